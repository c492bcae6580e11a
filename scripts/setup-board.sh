#!/usr/bin/env bash
# What the board test (tests/tests/board.rs) and scripts/board.sh need
# beyond the Rust toolchain: the Arm target and QEMU's Arm system emulator.
# Installs each when missing; `.ci/run` runs it first. Needs the network
# (rustup, apt) only when something is missing.
set -euo pipefail
target=thumbv7em-none-eabihf
if ! rustup target list --installed | grep -qx "$target"; then
  echo "setup: rustup target add $target" >&2
  rustup target add "$target"
fi
if ! command -v qemu-system-arm > /dev/null; then
  echo "setup: apt-get install qemu-system-arm" >&2
  sudo=""; (( EUID == 0 )) || sudo=sudo
  $sudo apt-get install -y --no-install-recommends qemu-system-arm \
    || { $sudo apt-get update && $sudo apt-get install -y --no-install-recommends qemu-system-arm; }
fi
qemu-system-arm --version | head -1 >&2
