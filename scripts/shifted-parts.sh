#!/usr/bin/env bash
# Which part of the shifted look costs the shipped blobs their accuracy: the
# seed-41 shifted test set (1,000 captures, `--counts paper`, 96 px) rendered
# with no part, each part alone and all parts but one (`simulate
# --shifted-parts`; the same grasps in every set), each scored int8 through
# the core. Prints one markdown table per shape (accuracy, under-counts).
#
#   scripts/shifted-parts.sh [WORK_DIR] [SHAPE...]   (default /tmp/hc/shifted-parts, all three; needs jq)
set -euo pipefail
work=${1:-/tmp/hc/shifted-parts}; shift || true
shapes=${*:-sphere cylinder cube}
bin=${HANDCOUNT:-target/release/handcount}
parts=(objects surfaces light camera blur jpeg)
mkdir -p "$work"
# score SHAPE NAME SIMULATE-ARGS...: simulate the set once, print "accuracy under-count".
score() {
  local shape=$1 name=$2; shift 2
  local dir="$work/$shape-$name"
  [[ -d "$dir" ]] || $bin simulate --shape "$shape" --counts paper --seed 41 --n 1000 --out "$dir" "$@" > /dev/null
  [[ -f "$dir.json" ]] || $bin eval --model "models/$shape.hcm" --data "$dir" --prior paper --report "$dir.json" > /dev/null
  jq -r '"\(.accuracy * 10000 | round / 100) % | \(.under_count_rate * 10000 | round / 100) %"' "$dir.json"
}
for shape in $shapes; do
  echo "### $shape"
  echo
  echo "| parts of the shifted look | accuracy | under-count |"
  echo "| --- | --- | --- |"
  echo "| none, 64 px PNG | $(score "$shape" none-64 --style shifted --size 64 --shifted-parts none) |"
  echo "| none, 96 px PNG (fitted to 64 by the reader) | $(score "$shape" none --style shifted --size 96 --shifted-parts none) |"
  for p in "${parts[@]}"; do
    echo "| $p alone | $(score "$shape" "only-$p" --style shifted --size 96 --shifted-parts "$p") |"
  done
  for p in "${parts[@]}"; do
    rest=$(printf '%s\n' "${parts[@]}" | grep -vx "$p" | paste -sd,)
    echo "| all but $p | $(score "$shape" "without-$p" --style shifted --size 96 --shifted-parts "$rest") |"
  done
  echo "| all (the shifted style) | $(score "$shape" all --style shifted --size 96) |"
  echo
done
