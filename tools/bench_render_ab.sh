#!/usr/bin/env bash
# A/B timing of the rasterizer: runs `skelgs bench render ARGS --json` for each binary in
# turn, ROUNDS times interleaved (so drift of a shared machine hits both alike), and
# prints each binary's minimum forward and backward time per step (of the runs' means),
# and the fastest single step of all its runs.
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
  for bin in "$@"; do
    # shellcheck disable=SC2086 # ARGS is a list of options
    printf '%s\t%s\n' "$bin" "$("$bin" bench render $args --json)" >>"$results"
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
PY
