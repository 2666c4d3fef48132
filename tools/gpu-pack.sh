#!/usr/bin/env bash
# Builds tofu with candle's CUDA backend here (no GPU needed) and packs what
# the GPU machine needs into gpu-carry/ (ignored by git): the binary
# (stripped, xz) and the parity fixture. Then tools/gpu-run.sh runs there
# (docs/gpu.md).
#
#   tools/gpu-pack.sh            # CUDA toolchain in $CUDA_TOOLCHAIN (default /tmp/cuda-tc)
#
# The binary is built in the one target folder, so target/debug/tofu is the
# CUDA build for a moment: the script builds the CPU one again at the end.
set -euo pipefail
cd "$(dirname "$0")/.."

toolchain=${CUDA_TOOLCHAIN:-/tmp/cuda-tc}
[ -f "$toolchain/env.sh" ] || tools/cuda-toolchain.sh "$toolchain"
carry=gpu-carry
rm -rf "$carry"
mkdir -p "$carry"
(
    # shellcheck disable=SC1091
    source "$toolchain/env.sh"
    cargo build --features cuda --bin tofu
    strip -o "$carry/tofu" target/debug/tofu
)
xz -T2 -6 "$carry/tofu"
tar -C ../shared/fixtures -cJf "$carry/fixture.tar.xz" tofu-reference-parity
cargo build --bin tofu # the CPU build back in target/debug

tracked=$(git ls-files -z | xargs -0 du -cb | tail -1 | cut -f1)
carried=$(du -cb "$carry"/* | tail -1 | cut -f1)
ls -l "$carry"
total=$((tracked + carried))
echo "working tree $((tracked / 1048576)) MiB + gpu-carry $((carried / 1048576)) MiB = $((total / 1048576)) MiB of 64"
if [ "$total" -gt $((64 * 1048576)) ]; then
    echo "over the 64 MiB a device run carries" >&2
    exit 1
fi
