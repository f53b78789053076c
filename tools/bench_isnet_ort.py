"""Times the ISNet model of an @imgly/background-removal-data install in ONNX Runtime
(CPU), the peer of `skelgs bench segment`, for a side-by-side run on one machine:

    pip install onnxruntime numpy
    python3 tools/bench_isnet_ort.py node_modules/@imgly/background-removal-data [--iters 3]
"""
import argparse
import json
import pathlib
import time

import numpy as np
import onnxruntime as ort

parser = argparse.ArgumentParser()
parser.add_argument("package")
parser.add_argument("--iters", type=int, default=3)
parser.add_argument("--model", default="/models/medium")
args = parser.parse_args()
dist = pathlib.Path(args.package)
if (dist / "dist").is_dir():
    dist = dist / "dist"
entry = json.loads((dist / "resources.json").read_text())[args.model]
onnx_bytes = b"".join((dist / c["hash"]).read_bytes() for c in entry["chunks"])
session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
x = (np.random.default_rng(0).random((1, 3, 1024, 1024), dtype=np.float32) - 0.5)
session.run(None, {session.get_inputs()[0].name: x})
times = []
for _ in range(args.iters):
    t = time.perf_counter()
    session.run(None, {session.get_inputs()[0].name: x})
    times.append(time.perf_counter() - t)
print(f"ONNX Runtime {ort.__version__}: per frame mean {np.mean(times):.2f} s, min {min(times):.2f} s over {args.iters}")
