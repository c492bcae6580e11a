#!/usr/bin/env bash
# The board image's own figures, measured on QEMU's MPS2 board
# (firmware/README.md, "The board"):
#
#   scripts/board.sh [--board an386|an500] [MODEL.hcm]     (default an386, models/sphere.hcm)
#
# prints, one per line:
#   golden: N/N bit-exact        every golden capture of every shipped blob,
#                                portable and DSP kernels, logits bit for bit
#   flash: X KiB                 vector table + code + read-only data + .data's
#                                load image, from MODEL's linked ELF
#   ram: Y KiB                   .data + .bss + .uninit + the measured stack
#   stack: Z KiB                 the deepest stack of an inference, by painting
#                                on the board (worst of both kernel sets)
#   instructions per inference: portable P, dsp D (P/D x fewer)
#   the cycle and time estimates for a Cortex-M4 at 168 MHz and a Cortex-M7
#   at 480 MHz (the method and its error: firmware/README.md)
# and the budgets (flash <= 512 KiB, RAM <= 128 KiB: an STM32F4 or nRF52840
# class part), then exits non-zero if a golden capture differs.
#
# Instructions: the image reads the board's 25 MHz timer around the
# inference; `-icount shift=0` makes QEMU's clock advance 1 ns per executed
# instruction, so a tick is 40 instructions, which the image's calibration
# loop (2,000,000 instructions) confirms on every run of this script.
#
# Needs the Arm target and qemu-system-arm (scripts/setup-board.sh) and the
# host CLI (target/release/handcount, built when missing) for the streams.
set -euo pipefail
cd "$(dirname "$0")/.."
board=an386
while [[ ${1:-} == --* ]]; do
  case $1 in
    --board) board=$2; shift ;;
    *) echo "unknown option $1 (--board an386|an500)" >&2; exit 2 ;;
  esac
  shift
done
model=$(realpath "${1:-models/sphere.hcm}")
case $board in an386 | an500) ;; *) echo "--board: an386 or an500" >&2; exit 2 ;; esac
target=thumbv7em-none-eabihf
rustup target list --installed | grep -qx $target && command -v qemu-system-arm > /dev/null \
  || { echo "error: needs the Arm target and qemu-system-arm: scripts/setup-board.sh" >&2; exit 2; }
bin=${HANDCOUNT:-target/release/handcount}
[[ -x $bin ]] || cargo build -q --release -p handcount
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
export HANDCOUNT_BOARD=$board

# The board image with `$1` embedded, copied to `$2`.
build() {
  HANDCOUNT_FIRMWARE_MODEL=$1 CARGO_TARGET_DIR=target/board cargo build -q --locked \
    -p handcount-firmware --features image,defmt --profile firmware --target $target
  cp target/board/$target/firmware/handcount-firmware "$2"
}
field() { awk -v p="$1" 'index($0, p) == 1 { print substr($0, length(p) + 1) }'; }

# Every golden capture of every shipped blob, both kernel sets.
good=0 all=0
for shape in sphere cylinder cube; do
  build "$PWD/models/$shape.hcm" "$work/$shape.elf"
  for capture in tests/golden/$shape/c*/; do
    name=$(basename "$capture")
    $bin frames "$capture" > "$work/stream"
    want=$(jq -r --arg c "$name" '.logits[$c] | map(tostring) | join(" ")' tests/golden/$shape/logits.json)
    ok=1
    for kernels in portable dsp; do
      got=$(firmware/boards/qemu-run "$work/$shape.elf" "$work/stream" $kernels | field "logits ") || true
      [[ $got == "$want" ]] || { ok=0; echo "differs: $shape $name $kernels: $got (golden $want)" >&2; }
    done
    good=$(( good + ok )) all=$(( all + 1 ))
  done
done
echo "golden: $good/$all bit-exact"

