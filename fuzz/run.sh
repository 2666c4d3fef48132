#!/usr/bin/env bash
# Runs the fuzz targets (default all) for SECONDS each (default 600) with cargo-fuzz on the
# nightly toolchain, without a sanitizer (safe Rust: panics, aborts, hangs and
# memory blow-ups are what is looked for). New inputs grow fuzz/corpus/<target>
# (not committed); the committed seeds are fuzz/seeds/<target>; crashes land in
# fuzz/artifacts/<target> and become regression tests (tests/fuzz_regressions.rs).
# Prints one summary line per target; full logs in fuzz/logs/.
# Usage: bash fuzz/run.sh [SECONDS] [TARGET...]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-600}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(mcap_ingest rig_files model_bundle)
mkdir -p fuzz/logs
cargo +nightly fuzz build -s none
for target in "${targets[@]}"; do
  mkdir -p "fuzz/corpus/$target"
  extra=()
  max_len=65536
  # The shipped model seeds the bundle loader with a complete bundle.
  if [ "$target" = model_bundle ]; then extra=(models); max_len=4000000; fi
  log="fuzz/logs/$target.log"
  status=0
  cargo +nightly fuzz run -s none "$target" "fuzz/corpus/$target" "fuzz/seeds/$target" "${extra[@]}" -- \
    -max_total_time="$seconds" -max_len="$max_len" -rss_limit_mb=4096 -timeout=20 -print_final_stats=1 \
    > "$log" 2>&1 || status=$?
  runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo '?')
  cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*' || echo '?')
  crashes=$(ls "fuzz/artifacts/$target" 2>/dev/null | wc -l)
  echo "$target: ${seconds} s, $runs runs, coverage $cov, exit $status, artifacts $crashes"
done
