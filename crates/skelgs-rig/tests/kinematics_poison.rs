//! Poison values through forward kinematics and LBS (`frame_kinematics`, `deform`,
//! `deform_backward`, `fk_backward`): zero, NaN and infinite pose quaternions, NaN and
//! infinite root translations, and huge or denormal (but valid) pose quaternions.
//!
//! The rule: nothing panics. A pose with no rotation (zero or non-finite quaternion
//! window mean) or a non-finite root has no meaning, so it poisons exactly what depends
//! on it and nothing else: the joints outside the poisoned joint's subtree, the Gaussians
//! skinned to none of the subtree, the frames whose smoothing window misses the poisoned
//! frame and, for a root translation, every rotation, are bit for bit those of the
//! healthy motion; what it does poison is NaN (never a finite wrong value and never
//! infinite), which the rasterizer culls, and its gradient reaches `θ` / `t_o` as a
//! non-finite value, which the rigid stage reports as `FitError::NonFinite` naming the
//! joint and frame. Huge and denormal quaternions are valid rotations and give finite
//! results equal to those of the normalised quaternion.

use glam::{DQuat, DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use skelgs_rig::kinematics::{self, deform, deform_backward, FrameKinematics};
use skelgs_rig::motion::frame_kinematics;
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::{skin, SkinWeights, SkinningMode};

const NAN: f32 = f32::NAN;
const INF: f32 = f32::INFINITY;
const DENORMAL: f32 = f32::MIN_POSITIVE / 2.0;
const FRAMES: usize = 3;
const WINDOW: usize = 1;

/// root → spine → {arm_l → hand_l, arm_r}
fn skeleton() -> Skeleton {
    Skeleton {
        names: ["root", "spine", "arm_l", "hand_l", "arm_r"]
            .map(String::from)
            .to_vec(),
        parents: vec![-1, 0, 1, 2, 1],
        positions: vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(0.0, 0.2, 0.0),
            Vec3::new(0.1, 0.3, 0.0),
            Vec3::new(0.25, 0.3, 0.05),
            Vec3::new(-0.1, 0.3, 0.0),
        ],
    }
}

fn subtree(s: &Skeleton, j: usize) -> Vec<bool> {
    let mut inside = vec![false; s.len()];
    inside[j] = true;
    for k in j + 1..s.len() {
        if s.parents[k] >= 0 && inside[s.parents[k] as usize] {
            inside[k] = true;
        }
    }
    inside
}

struct Scene {
    s: Skeleton,
    means: Vec<f32>,
    quats: Vec<f32>,
    skin: SkinWeights,
    theta: Vec<f32>,
    root: Vec<f32>,
    d_means: Vec<f32>,
    d_quats: Vec<f32>,
}

