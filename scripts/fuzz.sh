#!/usr/bin/env bash
# Runs every fuzz target for SECONDS (default 15) from the committed seed corpus
# (fuzz/corpus/TARGET); new inputs go to a scratch corpus, not into the repository. A crash
# stops the script non-zero and leaves the input in fuzz/artifacts/TARGET/: add it to
# fuzz/corpus/TARGET and a regression test, then fix the bug.
# The targets are built with cargo-fuzz's coverage instrumentation (its flags for
# `cargo fuzz build -O -s none`, set here so that cargo-fuzz itself need not be installed), on the
# stable toolchain without sanitizers: they check for panics, hangs and huge allocations, not
# memory errors. One difference: cargo-fuzz builds every crate as one codegen unit (for
# ThinLTO's inlining at full speed); here the profile's units stand, which builds in less time on
# two cores for somewhat fewer inputs a second.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-15}
triple=$(rustc -vV | sed -n 's/^host: //p')
sancov="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4"
sancov+=" -Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table"
sancov+=" -Cllvm-args=-sanitizer-coverage-trace-compares -Cllvm-args=-sanitizer-coverage-stack-depth"
sancov+=" -Cllvm-args=-simplifycfg-branch-fold-threshold=0 --cfg fuzzing"
# `--target`: the flags reach the targets and their dependencies, not build scripts or proc macros.
RUSTFLAGS="$sancov ${RUSTFLAGS:-}" cargo build --manifest-path fuzz/Cargo.toml --release --target "$triple" --bins
bin=fuzz/target/$triple/release
scratch=$(mktemp -d)
for t in $(sed -n '/^\[\[bin\]\]/{n;s/^name = "\(.*\)"/\1/p}' fuzz/Cargo.toml); do
  mkdir -p "$scratch/$t" "fuzz/artifacts/$t"
  echo "fuzz: $t for ${secs}s"
  rc=0
  "$bin/$t" -artifact_prefix="fuzz/artifacts/$t/" "$scratch/$t" "fuzz/corpus/$t" \
    -max_total_time="$secs" -timeout=10 -rss_limit_mb=2048 -max_len=65536 -print_final_stats=1 \
    >"$scratch/$t.log" 2>&1 || rc=$?
  grep -E "^stat::(number_of_executed_units|new_units_added)" "$scratch/$t.log" || true
  if [ "$rc" -ne 0 ]; then
    grep -vE "^(INFO|#)" "$scratch/$t.log" | tail -40 >&2
    echo "fuzz: $t FAILED (input in fuzz/artifacts/$t)" >&2
    exit 1
  fi
done
rm -rf "$scratch"
