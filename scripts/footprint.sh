#!/usr/bin/env bash
# Footprint of the firmware image against the wrist module's budgets: code,
# read-only data (the model), static RAM, and the inference's worst stack,
# measured by stack painting (the image paints 256 KiB below its frame, runs
# the inference on a golden capture, and reports the deepest byte touched),
# for the portable kernels (what a board runs) and the fastest on this CPU.
#
#   scripts/footprint.sh [MODEL.hcm]     (default models/sphere.hcm)
#
# Budgets: flash (code + read-only data) <= 512 KiB, static RAM + stack
# <= 192 KiB, no heap (the image has no allocator).
set -euo pipefail
model=$(realpath "${1:-models/sphere.hcm}")
bin=${HANDCOUNT:-target/release/handcount}
HANDCOUNT_FIRMWARE_MODEL=$model cargo build -q -p handcount-firmware --features image --profile firmware
image=target/firmware/handcount-firmware
capture=tests/golden/sphere/c000003
[[ -x $bin ]] || cargo build -q --release -p handcount
sec() { size -A -d "$image" | awk -v s="$1" '$1 == s { n = $2 } END { print n + 0 }'; }
text=$(sec .text); rodata=$(( $(sec .rodata) + $(sec .eh_frame) + $(sec .eh_frame_hdr) ))
data=$(( $(sec .data.rel.ro) + $(sec .got) + $(sec .data) ))
bss=$(sec .bss)
stack() { $bin frames "$capture" | "$image" "$@" | awk '$1 == "stack_peak_bytes" { print $2 }'; }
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
printf '%-40s %s   (budget 512 KiB)\n' "flash = code + read-only + data" "$(kib "$flash")"
worst=$(( stack_best > stack_portable ? stack_best : stack_portable ))
printf '%-40s %s   (budget 192 KiB)\n' "RAM = static + worst stack" "$(kib $(( ram + worst )))"
printf '%-40s %s\n' "heap" "none (no allocator linked)"
(( flash <= 512 * 1024 && ram + worst <= 192 * 1024 )) && echo "within budget" || { echo "OVER BUDGET"; exit 1; }
