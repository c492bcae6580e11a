#!/usr/bin/env bash
# The paper's comparison on our captures (issue 16): every counting method
# trained on the same fresh simulated stream per shape (the same seeds, the
# same captures per epoch, the same epochs: one data budget for all), each
# scored on the same fresh 2,000-capture `--counts paper` test set (seed 12),
# then scripts/compare-table.py writes the results table into docs/COMPARISON.md.
#
#   scripts/compare.sh [WORK_DIR] [SHAPE...]      (default /tmp/hc, all three; needs jq, python3)
#
# EPOCHS (epochs of CAPTURES fresh captures each, default 4 / 10000), SEEDS
# (training seeds per method, default "1"; two give each cell a spread),
# METHODS (default all, see below), EXTRA (more `train` options for every
# run), TEST_CAPTURES (default 2000), DOC (default docs/COMPARISON.md). A
# killed run resumes where it stopped when
# the script is started again; finished runs and scores are kept. Runs use
# both cores (two replicas) one after the other, so their minutes compare.
#
# The contrastive model splits the epochs as its recipe does (all but the
# last for SupCon, the last for its classifier); single views see each view
# as its own sample, so the same captures cost them four times the steps.
# Classifiers (contrastive, cross-entropy, single views, transformer,
# tactile, tactile beside the images) are scored with `--prior paper`, the correction every shipped model
# gets; the density map and the detector regress counts and have no prior.
set -euo pipefail
work=${1:-/tmp/hc}; shift || true
shapes=${*:-sphere cylinder cube}
epochs=${EPOCHS:-4} captures=${CAPTURES:-10000}
seeds=${SEEDS:-1}
read -ra extra <<< "${EXTRA:-}"
test_n=${TEST_CAPTURES:-2000} doc=${DOC:-docs/COMPARISON.md}
methods=${METHODS:-contrastive cross-entropy single-max transformer-es transformer-ce density detector tactile-supcon tactile-ce tactile-images}
bin=${HANDCOUNT:-target/release/handcount}
[[ -x "$bin" ]] || cargo build --release --locked -p handcount
first=$(( epochs > 1 ? epochs - 1 : 1 ))
options_for() {  # the `train` options of each method
  case $1 in
    contrastive) echo --contrastive-epochs "$first" --classifier-epochs 1 --finetune-epochs 0 ;;
    cross-entropy) echo --objective cross-entropy --contrastive-epochs "$epochs" --classifier-epochs 0 ;;
    single-max) echo --views single-max --contrastive-epochs "$first" --classifier-epochs 1 --finetune-epochs 0 ;;
    transformer-es) echo --method transformer --loss error-sensitive --epochs "$epochs" --lr 5e-4 ;;
    transformer-ce) echo --method transformer --loss cross-entropy --epochs "$epochs" --lr 5e-4 ;;
    density) echo --method density --epochs "$epochs" ;;
    detector) echo --method detector --epochs "$epochs" ;;
    tactile-supcon) echo --method tactile --objective supcon --epochs "$epochs" ;;
    tactile-ce) echo --method tactile --objective cross-entropy --epochs "$epochs" ;;
    tactile-images) echo --method tactile-images --epochs "$epochs" ;;
    *) echo "unknown method $1" >&2; exit 2 ;;
  esac
}
# What each method is scored with, one `eval` per line: a name and options.
scores_for() {
  case $1 in
    density | detector) printf 'max\t--combine max-over-views\nmass\t--combine mass-over-views\n' ;;
    *) printf 'prior\t--prior paper\n' ;;
  esac
}
for shape in $shapes; do
  test_set="$work/sets/$shape-fresh"
  [[ -d "$test_set" ]] || $bin simulate --shape "$shape" --n "$test_n" --seed 12 --counts paper --out "$test_set"
  for method in $methods; do
    read -ra opts <<< "$(options_for "$method")"
    for seed in $seeds; do
      dir="$work/compare/e$epochs-c$captures/$shape/$method-s$seed"
      mkdir -p "$dir"
      until [[ -f "$dir/model.bpk" ]]; do
        resume=(); [[ -f "$dir/checkpoint.bin" ]] && resume=(--resume)
        echo "$(date +%H:%M) $shape $method seed $seed" >&2
        $bin train --simulate "$shape" --captures-per-epoch "$captures" --sim-seed 500 --seed "$seed" \
          "${opts[@]}" "${extra[@]}" --out "$dir" "${resume[@]}" >> "$dir/log.txt" 2>&1
      done
      while IFS=$'\t' read -r name eval_opts; do
        read -ra eopts <<< "$eval_opts"
        [[ -f "$dir/eval-$name.json" ]] || $bin eval --model "$dir/model.bpk" --data "$test_set" "${eopts[@]}" \
          --report "$dir/eval-$name.json" --confusion "$dir/confusion-$name.png" > "$dir/eval-$name.txt"
      done < <(scores_for "$method")
    done
  done
done
python3 "$(dirname "$0")/compare-table.py" "$work/compare/e$epochs-c$captures" "$doc" \
  "$epochs epochs of $(printf "%'d" "$captures") fresh captures"
