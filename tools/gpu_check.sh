#!/usr/bin/env bash
# The CUDA path in one command, on a machine with an NVIDIA GPU and the CUDA toolkit
# (Debian: `nvidia-cuda-toolkit` from non-free): builds skelgs with `--features cuda`,
# verifies the Zero-1-to-3 and Zero123++ fixtures of testdata/ on the GPU against their
# reference outputs (f32, the fixtures' tolerances), and times one SDS step of
# zero123-xl's full shapes on the GPU. Exits non-zero at the first failure.
#
#   tools/gpu_check.sh            # CUDA_COMPUTE_CAP from nvidia-smi, or set it (e.g. 90)
set -euo pipefail
cd "$(dirname "$0")/.."

command -v nvcc >/dev/null || {
    echo "gpu_check: nvcc not found: install the CUDA toolkit" >&2
    exit 2
}
command -v nvidia-smi >/dev/null || {
    echo "gpu_check: nvidia-smi not found: this machine has no NVIDIA driver" >&2
    exit 2
}
nvidia-smi -L
if [[ -z "${CUDA_COMPUTE_CAP:-}" ]]; then
    CUDA_COMPUTE_CAP=$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader | head -1 | tr -d .)
    # candle's kernel build asks for 90a on a 9.0 card, which only CUDA 12 compiles;
    # with an older toolkit, 8.0 kernels (PTX) run there through the driver's JIT.
    nvcc_major=$(nvcc --version | sed -n 's/.*release \([0-9]*\)\..*/\1/p')
    if (( CUDA_COMPUTE_CAP >= 90 && nvcc_major < 12 )); then
        CUDA_COMPUTE_CAP=80
    fi
fi
export CUDA_COMPUTE_CAP
echo "gpu_check: compute capability $CUDA_COMPUTE_CAP, $(nvcc --version | tail -1)"

cargo build --release -p skelgs --features cuda
bin=target/release/skelgs
for fixture in testdata/zero123/tiny_kxic testdata/zero123/tiny_ashawkey testdata/zero123pp; do
    echo "== skelgs prior verify --device cuda $fixture"
    "$bin" prior verify --device cuda "$fixture"
done
echo "== skelgs bench sds --device cuda"
"$bin" bench sds --device cuda --iters 3
echo "gpu_check: all passed"
