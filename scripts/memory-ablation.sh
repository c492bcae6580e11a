#!/usr/bin/env bash
# The SupCon memory (`train --memory N`) against none, side by side: two runs
# from scratch on the same fresh simulated stream (same seeds, same schedule),
# each pinned to a core of its own (one replica each) so that both see the
# same machine, then both scored on the fresh seed-12 `--counts paper` set.
#
#   scripts/memory-ablation.sh [WORK_DIR] [SHAPE] [MEMORY]   (default /tmp/hc sphere 1024; needs jq)
#
# EPOCHS (stage 1, default 2), CAPTURES (per epoch, default 10000): small on
# purpose (about 12 minutes here): it asks whether the memory speeds early
# learning, which is what the 90-minute training target needs. EXTRA: more
# `train` options for both runs (e.g. "--init models/sphere/model.bpk --batch
# 64 --lr 2e-4" to compare them as continuations of a trained model), TAG: a
# name for the pair's folders (default from-scratch).
set -euo pipefail
work=${1:-/tmp/hc} shape=${2:-sphere} memory=${3:-1024}
epochs=${EPOCHS:-2} captures=${CAPTURES:-10000} tag=${TAG:-from-scratch}
read -ra extra <<< "${EXTRA:-}"
bin=${HANDCOUNT:-target/release/handcount}
fresh="$work/sets/$shape-fresh"
[[ -d "$fresh" ]] || $bin simulate --shape "$shape" --n 2000 --seed 12 --counts paper --out "$fresh"
common=(train --simulate "$shape" --captures-per-epoch "$captures" --sim-seed 400 --contrastive-epochs "$epochs"
        --classifier-epochs 1 --finetune-epochs 0 --replicas 1 "${extra[@]}")
run() {  # run CORE NAME ARGS...: train (resuming) and score one variant
  local core=$1 name=$2; shift 2
  local dir="$work/memory-ablation/$tag/$shape-$name"
  mkdir -p "$dir"
  until [[ -f "$dir/model.bpk" ]]; do
    resume=(); [[ -f "$dir/checkpoint.bin" ]] && resume=(--resume)
    taskset -c "$core" $bin "${common[@]}" "$@" --out "$dir" "${resume[@]}" >> "$dir/log.txt" 2>&1
  done
  taskset -c "$core" $bin eval --model "$dir/model.bpk" --data "$fresh" --report "$dir/eval-fresh.json" > /dev/null
}
run 0 none --memory 0 & a=$!
run 1 "memory-$memory" --memory "$memory" & b=$!
wait $a $b
for dir in "$work/memory-ablation/$tag/$shape-none" "$work/memory-ablation/$tag/$shape-memory-$memory"; do
  printf '%-22s %5.1f min  probe by epoch %s  classifier held-out %5.1f %%  fresh %5.1f %% (RMSE %.3f)\n' \
    "$(basename "$dir")" "$(jq '[.report.history[] | select(.inherited | not) | .seconds] | add / 60' "$dir/train.json")" \
    "$(jq -r '[.report.history[] | select(.stage == 1 and (.inherited | not)) | .probe_accuracy * 1000 | round / 10] | map(tostring) | join(" / ")' "$dir/train.json")" \
    "$(jq '[.report.history[] | select(.stage == 2 and (.inherited | not))] | last | .test_accuracy * 100' "$dir/train.json")" \
    "$(jq '.accuracy * 100' "$dir/eval-fresh.json")" "$(jq .rmse "$dir/eval-fresh.json")"
done
