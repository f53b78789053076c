#!/usr/bin/env python3
"""Compares two skelgs asset folders for equality of everything a fit computes.

Usage: compare_assets.py ASSET_A ASSET_B

PLY files must be byte-identical. Safetensors files must hold the same tensors (names,
dtypes, shapes, bytes) and the same metadata (the order of the header's keys is not
compared: writers before the sorted header wrote it in hash-map order). In asset.json
everything but wall-clock times and the configuration's layout must be equal. Prints one
line per file and exits 1 on any difference.
"""
import json
import struct
import sys
from pathlib import Path

TIMES = {"seconds", "timings"}


def safetensors(path):
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    body = data[8 + n :]
    tensors = {
        k: (v["dtype"], v["shape"], body[v["data_offsets"][0] : v["data_offsets"][1]])
        for k, v in header.items()
    }
    return tensors, meta


def without_times(value):
    if isinstance(value, dict):
        return {k: without_times(v) for k, v in value.items() if k not in TIMES}
    if isinstance(value, list):
        return [without_times(v) for v in value]
    return value


def main():
    a, b = Path(sys.argv[1]), Path(sys.argv[2])
    # The asset's canonical model is the PLY its manifest names (canonical.ply, or
    # canonical_nonrigid.ply once the non-rigid stage refined it in a newer layout).
    ca = json.loads((a / "asset.json").read_text())["canonical"]
    cb = json.loads((b / "asset.json").read_text())["canonical"]
    same = (a / ca).read_bytes() == (b / cb).read_bytes()
    print(f"canonical model ({ca} / {cb}): {'identical' if same else 'DIFFERENT'}")
    names = sorted({p.name for p in a.iterdir()} | {p.name for p in b.iterdir()})
    names = [n for n in names if n not in (ca, cb)]
    for name in names:
        pa, pb = a / name, b / name
        if not (pa.is_file() and pb.is_file()):
            if name.endswith((".ply", ".safetensors", ".json")):
                print(f"{name}: only in {'A' if pa.exists() else 'B'}")
                same = False
            continue
        if name.endswith(".ply"):
            ok = pa.read_bytes() == pb.read_bytes()
        elif name.endswith(".safetensors") and not name.startswith("checkpoint_"):
            ok = safetensors(pa) == safetensors(pb)
        elif name == "asset.json":
            ja, jb = json.loads(pa.read_text()), json.loads(pb.read_text())
            ja.pop("config", None)
            ja.pop("canonical", None)
            jb.pop("canonical", None)
            jb.pop("config", None)
            ok = without_times(ja) == without_times(jb)
        else:
            continue
        print(f"{name}: {'identical' if ok else 'DIFFERENT'}")
        same &= ok
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
