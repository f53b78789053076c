//! The synthetic datasets: deterministic, well framed, and true to their ground truth.

use std::path::Path;

use skelgs_core::dataset::{self, Dataset};
use skelgs_synth::dataset::{synthesize, SynthOptions};
use skelgs_synth::subjects::{Subject, SUBJECTS};

fn make(subject: &str, seed: u64, size: u32, frames: usize, dir: &Path) -> Dataset {
    let options = SynthOptions {
        frames,
        size,
        seed,
        ..SynthOptions::default()
    };
    let subject = Subject::build(subject, seed).unwrap();
    synthesize(&subject, &options, dir, &|| {}).unwrap()
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for view in std::fs::read_dir(dir).unwrap().flatten() {
        if view.path().is_dir() {
            for f in std::fs::read_dir(view.path()).unwrap().flatten() {
                let name = format!(
                    "{}/{}",
                    view.file_name().to_string_lossy(),
                    f.file_name().to_string_lossy()
                );
                out.push((name, std::fs::read(f.path()).unwrap()));
            }
        } else {
            out.push((
                view.file_name().to_string_lossy().into_owned(),
                std::fs::read(view.path()).unwrap(),
            ));
        }
    }
    out.sort();
    out
}

#[test]
fn deterministic_for_a_seed_and_different_across_seeds() {
    let tmp = tempfile::tempdir().unwrap();
    make("quadruped", 7, 48, 3, &tmp.path().join("a"));
    make("quadruped", 7, 48, 3, &tmp.path().join("b"));
    make("quadruped", 8, 48, 3, &tmp.path().join("c"));
    let (a, b, c) = (
        files(&tmp.path().join("a")),
        files(&tmp.path().join("b")),
        files(&tmp.path().join("c")),
    );
    assert_eq!(
        a.len(),
        3 * 11 + 2,
        "33 frames, dataset.json, ground_truth.json"
    );
    assert!(a == b, "same seed, same bytes");
    let differing = a.iter().zip(&c).filter(|(x, y)| x.1 != y.1).count();
    assert!(
        differing > 30,
        "another seed changes the images ({differing} files differ)"
    );
}

#[test]
fn every_view_sees_the_whole_subject_and_the_joints_lie_in_the_reference_mask() {
    let tmp = tempfile::tempdir().unwrap();
    for name in SUBJECTS {
        let dir = tmp.path().join(name);
        let ds = make(name, 1, 128, 4, &dir);
        let report = dataset::check(&dir);
        assert!(report.problems.is_empty(), "{name}: {:?}", report.problems);
        let gt = ds.ground_truth().unwrap().unwrap();
        let subject = Subject::build(name, 1).unwrap();
        assert_eq!(gt.joints.names, subject.skeleton.names);
        assert_eq!(gt.frames, 4);

        for v in 0..ds.info.views.len() {
            for f in 0..4 {
                let img = ds.load_rgba(v, f).unwrap();
                let (w, h) = (img.width as usize, img.height as usize);
                let alpha = |x: usize, y: usize| img.rgba[4 * (y * w + x) + 3];
                let area: f32 = (0..h)
                    .flat_map(|y| (0..w).map(move |x| (x, y)))
                    .map(|(x, y)| alpha(x, y))
                    .sum();
                assert!(
                    area > 100.0,
                    "{name} view {v} frame {f}: silhouette of {area} px"
                );
                let border = (0..w).all(|x| alpha(x, 0) == 0.0 && alpha(x, h - 1) == 0.0)
                    && (0..h).all(|y| alpha(0, y) == 0.0 && alpha(w - 1, y) == 0.0);
                assert!(
                    border,
                    "{name} view {v} frame {f}: the silhouette touches the border"
                );
            }
        }

        // Joints are pivots inside the flesh, so they project into the mask: alpha > 0.5
        // somewhere in the 3×3 pixels around the projection (the shared datasets' rule).
        let r = ds.info.reference();
        let cam = &ds.info.views[r].camera;
        for (f, joints) in gt.positions.iter().enumerate() {
            let img = ds.load_rgba(r, f).unwrap();
            for (j, p) in joints.iter().enumerate() {
                let c = cam.to_camera(glam::Vec3::from(*p));
                let (u, v) = (cam.fx * c.x / c.z + cam.cx, cam.fy * c.y / c.z + cam.cy);
                let (px, py) = (u.floor() as i64, v.floor() as i64);
                let inside = (-1..=1)
                    .flat_map(|dy| (-1..=1).map(move |dx| (px + dx, py + dy)))
                    .any(|(x, y)| {
                        x >= 0
                            && y >= 0
                            && x < 128
                            && y < 128
                            && img.rgba[4 * (y as usize * 128 + x as usize) + 3] > 0.5
                    });
                assert!(
                    inside,
                    "{name} frame {f}: joint {} projects outside the mask at ({u:.1}, {v:.1})",
                    gt.joints.names[j]
                );
            }
        }

        // Normalised: every vertex of every frame lies in the sphere of radius 0.5.
        let boxes = gt.extra["mesh_bbox"].as_array().unwrap();
        for b in boxes {
            for corner in b.as_array().unwrap() {
                for x in corner.as_array().unwrap() {
                    assert!(x.as_f64().unwrap().abs() <= 0.5 + 1e-5);
                }
            }
        }
    }
}

#[test]
fn the_ground_truth_follows_the_motion() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = make("biped", 0, 32, 32, &tmp.path().join("b"));
    let gt = ds.ground_truth().unwrap().unwrap();
    let elbow = gt
        .joints
        .names
        .iter()
        .position(|n| n == "forearm_right")
        .unwrap();
    let travel = (gt.positions[31][elbow][1] - gt.positions[0][elbow][1]).abs();
    assert!(travel > 0.1, "the raised elbow moves ({travel})");
    // Rest pose and frames share one normalisation, so all joints stay near the origin.
    for p in gt
        .joints
        .rest_positions
        .iter()
        .chain(gt.positions.iter().flatten())
    {
        assert!(glam::Vec3::from(*p).length() < 0.6, "{p:?}");
    }
}
