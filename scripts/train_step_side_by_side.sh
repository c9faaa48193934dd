#!/usr/bin/env bash
# `npf bench train-step` (the fused cases) and its PyTorch twin (f32 by autograd's double
# backward, f32 with ∂ψ/∂p by hand; bf16 autocast and bf16 by hand only where the CPU has
# AMX or AVX-512 BF16 — elsewhere oneDNN emulates bf16 and it is many times slower) one right
# after the other, ROUNDS times (default 3), at W = 64, 128, 256, 512, as JSON lines. Needs a
# release build and `pip install torch`.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
npf=${NPF:-target/release/npf}
modes=("" "--hand")
if grep -qwE 'amx_bf16|avx512_bf16' /proc/cpuinfo; then
  modes+=("--bf16" "--bf16 --hand")
fi
echo "# $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; torch modes: ${modes[*]:-f32}" >&2
for r in $(seq "$rounds"); do
  echo "# round $r $(date +%T), load $(cut -d' ' -f1 /proc/loadavg)" >&2
  "$npf" bench train-step --case W= --json | grep -E 'ms_per_step|of_peak|"peak"'
  for flags in "${modes[@]}"; do
    # shellcheck disable=SC2086
    python3 scripts/torch_train_step.py --widths 64,128,256,512 $flags | grep ms_per_step
  done
done
