#!/usr/bin/env bash
# A live session on a loaded machine: a camera process publishes
# synthetic-8cam (8 × 512×376 rgb8, 30 fps) over iceoryx2 to `tofu live
# --record` while a parallel build of this project keeps every core busy;
# then the session's recording is read back with `tofu inspect`. Prints the
# frame sets that had all their frames (the publisher's manifest) against the
# complete sets live and on replay, and the frames lost per camera.
#
#   bash tools/load-test.sh [SECONDS] [OUT]
#
# PUBLISHER=python takes the reference Python publisher
# (tools/camera_publisher.py, the sample recording's images; PYTHON names an
# interpreter with tools/requirements.txt) instead of rig-sim. LOAD replaces
# the build with another command (run in its own process group).
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-20}"
out="${2:-$(mktemp -d)}"
mkdir -p "$out"
cargo build --bins --quiet
triggers=$(python3 -c "print(int($seconds * 30))")
sed "0,/^name = .*/s//name = \"load-test-$$\"/" rig-config/synthetic-8cam.toml > "$out/rig.toml"

# The load: a from-scratch build of this project, as many jobs as cores.
# Its own process group, so that stopping it stops every compiler it started.
${LOAD:-setsid cargo build --release --target-dir "$out/load-target" --quiet} > "$out/load.txt" 2>&1 &
load=$!
trap 'kill -- -$load 2>/dev/null || true; rm -rf "$out/load-target"' EXIT
sleep 20 # the build is compiling in parallel by now

target/debug/tofu live -v --rig "$out/rig.toml" --no-surface-sweep --idle-timeout-s 3 \
    --record "$out/session.mcap" --report "$out/live.json" > "$out/live.txt" 2>&1 &
live=$!
if [ "${PUBLISHER:-rig-sim}" = python ]; then
    ${PYTHON:-python3} tools/camera_publisher.py --rig "$out/rig.toml" \
        --recording recordings/sample-8cam.mcap --triggers "$triggers" \
        --wait-subscribers 1 --wait-timeout-s 120 --manifest "$out/sent.jsonl" > "$out/sim.txt" 2>&1
else
    target/debug/rig-sim --rig "$out/rig.toml" --rendered-frames 4 --triggers "$triggers" \
        --wait-subscribers 1 --wait-timeout-s 120 --manifest "$out/sent.jsonl" > "$out/sim.txt" 2>&1
fi
wait "$live"
loadavg=$(cut -d' ' -f1 /proc/loadavg)
kill -- -$load 2>/dev/null || true
target/debug/tofu inspect "$out/session.mcap" > "$out/inspect.txt"

python3 - "$out" "$loadavg" <<'EOF'
import collections, json, re, sys
out, loadavg = sys.argv[1], sys.argv[2]
sent = collections.defaultdict(set)
for line in open(f"{out}/sent.jsonl"):
    frame = json.loads(line)
    sent[frame["trigger"]].add(frame["camera"])
live = json.load(open(f"{out}/live.json"))
cameras = len(live["cameras"])
full = sum(1 for c in sent.values() if len(c) == cameras)
inspect = open(f"{out}/inspect.txt").read()
replayed = int(re.search(r"frame sets: (\d+) complete", inspect).group(1))
print(f"load average at the end: {loadavg} on {len(open('/proc/cpuinfo').read().split('processor')) - 1} cores")
print(f"triggers published: {len(sent)}, with all {cameras} frames delivered: {full}")
print(f"complete sets live: {live['sync']['complete_sets']}, on replay of the recording: {replayed}")
print(f"sets reconstructed live: {live['sets_reconstructed']} (the rest replaced by newer ones)")
for camera, sync in zip(live["cameras"], live["sync"]["cameras"]):
    print(f"  {camera['name']}: received {sync['received']}, in sets {sync['in_sets']}, late {sync['late']}, "
          f"trigger gaps {camera['trigger_gaps']}, recorded {camera['recorded']}")
lost = full - min(live["sync"]["complete_sets"], replayed)
print("no set with all its frames lost" if lost <= 0 else f"{lost} sets with all their frames lost")
sys.exit(1 if lost > 0 else 0)
EOF
if [ "${PUBLISHER:-rig-sim}" = python ]; then
    # Byte for byte: every frame the publisher sent against the recording.
    ${PYTHON:-python3} tools/check_sent_recorded.py "$out/sent.jsonl" "$out/session.mcap" \
        --summary "$out/live.json"
fi
