#!/usr/bin/env bash
# Runs every fuzz target for SECONDS (default 15) from the committed seed corpus
# (fuzz/corpus/TARGET); new inputs go to a scratch corpus, not into the repository. A crash
# stops the script non-zero and leaves the input in fuzz/artifacts/TARGET/: add it to
# fuzz/corpus/TARGET and a regression test, then fix the bug.
# Needs cargo-fuzz (`cargo install cargo-fuzz --locked`); works on the stable toolchain
# without sanitizers (`-s none`): the targets check for panics, not memory errors.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-15}
cargo fuzz build -s none -O
scratch=$(mktemp -d)
for t in $(cargo fuzz list); do
  mkdir -p "$scratch/$t"
  echo "fuzz: $t for ${secs}s"
  rc=0
  cargo fuzz run -s none -O "$t" "$scratch/$t" "fuzz/corpus/$t" -- \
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
