#!/usr/bin/env bash
# The SupCon memory (`train --memory N`) against none, side by side
# (scripts/side-by-side.sh: same stream, seeds and schedule, a core each),
# both scored on the fresh seed-12 `--counts paper` set.
#
#   scripts/memory-ablation.sh [WORK_DIR] [SHAPE] [MEMORY]   (default /tmp/hc sphere 1024; needs jq)
#
# EPOCHS (stage 1, default 2), CAPTURES (per epoch, default 10000): small on
# purpose (about 12 minutes here): it asks whether the memory speeds early
# learning, which is what the 90-minute training target needs. EXTRA: more
# `train` options for both runs (e.g. "--init models/sphere/model.bpk --batch
# 64 --lr 2e-4" to compare them as continuations of a trained model), TAG: a
# name for the pair's folders (default memory-from-scratch).
set -euo pipefail
work=${1:-/tmp/hc} shape=${2:-sphere} memory=${3:-1024}
exec "$(dirname "$0")/side-by-side.sh" "$work" "$shape" "${TAG:-memory-from-scratch}" \
  none "--memory 0" "memory-$memory" "--memory $memory"
