//! What `skelgs export` hands a user, read back: the one-frame `--ply` (the asset's own
//! model, in the chosen axes) and a `--fps` resample (the clip's whole duration, in the
//! GLB and the BVH alike).

mod common;

use std::path::{Path, PathBuf};

use common::{run_err, run_ok, skelgs};
use glam::Quat;
use skelgs_core::ply::read_ply;

/// A 4-frame, 16 fps full asset (static, rig, rigid, non-rigid) fitted in about a second.
fn tiny_asset(tmp: &Path) -> PathBuf {
    let (data, asset, config) = (tmp.join("D"), tmp.join("A"), tmp.join("C.toml"));
    std::fs::write(
        &config,
        "[static]\nsteps = 40\nnum_points = 400\n[rig]\nresolution = 40\n[rigid]\nsteps = 12\n[nonrigid]\nsteps = 12\n",
    )
    .unwrap();
    run_ok(
        skelgs()
            .args(["synth", "worm", "--frames", "4", "--size", "40", "--out"])
            .arg(&data),
    );
    run_ok(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&asset),
    );
    asset
}

fn manifest(asset: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap()
}

#[test]
fn ply_is_the_assets_own_model_in_the_ply_frames_axes() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = tiny_asset(tmp.path());
    let name = manifest(&asset)["canonical"].as_str().unwrap().to_string();
    assert_eq!(name, "canonical_nonrigid.ply", "a full fit's model");
    let model = read_ply(&asset.join(&name)).unwrap();
    assert_ne!(
        model,
        read_ply(&asset.join("canonical.ply")).unwrap(),
        "the non-rigid stage refined the static model, so the test tells them apart"
    );

    let (ours, theirs) = (tmp.path().join("ours.ply"), tmp.path().join("3dgs.ply"));
    let out = run_ok(
        skelgs()
            .arg("export")
            .arg(&asset)
            .arg("--ply")
            .arg(&ours)
            .args(["--ply-axes", "skelgs"]),
    );
    assert!(out.contains("skelgs, +Y up"), "{out}");
    assert_eq!(read_ply(&ours).unwrap(), model);

    let out = run_ok(skelgs().arg("export").arg(&asset).arg("--ply").arg(&theirs));
    assert!(out.contains("3DGS, y down"), "the default axes: {out}");
    let turned = read_ply(&theirs).unwrap();
    assert_eq!(turned.len(), model.len());
    assert_eq!(turned.log_scales, model.log_scales);
    assert_eq!(turned.opacity_logits, model.opacity_logits);
    assert_eq!(turned.sh_degree, model.sh_degree);
    let half_turn = Quat::from_xyzw(0.0, 0.0, 1.0, 0.0);
    for i in 0..model.len() {
        let (p, q) = (
            &model.means[3 * i..3 * i + 3],
            &turned.means[3 * i..3 * i + 3],
        );
        assert_eq!([q[0], q[1], q[2]], [-p[0], -p[1], p[2]], "mean {i}");
        let r = &model.quats[4 * i..4 * i + 4];
        let want = half_turn * Quat::from_xyzw(r[1], r[2], r[3], r[0]);
        let got = &turned.quats[4 * i..4 * i + 4];
        let got = Quat::from_xyzw(got[1], got[2], got[3], got[0]);
        assert!(
            (got - want).length() < 1e-6,
            "rotation {i}: {got} vs {want}"
        );
    }
}

#[test]
fn ply_into_a_missing_folder_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = tiny_asset(tmp.path());
    let target = tmp.path().join("no_such_dir").join("model.ply");
    let err = run_err(skelgs().arg("export").arg(&asset).arg("--ply").arg(&target));
    assert!(err.contains("no_such_dir"), "{err}");
    let err = run_err(skelgs().arg("export").arg(&asset));
    assert!(err.contains("--ply"), "the choices name --ply: {err}");
}

