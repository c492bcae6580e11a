#!/usr/bin/env bash
# How the shipped models fare on a look no training run saw, and after
# fine-tuning on a few hundred captures of it (the recorded-captures issue's
# measurement), written into each model card: models/<shape>/shifted.json and
# the card's section "## A look it never saw, and fine-tuning".
#
#   scripts/fine-tune-report.sh [WORK_DIR] [SHAPE...]   (default /tmp/hc, all three; needs jq)
#
# The look: `handcount simulate --style shifted --size 96 --counts paper`
# (docs/lab/fine-tuning.md), standing in for a user's
# recorded set. Test set: seed 41, 1,000 captures. Fine-tuning sets: seed 40,
# 300 captures, and its first 100. Each fine-tuning is the recipe of
# docs/lab/fine-tuning.md (`handcount train --data SET --init models/SHAPE/model.bpk
# --contrastive-epochs 5 --classifier-epochs 5 --lr 3e-4 --warmup-steps 10`,
# the folder's 9:1 split), exported with `--calibration SET` and scored with `--prior paper`,
# and scored int8 through the core on the shifted test set and on the normal
# fresh set (seed 12, 2,000 captures, the one the card's other figures use).
# This is the earlier recipe's measurement, kept for the cards' history;
# scripts/transfer-report.sh measures `handcount fine-tune` (the README's).
# Runs are kept under WORK_DIR/runs and reused when the script runs again
# (remove them after the models change).
# MODELS=DIR reads DIR/<shape>.hcm and DIR/<shape>/model.bpk and writes the
# card there instead of models/ (a candidate model before it ships).
set -euo pipefail
source "$(dirname "$0")/card-section.sh"
work=${1:-/tmp/hc}; shift || true
shapes=${*:-sphere cylinder cube}
bin=${HANDCOUNT:-target/release/handcount}
models=${MODELS:-models}
recipe=(--contrastive-epochs 5 --classifier-epochs 5 --lr 3e-4 --warmup-steps 10)
runs_dir=$work/runs; [[ $models == models ]] || runs_dir=$work/runs/$(basename "$models")
mkdir -p "$runs_dir"
shifted() { # shifted SHAPE SEED N DIR
  [[ -d "$4" ]] || $bin simulate --shape "$1" --style shifted --size 96 --counts paper --seed "$2" --n "$3" --out "$4" > /dev/null
}
for shape in $shapes; do
  test="$work/$shape-shifted-test" fresh="$work/$shape-fresh"
  shifted "$shape" 41 1000 "$test"
  [[ -d "$fresh" ]] || $bin simulate --shape "$shape" --n 2000 --seed 12 --counts paper --out "$fresh" > /dev/null
  $bin eval --model "$models/$shape.hcm" --data "$test" --prior paper --report "$runs_dir/$shape-zero-shot-shifted.json" > /dev/null
  $bin eval --model "$models/$shape.hcm" --data "$fresh" --prior paper --report "$runs_dir/$shape-zero-shot-normal.json" > /dev/null
  runs=()
  for n in 100 300; do
    set_dir="$work/$shape-shifted-$n" run="$runs_dir/$shape-fine-tuned-$n"
    shifted "$shape" 40 "$n" "$set_dir"
    if [[ ! -f "$run/timing.json" ]]; then
      t0=$(date +%s.%N)
      $bin train --data "$set_dir" --init "$models/$shape/model.bpk" "${recipe[@]}" --out "$run" --force
      t1=$(date +%s.%N)
      $bin export --model "$run/model.bpk" --calibration "$set_dir" --out "$run/$shape.hcm" --force
      t2=$(date +%s.%N)
      jq -n --arg t "$(echo "$t1 - $t0" | bc)" --arg e "$(echo "$t2 - $t1" | bc)" \
        '{train_seconds: ($t | tonumber), export_seconds: ($e | tonumber)}' > "$run/timing.json"
    fi
    $bin eval --model "$run/$shape.hcm" --data "$test" --prior paper --report "$run/eval-shifted.json" > /dev/null
    $bin eval --model "$run/$shape.hcm" --data "$fresh" --prior paper --report "$run/eval-normal.json" > /dev/null
    runs+=("$run")
  done
  jq -n --arg shape "$shape" --arg commit "$(git rev-parse --short HEAD)" --arg recipe "${recipe[*]}" \
    --slurpfile zs "$runs_dir/$shape-zero-shot-shifted.json" --slurpfile zn "$runs_dir/$shape-zero-shot-normal.json" \
    --slurpfile ds "$test/dataset.json" \
    --slurpfile t1 "${runs[0]}/train.json" --slurpfile s1 "${runs[0]}/eval-shifted.json" --slurpfile n1 "${runs[0]}/eval-normal.json" --slurpfile m1 "${runs[0]}/timing.json" \
    --slurpfile t3 "${runs[1]}/train.json" --slurpfile s3 "${runs[1]}/eval-shifted.json" --slurpfile n3 "${runs[1]}/eval-normal.json" --slurpfile m3 "${runs[1]}/timing.json" '
    def scores(e): { accuracy: e.accuracy, rmse: e.rmse, over_count_rate: e.over_count_rate, under_count_rate: e.under_count_rate,
                     per_count_accuracy: e.per_count_accuracy, look_again_rate: e.decision.look_again_rate,
                     acted_over_count_rate: e.decision.acted_over_count_rate };
    def tuned(n; t; s; nn; m): { captures: n, train_seconds: m.train_seconds, export_seconds: m.export_seconds,
                     held_out_split: { captures: (t.report.test_captures | length), before: t.report.init_comparison.before, after: t.report.init_comparison.after },
                     shifted: scores(s), normal: scores(nn) };
    { shape: $shape, measured_at_commit: $commit, model: ("../" + $shape + ".hcm and the model.bpk it was exported from"),
      shifted_test: { options: $ds[0].options, per_count: $ds[0].report.per_count },
      fine_tuning: { recipe: ("handcount train --data SET --init model.bpk " + $recipe), export: "--calibration SET; eval --prior paper",
                     sets: "seed 40, --style shifted --size 96 --counts paper: 300 captures and its first 100 (9:1 split inside)" },
      zero_shot: { shifted: scores($zs[0]), normal: scores($zn[0]) },
      fine_tuned: [ tuned(100; $t1[0]; $s1[0]; $n1[0]; $m1[0]), tuned(300; $t3[0]; $s3[0]; $n3[0]; $m3[0]) ],
      targets: { shifted_zero_shot_accuracy: 0.90, fine_tuned_300_accuracy: 0.97, fine_tuned_300_rmse: 0.2,
                 normal_points_lost_at_most: 1.0, fine_tuning_minutes_at_most: 10 } }' > "$models/$shape/shifted.json"
  j="$models/$shape/shifted.json"
  replace_section "$models/$shape/README.md" "## A look it never saw, and fine-tuning" <<MD
