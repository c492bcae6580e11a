#!/usr/bin/env bash
# Copy a finished training run into models/<shape>/ and write its model card
# (card.json for tools, README.md for people) from the run's own reports:
# options, training minutes, the learning curve (held-out accuracy against
# training minutes), and the scores on a fresh `--counts paper` set and a
# fresh balanced set.
#
#   [SOURCE_COMMIT=abc1234] [INIT_NOTE="..."] scripts/model-card.sh SHAPE RUN_DIR FRESH_DATA BALANCED_DATA   (needs jq)
#
# INIT_NOTE: for a run continued with --init, what its starting model was
# (its path in train.json may be a temporary copy).
set -euo pipefail
shape=$1 run=$2 fresh=$3 balanced=$4
out=models/$shape
mkdir -p "$out"
rm -f "$out"/{eval-held-out.json,confusion-held-out.png}  # folder-split runs only
cp "$run"/{model.bpk,train.json,curves.png,eval-fresh.json,eval-balanced.json,confusion-fresh.png,confusion-balanced.png} "$out/"
commit=${SOURCE_COMMIT:-$(git rev-parse --short HEAD)}  # the commit the training binary was built from
jq -n --arg shape "$shape" --arg commit "$commit" \
  --slurpfile t "$run/train.json" --slurpfile f "$run/eval-fresh.json" --slurpfile b "$run/eval-balanced.json" \
  --slurpfile df "$fresh/dataset.json" --slurpfile db "$balanced/dataset.json" '
  def scores(e): { captures: e.captures, accuracy: e.accuracy, rmse: e.rmse, over_count_rate: e.over_count_rate,
                   under_count_rate: e.under_count_rate, per_count_accuracy: e.per_count_accuracy };
  {
    model: ($shape + " float checkpoint (Burn burnpack), SupCon + Fourier"
            + (if ($t[0].config.density_weight // 0) > 0 then " with the density loss" else "" end)
            + (if $t[0].config.finetune_epochs > 0 then ", fine-tuned end to end" else "" end)),
    file: "model.bpk",
    source_commit: $commit,
    training: { config: $t[0].config, minutes: ($t[0].history // $t[0].report.history | last.minutes),
                macs_per_capture: $t[0].macs_per_input,
                machine: ("2-core x86_64 dev machine, both cores (" + ($t[0].config.replicas | tostring) + " replicas)") },
    init: $t[0].config.init, init_comparison: $t[0].report.init_comparison,
    curve: [ $t[0].report.history[] | { stage, epoch, minutes, loss, inherited: (.inherited // false),
             held_out_accuracy: (.test_accuracy // .probe_accuracy), measure: (if .stage == 1 then "centroid probe" else "classifier" end) } ],
    fresh_test_data: { options: $df[0].options, per_count: $df[0].report.per_count },
    balanced_test_data: { options: $db[0].options, per_count: $db[0].report.per_count },
    fresh: scores($f[0]),
    balanced: scores($b[0]),
    targets: { accuracy: 0.97, rmse: 0.2, over_count_rate: 0.02, balanced_per_count: 0.9 }
  }' > "$out/card.json"
sim() { jq -r ".training.config.simulate.$1" "$out/card.json"; }
met() {  # met ACC RMSE OVER BALANCED_MIN
  jq -r "if .fresh.accuracy >= .targets.accuracy and .fresh.rmse <= .targets.rmse and .fresh.over_count_rate <= .targets.over_count_rate
         and ([.balanced.per_count_accuracy[] | select(. != null)] | min) >= .targets.balanced_per_count then \"met\" else \"**not met**\" end" "$out/card.json"
}
{
cat <<MD
# $shape model (float)

\`model.bpk\`: the $shape counting network (residual CNN encoder$(jq -r '(.training.config.net.extra_blocks // .training.config.depth // [0,0,0]) as $d | if ($d | add) > 0 then ", with \($d | map(tostring) | join(" / ")) stride-1 residual blocks after its three down blocks (`--depth \($d | map(tostring) | join(","))`)" else "" end' "$out/card.json"), projection
head, Fourier term, dense classifier; $(jq -r .training.macs_per_capture "$out/card.json") multiply-accumulates per
capture), trained with \`handcount train --simulate $shape\` at commit \`$commit\`
in $(jq -r ".training.minutes * 10 | round / 10" "$out/card.json") minutes on the 2-core dev machine (both cores,
$(jq -r .training.config.replicas "$out/card.json") replicas): SupCon with the Fourier term ($(jq -r .training.config.contrastive_epochs "$out/card.json") epochs$(jq -r 'if (.training.config.density_weight // 0) > 0 then ", with the density loss at weight \(.training.config.density_weight): a training-only head on the encoder'"'"'s last map learns where each simulated object is" else "" end' "$out/card.json")), the classifier on the
frozen encoder ($(jq -r .training.config.classifier_epochs "$out/card.json"))$(jq -r 'if .training.config.finetune_epochs > 0 then ", then everything end to end (\(.training.config.finetune_epochs))" else " (no end-to-end stage)" end' "$out/card.json"), $(jq -r .training.config.schedule "$out/card.json") learning
rate. Full options in \`train.json\` and \`card.json\`.
$(jq -r 'if .init == null then "" else "\nContinued from a trained model (`--init`): \(.init)'"${INIT_NOTE:+ ($INIT_NOTE)}"', whose own run is the\nfirst part of the curve below (marked *inherited*); the minutes count both runs.\nOn this run'"'"'s held-out set: \(.init_comparison.before * 1000 | round / 10) % at the start, \(.init_comparison.after * 1000 | round / 10) % after.\n" end' "$out/card.json")

Data: every epoch $(sim captures_per_epoch) fresh simulated captures, counts balanced (training
stream seed $(sim seed)); held out: a fixed set of $(sim held_out_captures) captures, \`--counts $(sim held_out_counts)\`,
seed $(sim held_out_seed). Test sets (seeds no training saw): 2,000 captures \`--counts paper\`, seed
$(jq -r .fresh_test_data.options.seed "$out/card.json"), and 2,000 balanced captures, seed $(jq -r .balanced_test_data.options.seed "$out/card.json").

<!-- test sets table: written by \`cargo run -p handcount --example tables\` -->
<!-- end of shipped-models table -->

Targets (accuracy >= 97 %, RMSE <= 0.2, over-count <= 2 % on the paper set,
every count >= 90 % on the balanced set): $(met). Confusion matrices:
\`confusion-fresh.png\`, \`confusion-balanced.png\`.

## Learning curve

Held-out accuracy against training minutes (stage 1: nearest-centroid probe
of z'; stages 2 and 3: the classifier), from \`train.json\`:

![curves](curves.png)

<!-- learning curve table: written by \`cargo run -p handcount --example tables\` -->
<!-- end of shipped-models table -->

Reproduce with \`scripts/train-models.sh /tmp/hc $shape\`; score with

    handcount eval --model models/$shape/model.bpk --data DIR
MD
} > "$out/README.md"
cargo run -q --release -p handcount --example tables  # the card's tables, from the JSON just written (handcount::tables)
echo "wrote $out"
