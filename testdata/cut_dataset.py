"""Cuts a SPEC.md dataset down to every STRIDE-th frame, keeping dataset.json and
ground_truth.json consistent; the PNGs are copied byte for byte. Made the copies here:
    python3 testdata/cut_dataset.py shared/data/cesium_man testdata/cesium_man 4"""
import json, os, shutil, sys

src, dst, stride = sys.argv[1], sys.argv[2], int(sys.argv[3])
d = json.load(open(os.path.join(src, "dataset.json")))
g = json.load(open(os.path.join(src, "ground_truth.json")))
n_old = d["frames"]
keep = list(range(0, n_old, stride))
n = len(keep)
os.makedirs(dst)
for v in d["views"]:
    os.makedirs(os.path.join(dst, v["name"]))
    for k, old in enumerate(keep):
        shutil.copyfile(os.path.join(src, v["name"], f"{old:04}.png"),
                        os.path.join(dst, v["name"], f"{k:04}.png"))
note = (f"Cut down for the skelgs tests: frames {', '.join(map(str, keep))} of the "
        f"{n_old}-frame render (every {stride}th), renumbered 0-{n - 1}; fps "
        f"{d['fps']} -> {d['fps'] / stride:g}.")
d["frames"] = n
fps = d["fps"] / stride
d["fps"] = int(fps) if fps == int(fps) else fps
d["source"] = d["source"] + " " + note
assert g["frames"] == n_old
g["frames"] = n
g["positions"] = [g["positions"][i] for i in keep]
g["mesh_bbox"] = [g["mesh_bbox"][i] for i in keep]
s = g["sampling"]
s["rule"] = (f"f_k = start + (end - start) * {stride}k / ({n_old} - 1): every {stride}th frame "
             f"of the {n_old} frames sampled evenly over the clip, both ends included")
s["source_frames"] = [s["source_frames"][i] for i in keep]
s["source_times_s"] = [s["source_times_s"][i] for i in keep]
rc = g["render_check"]
images = [dict(im, frame=keep.index(im["frame"])) for im in rc["images"] if im["frame"] in keep]
dropped = sorted({im["frame"] for im in rc["images"] if im["frame"] not in keep})
rc["images"] = images
rc["max_abs_diff_px"] = max(im["max_abs_diff_px"] for im in images)
rc["joints_in_mask"] = [sum(im["joints_in_mask"] for im in images), sum(im["joints"] for im in images)]
g["render"]["images"] = n * len(d["views"])
g["cut_down"] = {
    "from": f"shared/data/{os.path.basename(os.path.normpath(src))} ({n_old} frames)",
    "kept_source_frames": keep,
    "note": note + " The normalisation (scale, centre) is the full clip's; render_check keeps "
            f"the images of the kept frames (dropped: original frame {', '.join(map(str, dropped))}).",
}
json.dump(d, open(os.path.join(dst, "dataset.json"), "w"), indent=1)
json.dump(g, open(os.path.join(dst, "ground_truth.json"), "w"), separators=(",", ":"))
print(dst, n, "frames", rc["joints_in_mask"], rc["max_abs_diff_px"])