The int8 blob through the core on a look no training run saw (objects like
the paper's real ones, other surfaces and light, wider cameras, blur, JPEG
views at 96 px; \`handcount simulate --style shifted\`, 1,000 captures of
seed 41), as shipped and after fine-tuning on 100 or 300 captures of that
look (seed 40; \`$(jq -r .fine_tuning.recipe "$j")\`, then \`export
$(jq -r .fine_tuning.export "$j")\`), with the normal fresh set beside it
(seed 12, 2,000 captures). Measured by \`scripts/fine-tune-report.sh\` at
commit \`$(jq -r .measured_at_commit "$j")\`; every figure in \`shifted.json\`.

<!-- shifted look table: written by \`cargo run -p handcount --example tables\` -->
<!-- end of shipped-models table -->

Held-out split of the fine-tuning set (its 10 / 30 captures), before -> after:
$(jq -r '[.fine_tuned[] | "\(.captures) captures \(.held_out_split.before * 10000 | round / 100) -> \(.held_out_split.after * 10000 | round / 100) %"] | join("; ")' "$j").
Targets (the recorded-captures issue): zero-shot >= 90 %; after 300 captures
>= 97 % with RMSE <= 0.2, at most 1 point lost on the normal set, fine-tuning
<= 10 minutes.
MD
  jq -c '{shape, zero_shot: .zero_shot.shifted.accuracy, ft100: .fine_tuned[0].shifted.accuracy, ft300: .fine_tuned[1].shifted.accuracy, ft300_normal: .fine_tuned[1].normal.accuracy}' "$j"
done
# The card's tables, from the JSON just written (handcount::tables; the
# repository's models/ only: another MODELS folder keeps its blocks empty).
if [[ $models == models ]]; then cargo run -q --release -p handcount --example tables; fi
