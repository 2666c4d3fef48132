#!/usr/bin/env bash
# Soak: rig-sim publishes the 8-camera synthetic rig at 30 fps while
# `tofu live` reconstructs it (newest set first) into a rerun recording, for
# MINUTES (default 30). One camera process goes away for 30 s five minutes in.
# Writes OUT/live.json (summary, counters and RSS every 30 s) and prints a
# markdown report (tools/soak_report.py) to OUT/soak.md.
# Usage: bash tools/soak.sh [MINUTES] [OUT] [rrd|none]  (none: no rerun sink)
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:-30}
out=${2:-/tmp/tofu-soak}
sink=${3:-rrd}
mkdir -p "$out"
cargo build --bins
rig="$out/rig.toml"
# A rig name of its own: no other run's services are met.
sed "0,/^name = .*/s//name = \"soak-$$\"/" rig-config/synthetic-8cam.toml > "$rig"
fps=30
stall_at=$((5 * 60 * fps))
rerun=()
if [ "$sink" = rrd ]; then rerun=(--rrd "$out/soak.rrd"); fi
target/debug/tofu live --rig "$rig" --seconds $((minutes * 60)) --sample-every-s 30 \
  "${rerun[@]}" --report "$out/live.json" > "$out/live.out" 2> "$out/live.err" &
live=$!
target/debug/rig-sim --rig "$rig" --rendered-frames 30 --fps "$fps" \
  --stall-camera cam03 --stall-at "$stall_at" --stall-for $((30 * fps)) \
  --wait-subscribers 1 --wait-timeout-s 120 > "$out/sim.out" 2> "$out/sim.err" &
sim=$!
trap 'kill $sim $live 2>/dev/null || true' EXIT
wait $live
kill -INT $sim 2>/dev/null || true
wait $sim 2>/dev/null || true
cat "$out/live.out"
python3 tools/soak_report.py "$out/live.json" "$minutes" > "$out/soak.md"
echo "report: $out/soak.md"
