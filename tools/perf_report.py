#!/usr/bin/env python3
"""Measures the rasterizer and the rigid stage and writes docs/performance.md and
docs/performance.png.

    python3 -m pip install matplotlib        # the plot's only dependency
    tools/perf_report.py target/release/skelgs --baseline old/skelgs

Every rasterizer figure is the minimum over ROUNDS interleaved runs of
`skelgs bench render --json` (so a shared machine's drift hits both builds alike); the
fit scaling runs `skelgs synth biped` and a rigid-only quick fit at T = 32, 64, 128, 240
frames (128 px views) and reads the stage time from the fit's summary line and the peak
memory from /usr/bin/time. `--no-fit` and `--no-scale` leave out the slow parts.
"""

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DONUT = os.path.join(ROOT, "testdata", "raster", "donut128")


def run_bench(binary, args):
    out = subprocess.run([binary, "bench", "render", *args, "--json"], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def keep_min(best, r):
    """`r` with the smaller forward and backward of `best` and `r`."""
    if best is not None:
        r["forward_ms"] = min(r["forward_ms"], best["forward_ms"])
        r["backward_ms"] = min(r["backward_ms"], best["backward_ms"])
    return r


def bench(binary, args, rounds):
    best = None
    for _ in range(rounds):
        best = keep_min(best, run_bench(binary, args))
    return best


def interleaved(binaries, args, rounds):
    """Per binary, the minimum forward and backward over `rounds` alternating runs."""
    results = {b: None for b in binaries}
    for _ in range(rounds):
        for b in binaries:
            results[b] = keep_min(results[b], run_bench(b, args))
    return results


def donut_camera(scale, path):
    with open(os.path.join(DONUT, "camera.json")) as f:
        cam = json.load(f)
    for key in ("width", "height", "fx", "fy", "cx", "cy"):
        cam[key] *= scale
    with open(path, "w") as f:
        json.dump(cam, f)
    return path


def peak_rss_mib(cmd):
    """Runs `cmd` under /usr/bin/time -v; returns (stdout, peak resident MiB)."""
    proc = subprocess.run(["/usr/bin/time", "-v", *cmd], check=True, capture_output=True,
                          text=True)
    kib = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr).group(1))
    return proc.stdout + proc.stderr, kib / 1024.0


def fit_scaling(binary, work, frames_list):
    rows = []
    for frames in frames_list:
        data, asset = os.path.join(work, f"biped{frames}"), os.path.join(work, f"fit{frames}")
        subprocess.run([binary, "synth", "biped", "--out", data, "--frames", str(frames),
                        "--size", "128"], check=True, capture_output=True)
        log, peak = peak_rss_mib([binary, "fit", data, "--out", asset, "--preset", "quick",
                                  "--mode", "rigid"])
        stage = float(re.search(r"^rigid: .* steps in ([0-9.]+) s", log, re.M).group(1))
        rows.append({"frames": frames, "rigid_s": stage, "peak_mib": peak})
        print(f"T={frames}: rigid stage {stage:.1f} s, peak {peak:.0f} MiB", file=sys.stderr)
    return rows


BEGIN, END = "<!-- perf_report.py: begin -->", "<!-- perf_report.py: end -->"


