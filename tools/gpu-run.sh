#!/usr/bin/env bash
# On the GPU machine, in the repository root with gpu-carry/ from
# tools/gpu-pack.sh: parity of fixture A through the CUDA path, the
# networks per stage on the GPU, PyTorch CUDA on the same architectures
# and weights, and replay of the shipped sample on the GPU and on the CPU.
# Everything lands in $OUT (default gpu-out/). Needs the NVIDIA driver
# (CUDA 13.0 or later: 580+), CUDA 13's cuBLAS, cuRAND, NVRTC and runtime
# libraries (a CUDA 13 toolkit or PyTorch's cu13 wheels: found below), and
# for the comparison Python with torch, numpy, safetensors, pillow.
#
#   bash tools/gpu-run.sh
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-gpu-out}
mkdir -p "$out"
work=$(mktemp -d)
log() { echo "== $*" | tee -a "$out/steps.txt"; }

nvidia-smi >"$out/nvidia-smi.txt" 2>&1
python3 --version >>"$out/nvidia-smi.txt" 2>&1

# CUDA 13 libraries: the toolkit's or those of PyTorch's wheels.
libs=$(python3 - <<'EOF'
import glob, os, site, sys
wanted = ["libcublas.so.13", "libcublasLt.so.13", "libcurand.so.10", "libnvrtc.so.13", "libcudart.so.13"]
roots = [p for p in sys.path if p.endswith("site-packages")] + ["/usr/local/cuda", "/usr/lib/x86_64-linux-gnu"]
dirs = []
for name in wanted:
    for root in roots:
        hits = glob.glob(os.path.join(root, "**", name), recursive=True)
        if hits:
            d = os.path.dirname(hits[0])
            if d not in dirs:
                dirs.append(d)
            break
print(":".join(dirs))
EOF
)
export LD_LIBRARY_PATH="$libs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
echo "LD_LIBRARY_PATH=$LD_LIBRARY_PATH" >>"$out/steps.txt"

xz -dc gpu-carry/tofu.xz >"$work/tofu"
chmod +x "$work/tofu"
tar -C "$work" -xJf gpu-carry/fixture.tar.xz
ldd "$work/tofu" >"$out/ldd.txt" 2>&1
if grep -q "not found" "$out/ldd.txt"; then
    log "missing libraries (see ldd.txt)"
fi

log "parity of fixture A on cuda"
"$work/tofu" parity "$work/tofu-reference-parity" --device cuda 2>&1 | tee "$out/parity-cuda.txt"

log "networks per stage on cuda (lite, reference), median of 5 after a warm-up"
"$work/tofu" bench-model --device cuda --repeats 5 --fixture "$work/tofu-reference-parity" \
    2>&1 | tee "$out/bench-model-cuda.txt"

log "pytorch cuda, same architectures and weights"
TOFU_FIXTURE="$work/tofu-reference-parity" python3 tools/torch_bench.py --device cuda --repeats 5 \
    --json "$out/torch-cuda.json" 2>&1 | tee "$out/torch-cuda.txt"

log "replay of the sample on cuda"
"$work/tofu" replay recordings/sample-8cam.mcap --device cuda --no-images \
    --report "$out/replay-cuda.json" 2>&1 | tail -20 | tee "$out/replay-cuda.txt"

log "replay of the sample on cuda, networks only (--no-surface-sweep)"
"$work/tofu" replay recordings/sample-8cam.mcap --device cuda --no-images --no-surface-sweep \
    --report "$out/replay-cuda-networks.json" 2>&1 | tail -20 | tee "$out/replay-cuda-networks.txt"

log "replay of the sample on this machine's CPU (baseline, 8 sets)"
"$work/tofu" replay recordings/sample-8cam.mcap --device cpu --no-images --max-sets 8 \
    --report "$out/replay-cpu.json" 2>&1 | tail -20 | tee "$out/replay-cpu.txt"
log "done"
