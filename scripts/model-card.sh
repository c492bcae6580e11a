#!/usr/bin/env bash
# Copy a finished training run into models/<shape>/ and write its model card
# (card.json for tools, README.md for people) from the run's own reports.
#
#   [SOURCE_COMMIT=abc1234] scripts/model-card.sh SHAPE RUN_DIR TRAIN_DATA FRESH_DATA   (needs jq)
set -euo pipefail
shape=$1 run=$2 train=$3 fresh=$4
out=models/$shape
mkdir -p "$out"
cp "$run"/{model.bpk,train.json,curves.png,eval-held-out.json,eval-fresh.json,confusion-held-out.png,confusion-fresh.png} "$out/"
commit=${SOURCE_COMMIT:-$(git rev-parse --short HEAD)}  # the commit the training binary was built from
jq -n --arg shape "$shape" --arg commit "$commit" \
  --slurpfile t "$run/train.json" --slurpfile h "$run/eval-held-out.json" --slurpfile f "$run/eval-fresh.json" \
  --slurpfile dt "$train/dataset.json" --slurpfile df "$fresh/dataset.json" '{
    model: ($shape + " float checkpoint (Burn burnpack), SupCon + Fourier"),
    file: "model.bpk",
    source_commit: $commit,
    training: { config: $t[0].config, minutes: ($t[0].report.seconds / 60), macs_per_capture: $t[0].macs_per_input,
                machine: "2-core x86_64 dev machine, one core (flex backend is single-threaded here)" },
    training_data: { generator: $dt[0].generator, options: $dt[0].options, per_count: $dt[0].report.per_count },
    fresh_test_data: { options: $df[0].options, per_count: $df[0].report.per_count },
    held_out: { captures: $h[0].captures, accuracy: $h[0].accuracy, rmse: $h[0].rmse,
                over_count_rate: $h[0].over_count_rate, under_count_rate: $h[0].under_count_rate,
                per_count_accuracy: $h[0].per_count_accuracy },
    fresh: { captures: $f[0].captures, accuracy: $f[0].accuracy, rmse: $f[0].rmse,
             over_count_rate: $f[0].over_count_rate, under_count_rate: $f[0].under_count_rate,
             per_count_accuracy: $f[0].per_count_accuracy },
    targets: { accuracy: 0.97, rmse: 0.2 }
  }' > "$out/card.json"
pct() { jq -r "$1 * 1000 | round / 10" "$out/card.json"; }
num() { jq -r "$1 * 1000 | round / 1000" "$out/card.json"; }
cat > "$out/README.md" <<MD
# $shape model (float)

\`model.bpk\`: the $shape counting network (residual CNN encoder, projection
head, Fourier term, dense classifier; $(jq -r .training.macs_per_capture "$out/card.json") multiply-accumulates per
capture), trained with \`handcount train\` (SupCon with the Fourier term, then
the classifier) at commit \`$commit\` in $(jq -r ".training.minutes * 10 | round / 10" "$out/card.json") minutes on one core of the 2-core dev
machine. Full options in \`train.json\` and \`card.json\`.

Data: $(jq -r .training_data.options.n "$out/card.json") simulated captures, \`--counts paper\`, seed
$(jq -r .training_data.options.seed "$out/card.json"), 64x64 views (per count: $(jq -c .training_data.per_count "$out/card.json"));
9:1 split by capture (training seed $(jq -r .training.config.seed "$out/card.json")). Fresh test set: 2,000 captures,
\`--counts paper\`, seed $(jq -r .fresh_test_data.options.seed "$out/card.json").

| test set | captures | accuracy | RMSE | over-count | under-count |
| --- | --- | --- | --- | --- | --- |
| held-out split | $(jq -r .held_out.captures "$out/card.json") | $(pct .held_out.accuracy) % | $(num .held_out.rmse) | $(pct .held_out.over_count_rate) % | $(pct .held_out.under_count_rate) % |
| fresh, seed $(jq -r .fresh_test_data.options.seed "$out/card.json") | $(jq -r .fresh.captures "$out/card.json") | $(pct .fresh.accuracy) % | $(num .fresh.rmse) | $(pct .fresh.over_count_rate) % | $(pct .fresh.under_count_rate) % |

Targets: accuracy >= 97 %, RMSE <= 0.2 — **not met** (see docs/TRAINING.md).
Confusion matrices: \`confusion-held-out.png\`, \`confusion-fresh.png\`; curves:
\`curves.png\`. Reproduce with \`scripts/train-models.sh /tmp/hc $shape\`; score with

    handcount eval --model models/$shape/model.bpk --data DIR [--held-out]
MD
echo "wrote $out"