def write_section(path, body):
    """Replaces the generated section of `path` (between the markers), keeping the
    hand-written text around it; a missing file gets a title and the section."""
    text = f"# Performance\n\n{BEGIN}\n{END}\n"
    if os.path.exists(path):
        with open(path) as f:
            text = f.read()
    if BEGIN not in text or END not in text:
        text += f"\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    with open(path, "w") as f:
        f.write(f"{head}{BEGIN}\n{body}{END}{tail}")


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def plot(path, by_count, by_size, scaling, label):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 3 if scaling else 2
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels, 4))
    for ax, rows, key, xlabel in ((axes[0], by_count, "gaussians", "Gaussians (512²)"),
                                  (axes[1], by_size, "width", "image width (10k Gaussians)")):
        xs = [r[key] for r in rows]
        ax.plot(xs, [r["forward_ms"] for r in rows], "o-", label="forward")
        ax.plot(xs, [r["backward_ms"] for r in rows], "s-", label="backward")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("ms per view")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    if scaling:
        ax = axes[2]
        xs = [r["frames"] for r in scaling]
        ax.plot(xs, [r["rigid_s"] for r in scaling], "o-", label="rigid stage (s)")
        ax.set_xlabel("frames T (biped, 128², quick preset)")
        ax.set_ylabel("seconds")
        ax.grid(True, alpha=0.3)
        twin = ax.twinx()
        twin.plot(xs, [r["peak_mib"] for r in scaling], "s--", color="tab:red",
                  label="peak memory (MiB)")
        twin.set_ylabel("MiB")
        ax.legend(loc="upper left")
        twin.legend(loc="lower right")
    fig.suptitle(f"skelgs rasterizer and rigid stage, {label}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("binary", help="the skelgs binary to measure")
    ap.add_argument("--baseline", help="an earlier skelgs binary, timed alongside")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-fit", action="store_true", help="leave out the T scaling")
    ap.add_argument("--no-scale", action="store_true", help="leave out 1M at 1080p")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs"))
    a = ap.parse_args()
    binaries = [a.binary] + ([a.baseline] if a.baseline else [])
    work = tempfile.mkdtemp(prefix="skelgs-perf-")
    cam512 = donut_camera(4, os.path.join(work, "donut512.json"))
    scenes = [
        ("10k random, 512²", ["--random", "10000", "--size", "512x512", "--iters", "20"]),
        ("10k random, 7 views of 256²", ["--random", "10000", "--size", "256x256",
                                         "--views", "7", "--iters", "10"]),
        ("donut (45,624), 512²", ["--ply", os.path.join(DONUT, "gaussians.ply"),
                                  "--camera", cam512, "--iters", "10"]),
        ("donut (45,624), 128²", ["--ply", os.path.join(DONUT, "gaussians.ply"),
                                  "--camera", os.path.join(DONUT, "camera.json")]),
    ]
    table = []
    for name, args in scenes:
        r = interleaved(binaries, args, a.rounds)
        table.append((name, r))
        print(name, {os.path.basename(b): (round(v["forward_ms"], 2), round(v["backward_ms"], 2))
                     for b, v in r.items()}, file=sys.stderr)
    by_count = []
    for n in (1000, 3000, 10000, 30000, 100000):
        r = bench(a.binary, ["--random", str(n), "--size", "512x512", "--iters", "10"], a.rounds)
        by_count.append(r)
    by_size = []
    for w in (128, 256, 512, 1024):
        r = bench(a.binary, ["--random", "10000", "--size", f"{w}x{w}", "--iters", "10"],
                  a.rounds)
        by_size.append(r)
    big = None
    if not a.no_scale:
        log, peak = peak_rss_mib([a.binary, "bench", "render", "--random", "1000000", "--size",
                                  "1920x1080", "--iters", "3", "--json"])
        big = json.loads(log.splitlines()[0])
        big["peak_mib"] = peak
    scaling = None if a.no_fit else fit_scaling(a.binary, work, (32, 64, 128, 240))

    label = f"{cpu_name()}, {os.cpu_count()} threads"
    lines = ["Written by `tools/perf_report.py` (rerun it to refresh this section and "
             "`performance.png`); times are milliseconds per step, the minimum over "
             f"{a.rounds} interleaved runs, on {label}.", ""]
    head = "| scene | " + " | ".join(
        f"{'this build' if b == a.binary else 'baseline'} forward / backward" for b in binaries)
    lines += [head + " |", "|---" * (1 + len(binaries)) + "|"]
    for name, r in table:
        cells = " | ".join(f"{r[b]['forward_ms']:.1f} / {r[b]['backward_ms']:.1f}"
                           for b in binaries)
        lines.append(f"| {name} | {cells} |")
    lines += ["", "Against the number of Gaussians (random ball, 512², one view):", "",
              "| Gaussians | forward | backward | tile intersections |", "|---|---|---|---|"]
    lines += [f"| {r['gaussians']} | {r['forward_ms']:.1f} | {r['backward_ms']:.1f} | "
              f"{r['intersections']} |" for r in by_count]
    lines += ["", "Against the image size (10k Gaussians, one view):", "",
              "| size | forward | backward |", "|---|---|---|"]
    lines += [f"| {r['width']}² | {r['forward_ms']:.1f} | {r['backward_ms']:.1f} |"
              for r in by_size]
    if big:
        lines += ["", f"Scale check: 1,000,000 random Gaussians at 1920×1080, forward "
                  f"{big['forward_ms']:.0f} ms, backward {big['backward_ms']:.0f} ms, peak "
                  f"memory {big['peak_mib']:.0f} MiB (the whole process)."]
    if scaling:
        lines += ["", "Rigid-only fit of `skelgs synth biped` at 128², quick preset (the "
                  "rigid stage's budget is per frame, so its time should grow linearly "
                  "with T):", "", "| frames T | rigid stage (s) | s per frame | peak memory "
                  "of the fit (MiB) |", "|---|---|---|---|"]
        lines += [f"| {r['frames']} | {r['rigid_s']:.1f} | {r['rigid_s'] / r['frames']:.2f} "
                  f"| {r['peak_mib']:.0f} |" for r in scaling]
    lines += ["", "![time per view against Gaussians and image size; rigid stage against T]"
              "(performance.png)", ""]
    write_section(os.path.join(a.out, "performance.md"), "\n".join(lines))
    plot(os.path.join(a.out, "performance.png"), by_count, by_size, scaling, label)
    json.dump({"scenes": table, "by_count": by_count, "by_size": by_size, "big": big,
               "scaling": scaling}, open(os.path.join(work, "results.json"), "w"), indent=1)
    print(f"wrote {a.out}/performance.md and performance.png (raw: {work}/results.json)",
          file=sys.stderr)


if __name__ == "__main__":
    main()
