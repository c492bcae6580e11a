#!/usr/bin/env bash
# Reproduce the shipped float models in models/<shape>/: train each shape on
# fresh simulated captures every epoch (`handcount train --simulate`, 20,000
# balanced captures an epoch, training stream seed 100, a fixed held-out set
# of 1,000 `--counts paper` captures, seed 101), both cores (two replicas);
# then score a fresh 2,000-capture `--counts paper` test set (seed 12) and a
# fresh 2,000-capture balanced set (seed 15), and copy the run into models/
# with its model card. Where a shape's model was then trained on from that
# model (`--init`, a warm restart on a training stream of its own, seed 300),
# the script does the same and ships the continued run. A killed run resumes where it stopped (checkpoints
# after every epoch); run the script again.
#
#   scripts/train-models.sh [WORK_DIR] [SHAPE...]     (default: /tmp/hc, all three)
set -euo pipefail
work=${1:-/tmp/hc}; shift || true
shapes=${*:-sphere cylinder cube}
bin=${HANDCOUNT:-target/release/handcount}
cargo build --release -p handcount
mkdir -p "$work"
# Stage-1, stage-2 and stage-3 epochs of 20,000 captures (about 70-90 minutes
# a shape on the 2-core dev machine when nothing else runs). The sphere run
# keeps two end-to-end epochs (stage 3; held-out 95.9 % after stage 2, 95.8 /
# 96.0 % after: about no change, as in its first run); the later first runs
# stop after stage 2 (the cylinder's continuation has one end-to-end
# epoch). All three models train with the density loss from the start
# (docs/lab/density-loss.md: sphere int8 97.65 % against
# the continued model's 96.10 %, in 102 minutes; cylinder 94.25 % against
# 91.15 %, in 89.9; cube 98.60 % against 97.70 %, in 89.1). With the
# training kernels (2026-12-23) the cylinder's whole recipe, continuation
# included, took 89.1 minutes (145.6 before). The cylinder's encoder is
# deeper (`--depth 1,1,1`, a stride-1 residual block after each down block;
# docs/lab/depth.md): its first run reached in 69.1 minutes what the
# default's whole recipe did not in 89.1 (int8 95.65 against 95.00 % on the
# paper set, float 80.10 against 78.65 % on the balanced set); the cube's
# the same way in 78.7 minutes (int8 99.15 against 98.60 %, balanced 83.40
# against 78.75 %), and the sphere's in 74.2 (beside builds; int8 98.70
# against 97.65 %, balanced 92.50 against 89.40 %).
epochs_for() {
  case $1 in
    sphere) echo --contrastive-epochs 12 --classifier-epochs 2 --finetune-epochs 2 --density-weight 1 --depth 1,1,1 ;;
    *) echo --contrastive-epochs 12 --classifier-epochs 2 --finetune-epochs 0 --density-weight 1 --depth 1,1,1 ;;
  esac
}
# The continuation, per shape (empty: none; `--init` gives it the first
# run's network shape): the deep cylinder's, with the density loss kept on
# (2 + 1 + 1 epochs, batch 64, lr 4e-4; 17.9 minutes, 86.9 in all), took
# its held-out accuracy from 94.5 to 95.4 % and the balanced set from 80.10
# to 81.65 % (paper set level: int8 95.60 %). The
# default-depth cylinder's was 6 + 2 + 2 epochs; the sphere's and cube's old
# ones (8 + 2 epochs at a lower learning rate, before the density loss) are
# no longer needed.
continue_for() {
  case $1 in
    cylinder) echo --sim-seed 300 --contrastive-epochs 2 --classifier-epochs 1 --finetune-epochs 1 --density-weight 1 --batch 64 --lr 4e-4 ;;
    *) echo ;;
  esac
}
# train RUN ARGS...: train into RUN until its model exists, resuming.
train() {
  local run=$1; shift
  until [[ -f "$run/model.bpk" ]]; do
    resume=(); [[ -f "$run/checkpoint.bin" ]] && resume=(--resume)
    $bin train --simulate "$shape" --captures-per-epoch 20000 "$@" --out "$run" \
      --stop-after-epochs "${RESTART_EVERY:-1000}" "${resume[@]}"
  done
}
for shape in $shapes; do
  read -ra epochs <<< "$(epochs_for "$shape")"
  read -ra more <<< "$(continue_for "$shape")"
  fresh="$work/$shape-fresh" balanced="$work/$shape-balanced"
  [[ -d "$fresh" ]] || $bin simulate --shape "$shape" --n 2000 --seed 12 --counts paper --out "$fresh"
  [[ -d "$balanced" ]] || $bin simulate --shape "$shape" --n 2000 --seed 15 --counts balanced --out "$balanced"
  run="$work/runs/$shape"
  # One process trains at most RESTART_EVERY epochs (default: the whole run),
  # then the run goes on in a fresh one with --resume (which repeats the
  # uninterrupted run exactly). Restarts were a workaround for a slowdown in
  # long-lived processes, fixed since (docs/lab/slowdown.md); each
  # costs a few minutes, the next epoch's captures simulated in the foreground.
  train "$run" "${epochs[@]}"
  if (( ${#more[@]} )); then
    train "$run-continued" --init "$run/model.bpk" "${more[@]}"
    run="$run-continued"
  fi
  $bin eval --model "$run/model.bpk" --data "$fresh" --report "$run/eval-fresh.json" --confusion "$run/confusion-fresh.png"
  $bin eval --model "$run/model.bpk" --data "$balanced" \
    --report "$run/eval-balanced.json" --confusion "$run/confusion-balanced.png"
  scripts/model-card.sh "$shape" "$run" "$fresh" "$balanced"
done
