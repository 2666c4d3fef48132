#!/usr/bin/env bash
# CUDA's compiler, headers and libraries from PyPI, laid out as a CUDA_HOME
# that `cargo build --features cuda` can use on a machine without a GPU or a
# CUDA install (docs/gpu.md).
#
#   tools/cuda-toolchain.sh DIR      # then: source DIR/env.sh
#
# Versions are pinned to CUDA 13.0, the GPU machine's driver (580) level: PTX
# from a newer compiler (nvvm 13.5 writes PTX ISA 9.5) is refused by that
# driver. The driver library itself (libcuda.so.1) only exists where a GPU
# does, so a link stub is built here from the driver functions cudarc binds;
# the binary then needs the real one at run time, nothing else.
set -euo pipefail

dir=${1:?usage: tools/cuda-toolchain.sh DIR}
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
python=${PYTHON:-python3}

if [ ! -x "$dir/venv/bin/pip" ]; then
    "$python" -m venv "$dir/venv"
fi
"$dir/venv/bin/pip" install --quiet \
    "nvidia-cuda-nvcc==13.0.88" "nvidia-nvvm==13.0.88" "nvidia-cuda-crt==13.0.88" \
    "nvidia-cuda-runtime==13.0.96" "nvidia-cuda-cccl==13.0.85" \
    "nvidia-cuda-nvrtc==13.0.88" "nvidia-cublas==13.0.2.14" "nvidia-curand==10.4.0.35"

cu13=$("$dir/venv/bin/python" -c 'import nvidia.cu13; print(list(nvidia.cu13.__path__)[0])')
home="$dir/home"
rm -rf "$home"
mkdir -p "$home/lib/stubs"
for sub in bin include nvvm; do
    ln -s "$cu13/$sub" "$home/$sub"
done
# The linker wants unversioned names; the binary records the versioned ones.
for lib in "$cu13"/lib/*.so.*; do
    name=$(basename "$lib")
    ln -sf "$lib" "$home/lib/$name"
    ln -sf "$lib" "$home/lib/${name%%.so.*}.so"
done

# Link stub of the driver API, soname libcuda.so.1 like the real one.
cudarc=$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-0.19.*/src/driver/sys/mod.rs | tail -1)
grep -o '^pub unsafe fn cu[A-Za-z0-9_]*' "$cudarc" | sed 's/^pub unsafe fn //' | sort -u |
    sed 's/.*/int &(void) { return 999; }/' >"$home/lib/stubs/libcuda.c"
cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$home/lib/stubs/libcuda.so" "$home/lib/stubs/libcuda.c"

cat >"$dir/env.sh" <<EOF
# CUDA 13.0 from PyPI for \`cargo build --features cuda\` (tools/cuda-toolchain.sh).
export CUDA_HOME="$home"
export PATH="$home/bin:\$PATH"
export LIBRARY_PATH="$home/lib:$home/lib/stubs\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
# H100: sm_90. candle's kernels are PTX (JIT-compiled by the driver for the
# GPU it finds); its statically built kernels are compiled for this one.
export CUDA_COMPUTE_CAP=\${CUDA_COMPUTE_CAP:-90}
export CUDARC_CUDA_VERSION=13000
EOF
echo "CUDA 13.0 toolchain in $dir: source $dir/env.sh"
