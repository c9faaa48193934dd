#!/usr/bin/env bash
# `npf bench train-step` and its PyTorch twin (f32, f32 with ∂ψ/∂p by hand, bf16 autocast, bf16
# by hand) one right after the other, ROUNDS times (default 3), as JSON lines: the comparison
# the README's figures table reports. Needs a release build and `pip install torch`.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
npf=target/release/npf
for r in $(seq "$rounds"); do
  echo "# round $r $(date +%T), load $(cut -d' ' -f1 /proc/loadavg)" >&2
  "$npf" bench train-step --json | grep ms_per_step | grep -v '"tape,'
  for flags in "" "--hand" "--bf16" "--bf16 --hand"; do
    # shellcheck disable=SC2086
    python3 scripts/torch_train_step.py --widths 128,512 $flags | grep ms_per_step
  done
done
