//! Skeleton extraction on the procedural subjects, whose true joints are known. The
//! Gaussians are sampled on the true surface, so the test measures the extraction and
//! not a fit.

use glam::Vec3;
use rand::SeedableRng;
use skelgs_core::gaussians::{logit, rgb_to_sh0};
use skelgs_core::Gaussians;
use skelgs_rig::extract::{extract, RigOptions};
use skelgs_rig::joints::sample_surface;
use skelgs_rig::surface::TriMesh;
use skelgs_synth::dataset::{synthesize, SynthOptions};
use skelgs_synth::subjects::{Subject, SUBJECTS};

/// Gaussians on the normalised surface of `subject` at frame 0, and the true joints.
fn subject_gaussians(name: &str) -> (Gaussians, Vec<Vec3>, Vec<i32>, Vec<String>) {
    let tmp = tempfile::tempdir().unwrap();
    let subject = Subject::build(name, 0).unwrap();
    let options = SynthOptions {
        frames: 1,
        size: 16,
        ..SynthOptions::default()
    };
    let ds = synthesize(&subject, &options, &tmp.path().join("d"), &|| {}).unwrap();
    let gt = ds.ground_truth().unwrap().unwrap();
    let norm = &gt.extra["normalisation"];
    let scale = norm["scale"].as_f64().unwrap() as f32;
    let c = norm["centre_before_scale"].as_array().unwrap();
    let centre = Vec3::new(
        c[0].as_f64().unwrap() as f32,
        c[1].as_f64().unwrap() as f32,
        c[2].as_f64().unwrap() as f32,
    );
    let posed = subject.body.pose(&subject.skeleton, &subject.pose_at(0.0));
    let mesh = TriMesh {
        positions: posed.iter().map(|p| scale * (*p - centre)).collect(),
        triangles: subject.body.mesh.triangles.clone(),
        colours: Vec::new(),
    };
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
    let mut g = Gaussians::new(0);
    for p in sample_surface(&mesh, 20_000, &mut rng) {
        g.push(
            p,
            [1.0, 0.0, 0.0, 0.0],
            Vec3::splat(0.008f32.ln()),
            logit(0.9),
            &[rgb_to_sh0(0.5); 3],
        );
    }
    let joints = gt.positions[0].iter().map(|p| Vec3::from(*p)).collect();
    (
        g,
        joints,
        gt.joints.parents.clone(),
        gt.joints.names.clone(),
    )
}

#[test]
fn extracted_skeletons_follow_the_true_ones() {
    for name in SUBJECTS {
        let (g, truth, parents, _) = subject_gaussians(name);
        let ex = extract(&g, &RigOptions::default()).unwrap();
        let s = &ex.skeleton;
        // Connected and acyclic: one root, every parent earlier (a tree by construction).
        assert_eq!(s.parents.iter().filter(|&&p| p == -1).count(), 1, "{name}");
        assert!(
            s.parents.iter().enumerate().all(|(j, &p)| p < j as i32),
            "{name}"
        );
        for (c, p) in s.bones() {
            assert!(
                ex.occupancy.segment_inside(s.positions[c], s.positions[p]),
                "{name}: bone {c}-{p} leaves the volume"
            );
        }
        let mut worst: f32 = 0.0;
        for (j, t) in truth.iter().enumerate() {
            let is_end = !parents.contains(&(j as i32));
            let d = s
                .positions
                .iter()
                .map(|p| (*p - *t).length())
                .fold(f32::INFINITY, f32::min);
            eprintln!(
                "{name}: true joint {j}{} nearest extracted at {d:.3}",
                if is_end { " (end)" } else { "" }
            );
            if !is_end {
                worst = worst.max(d);
            }
        }
        eprintln!(
            "{name}: {} joints extracted, worst inner-joint distance {worst:.3}, timings {:?}",
            s.len(),
            ex.timings
        );
        assert!(
            worst <= 0.08,
            "{name}: a true joint is {worst:.3} from every extracted one"
        );
        assert!(ex.surface.is_watertight(), "{name}: the surface is closed");
    }
}

/// Structural names on the extracted skeletons: the extracted joint nearest each true
/// hand, foot and head is named by its side and role (the subjects' own left is +X for
/// the upright biped and −Z for the quadruped facing +X, as `naming` defines it).
#[test]
fn extracted_joints_are_named_by_side_and_role() {
    let cases: [(&str, &[(&str, &str)]); 2] = [
        (
            "quadruped",
            &[
                ("front_left_lower", "left_limb"),
                ("front_right_lower", "right_limb"),
                ("hind_left_lower", "left_limb"),
                ("hind_right_lower", "right_limb"),
                ("head", "head"),
            ],
        ),
        (
            "biped",
            &[
                ("forearm_left", "left_limb"),
                ("forearm_right", "right_limb"),
                ("shin_left", "left_limb"),
                ("shin_right", "right_limb"),
                ("head", "head"),
            ],
        ),
    ];
    for (subject, expected) in cases {
        let (g, truth, _, names) = subject_gaussians(subject);
        let s = extract(&g, &RigOptions::default()).unwrap().skeleton;
        eprintln!("{subject}: {:?}", s.names);
        for (true_joint, prefix) in expected {
            let t = truth[names.iter().position(|n| n == true_joint).unwrap()];
            let nearest = (0..s.len())
                .min_by(|&a, &b| {
                    (s.positions[a] - t)
                        .length()
                        .total_cmp(&(s.positions[b] - t).length())
                })
                .unwrap();
            let name = &s.names[nearest];
            let ok = if *prefix == "head" {
                name == "head" || name.starts_with("spine_")
            } else {
                name.starts_with(prefix)
            };
            assert!(
                ok,
                "{subject}: the joint nearest the true {true_joint} is {name}, expected {prefix}…"
            );
        }
    }
}
