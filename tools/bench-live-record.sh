#!/usr/bin/env bash
# Measures `tofu record` on a live rig: rig-sim publishes synthetic-8cam
# (8 × 512×376 rgb8) at 30 fps over iceoryx2 while tofu record writes every
# frame (raw) into an MCAP file; both print their per-camera accounting.
#
#   bash tools/bench-live-record.sh [TRIGGERS] [FORMAT]
set -euo pipefail
cd "$(dirname "$0")/.."
triggers="${1:-300}"
format="${2:-raw}"
cargo build --release --bins --quiet
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
# A rig name of its own, so no other run's services are met.
sed "0,/^name = .*/s//name = \"bench-live-$$\"/" rig-config/synthetic-8cam.toml > "$work/rig.toml"
target/release/tofu record --rig "$work/rig.toml" -o "$work/live.mcap" --format "$format" --idle-timeout-s 2 > "$work/record.txt" &
recorder=$!
target/release/rig-sim --rig "$work/rig.toml" --triggers "$triggers" --wait-subscribers 1
wait "$recorder"
cat "$work/record.txt"
ls -l "$work/live.mcap" | awk '{printf "recording: %.1f MB\n", $5 / 1e6}'
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