/// The animation's key times in a GLB: (number of keys, the largest) from the JSON chunk.
fn glb_key_times(path: &Path) -> (usize, f64) {
    let bytes = std::fs::read(path).unwrap();
    let len = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let doc: serde_json::Value = serde_json::from_slice(&bytes[20..20 + len]).unwrap();
    let samplers = doc["animations"][0]["samplers"].as_array().unwrap();
    let input = samplers[0]["input"].as_u64().unwrap() as usize;
    assert!(
        samplers.iter().all(|s| s["input"] == input),
        "one time axis"
    );
    let accessor = &doc["accessors"][input];
    (
        accessor["count"].as_u64().unwrap() as usize,
        accessor["max"][0].as_f64().unwrap(),
    )
}

/// A BVH's `Frames:`, `Frame Time:` and its last frame line.
fn bvh_timing(path: &Path) -> (usize, f64, String) {
    let text = std::fs::read_to_string(path).unwrap();
    let value = |key: &str| {
        let line = text.lines().find(|l| l.starts_with(key)).unwrap();
        line[key.len()..].trim().to_string()
    };
    let last = text.lines().rev().find(|l| !l.trim().is_empty()).unwrap();
    (
        value("Frames:").parse().unwrap(),
        value("Frame Time:").parse().unwrap(),
        last.to_string(),
    )
}

/// A clip of N frames at rate r spans (N − 1) / r, first key to last; a resample to f
/// covers it with keys at i / f up to the first at or past the end, which holds the
/// clip's last pose: the same samples in the GLB and the BVH.
#[test]
fn an_fps_resample_keeps_the_clips_whole_duration_in_glb_and_bvh() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = tiny_asset(tmp.path());
    let m = manifest(&asset);
    let (frames, clip_fps) = (
        m["frames"].as_u64().unwrap() as usize,
        m["fps"].as_f64().unwrap(),
    );
    assert_eq!((frames, clip_fps), (4, 16.0));
    let duration = (frames - 1) as f64 / clip_fps;

    let export = |fps: Option<&str>| {
        let tag = fps.unwrap_or("clip");
        let (glb, bvh) = (
            tmp.path().join(format!("{tag}.glb")),
            tmp.path().join(format!("{tag}.bvh")),
        );
        let mut cmd = skelgs();
        cmd.arg("export")
            .arg(&asset)
            .arg("--glb")
            .arg(&glb)
            .arg("--bvh")
            .arg(&bvh);
        if let Some(fps) = fps {
            cmd.args(["--fps", fps]);
        }
        run_ok(cmd.arg("--no-mesh").arg("--no-gaussians"));
        (glb_key_times(&glb), bvh_timing(&bvh))
    };
    let ((keys, max), (_, _, clip_last)) = export(None);
    assert_eq!(keys, frames);
    assert!(
        (max - duration).abs() < 1e-6,
        "the clip's own GLB ends at {max}"
    );

    // (rate, frames): 32 fps lands on the clip's end exactly; at 24 (4.5 frame times),
    // 30 (5.625) and 8 (1.5) the last key is the next one past it.
    for (fps, want) in [(32.0, 7), (24.0, 6), (30.0, 7), (8.0, 3)] {
        let ((keys, max), (bvh_frames, frame_time, last)) = export(Some(&fps.to_string()));
        assert_eq!(
            (keys, bvh_frames),
            (want, want),
            "{fps} fps: GLB keys, BVH frames"
        );
        assert!(
            (frame_time - 1.0 / fps).abs() < 1e-7,
            "{fps} fps: Frame Time {frame_time}"
        );
        let bvh_end = (bvh_frames - 1) as f64 * frame_time;
        assert!(
            (max - (want - 1) as f64 / fps).abs() < 1e-6 && (max - bvh_end).abs() < 1e-6,
            "{fps} fps: the GLB's last key at {max}, the BVH's at {bvh_end}"
        );
        assert!(
            max >= duration - 1e-6 && max < duration + 1.0 / fps,
            "{fps} fps: the last key at {max} s, the clip's at {duration} s"
        );
        assert_eq!(
            last, clip_last,
            "{fps} fps: the last frame holds the clip's last pose"
        );
    }
}
