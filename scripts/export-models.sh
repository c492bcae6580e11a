#!/usr/bin/env bash
# Quantize the shipped float models to the int8 blobs models/<shape>.hcm and
# write each blob's card (models/<shape>/int8.json): calibration set, the
# core checked against the reference bit for bit, int8/float agreement and
# int8 figures on the fresh test sets.
#
#   scripts/export-models.sh [WORK_DIR] [SHAPES...]   (needs jq; HANDCOUNT=binary)
#
# Calibration: 256 captures of a simulated `--counts paper` set of seed 11
# (no training epoch and no test set draws from it); the familiarity
# statistics on 2,000 balanced captures of seed 11 (`--familiarity-data`:
# every count's spread known, not only the paper mix's common ones); fresh test sets: 2,000
# captures of seed 12 with the paper's count distribution (the set
# scripts/train-models.sh scores), and 2,000 balanced captures of seed 15.
# Count prior: the blob carries the model's own scores (trained on balanced
# counts); the task's prior is applied at decision time, so each set is
# scored with the prior of its counts: `--prior paper` on the paper set
# (int8 and float alike, and their agreement), `--prior uniform` on the
# balanced one.
set -euo pipefail
source "$(dirname "$0")/card-section.sh"
work=${1:-/tmp/handcount-export}
shift || true
shapes=${*:-sphere cylinder cube}
bin=${HANDCOUNT:-target/release/handcount}
mkdir -p "$work"
for shape in $shapes; do
  train="$work/$shape-calibration" fresh="$work/$shape-fresh" balanced="$work/$shape-balanced"
  familiar="$work/$shape-familiarity"
  [[ -d "$train" ]] || $bin simulate --shape "$shape" --n 2000 --seed 11 --counts paper --out "$train"
  [[ -d "$familiar" ]] || $bin simulate --shape "$shape" --n 2000 --seed 11 --counts balanced --out "$familiar"
  [[ -d "$fresh" ]] || $bin simulate --shape "$shape" --n 2000 --seed 12 --counts paper --out "$fresh"
  [[ -d "$balanced" ]] || $bin simulate --shape "$shape" --n 2000 --seed 15 --counts balanced --out "$balanced"
  $bin export --model "models/$shape/model.bpk" --calibration "$train" --captures 256 --familiarity-data "$familiar" \
    --out "models/$shape.hcm" --force
  $bin verify --model "models/$shape.hcm" --data "$fresh" --float "models/$shape/model.bpk" --prior paper --report "$work/$shape-verify.json" \
    || echo "warning: $shape: the core and the reference differ"
  $bin eval --model "models/$shape.hcm" --data "$fresh" --prior paper --report "$work/$shape-int8-fresh.json" \
    --confusion "models/$shape/confusion-int8-fresh.png" > /dev/null
  $bin eval --model "models/$shape.hcm" --data "$balanced" --prior uniform --report "$work/$shape-int8-balanced.json" \
    --confusion "models/$shape/confusion-int8-balanced.png" > /dev/null
  $bin eval --model "models/$shape/model.bpk" --data "$fresh" --prior paper --report "$work/$shape-float-fresh.json" > /dev/null
  jq -n --arg shape "$shape" --arg commit "$(git rev-parse --short HEAD)" --arg bytes "$(stat -c %s "models/$shape.hcm")" \
    --slurpfile v "$work/$shape-verify.json" --slurpfile q "$work/$shape-int8-fresh.json" \
    --slurpfile qb "$work/$shape-int8-balanced.json" \
    --slurpfile f "$work/$shape-float-fresh.json" --slurpfile dt "$train/dataset.json" \
    --slurpfile fd "$familiar/dataset.json" '{
      model: ($shape + " int8 blob for handcount-core"), file: ("../" + $shape + ".hcm"), bytes: ($bytes | tonumber),
      source: "model.bpk (this folder)", exported_at_commit: $commit,
      count_prior: "none folded in: the scores are the model own, trained on balanced counts; the task gives the prior at run time (count and eval --prior, the firmware prior= word)",
      calibration: { data: $dt[0].options, captures: 256,
                     familiarity_statistics: { data: $fd[0].options, captures: $fd[0].options.n,
                                               vector: "the pooled encoder features, a weight per count and feature",
                                               threshold: "1 % of those captures beyond it" },
                     ranges: "max of per-capture extremes, narrowed to the least-squares range",
                     equalization: "cross-layer, each channel scaled by (widest channel range / its range)^0.5",
                     bias_correction: "per channel: sum (w_q - w) * E[x], then one sweep of empirical correction (int8 reference mean vs float mean, layer by layer)" },
      fresh_test: { captures: $v[0].captures, core_equals_reference: $v[0].bit_exact, kernels: $v[0].kernels,
                    int8_float_agreement: $v[0].int8_float_agreement,
                    int8: { accuracy: $q[0].accuracy, rmse: $q[0].rmse, over_count_rate: $q[0].over_count_rate,
                            under_count_rate: $q[0].under_count_rate, per_count_accuracy: $q[0].per_count_accuracy },
                    decision_helper: $q[0].decision,
                    prior: "paper", familiarity: $q[0].familiarity,
                    float_same_prior: { accuracy: $f[0].accuracy, rmse: $f[0].rmse } },
      balanced_test: { captures: $qb[0].captures, seed: 15, prior: "uniform",
                       int8: { accuracy: $qb[0].accuracy, rmse: $qb[0].rmse, over_count_rate: $qb[0].over_count_rate,
                               under_count_rate: $qb[0].under_count_rate, per_count_accuracy: $qb[0].per_count_accuracy },
                       decision_helper: $qb[0].decision, familiarity: $qb[0].familiarity },
      goals: { int8_float_agreement: 0.995, accuracy_within: 0.005 }
    }' > "models/$shape/int8.json"
  jq -c '{shape: "'"$shape"'", agreement: .fresh_test.int8_float_agreement, int8: .fresh_test.int8.accuracy, float: .fresh_test.float_same_prior.accuracy}' "models/$shape/int8.json"
  replace_section "models/$shape/README.md" "## Int8 blob" <<MD
\`../$shape.hcm\` ($(jq -r .bytes "models/$shape/int8.json") bytes), exported from this checkpoint by \`scripts/export-models.sh\`, with the model's own scores (no count prior folded in: the task gives it at run time, \`--prior\`); its card is \`int8.json\` (calibration set, method, figures).

<!-- int8 figures table: written by \`cargo run -p handcount --example tables\` -->
<!-- end of shipped-models table -->
MD
done
cargo run -q --release -p handcount --example tables  # the cards' int8 figures and every table, from the JSON just written (handcount::tables)
