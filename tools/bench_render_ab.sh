#!/usr/bin/env bash
# A/B timing of the rasterizer: runs `skelgs bench render ARGS --json` for each binary in
# turn, ROUNDS times interleaved (so drift of a shared machine hits both alike), and
# prints each binary's minimum forward and backward time per step (of the runs' means),
# and the fastest single step of all its runs; then each binary's time against the
# first's, as the median of the rounds' ratios.
#
#   tools/bench_render_ab.sh "--random 10000 --size 512x512 --iters 20" old/skelgs target/release/skelgs
#   ROUNDS=5 tools/bench_render_ab.sh "--random 10000 --size 256x256 --views 7" a b
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 \"BENCH RENDER ARGS\" BINARY [BINARY ...]" >&2
  exit 2
fi
args="$1"
shift
rounds="${ROUNDS:-3}"
results="$(mktemp)"
trap 'rm -f "$results"' EXIT
for _ in $(seq "$rounds"); do
  position=0
  for bin in "$@"; do
    position=$((position + 1))
    # By position, so that one binary given twice (an A/A check) is two builds.
    # shellcheck disable=SC2086 # ARGS is a list of options
    printf '%s\t%s\n' "$position: $bin" "$("$bin" bench render $args --json)" >>"$results"
  done
done
python3 - "$results" <<'PY'
import json, sys
runs = {}
for line in open(sys.argv[1]):
    name, report = line.rstrip("\n").split("\t", 1)
    runs.setdefault(name, []).append(json.loads(report))
for name, rs in runs.items():
    fwd = min(r["forward_ms"] for r in rs)
    bwd = min(r["backward_ms"] for r in rs)
    line = (f"{name}: forward {fwd:.2f} ms, backward {bwd:.2f} ms (min of {len(rs)}; "
            f"{rs[0]['intersections']} intersections per frame)")
    # Builds from before the fastest-step fields give only the means.
    if all("forward_fastest_ms" in r for r in rs):
        line += (f"; fastest step {min(r['forward_fastest_ms'] for r in rs):.2f} / "
                 f"{min(r['backward_fastest_ms'] for r in rs):.2f} ms")
    print(line)
# Each build against the first, round by round: runs seconds apart share the machine's
# spell, so the median of the per-round ratios drifts less than a ratio of minima.
names = list(runs)
for name in names[1:]:
    ratios = [
        [b[k] / a[k] for a, b in zip(runs[names[0]], runs[name])]
        for k in ("forward_ms", "backward_ms")
    ]
    f, b = (sorted(r)[len(r) // 2] for r in ratios)
    print(f"{name} / {names[0]}: forward {f:.3f}, backward {b:.3f} (median of "
          f"{len(ratios[0])} rounds' ratios)")
PY
