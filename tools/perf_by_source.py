#!/usr/bin/env python3
"""Where a `perf record` profile of skelgs spends its samples, by the project's source
file (or by line of one file).

    perf record -F 999 -o perf.data target/release/skelgs fit ...
    tools/perf_by_source.py perf.data target/release/skelgs          # by file
    tools/perf_by_source.py perf.data target/release/skelgs hexplane.rs   # by line

The kernels are inlined into a few large functions (`simd::run_avx2_fma` and rayon's
closures), so perf's symbols say little. This gives every sample in the binary to
binutils' `addr2line -i` and counts it under the innermost inlined frame in one of the
project's files (`crates/*/src/`), past the vector helpers (`f32x8.rs`, `simd.rs`),
whose arithmetic counts for the loop that calls it; samples in other libraries are
counted by library. Shares are of all samples, the kernel's and other libraries' included. Needs
perf and binutils; the binary must be the one that was recorded (with its debug info,
which the release profile keeps).
"""
import collections
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The lanes' arithmetic: a sample there counts for the loop that called it.
HELPERS = ("f32x8.rs", "simd.rs")


def text_mapping(data, binary):
    """(load address, file offset) of the binary's executable mapping, and the ELF's
    difference between that segment's virtual address and its file offset."""
    events = subprocess.run(["perf", "script", "-i", data, "--show-mmap-events", "-F", "ip"],
                            capture_output=True, text=True, check=True).stdout
    name = os.path.realpath(binary)
    for line in events.splitlines():
        found = re.search(r"\[(0x[0-9a-f]+)\(0x[0-9a-f]+\) @ (0x[0-9a-f]+) .*\]: r-xp (\S+)", line)
        if found and os.path.realpath(found.group(3)) == name:
            load, offset = int(found.group(1), 16), int(found.group(2), 16)
            break
    else:
        sys.exit(f"perf_by_source: {data} has no executable mapping of {binary}")
    segments = subprocess.run(["readelf", "-lW", binary], capture_output=True, text=True,
                              check=True).stdout
    for line in segments.splitlines():
        fields = line.split()
        if fields[:1] == ["LOAD"] and "E" in fields[6:-1]:
            return load, offset, int(fields[2], 16) - int(fields[1], 16)
    sys.exit(f"perf_by_source: {binary} has no executable segment")


def main():
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    data, binary = sys.argv[1], sys.argv[2]
    by_line = sys.argv[3] if len(sys.argv) == 4 else None
    crates = os.path.join(ROOT, "crates") + os.sep
    load, offset, delta = text_mapping(data, binary)
    samples = subprocess.run(["perf", "script", "-i", data, "-F", "ip,dso"],
                             capture_output=True, text=True, check=True).stdout.splitlines()
    name = os.path.basename(binary)
    addresses, elsewhere = collections.Counter(), collections.Counter()
    for line in samples:
        fields = line.split()
        if len(fields) < 2:
            continue
        if fields[1].strip("()").endswith("/" + name):
            addresses[int(fields[0], 16) - load + offset + delta] += 1
        else:
            elsewhere[fields[1].strip("()")] += 1
    total = sum(addresses.values()) + sum(elsewhere.values())
    lookup = subprocess.run(["addr2line", "-e", binary, "-a", "-i", "-f", "-C"]
                            + [hex(a) for a in sorted(addresses)],
                            capture_output=True, text=True, check=True).stdout.splitlines()
    places, current, lines = {}, None, iter(lookup)
    for text in lines:
        if text.startswith("0x"):
            current = int(text, 16)
            places[current] = []
        elif current is not None:
            # addr2line prints the function, then its file:line (with a discriminator).
            places[current].append(next(lines, "?").split(" ")[0])
    counts = collections.Counter()
    for address, n in addresses.items():
        inner = next((p.rsplit("/", 1)[-1] for p in places.get(address, [])
                      if p.startswith(crates) and not p.split(":")[0].endswith(HELPERS)), "?")
        if by_line is None:
            counts[inner.split(":")[0]] += n
        elif inner.split(":")[0] == by_line:
            counts[inner] += n
    print(f"{total} samples; {sum(addresses.values())} in {name}")
    for where, n in counts.most_common(40):
        print(f"{100 * n / total:6.2f} %  {where}")
    if by_line is None:
        for library, n in elsewhere.most_common(5):
            print(f"{100 * n / total:6.2f} %  {library}")


if __name__ == "__main__":
    main()
