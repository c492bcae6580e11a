#!/usr/bin/env bash
# The ablation of docs/lab/ablation-supcon-memory.md: per shape, SupCon+Fourier (w1 = 0.5), plain
# SupCon (w1 = 0) and the same network trained with cross-entropy alone, each
# given about the same budget (~6 minutes on one core of the dev machine, far
# less than the shipped models' ~35), on the training sets of
# scripts/train-models.sh; each scored on its held-out split and the fresh set.
#
#   scripts/ablation.sh [WORK_DIR] [SHAPE...]   (default: /tmp/hc, all three)
set -euo pipefail
work=${1:-/tmp/hc}; shift || true
shapes=${*:-sphere cylinder cube}
bin=${HANDCOUNT:-target/release/handcount}
# shape:SupCon stage-1 epochs:stage-2 epochs:cross-entropy epochs
for spec in sphere:2:2:4 cylinder:1:2:2 cube:7:5:12; do
  IFS=: read -r shape e1 e2 ece <<<"$spec"
  [[ " $shapes " == *" $shape "* ]] || continue
  for variant in supcon-fourier supcon-plain cross-entropy; do
    run="$work/ablation/$shape-$variant"
    case $variant in
      supcon-fourier) args=(--contrastive-epochs "$e1" --classifier-epochs "$e2" --fourier-weight 0.5) ;;
      supcon-plain) args=(--contrastive-epochs "$e1" --classifier-epochs "$e2" --fourier-weight 0) ;;
      cross-entropy) args=(--objective cross-entropy --contrastive-epochs 0 --classifier-epochs "$ece") ;;
    esac
    [[ -f "$run/model.bpk" ]] || $bin train --data "$work/$shape-train" --out "$run" "${args[@]}"
    $bin eval --model "$run/model.bpk" --data "$work/$shape-train" --held-out --report "$run/eval-held-out.json" >/dev/null
    $bin eval --model "$run/model.bpk" --data "$work/$shape-fresh" --report "$run/eval-fresh.json" >/dev/null
  done
done
# One line per run: name, minutes, held-out and fresh accuracy and RMSE (needs jq).
for run in "$work"/ablation/*/; do
  printf '%-28s %5.1f min  held-out %5.1f %% rmse %.3f  fresh %5.1f %% rmse %.3f\n' "$(basename "$run")" \
    "$(jq '.report.seconds / 60' "$run/train.json")" \
    "$(jq '.accuracy * 100' "$run/eval-held-out.json")" "$(jq .rmse "$run/eval-held-out.json")" \
    "$(jq '.accuracy * 100' "$run/eval-fresh.json")" "$(jq .rmse "$run/eval-fresh.json")"
done