fn scene() -> Scene {
    let s = skeleton();
    let mut rng = Pcg64Mcg::seed_from_u64(17);
    let n = 60;
    let means: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-0.3..0.4)).collect();
    let quats: Vec<f32> = (0..4 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let points: Vec<Vec3> = means.chunks(3).map(Vec3::from_slice).collect();
    let skin = skin(&points, &s, 2, SkinningMode::Idw);
    let theta: Vec<f32> = (0..FRAMES * s.len())
        .flat_map(|_| {
            let axis = DVec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize();
            let q = DQuat::from_axis_angle(axis, rng.random_range(-0.6..0.6));
            [q.w as f32, q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    let root = (0..3 * FRAMES)
        .map(|_| rng.random_range(-0.1..0.1))
        .collect();
    Scene {
        d_means: (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        d_quats: (0..4 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        s,
        means,
        quats,
        skin,
        theta,
        root,
    }
}

struct Posed {
    k: FrameKinematics,
    means: Vec<f32>,
    quats: Vec<f32>,
    d_canon_means: Vec<f32>,
    d_canon_quats: Vec<f32>,
    d_theta: Vec<f64>,
    d_root: Vec<f64>,
}

/// The rigid stage's glue for one frame: FK, LBS, and the backward of both.
fn pose(sc: &Scene, theta: &[f32], root: &[f32], frame: usize, window: usize) -> Posed {
    let k = frame_kinematics(&sc.s, theta, root, FRAMES, frame, window);
    let (mut means, mut quats) = (vec![0.0; sc.means.len()], vec![0.0; sc.quats.len()]);
    deform(&k, &sc.means, &sc.quats, &sc.skin, &mut means, &mut quats);
    let (mut dm, mut dq) = (vec![0.0; sc.means.len()], vec![0.0; sc.quats.len()]);
    let jg = deform_backward(
        &k,
        &sc.means,
        &sc.quats,
        &sc.skin,
        &sc.d_means,
        &sc.d_quats,
        &mut dm,
        &mut dq,
    );
    let mut d_theta = vec![0.0; theta.len()];
    let mut d_root = vec![0.0; root.len()];
    kinematics::fk_backward(&sc.s, &k, &jg, FRAMES, window, &mut d_theta, &mut d_root);
    Posed {
        k,
        means,
        quats,
        d_canon_means: dm,
        d_canon_quats: dq,
        d_theta,
        d_root,
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Whether Gaussian i is moved by any joint in `affected`.
fn touched(sc: &Scene, i: usize, affected: &[bool]) -> bool {
    let k = sc.skin.k;
    (0..k).any(|s| affected[sc.skin.indices[k * i + s] as usize])
}

/// One poisoned motion: its poses and, per frame, whether that frame's window mean of
/// the joint's poses has no rotation.
struct Case {
    name: String,
    theta: Vec<f32>,
    joint: usize,
    window: usize,
    degenerate: [bool; FRAMES],
}

fn cases(sc: &Scene) -> Vec<Case> {
    let b = sc.s.len();
    let mut cases = Vec::new();
    let at = |frame: usize, joint: usize| 4 * (frame * b + joint)..4 * (frame * b + joint) + 4;
    for joint in 0..b {
        let poisons: [(&str, [f32; 4]); 5] = [
            ("NaN", [NAN; 4]),
            ("one NaN", [1.0, NAN, 0.0, 0.0]),
            ("+inf", [INF, 0.0, 0.0, 0.0]),
            ("-inf", [0.3, 0.0, -INF, 0.0]),
            ("zero", [0.0; 4]),
        ];
        for (label, q) in poisons {
            for frame in 0..FRAMES {
                let mut theta = sc.theta.clone();
                theta[at(frame, joint)].copy_from_slice(&q);
                for window in [0, WINDOW] {
                    // A zero pose is averaged with its neighbours' when the window holds
                    // more than its own frame; non-finite values poison every window
                    // that holds them.
                    let degenerate = std::array::from_fn(|t| {
                        let win = kinematics::window(t, FRAMES, window);
                        win.contains(&frame) && (label != "zero" || win.count() == 1)
                    });
                    cases.push(Case {
                        name: format!(
                            "{label} pose of joint {joint} at frame {frame}, window {window}"
                        ),
                        theta: theta.clone(),
                        joint,
                        window,
                        degenerate,
                    });
                }
            }
        }
        // Poses q and −q (the same rotation) at frames 0 and 1: frame 0's window mean
        // (frames 0 and 1) is zero although no pose is.
        let mut theta = sc.theta.clone();
        let q: Vec<f32> = theta[at(0, joint)].iter().map(|v| -v).collect();
        theta[at(1, joint)].copy_from_slice(&q);
        cases.push(Case {
            name: format!("cancelling poses of joint {joint} at frames 0 and 1"),
            theta,
            joint,
            window: WINDOW,
            degenerate: [true, false, false],
        });
    }
    cases
}

#[test]
fn a_pose_without_rotation_poisons_only_its_subtree_and_window() {
    let sc = scene();
    let b = sc.s.len();
    let n = sc.means.len() / 3;
    let mut checked = 0;
    for case in cases(&sc) {
        let affected = subtree(&sc.s, case.joint);
        for frame in 0..FRAMES {
            let name = format!("{}, frame {frame}", case.name);
            let healthy = pose(&sc, &sc.theta, &sc.root, frame, case.window);
            let got = pose(&sc, &case.theta, &sc.root, frame, case.window);
            let exact = |what: &str, a: &[f32], b: &[f32]| {
                assert_eq!(bits(a), bits(b), "{name}: {what}");
            };
            let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
            if !case.degenerate[frame] {
                let win = kinematics::window(frame, FRAMES, case.window);
                if case.theta[..] == sc.theta[..]
                    || !win.clone().any(|t| {
                        case.theta[4 * t * b..4 * (t + 1) * b]
                            != sc.theta[4 * t * b..4 * (t + 1) * b]
                    })
                {
                    // The window misses the edit: everything is the healthy result.
                    exact("means", &got.means, &healthy.means);
                    exact("quats", &got.quats, &healthy.quats);
                    exact("d means", &got.d_canon_means, &healthy.d_canon_means);
                    exact("d quats", &got.d_canon_quats, &healthy.d_canon_quats);
                    assert_eq!(got.d_theta, healthy.d_theta, "{name}: d theta");
                } else {
                    // A zero pose averaged with others: an ordinary rotation.
                    for v in [
                        &got.means,
                        &got.quats,
                        &got.d_canon_means,
                        &got.d_canon_quats,
                    ] {
                        assert!(finite(v), "{name}: not finite");
                    }
                    assert!(got.d_theta.iter().all(|v| v.is_finite()), "{name}");
                }
                continue;
            }
            checked += 1;
            for j in (0..b).filter(|&j| !affected[j]) {
                assert_eq!(got.k.world_q[j], healthy.k.world_q[j], "{name}: joint {j}");
                assert_eq!(got.k.world_a[j], healthy.k.world_a[j], "{name}: joint {j}");
                assert_eq!(got.k.world_b[j], healthy.k.world_b[j], "{name}: joint {j}");
            }
            let mut poisoned = 0;
            for i in 0..n {
                let (m, q) = (&got.means[3 * i..3 * i + 3], &got.quats[4 * i..4 * i + 4]);
                if touched(&sc, i, &affected) {
                    // Poisoned as NaN: never infinite, never a finite wrong value.
                    assert!(
                        m.iter().chain(q).all(|v| v.is_nan()),
                        "{name}: Gaussian {i} is {m:?} {q:?}, not NaN"
                    );
                    poisoned += 1;
                } else {
                    exact("means", m, &healthy.means[3 * i..3 * i + 3]);
                    exact("quats", q, &healthy.quats[4 * i..4 * i + 4]);
                    exact(
                        "d means",
                        &got.d_canon_means[3 * i..3 * i + 3],
                        &healthy.d_canon_means[3 * i..3 * i + 3],
                    );
                    exact(
                        "d quats",
                        &got.d_canon_quats[4 * i..4 * i + 4],
                        &healthy.d_canon_quats[4 * i..4 * i + 4],
                    );
                }
            }
            assert!(
                poisoned > 0,
                "{name}: the scene must have Gaussians on the joint"
            );
            // The poison is not swallowed: the pose gradient shows it, so the rigid stage
            // stops with a named error instead of training on.
            assert!(
                got.d_theta.iter().any(|v| !v.is_finite()),
                "{name}: the poison vanished from the pose gradient"
            );
        }
    }
    assert!(checked > 50, "only {checked} poisoned frames");
}

#[test]
fn a_non_finite_root_translation_poisons_positions_only() {
    let sc = scene();
    for v in [NAN, INF, -INF] {
        for axis in 0..3 {
            let mut root = sc.root.clone();
            root[3 + axis] = v; // frame 1
            for frame in 0..FRAMES {
                let healthy = pose(&sc, &sc.theta, &sc.root, frame, WINDOW);
                let got = pose(&sc, &sc.theta, &root, frame, WINDOW);
                assert_eq!(
                    bits(&got.quats),
                    bits(&healthy.quats),
                    "{v} root: rotations"
                );
                assert_eq!(
                    bits(&got.d_canon_quats),
                    bits(&healthy.d_canon_quats),
                    "{v} root: rotation gradients"
                );
                if frame != 1 {
                    // The root translation is not smoothed: other frames are untouched.
                    assert_eq!(bits(&got.means), bits(&healthy.means));
                    continue;
                }
                // Every Gaussian moves with the root: all positions are poisoned, each
                // as NaN or as the infinity itself, never a finite wrong value.
                for (i, p) in got.means.chunks(3).enumerate() {
                    assert!(
                        p.iter().any(|x| !x.is_finite()),
                        "{v} root: Gaussian {i} at {p:?} looks healthy"
                    );
                }
                assert!(got.d_root[3..6].iter().all(|x| x.is_finite()));
                assert!(got.d_theta.iter().all(|x| x.is_finite()));
            }
        }
    }
}

#[test]
fn huge_and_denormal_pose_quaternions_are_ordinary_rotations() {
    let sc = scene();
    let b = sc.s.len();
    for scale in [1e30f32, 1e-30, DENORMAL, f32::MAX / 2.0] {
        let theta: Vec<f32> = sc.theta.iter().map(|&v| v * scale).collect();
        // The same directions in float64 (the f32 product rounds, denormals coarsely).
        let theta64: Vec<f64> = theta.iter().map(|&v| v as f64 / scale as f64).collect();
        let root64: Vec<f64> = sc.root.iter().map(|&v| v as f64).collect();
        for frame in 0..FRAMES {
            let want = kinematics::forward(&sc.s, &theta64, &root64, FRAMES, frame, WINDOW);
            let got = pose(&sc, &theta, &sc.root, frame, WINDOW);
            for j in 0..b {
                let (a, e) = (got.k.world_q[j], want.world_q[j]);
                assert!(
                    (a - e).length() < 1e-12,
                    "scale {scale:e}, frame {frame}, joint {j}: {a:?} vs {e:?}"
                );
            }
            let (mut wm, mut wq) = (vec![0.0; sc.means.len()], vec![0.0; sc.quats.len()]);
            deform(&want, &sc.means, &sc.quats, &sc.skin, &mut wm, &mut wq);
            for (a, e) in got.means.iter().zip(&wm) {
                assert!((a - e).abs() <= 1e-6, "scale {scale:e}: {a} vs {e}");
            }
            assert!(got.d_theta.iter().all(|v| v.is_finite()), "scale {scale:e}");
            assert!(got.d_canon_means.iter().all(|v| v.is_finite()));
            assert!(got.d_canon_quats.iter().all(|v| v.is_finite()));
        }
    }
    // Canonical rotations that are zero or non-finite: the posed rotation is poisoned
    // for that Gaussian only; nothing panics.
    let mut quats = sc.quats.clone();
    quats[..4].fill(0.0);
    quats[4..8].fill(NAN);
    let k = frame_kinematics(&sc.s, &sc.theta, &sc.root, FRAMES, 1, WINDOW);
    let (mut m, mut q) = (vec![0.0; sc.means.len()], vec![0.0; quats.len()]);
    deform(&k, &sc.means, &quats, &sc.skin, &mut m, &mut q);
    let (mut hm, mut hq) = (vec![0.0; sc.means.len()], vec![0.0; quats.len()]);
    deform(&k, &sc.means, &sc.quats, &sc.skin, &mut hm, &mut hq);
    assert_eq!(bits(&m), bits(&hm));
    assert_eq!(
        q[..4],
        [0.0; 4],
        "a zero rotation stays zero (the rasterizer's identity)"
    );
    assert!(q[4..8].iter().all(|v| v.is_nan()));
    assert_eq!(bits(&q[8..]), bits(&hq[8..]));
}
