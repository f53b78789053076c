#!/usr/bin/env bash
# The single-video table of README.md ("What a fit can know"): every multi-view dataset
# fitted from its reference view alone (`--anchors ignore`), without and with the shape
# prior, scored on its four eval views (quick preset, seed 0).
#
#   tools/shape_prior_table.sh [SKELGS] [WORK_DIR]
#
# Columns: the canonical frame (the static stage) without the prior, with it, and with it
# placed at the true depth (`shape_prior.depth_offset` from ground_truth.json: the depth
# of the true joints' mean along the reference axis, which one silhouette cannot give);
# then all frames (the full fit) without and with it. Needs python3 (json only).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
skelgs=$(realpath "${1:-$root/target/release/skelgs}")
work=$(realpath -m "${2:-$(mktemp -d)}")
mkdir -p "$work"
cd "$work"

datasets=("$root/testdata/rigged_simple" "$root/testdata/cesium_man")
for s in worm quadruped biped; do
    [ -d "$s" ] || "$skelgs" synth "$s" --frames 32 --size 128 --out "$s" >/dev/null
    datasets+=("$work/$s")
done

# "PSNR / SSIM / IoU" of asset $1 on dataset $2 (its eval JSON kept for the mean row).
score() {
    "$skelgs" eval "$1" "$2" --json "$1.eval.json" >/dev/null
    python3 -c 'import json,sys; e=json.load(open(sys.argv[1])); print("%.2f / %.3f / %.2f" % (e["psnr"], e["ssim"], e["mask_iou"]))' "$1.eval.json"
}

# The mean "PSNR / SSIM / IoU" of the eval JSONs named by suffix $1 over all datasets.
mean() {
    python3 - "$1" "${names[@]}" <<'EOF'
import json, sys
rows = [json.load(open(f"{n}.{sys.argv[1]}.eval.json")) for n in sys.argv[2:]]
m = lambda k: sum(r[k] for r in rows) / len(rows)
print("%.2f / %.3f / %.2f" % (m("psnr"), m("ssim"), m("mask_iou")))
EOF
}

# The true joints' mean depth at the canonical frame relative to the origin's, along
# the reference camera's axis.
true_offset() {
    python3 - "$1" <<'EOF'
import json, sys
d = json.load(open(sys.argv[1] + "/dataset.json"))
g = json.load(open(sys.argv[1] + "/ground_truth.json"))
ref = next(v for v in d["views"] if v["role"] == "reference")
row = ref["camera"]["world_to_camera"][2]
joints = g["positions"][d["frames"] // 2]
mean = [sum(j[k] for j in joints) / len(joints) for k in range(3)]
print("%.4f" % sum(row[k] * mean[k] for k in range(3)))
EOF
}

# Fits dataset $1 into asset $2 from its reference view alone; on failure prints the log.
fit() {
    if ! "$skelgs" fit "$1" --out "$2" --preset quick --anchors ignore "${@:3}" >"$2.log" 2>&1; then
        echo "fit of $1 into $2 failed:" >&2
        cat "$2.log" >&2
        exit 1
    fi
}

echo "| dataset | canonical frame (static stage): none | inflate | inflate at the true depth (depth_offset) | all frames (full fit): none | inflate |"
echo "|---|---|---|---|---|---|"
names=()
for d in "${datasets[@]}"; do
    n=$(basename "$d")
    names+=("$n")
    offset=$(true_offset "$d")
    printf '[shape_prior]\ndepth_offset = %s\n' "$offset" >"$n.depth.toml"
    fit "$d" "$n.static_none" --stages static --shape-prior none
    fit "$d" "$n.static_inflate" --stages static
    fit "$d" "$n.static_depth" --stages static --config "$n.depth.toml"
    fit "$d" "$n.full_none" --shape-prior none
    fit "$d" "$n.full_inflate"
    echo "| $n | $(score "$n.static_none" "$d") | $(score "$n.static_inflate" "$d") | $(score "$n.static_depth" "$d") ($(printf "%.3f" "$offset")) | $(score "$n.full_none" "$d") | $(score "$n.full_inflate" "$d") |"
done
echo "| mean | $(mean static_none) | $(mean static_inflate) | $(mean static_depth) | $(mean full_none) | $(mean full_inflate) |"
