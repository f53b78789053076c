#!/usr/bin/env python3
"""Side-by-side mask comparisons: for each RENDER.png (RGBA, e.g. `skelgs render ASSET
--camera CAM.json --frame T --rgba`) and TRUTH.png (the dataset's RGBA frame), both
alphas thresholded at 0.5 as `skelgs eval`'s mask IoU does: grey where both cover,
red where only the truth does, green where only the render does; the IoU is printed.

    python3 tools/mask_diff.py OUT.png RENDER1.png TRUTH1.png [RENDER2.png TRUTH2.png ...]
        [--crop X,Y,W,H] [--scale N]

Needs numpy and Pillow (Debian: python3-numpy python3-pil).
"""
import argparse

import numpy as np
from PIL import Image


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("pairs", nargs="+", help="RENDER.png TRUTH.png, repeated")
    ap.add_argument("--crop", help="X,Y,W,H of each panel", default=None)
    ap.add_argument("--scale", type=int, default=1, help="nearest-neighbour upscale")
    a = ap.parse_args()
    if len(a.pairs) % 2:
        ap.error("give RENDER TRUTH pairs")
    panels = []
    for render, truth in zip(a.pairs[::2], a.pairs[1::2]):
        ours = np.asarray(Image.open(render).convert("RGBA"))[..., 3] > 127
        true = np.asarray(Image.open(truth).convert("RGBA"))[..., 3] > 127
        if ours.shape != true.shape:
            raise SystemExit(f"{render} is {ours.shape}, {truth} is {true.shape}")
        img = np.zeros(ours.shape + (3,), np.uint8)
        img[ours & true] = (200, 200, 200)
        img[true & ~ours] = (255, 0, 0)
        img[ours & ~true] = (0, 255, 0)
        union = (ours | true).sum()
        iou = (ours & true).sum() / union if union else 1.0
        print(f"{render} vs {truth}: IoU {iou:.3f}")
        if a.crop:
            x, y, w, h = map(int, a.crop.split(","))
            img = img[y : y + h, x : x + w]
        panels.append(img)
    out = np.hstack(panels)
    out = out.repeat(a.scale, axis=0).repeat(a.scale, axis=1)
    Image.fromarray(out).save(a.out)


if __name__ == "__main__":
    main()
