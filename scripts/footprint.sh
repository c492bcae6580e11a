#!/usr/bin/env bash
# Footprint of the firmware image against the wrist module's budgets: code,
# read-only data (the model), static RAM, and the inference's worst stack,
# measured by stack painting (the image paints 256 KiB below its frame, runs
# the inference on a golden capture, and reports the deepest byte touched),
# for the portable kernels (what a board runs) and the fastest on this CPU.
#
#   scripts/footprint.sh [--float] [MODEL.hcm]     (default models/sphere.hcm)
#
# Budgets: flash (code + read-only data) <= 512 KiB, static RAM + stack
# <= 192 KiB, no heap (the image has no allocator).
#
# The board image (Cortex-M4F/M7 on QEMU, measured there): scripts/board.sh.
#
# --float: also build the float comparison image (firmware/float-image: the
# same network in f32 on Burn's ndarray backend, no std, with a heap) with
# the float model beside the blob (models/<shape>/model.bpk), and print both
# side by side, with the heap the float image used (counted by its
# allocator) and the latency of one inference on this machine, pinned to
# core 1 (`taskset -c 1`): the int8 core by `handcount bench` (median of
# 1,000), the float image by its own `time` (median of 51).
set -euo pipefail
flash_budget=$(( 512 * 1024 )) ram_budget=$(( 192 * 1024 ))
float=0
while [[ ${1:-} == --* ]]; do
  case $1 in
    --float) float=1 ;;
    *) echo "unknown option $1 (--float; the board: scripts/board.sh)" >&2; exit 2 ;;
  esac
  shift
done
model=$(realpath "${1:-models/sphere.hcm}")
bin=${HANDCOUNT:-target/release/handcount}
HANDCOUNT_FIRMWARE_MODEL=$model cargo build -q -p handcount-firmware --features image --profile firmware
image=target/firmware/handcount-firmware
capture=tests/golden/sphere/c000003
[[ -x $bin ]] || cargo build -q --release -p handcount
sec() { size -A -d "$2" | awk -v s="$1" '$1 == s { n = $2 } END { print n + 0 }'; }
# code, read-only data (unwind tables with it), initialised data, .bss of an image
parts() { echo "$(sec .text "$1") $(( $(sec .rodata "$1") + $(sec .eh_frame "$1") + $(sec .eh_frame_hdr "$1") ))" \
               "$(( $(sec .data.rel.ro "$1") + $(sec .got "$1") + $(sec .data "$1") )) $(sec .bss "$1")"; }
read -r text rodata data bss <<< "$(parts "$image")"
line() { awk -v p="$1" '$1 == p { print $2 }'; }
stack() { $bin frames "$capture" | "$image" "$@" | line stack_peak_bytes; }
stack_portable=$(stack portable) stack_best=$(stack)
flash=$(( text + rodata + data )) ram=$(( data + bss ))
kib() { awk -v b="$1" 'BEGIN { printf "%7.1f KiB", b / 1024 }'; }
printf '%-40s %10s  %s\n' "image" "$(stat -c %s "$image") B" "$image (model $(stat -c %s "$model") B: $model)"
printf '%-40s %s\n' "code (.text)" "$(kib "$text")"
printf '%-40s %s\n' "read-only data (.rodata, model inside)" "$(kib "$rodata")"
printf '%-40s %s\n' "initialised data" "$(kib "$data")"
printf '%-40s %s\n' "static RAM (.bss: arena, frame buffer)" "$(kib "$bss")"
printf '%-40s %s\n' "stack, inference, portable kernels" "$(kib "$stack_portable")"
printf '%-40s %s\n' "stack, inference, fastest kernels here" "$(kib "$stack_best")"
printf '%-40s %s   (budget %s)\n' "flash = code + read-only + data" "$(kib "$flash")" "$(kib $flash_budget)"
worst=$(( stack_best > stack_portable ? stack_best : stack_portable ))
printf '%-40s %s   (budget %s)\n' "RAM = static + worst stack" "$(kib $(( ram + worst )))" "$(kib $ram_budget)"
printf '%-40s %s\n' "heap" "none (no allocator linked)"
within=1; (( flash <= flash_budget && ram + worst <= ram_budget )) || within=0
(( within )) && echo "within budget" || echo "OVER BUDGET"

if (( float )); then
  bpk=$(dirname "$model")/$(basename "$model" .hcm)/model.bpk
  HANDCOUNT_FIRMWARE_FLOAT_MODEL=$bpk cargo build -q --manifest-path firmware/float-image/Cargo.toml --profile firmware
  fimage=firmware/float-image/target/firmware/handcount-firmware-float
  heap_region=$(( 16 << 20 ))  # heap::BYTES in firmware/float-image/src/main.rs, inside .bss
  read -r ftext frodata fdata fbss <<< "$(parts "$fimage")"
  fbss=$(( fbss - heap_region ))
  fout=$($bin frames "$capture" | taskset -c 1 "$fimage" time)
  fstack=$(line stack_peak_bytes <<< "$fout") fheap=$(line heap_peak_bytes <<< "$fout")
  fms=$(line infer_ns_median <<< "$fout" | awk '{ printf "%.2f ms", $1 / 1e6 }')
  ims() { taskset -c 1 $bin bench --model "$model" --kernels "$1" --runs 1000 --report /tmp/footprint-bench.json > /dev/null
          jq -r '.timings[0].median_us' /tmp/footprint-bench.json | awk '{ printf "%.2f ms", $1 / 1e3 }'; }
  echo
  printf '%-34s %14s %14s\n' "" "int8 image" "float image"
  printf '%-34s %14s %14s\n' "image file" "$(stat -c %s "$image") B" "$(stat -c %s "$fimage") B"
  printf '%-34s %14s %14s\n' "code (.text)" "$(kib "$text")" "$(kib "$ftext")"
  printf '%-34s %14s %14s\n' "read-only data (model inside)" "$(kib "$rodata")" "$(kib "$frodata")"
  printf '%-34s %14s %14s\n' "flash = code + read-only + data" "$(kib "$flash")" "$(kib $(( ftext + frodata + fdata )))"
  printf '%-34s %14s %14s\n' "static RAM (.bss, no heap region)" "$(kib "$bss")" "$(kib "$fbss")"
  printf '%-34s %14s %14s\n' "heap, peak (counted)" "none" "$(kib "$fheap")"
  printf '%-34s %14s %14s\n' "stack, inference (portable int8)" "$(kib "$stack_portable")" "$(kib "$fstack")"
  printf '%-34s %14s %14s\n' "RAM = data + static + heap + stack" "$(kib $(( ram + stack_portable )))" "$(kib $(( fdata + fbss + fheap + fstack )))"
  printf '%-34s %14s %14s\n' "inference, portable int8 / float" "$(ims portable)" "$fms"
  printf '%-34s %14s %14s\n' "inference, fastest int8 here" "$(ims best)" ""
fi
(( within ))
