#!/usr/bin/env bash
# Lists the calls into `core::core_arch` (the SIMD intrinsics) left in a built binary.
# Every intrinsic of the AVX2 copies (`skelgs_core::simd!`) must be inlined into them: a
# call runs it outside the copy, slowly (the results stay right, so no test notices).
# The feature detection's own `__xgetbv` is the only call expected.
#
#   tools/check_simd_calls.sh target/release/skelgs
set -euo pipefail
bin="${1:-target/release/skelgs}"
calls="$(objdump -d --no-show-raw-insn "$bin" | grep -E 'call.*core_arch' | grep -v xgetbv || true)"
if [ -n "$calls" ]; then
  echo "$bin: intrinsics called, not inlined:" >&2
  objdump -d --no-show-raw-insn "$bin" | awk '/^[0-9a-f]+ <.*>:$/ {fn=$2} /call.*core_arch/ && !/xgetbv/ {print fn " -> " $NF}' | sort | uniq -c >&2
  exit 1
fi
echo "$bin: every intrinsic inlined"
