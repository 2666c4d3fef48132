#!/usr/bin/env bash
# tofu's networks and PyTorch's on the same architectures, weights and
# thread count, back to back on this machine: per stage, lite and reference
# (`tofu bench-model`, tools/torch_bench.py).
#
#   PYTHON=/path/to/venv/bin/python tools/bench-vs-pytorch.sh [OUT.txt]
#
# PYTHON needs torch, numpy, safetensors and pillow
# (tools/requirements-torch.txt). THREADS defaults to the machine's cores,
# REPEATS (timed runs, the median printed) to 1.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --bin tofu
repeats=${REPEATS:-1}
python=${PYTHON:-python3}
threads=${THREADS:-$(nproc)}
out=${1:-/dev/stdout}
{
    echo "# $(date -u +%Y-%m-%dT%H:%MZ) on $(uname -n): $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $threads threads"
    echo "# tofu: tofu bench-model --repeats $repeats"
    RAYON_NUM_THREADS=$threads target/debug/tofu bench-model --repeats "$repeats"
    echo "# pytorch: tools/torch_bench.py --threads $threads --repeats $repeats"
    "$python" tools/torch_bench.py --threads "$threads" --repeats "$repeats"
} | tee "$out"
