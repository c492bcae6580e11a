#!/usr/bin/env bash
# Whether a change to the training code keeps what a fixed seed trains: three
# tiny runs (a simulated sphere run, a fine-tune of it on a simulated folder,
# a spatial-head cube run), each exported to an int8 blob with one
# calibration set, and the blobs' SHA-256 printed (the .bpk files themselves
# differ run to run in Burn's parameter ids only). Run it before and after a
# refactor on the same machine and compare; float kernels differ between
# CPUs, so the hashes are a machine's, not constants.
#
#   scripts/same-trained-bytes.sh [HANDCOUNT_BINARY]     (about 15 s)
#
# Recorded on the 2-core AMD EPYC (Zen 5) for 5bfcd32 and 14fee8a (the split
# of train/mod.rs): a d6285f44eb6c2456, b 8873986f83d1cdf5, c 6d77e539b2d9fd53;
# for 20f9cc5 (the blobs then carry pooled familiarity statistics) and the
# nested TrainConfig with its Trainer after it: a 5541b5a850b01659,
# b c92ed186b43fdbb1, c 6d77e539b2d9fd53.
set -euo pipefail
bin=${1:-target/release/handcount}
[[ -x $bin ]] || cargo build -q --release -p handcount
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
q() { "$bin" "$@" >/dev/null 2>&1 || { echo "failed: handcount $*" >&2; exit 1; }; }
q simulate --n 40 --seed 3 --size 32 --out "$work/set"
q train --simulate sphere --captures-per-epoch 96 --contrastive-epochs 2 --classifier-epochs 2 --batch 16 --size 32 --seed 7 --out "$work/a"
q train --data "$work/set" --init "$work/a/model.bpk" --contrastive-epochs 1 --classifier-epochs 1 --batch 8 --seed 5 --out "$work/b"
q train --simulate cube --captures-per-epoch 64 --contrastive-epochs 1 --classifier-epochs 1 --batch 16 --size 32 --seed 9 --pooling spatial --out "$work/c"
for run in a b c; do
  q export --model "$work/$run/model.bpk" --calibration "$work/set" --out "$work/$run.hcm"
  echo "$run $(sha256sum < "$work/$run.hcm" | cut -c1-16)"
done
