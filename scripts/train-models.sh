#!/usr/bin/env bash
# Reproduce the shipped float models in models/<shape>/: simulate each shape's
# training set (--counts paper, the paper's set sizes, seed 11) and a fresh
# 2,000-capture test set (seed 12), train SupCon+Fourier, score the held-out
# split and the fresh set, copy the run into models/ with its model card. One
# shape takes about 30 minutes on one core of the 2-core dev machine (Burn's
# flex backend runs this network on one thread): run two shapes at once.
#
#   scripts/train-models.sh [WORK_DIR] [SHAPE...]     (default: /tmp/hc, all three)
set -euo pipefail
work=${1:-/tmp/hc}; shift || true
shapes=${*:-sphere cylinder cube}
bin=${HANDCOUNT:-target/release/handcount}
cargo build --release -p handcount
mkdir -p "$work"
# shape:captures:stage-1 epochs:stage-2 epochs (sized for ~35 min on one core)
for spec in sphere:6300:11:10 cylinder:10799:7:6 cube:1800:40:20; do
  IFS=: read -r shape n e1 e2 <<<"$spec"
  [[ " $shapes " == *" $shape "* ]] || continue
  [[ -d "$work/$shape-train" ]] || $bin simulate --shape "$shape" --n "$n" --seed 11 --counts paper --out "$work/$shape-train"
  [[ -d "$work/$shape-fresh" ]] || $bin simulate --shape "$shape" --n 2000 --seed 12 --counts paper --out "$work/$shape-fresh"
  run="$work/runs/$shape"
  resume=(); [[ -f "$run/checkpoint.bin" && ! -f "$run/model.bpk" ]] && resume=(--resume)
  [[ -f "$run/model.bpk" ]] || \
    $bin train --data "$work/$shape-train" --out "$run" --contrastive-epochs "$e1" --classifier-epochs "$e2" "${resume[@]}"
  $bin eval --model "$run/model.bpk" --data "$work/$shape-train" --held-out \
    --report "$run/eval-held-out.json" --confusion "$run/confusion-held-out.png"
  $bin eval --model "$run/model.bpk" --data "$work/$shape-fresh" \
    --report "$run/eval-fresh.json" --confusion "$run/confusion-fresh.png"
  scripts/model-card.sh "$shape" "$run" "$work/$shape-train" "$work/$shape-fresh"
done
