#!/usr/bin/env bash
# Two training recipes side by side: two runs on the same fresh simulated
# stream (same seeds, same schedule), each pinned to a core of its own with
# one replica so that both see the same machine, then both scored on a
# fresh 2,000-capture `--counts paper` set of the decide seed 13
# (docs/SEEDS.md: a choice made here must not read the report seed 12).
# What differs is only what the two option sets say.
#
#   scripts/side-by-side.sh WORK_DIR SHAPE TAG NAME_A "OPTIONS_A" NAME_B "OPTIONS_B"   (needs jq)
#
# e.g. scripts/side-by-side.sh /tmp/hc sphere widths base "" wide "--widths 16,24,48,128"
# Runs land in WORK_DIR/side-by-side/TAG/SHAPE-NAME; a killed pair resumes
# where it stopped when started again. EPOCHS (stage 1, default 2), CAPTURES
# (per epoch, default 10000), EXTRA (more `train` options for both runs).
set -euo pipefail
work=$1 shape=$2 tag=$3 name_a=$4 opts_a=$5 name_b=$6 opts_b=$7
epochs=${EPOCHS:-2} captures=${CAPTURES:-10000}
read -ra extra <<< "${EXTRA:-}"
bin=${HANDCOUNT:-target/release/handcount}
fresh="$work/sets/$shape-decide-13"
[[ -d "$fresh" ]] || $bin simulate --shape "$shape" --n 2000 --seed 13 --counts paper --out "$fresh"
common=(train --simulate "$shape" --captures-per-epoch "$captures" --sim-seed 400 --contrastive-epochs "$epochs"
        --classifier-epochs 1 --finetune-epochs 0 --replicas 1 "${extra[@]}")
run() {  # run CORE NAME OPTIONS: train (resuming) and score one variant
  local core=$1 dir="$work/side-by-side/$tag/$shape-$2"
  read -ra opts <<< "$3"
  mkdir -p "$dir"
  until [[ -f "$dir/model.bpk" ]]; do
    resume=(); [[ -f "$dir/checkpoint.bin" ]] && resume=(--resume)
    taskset -c "$core" $bin "${common[@]}" "${opts[@]}" --out "$dir" "${resume[@]}" >> "$dir/log.txt" 2>&1
  done
  taskset -c "$core" $bin eval --model "$dir/model.bpk" --data "$fresh" --report "$dir/eval-fresh.json" > /dev/null
}
run 0 "$name_a" "$opts_a" & a=$!
run 1 "$name_b" "$opts_b" & b=$!
wait $a $b
for name in "$name_a" "$name_b"; do
  dir="$work/side-by-side/$tag/$shape-$name"
  printf '%-22s %5.1f min  probe by epoch %s  classifier held-out %5.1f %%  fresh %5.1f %% (RMSE %.3f)\n' \
    "$(basename "$dir")" "$(jq '[.report.history[] | select(.inherited | not) | .seconds] | add / 60' "$dir/train.json")" \
    "$(jq -r '[.report.history[] | select(.stage == 1 and (.inherited | not)) | .probe_accuracy * 1000 | round / 10] | map(tostring) | join(" / ")' "$dir/train.json")" \
    "$(jq '[.report.history[] | select(.stage == 2 and (.inherited | not))] | last | .test_accuracy * 100' "$dir/train.json")" \
    "$(jq '.accuracy * 100' "$dir/eval-fresh.json")" "$(jq .rmse "$dir/eval-fresh.json")"
done
