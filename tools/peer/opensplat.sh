#!/usr/bin/env bash
# Side-by-side timing of our rasterizer and OpenSplat's CPU rasterizer on the same scenes.
#
#   tools/peer/opensplat.sh OPENSPLAT_SRC TORCH_DIR WORK SKELGS [ROUNDS]
#
# OPENSPLAT_SRC  a checkout of https://github.com/pierotofy/OpenSplat (AGPL-3.0). It is
#                copied to WORK and built there, never into this repository.
# TORCH_DIR      a libtorch: the `torch` folder of `pip install torch` (its lib/ and
#                include/), e.g. venv/lib/python3.11/site-packages/torch.
# WORK           a scratch folder outside the repository.
# SKELGS         our release binary (target/release/skelgs).
#
# Needs g++, Debian's nlohmann-json3-dev, and python3 with numpy and Pillow. A libtorch:
#   python3 -m venv venv && venv/bin/pip install torch==2.5.1
# (the CUDA wheels come along; only libtorch_cpu and libc10 are linked).
#
# OpenSplat's CPU path as shipped has two bugs, both fixed in the copy before timing:
#  1. the depth sort reads the camera depths, a strided view (every third float of the
#     projected points), as if packed, so Gaussians are composited out of order;
#  2. the gradient of the conic's off-diagonal term is halved (sigma = a x²/2 + b x y +
#     c y²/2, so dsigma/db = x y).
# The shipped copy is built too, only to compare its images. With pip's torch 2.5.1 the
# first bug does not show: einsum returns the projected points column-major, so the
# depth column happens to be packed (its stride is 1) and both copies' images are
# identical. That layout is torch's choice, not a guarantee, hence the fix.
#
# Each scene is written once by `skelgs bench render --save-scene`; then for ROUNDS
# rounds (default 3) both renderers time it in turn, and the table has each one's
# minimum per step. The images of view 0 are compared (PSNR against ours).
set -euo pipefail
[ $# -ge 4 ] || { sed -n '2,/^set -euo/p' "$0" | sed '$d' >&2; exit 2; }
src=$(realpath "$1") torch=$(realpath "$2") work=$3 skelgs=$(realpath "$4") rounds=${5:-3}
here=$(dirname "$(realpath "$0")")
repo=$(realpath "$here/../..")
work=$(realpath -m "$work")
case "$work/" in
    "$repo"/*) echo "WORK ($work) is inside the repository; OpenSplat's sources stay outside it" >&2
        exit 2 ;;
esac
case "$work$repo" in
    *" "*) echo "WORK and the repository's path must not contain spaces" >&2; exit 2 ;;
esac
mkdir -p "$work"
config=$torch/share/cmake/Torch/TorchConfig.cmake
[ -f "$config" ] || { echo "$torch is not a libtorch: no $config" >&2; exit 2; }
# What the builds were made from; they are rebuilt when it changes.
stamp="$(git -C "$src" rev-parse HEAD 2>/dev/null || echo unknown) $torch $(sha256sum "$here/opensplat_bench.cpp" | cut -c1-16)"

build() { # build VARIANT (fixed | shipped)
    local out=$work/$1
    rm -rf "$out" && mkdir -p "$out"
    cp -r "$src"/*.hpp "$src"/*.cpp "$src"/rasterizer "$out"/
    if [ "$1" = fixed ]; then
        python3 - "$out/rasterizer/gsplat-cpu/gsplat_cpu.cpp" <<'EOF'
import sys
path = sys.argv[1]
text = open(path).read()
fixes = [
    ("float *pDepths = static_cast<float *>(camDepths.data_ptr());",
     "torch::Tensor packedDepths = camDepths.contiguous();\n"
     "    float *pDepths = static_cast<float *>(packedDepths.data_ptr());"),
    ("pv_conic[gaussianId * 3 + 1] += 0.5f * v_sigma * xCam * yCam;",
     "pv_conic[gaussianId * 3 + 1] += v_sigma * xCam * yCam;"),
]
for old, new in fixes:
    if text.count(old) != 1:
        sys.exit(f"{path}: expected one '{old}', found {text.count(old)}")
    text = text.replace(old, new)
open(path, "w").write(text)
EOF
    fi
    # CMake's Release flags for OpenSplat's C++ (-O3 -DNDEBUG), and the string ABI that
    # TorchConfig.cmake asks of code linked with this libtorch (pip's: the old one).
    local abi
    abi=$(grep -o '_GLIBCXX_USE_CXX11_ABI=[01]' "$config" | head -1 || true)
    g++ -O3 -DNDEBUG -std=c++17 -D"${abi:-_GLIBCXX_USE_CXX11_ABI=1}" \
        -I"$out" -I"$out/rasterizer" -I"$torch/include" -I"$torch/include/torch/csrc/api/include" \
        "$here/opensplat_bench.cpp" "$out/project_gaussians.cpp" "$out/rasterize_gaussians.cpp" \
        "$out/spherical_harmonics.cpp" "$out/rasterizer/gsplat-cpu/gsplat_cpu.cpp" \
        -L"$torch/lib" -Wl,-rpath,"$torch/lib" -ltorch_cpu -lc10 -o "$out/opensplat_bench"
    echo "$stamp" >"$out/stamp"
}

for variant in fixed shipped; do
    if [ "$(cat "$work/$variant/stamp" 2>/dev/null)" != "$stamp" ]; then
        echo "building OpenSplat ($variant)" >&2
        build $variant
    fi
done
echo "OpenSplat $(git -C "$src" log -1 --format=%h 2>/dev/null || echo '(not a git checkout)'), torch at $torch" >&2

# The scenes of docs/performance.md: the donut fixture through its own camera, at 128²
# and with the intrinsics scaled to 512² (as tools/perf_report.py does).
donut=$(realpath "$here/../../testdata/raster/donut128")
python3 - "$donut/camera.json" "$work/donut512.json" <<'PY'
import json, sys
cam = json.load(open(sys.argv[1]))
for key in ("width", "height", "fx", "fy", "cx", "cy"):
    cam[key] *= 4
json.dump(cam, open(sys.argv[2], "w"))
PY
# name | bench arguments | views
scenes=(
    "10k random, 512²|--random 10000 --size 512x512|1"
    "10k random, 7 views of 256²|--random 10000 --size 256x256 --views 7|7"
    "donut (45,624), 512²|--ply $donut/gaussians.ply --camera $work/donut512.json|1"
    "donut (45,624), 128²|--ply $donut/gaussians.ply --camera $donut/camera.json|1"
)
iters=10
# The minimum forward and backward of JSON lines on stdin.
best() { python3 -c "import sys,json; r=[json.loads(l) for l in sys.stdin]; print(min(x['forward_ms'] for x in r), min(x['backward_ms'] for x in r))"; }
printf '| scene | skelgs forward / backward (ms) | OpenSplat forward / backward (ms) | ratio forward / forward+backward | PSNR of its image against ours: fixed / as shipped |\n|---|---|---|---|---|\n'
for scene in "${scenes[@]}"; do
    IFS='|' read -r name args views <<<"$scene"
    dir=$work/scene_$(echo "$name" | tr -c 'a-z0-9' _)
    # shellcheck disable=SC2086
    "$skelgs" bench render $args --iters 1 --save-scene "$dir" --json >/dev/null
    ours="" peer=""
    for _ in $(seq "$rounds"); do
        # shellcheck disable=SC2086
        ours+=$("$skelgs" bench render $args --iters $iters --json)$'\n'
        peer+=$("$work/fixed/opensplat_bench" "$dir" "$views" "$iters")$'\n'
    done
    "$work/fixed/opensplat_bench" "$dir" "$views" 1 "$dir/opensplat_fixed.ppm" >/dev/null
    "$work/shipped/opensplat_bench" "$dir" "$views" 1 "$dir/opensplat_shipped.ppm" >/dev/null
    read -r of ob <<<"$(printf '%s' "$ours" | best)"
    read -r pf pb <<<"$(printf '%s' "$peer" | best)"
    python3 - "$name" "$of" "$ob" "$pf" "$pb" "$dir" <<'EOF'
import sys
import numpy as np
from PIL import Image
name, of, ob, pf, pb, d = sys.argv[1], *map(float, sys.argv[2:6]), sys.argv[6]
ours = np.asarray(Image.open(f"{d}/render_00.png").convert("RGB"), dtype=np.float64) / 255
def psnr(path):
    theirs = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255
    return 10 * np.log10(1 / np.mean((theirs - ours) ** 2))
print(f"| {name} | {of:.1f} / {ob:.1f} | {pf:.1f} / {pb:.1f} | {pf / of:.1f}× / {(pf + pb) / (of + ob):.1f}× "
      f"| {psnr(f'{d}/opensplat_fixed.ppm'):.1f} / {psnr(f'{d}/opensplat_shipped.ppm'):.1f} dB |")
EOF
done
