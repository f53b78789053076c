#!/usr/bin/env python3
"""Instructions executed by the compositing and projection passes, counted exactly under
callgrind.

    tools/count_instructions.py BINARY [BENCH RENDER ARGS ...]
    tools/count_instructions.py target/release/skelgs --random 10000 --size 256x256 --views 7

Runs `BINARY bench render ARGS --iters 1` under `valgrind --tool=callgrind` (the bench's
two warm-up steps and its one timed step: three frames per view) and prints, for the
compositing forward and backward and the projection's eight-Gaussian batches forward and
backward (not the maths library's `exp` and `ln` that they call, nor the SH sum when it
is not inlined), the instructions per frame and the loop bodies that
execute them: the instructions that ran the same number of times, grouped, with that
count per frame. Wall time on a shared machine moves by tens of per cent from hour to
hour; these counts do not move at all, so a change to a kernel can be judged by what it
removes (a count is not a time: the core runs two or three of these instructions per
cycle, and a load that misses costs more than an add).

    tools/count_instructions.py --listing BINARY [BENCH RENDER ARGS ...]

also prints each listed loop body's instructions (binutils' `objdump -d`, in address
order), so that what a body is made of (its FMAs, its spills to the stack, its loads of
constants) can be counted.

Needs valgrind (Debian's package runs the AVX2 and FMA kernels) and binutils' addr2line.
"""
import collections
import json
import re
import subprocess
import sys
import tempfile

# An inlined function that marks each pass, and the source file of its loop bodies.
PASSES = {
    "forward_row": ("compositing forward", "composite.rs"),
    "backward_row": ("compositing backward", "composite.rs"),
    "project_batch": ("projection forward", "project.rs"),
    "project_backward_batch": ("projection backward", "project.rs"),
}


def position(token, previous):
    """A callgrind position: absolute, `+n`/`-n` relative to the previous, or `*` (same)."""
    if token == "*":
        return previous
    if token[0] in "+-":
        return previous + int(token, 0)
    return int(token, 0)


def costs_by_function(path):
    """{function id: {instruction address: executions}} from a --dump-instr=yes profile."""
    costs = collections.defaultdict(collections.Counter)
    function, address, after_call = None, 0, False
    for text in open(path):
        fields = text.split()
        if not fields:
            continue
        if text.startswith("fn="):
            function = fields[0][3:]
            continue
        if text.startswith("calls="):
            after_call = True  # the next line is the call's inclusive cost: not ours
            continue
        if "=" in fields[0] or text[0] not in "0123456789+-*":
            continue
        # `positions: instr line`: the address, then a source line this ignores.
        address = position(fields[0], address)
        if after_call:
            after_call = False
            continue
        if function is not None and len(fields) > 2:
            costs[function][address] += int(fields[2])
    return costs


def inlined_frames(binary, addresses):
    """{address: [(function, file:line), ...]} innermost first, from addr2line."""
    out = subprocess.run(
        ["addr2line", "-e", binary, "-a", "-f", "-C", "-i"] + [hex(a) for a in addresses],
        capture_output=True, text=True, check=True,
    ).stdout.splitlines()
    frames, current = {}, None
    names = iter(out)
    for text in names:
        if text.startswith("0x"):
            current = int(text, 16)
            frames[current] = []
        elif current is not None:
            frames[current].append((text, next(names, "?").rsplit("/", 1)[-1]))
    return frames


def listing(binary, addresses):
    """The instructions at `addresses`, in address order, as objdump prints them."""
    out = subprocess.run(
        ["objdump", "-d", "--no-show-raw-insn", f"--start-address={min(addresses)}",
         f"--stop-address={max(addresses) + 1}", binary],
        capture_output=True, text=True, check=True,
    ).stdout
    wanted = set(addresses)
    return [text.strip() for text in out.splitlines()
            if (at := re.match(r"\s*([0-9a-f]+):", text)) and int(at.group(1), 16) in wanted]


def main():
    show = len(sys.argv) > 1 and sys.argv[1] == "--listing"
    if show:
        del sys.argv[1]
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    binary, args = sys.argv[1], sys.argv[2:]
    with tempfile.NamedTemporaryFile(suffix=".callgrind") as profile:
        run = subprocess.run(
            ["valgrind", "--tool=callgrind", "--dump-instr=yes", "--demangle=no",
             f"--callgrind-out-file={profile.name}", binary, "bench", "render", *args,
             "--iters", "1", "--json"],
            capture_output=True, text=True,
        )
        if run.returncode != 0:
            sys.exit(f"the bench failed under valgrind:\n{run.stderr[-2000:]}")
        report = json.loads(run.stdout.strip().splitlines()[-1])
        frames = 3 * report["views"]
        costs = costs_by_function(profile.name)
    hot = {f: c for f, c in costs.items() if sum(c.values()) > 1000 * frames}
    for function, counts in hot.items():
        located = inlined_frames(binary, sorted(counts))
        # Inlined frames are named without their module: composite.rs's functions.
        names = {name.split("<")[0] for chain in located.values() for name, _ in chain}
        passes = [pass_ for name, pass_ in PASSES.items() if name in names]
        if len(passes) != 1:
            continue
        label, source = passes[0]
        total = sum(counts.values())
        print(f"{label}: {total / frames / 1e6:.2f} M instructions per frame "
              f"({frames} frames of {report['width']}x{report['height']}, "
              f"{report['intersections']} tile intersections per frame)")
        groups = collections.defaultdict(list)
        for address, n in counts.items():
            groups[n].append(address)
        ranked = sorted(groups.items(), key=lambda g: -g[0] * len(g[1]))
        print("  share  runs per frame  instructions  lines (most instructions first)")
        for n, addresses in ranked[:6]:
            lines = collections.Counter(
                next((where for _, where in located[a] if source in where), "?")
                for a in addresses
            )
            where = ", ".join(w.replace(f"{source}:", "") for w, _ in lines.most_common(4))
            print(f"  {100 * n * len(addresses) / total:4.1f} % {n / frames:14.0f}"
                  f"  {len(addresses):12d}  {source} {where}")
            if show:
                for instruction in listing(binary, addresses):
                    print(f"      {instruction}")


if __name__ == "__main__":
    main()
