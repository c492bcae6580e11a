#!/usr/bin/env bash
# How the shipped blobs transfer to a cell no training run saw: the second
# look (`handcount second-look`, an independent renderer: another gripper,
# objects, rig, light and sensor), zero-shot as recorded, zero-shot with the
# crops `handcount calibrate` finds, and after the README's fine-tune
# (`handcount fine-tune`) on 300 captures, and on 3,000. Writes models/<shape>/transfer.json
# and the card's section "## A second look: another renderer's cell".
#
#   scripts/transfer-report.sh [WORK_DIR] [SHAPE...]   (default /tmp/hc-transfer, all three; needs jq)
#
# Seeds (docs/SEEDS.md): fine-tuning set 73 (its own calibrate), test set 74
# (the crops copied from 73: the same cameras), 300 captures each,
# --counts paper, so they are scored with the paper's count prior (`eval
# --prior paper`). The larger fine-tuning set: 3,000 captures of seed 77
# (crops copied from 73). No recipe choice was made on them (those used 71,
# 72 and 76).
# Sets and runs under WORK_DIR are reused when the script runs again.
set -euo pipefail
source "$(dirname "$0")/card-section.sh"
work=${1:-/tmp/hc-transfer}; shift || true
shapes=${*:-sphere cylinder cube}
bin=${HANDCOUNT:-target/release/handcount}
mkdir -p "$work"
look() { # look SHAPE SEED DIR [CAPTURES]
  [[ -d "$3" ]] || $bin second-look --shape "$1" --n "${4:-300}" --seed "$2" --counts paper --out "$3" > /dev/null
}
fine_tune() { # fine_tune SET RUN SHAPE: the recipe with its defaults, timed (a run already timed is reused)
  if [[ ! -f "$2/timing.json" ]]; then
    mkdir -p "$2"
    t0=$(date +%s.%N)
    $bin fine-tune --data "$1" --init "models/$3/model.bpk" --out "$2" --force > "$2/fine-tune.log"
    jq -n --arg t "$(echo "$(date +%s.%N) - $t0" | bc)" '{seconds: ($t | tonumber)}' > "$2/timing.json"
  fi
}
for shape in $shapes; do
  tune="$work/$shape-73" test="$work/$shape-74" plain="$work/$shape-74-uncropped" run="$work/runs/$shape"
  look "$shape" 73 "$tune"
  look "$shape" 74 "$plain"
  $bin calibrate "$tune" > "$work/$shape-crops.txt"
  [[ -d "$test" ]] || cp -r "$plain" "$test"
  $bin calibrate "$test" --from "$tune" > /dev/null
  $bin eval --model "models/$shape.hcm" --data "$plain" --prior paper --report "$work/$shape-zero-shot.json" > /dev/null
  $bin eval --model "models/$shape.hcm" --data "$test" --prior paper --report "$work/$shape-zero-shot-cropped.json" > /dev/null
  fine_tune "$tune" "$run" "$shape"
  $bin eval --model "$run/model.hcm" --data "$test" --prior paper --report "$run/eval-74.json" > /dev/null
  large="$work/$shape-77" large_run="$work/runs/$shape-3000"
  look "$shape" 77 "$large" 3000
  $bin calibrate "$large" --from "$tune" > /dev/null
  fine_tune "$large" "$large_run" "$shape"
  $bin eval --model "$large_run/model.hcm" --data "$test" --prior paper --report "$large_run/eval-74.json" > /dev/null
  jq -n --arg shape "$shape" --arg commit "$(git rev-parse --short HEAD)" \
    --slurpfile zs "$work/$shape-zero-shot.json" --slurpfile zc "$work/$shape-zero-shot-cropped.json" \
    --slurpfile ft "$run/eval-74.json" --slurpfile tr "$run/train.json" --slurpfile tm "$run/timing.json" \
    --slurpfile lft "$large_run/eval-74.json" --slurpfile ltr "$large_run/train.json" --slurpfile ltm "$large_run/timing.json" \
    --slurpfile ds "$test/dataset.json" '
    def scores(e): { accuracy: e.accuracy, rmse: e.rmse, over_count_rate: e.over_count_rate, under_count_rate: e.under_count_rate,
                     per_count_accuracy: e.per_count_accuracy, look_again_rate: e.decision.look_again_rate,
                     acted_over_count_rate: e.decision.acted_over_count_rate,
                     unfamiliar_rate: e.familiarity.unfamiliar_rate, wrong_flagged: e.familiarity.wrong_flagged,
                     wrong_not_acted: e.familiarity.wrong_not_acted };
    def tuned(e; tr; tm): scores(e) + { seconds: tm.seconds, kept_start: (tr.report.kept_start // false),
                   held_out_split: { captures: (tr.report.test_captures | length),
                                     before: tr.report.init_comparison.before, after: tr.report.init_comparison.after } };
    { shape: $shape, measured_at_commit: $commit, model: ("../" + $shape + ".hcm and model.bpk"),
      look: "handcount second-look --n 300 --counts paper; fine-tuning seed 73, test seed 74; the larger fine-tuning set 3,000 captures of seed 77 (docs/SEEDS.md)",
      crops: $ds[0].view_crops,
      zero_shot: scores($zs[0]), zero_shot_cropped: scores($zc[0]),
      fine_tuned: tuned($ft[0]; $tr[0]; $tm[0]),
      fine_tuned_3000: tuned($lft[0]; $ltr[0]; $ltm[0]),
      recipe: "handcount calibrate SET; handcount fine-tune --data SET --init model.bpk --out RUN (defaults)",
      targets: { zero_shot_accuracy: 0.90, fine_tuned_accuracy: 0.97, fine_tuned_rmse: 0.2, acted_over_count_rate: 0.005 } }' \
    > "models/$shape/transfer.json"
  j="models/$shape/transfer.json"
  replace_section "models/$shape/README.md" "## A second look: another renderer's cell" <<MD
The int8 blob through the core on captures from an independent renderer
(\`handcount second-look\`: another gripper, objects, camera rig with the
hand small and high in a 4:3 frame, studio light, sensor and JPEG; 300
captures of seed 74), as recorded, with the crops \`handcount calibrate\`
found on the fine-tuning set (seed 73), and after \`handcount fine-tune\` on
those 300 captures with its defaults (held-out split
$(jq -r '.fine_tuned.held_out_split | "\(.captures) captures, \(.before * 10000 | round / 100) -> \(.after * 10000 | round / 100) %"' "$j");
$(jq -r '.fine_tuned.seconds / 6 | round / 10' "$j") minutes with the export), and after the same
command on 3,000 captures of seed 77 (the same cameras: the crops copied
from 73; held-out split
$(jq -r '.fine_tuned_3000.held_out_split | "\(.captures) captures, \(.before * 10000 | round / 100) -> \(.after * 10000 | round / 100) %"' "$j");
$(jq -r '.fine_tuned_3000.seconds / 6 | round / 10' "$j") minutes). Measured by
\`scripts/transfer-report.sh\` at commit \`$(jq -r .measured_at_commit "$j")\`;
every figure in \`transfer.json\`.

<!-- second look table: written by \`cargo run -p handcount --example tables\` -->
<!-- end of shipped-models table -->

Targets (the transfer issue): zero-shot >= 90 %; fine-tuned >= 97 % with
RMSE <= 0.2, over-counts acted on <= 0.5 %, never below zero-shot. The
familiarity check (the unfamiliar-capture issue): most of the shipped
blob's wrong counts flagged zero-shot, at most 5 % of the captures flagged
after the fine-tune.
MD
  jq -c '{shape, zero_shot: .zero_shot.accuracy, cropped: .zero_shot_cropped.accuracy, fine_tuned: .fine_tuned.accuracy, rmse: .fine_tuned.rmse, acted: .fine_tuned.acted_over_count_rate, fine_tuned_3000: .fine_tuned_3000.accuracy}' "$j"
done
cargo run -q --release -p handcount --example tables  # the card's tables, from the JSON just written (handcount::tables)