# The footprint of MODEL's image, and its inferences on MODEL's golden captures.
image=$work/model.elf
build "$model" "$image"
sec() { size -A -d "$image" | awk -v s="$1" '$1 == s { n = $2 } END { print n + 0 }'; }
flash=$(( $(sec .vector_table) + $(sec .text) + $(sec .rodata) + $(sec .data) ))
static=$(( $(sec .data) + $(sec .bss) + $(sec .uninit) ))
golden_dir=tests/golden/$(basename "$model" .hcm)
[[ -d $golden_dir ]] || golden_dir=tests/golden/sphere
stack=0
declare -A ticks
for capture in "$golden_dir"/c*/; do
  $bin frames "$capture" > "$work/stream"
  for kernels in portable dsp; do
    out=$(firmware/boards/qemu-run "$image" "$work/stream" $kernels)
    s=$(field stack_peak_bytes <<< "$out") t=$(field timer_ticks <<< "$out")
    (( s > stack )) && stack=$s
    ticks[$kernels]+="$t "
  done
done
cal=$(firmware/boards/qemu-run "$image" calibrate)
cal_instructions=$(awk '{ print $2 }' <<< "$cal") cal_ticks=$(awk '{ print $5 }' <<< "$cal")
median() { tr ' ' '\n' | grep . | sort -n | awk '{ v[NR] = $1 } END { print v[int((NR + 1) / 2)] }'; }
spread() { tr ' ' '\n' | grep . | sort -n | awk 'NR == 1 { lo = $1 } { hi = $1 } END { print hi - lo }'; }
per_tick=$(( cal_instructions / cal_ticks ))
portable=$(( $(median <<< "${ticks[portable]}") * per_tick ))
dsp=$(( $(median <<< "${ticks[dsp]}") * per_tick ))
macs=$(HANDCOUNT_BOARD=$board firmware/boards/qemu-run "$image" "$work/stream" dsp layers | awk '/^step / { for (i = 1; i < NF; i++) if ($i == "macs") m += $(i + 1) } END { print m }')
kib() { awk -v b="$1" 'BEGIN { printf "%.1f KiB", b / 1024 }'; }
ram=$(( static + stack ))
echo "flash: $(kib $flash)"
echo "ram: $(kib $ram) (static $(kib $static) + measured stack)"
echo "stack: $(kib $stack)"
echo "instructions per inference: portable $portable, dsp $dsp ($(awk -v a=$portable -v b=$dsp 'BEGIN { printf "%.2f", a / b }')x fewer; spread over the captures: $(( $(spread <<< "${ticks[portable]}") * per_tick )) / $(( $(spread <<< "${ticks[dsp]}") * per_tick ))); $macs multiply-accumulates"
echo "timer scale: $cal_instructions instructions in $cal_ticks ticks ($per_tick a tick)"
# Cycles per instruction, the bounds firmware/README.md derives ("Cycles").
estimate() {  # name MHz cpi_lo cpi_hi
  awk -v n="$1" -v f="$2" -v lo="$3" -v hi="$4" -v p=$portable -v d=$dsp -v m=$macs 'BEGIN {
    printf "%s @ %d MHz (CPI %.2f-%.2f): dsp %.0f-%.0f M cycles, %.0f-%.0f ms (%.2f-%.2f MAC/cycle); portable %.0f-%.0f ms\n",
      n, f, lo, hi, d * lo / 1e6, d * hi / 1e6, d * lo / f / 1e3, d * hi / f / 1e3, m / (d * hi), m / (d * lo),
      p * lo / f / 1e3, p * hi / f / 1e3 }'
}
estimate "Cortex-M4" 168 1.35 1.7
estimate "Cortex-M7" 480 0.65 1.0
budget_flash=$(( 512 * 1024 )) budget_ram=$(( 128 * 1024 ))
echo "budgets: flash $(kib $flash) of $(kib $budget_flash), ram $(kib $ram) of $(kib $budget_ram): $( (( flash <= budget_flash && ram <= budget_ram )) && echo within || echo OVER)"
(( good == all ))
