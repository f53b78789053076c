//! Forward kinematics and linear blend skinning of Gaussians, with their backward
//! (paper §3.2, eq. 8). The arithmetic is float64: it is a small part of a step, and the
//! chain of products down a skeleton keeps its precision.
//!
//! Poses: `θ [T, B, 4]` (w, x, y, z; a joint's local rotation about its rest position,
//! relative to its parent; not necessarily normalised) and a root translation
//! `t_o [T, 3]`. The rotation LBS uses at frame t is the window mean of θ over frames
//! t−w…t+w (truncated at the clip ends), normalised.
//!
//! Joint k's world map is `x ↦ A_k x + b_k` with `A_k = A_parent R_k` and
//! `b_k = A_parent (J_k − R_k J_k) + b_parent` (the root: `A = R`, `b = J − R J + t_o`).
//! A Gaussian moves by the blended map `M_i = Σ w_ik A_k`, `c_i = Σ w_ik b_k`:
//! `p = M_i p_c + c_i`. Its rotation is the normalised, sign-aligned blend of the joints'
//! world quaternions applied to `q_c`: a blend of rotations stays a rotation (the blended
//! matrix `M_i` generally is not), it needs no polar decomposition per Gaussian, and its
//! derivative is closed-form.

// Joint and influence indices read best as in the formulas.
#![allow(clippy::needless_range_loop)]

use glam::{DMat3, DQuat, DVec3, DVec4};
use rayon::prelude::*;

use crate::skeleton::Skeleton;
use crate::skinning::SkinWeights;

/// `(w, x, y, z)` → glam's quaternion.
fn quat(q: &[f64]) -> DQuat {
    DQuat::from_xyzw(q[1], q[2], q[3], q[0])
}

fn wxyz(q: DQuat) -> [f64; 4] {
    [q.w, q.x, q.y, q.z]
}

fn v4(q: DQuat) -> DVec4 {
    DVec4::new(q.w, q.x, q.y, q.z)
}

fn from_v4(v: DVec4) -> DQuat {
    DQuat::from_xyzw(v.y, v.z, v.w, v.x)
}

/// The rotation matrix of a unit quaternion (the usual formula, valid as a polynomial in
/// the four components, which the derivative below differentiates).
fn rotation(q: DQuat) -> DMat3 {
    let (w, x, y, z) = (q.w, q.x, q.y, q.z);
    DMat3::from_cols(
        DVec3::new(
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        ),
        DVec3::new(
            2.0 * (x * y - w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z + w * x),
        ),
        DVec3::new(
            2.0 * (x * z + w * y),
            2.0 * (y * z - w * x),
            1.0 - 2.0 * (x * x + y * y),
        ),
    )
}

/// `Σ_ab G_ab ∂R_ab/∂q` for the polynomial `rotation`, as (w, x, y, z).
fn rotation_vjp(q: DQuat, g: DMat3) -> DVec4 {
    let (w, x, y, z) = (q.w, q.x, q.y, q.z);
    // g.col(c)[r] is G_rc.
    let gm = |r: usize, c: usize| g.col(c)[r];
    let (g00, g01, g02) = (gm(0, 0), gm(0, 1), gm(0, 2));
    let (g10, g11, g12) = (gm(1, 0), gm(1, 1), gm(1, 2));
    let (g20, g21, g22) = (gm(2, 0), gm(2, 1), gm(2, 2));
    DVec4::new(
        2.0 * (-z * g01 + y * g02 + z * g10 - x * g12 - y * g20 + x * g21),
        2.0 * (y * g01 + z * g02 + y * g10 - 2.0 * x * g11 - w * g12 + z * g20 + w * g21
            - 2.0 * x * g22),
        2.0 * (-2.0 * y * g00 + x * g01 + w * g02 + x * g10 + z * g12 - w * g20 + z * g21
            - 2.0 * y * g22),
        2.0 * (-2.0 * z * g00 - w * g01 + x * g02 + w * g10 - 2.0 * z * g11
            + y * g12
            + x * g20
            + y * g21),
    )
}

/// Gradients of `a ⊗ b` with respect to `a` and `b`: `g ⊗ b̄` and `ā ⊗ g`.
fn mul_vjp(a: DQuat, b: DQuat, g: DVec4) -> (DVec4, DVec4) {
    let gq = from_v4(g);
    (v4(gq * b.conjugate()), v4(a.conjugate() * gq))
}

/// Gradient through `u ↦ u / |u|`.
fn normalise_vjp(u: DVec4, g: DVec4) -> DVec4 {
    let n = u.length();
    let q = u / n;
    (g - q * q.dot(g)) / n
}

/// The frames in the smoothing window of `t`.
pub fn window(t: usize, frames: usize, w: usize) -> std::ops::RangeInclusive<usize> {
    t.saturating_sub(w)..=(t + w).min(frames - 1)
}

/// Kinematics of one frame, kept for the backward.
#[derive(Clone, Debug)]
pub struct FrameKinematics {
    pub frame: usize,
    /// Window means of θ (before normalisation), per joint.
    mean: Vec<DVec4>,
    /// Normalised local rotations.
    pub local: Vec<DQuat>,
    /// World rotation of each joint as a quaternion and matrix, and its offset.
    pub world_q: Vec<DQuat>,
    pub world_a: Vec<DMat3>,
    pub world_b: Vec<DVec3>,
}

/// Forward kinematics of `frame` from the raw poses `theta [T, B, 4]` and `root [T, 3]`
/// with smoothing half-width `w`.
pub fn forward(
    skeleton: &Skeleton,
    theta: &[f64],
    root: &[f64],
    frames: usize,
    frame: usize,
    w: usize,
) -> FrameKinematics {
    let b = skeleton.len();
    assert_eq!(theta.len(), frames * b * 4, "theta must be [T, B, 4]");
    assert_eq!(root.len(), frames * 3, "root translation must be [T, 3]");
    let win = window(frame, frames, w);
    let count = (win.end() - win.start() + 1) as f64;
    let mut k = FrameKinematics {
        frame,
        mean: Vec::with_capacity(b),
        local: Vec::with_capacity(b),
        world_q: Vec::with_capacity(b),
        world_a: Vec::with_capacity(b),
        world_b: Vec::with_capacity(b),
    };
    for j in 0..b {
        let mut m = DVec4::ZERO;
        for s in win.clone() {
            let q = &theta[4 * (s * b + j)..4 * (s * b + j) + 4];
            m += DVec4::new(q[0], q[1], q[2], q[3]);
        }
        m /= count;
        let local = from_v4(m / m.length());
        let rest = skeleton.positions[j].as_dvec3();
        let (q, a, off) = match skeleton.parents[j] {
            p if p >= 0 => {
                let p = p as usize;
                let q = k.world_q[p] * local;
                let r = rotation(local);
                (
                    q,
                    rotation(q),
                    k.world_a[p] * (rest - r * rest) + k.world_b[p],
                )
            }
            _ => {
                let t = DVec3::from_slice(&root[3 * frame..3 * frame + 3]);
                let r = rotation(local);
                (local, r, rest - r * rest + t)
            }
        };
        k.mean.push(m);
        k.local.push(local);
        k.world_q.push(q);
        k.world_a.push(a);
        k.world_b.push(off);
    }
    k
}

/// World positions of the joints at this frame.
pub fn joint_positions(skeleton: &Skeleton, k: &FrameKinematics) -> Vec<DVec3> {
    (0..skeleton.len())
        .map(|j| {
            let rest = skeleton.positions[j].as_dvec3();
            k.world_a[j] * rest + k.world_b[j]
        })
        .collect()
}

/// The blend of Gaussian i: matrix, offset, unnormalised quaternion blend and the sign
/// of each joint's quaternion in it.
fn blend(k: &FrameKinematics, skin: &SkinWeights, i: usize) -> (DMat3, DVec3, DVec4, [f64; 16]) {
    let kk = skin.k;
    assert!(kk <= 16, "at most 16 influences per Gaussian");
    let (mut m, mut c, mut u) = (DMat3::ZERO, DVec3::ZERO, DVec4::ZERO);
    let mut signs = [1.0; 16];
    let lead = v4(k.world_q[skin.indices[kk * i] as usize]);
    // Renormalised in float64, so that identity poses give the identity exactly.
    let total: f64 = skin.weights[kk * i..kk * (i + 1)]
        .iter()
        .map(|&w| w as f64)
        .sum();
    for s in 0..kk {
        let j = skin.indices[kk * i + s] as usize;
        let wgt = skin.weights[kk * i + s] as f64 / total;
        m += k.world_a[j] * wgt;
        c += k.world_b[j] * wgt;
        let q = v4(k.world_q[j]);
        signs[s] = if q.dot(lead) < 0.0 { -1.0 } else { 1.0 };
        u += q * (wgt * signs[s]);
    }
    (m, c, u, signs)
}

/// Deformed means `[N, 3]` and rotations `[N, 4]` of the canonical Gaussians.
pub fn deform(
    k: &FrameKinematics,
    means: &[f32],
    quats: &[f32],
    skin: &SkinWeights,
    out_means: &mut [f32],
    out_quats: &mut [f32],
) {
    let n = means.len() / 3;
    assert_eq!(
        skin.indices.len(),
        n * skin.k,
        "skin weights and Gaussians disagree"
    );
    out_means
        .par_chunks_mut(3)
        .zip(out_quats.par_chunks_mut(4))
        .enumerate()
        .for_each(|(i, (pm, pq))| {
            let (m, c, u, _) = blend(k, skin, i);
            let p = m * DVec3::new(
                means[3 * i] as f64,
                means[3 * i + 1] as f64,
                means[3 * i + 2] as f64,
            ) + c;
            let qb = from_v4(u / u.length());
            let qc = quat(&[
                quats[4 * i] as f64,
                quats[4 * i + 1] as f64,
                quats[4 * i + 2] as f64,
                quats[4 * i + 3] as f64,
            ]);
            let q = qb * qc;
            pm.copy_from_slice(&[p.x as f32, p.y as f32, p.z as f32]);
            pq.copy_from_slice(&wxyz(q).map(|v| v as f32));
        });
}

/// Gaussian i's canonical mean and rotation and the gradients arriving at its deformed
/// ones, widened to float64.
struct Upstream {
    pc: DVec3,
    gp: DVec3,
    qc: DQuat,
    gq: DVec4,
}

fn upstream(means: &[f32], quats: &[f32], d_means: &[f32], d_quats: &[f32], i: usize) -> Upstream {
    let v3 = |s: &[f32]| DVec3::new(s[3 * i] as f64, s[3 * i + 1] as f64, s[3 * i + 2] as f64);
    let q4 = |s: &[f32]| [0, 1, 2, 3].map(|c| s[4 * i + c] as f64);
    Upstream {
        pc: v3(means),
        gp: v3(d_means),
        qc: quat(&q4(quats)),
        gq: DVec4::from_array(q4(d_quats)),
    }
}

/// Gradients with respect to the joints' world maps and quaternions.
#[derive(Clone, Debug)]
pub struct JointGrads {
    pub a: Vec<DMat3>,
    pub b: Vec<DVec3>,
    pub q: Vec<DVec4>,
}

impl JointGrads {
    fn zeros(b: usize) -> JointGrads {
        JointGrads {
            a: vec![DMat3::ZERO; b],
            b: vec![DVec3::ZERO; b],
            q: vec![DVec4::ZERO; b],
        }
    }

    fn add(mut self, o: &JointGrads) -> JointGrads {
        for j in 0..self.a.len() {
            self.a[j] += o.a[j];
            self.b[j] += o.b[j];
            self.q[j] += o.q[j];
        }
        self
    }
}

/// Gaussians per reduction chunk: fixed, so sums do not depend on the thread count.
const CHUNK: usize = 1024;

/// Back-propagates `d_means [N, 3]` and `d_quats [N, 4]` of the deformed Gaussians to the
/// joints (returned) and to the canonical means and rotations (added into the slices).
#[allow(clippy::too_many_arguments)]
pub fn deform_backward(
    k: &FrameKinematics,
    means: &[f32],
    quats: &[f32],
    skin: &SkinWeights,
    d_means: &[f32],
    d_quats: &[f32],
    d_canonical_means: &mut [f32],
    d_canonical_quats: &mut [f32],
) -> JointGrads {
    let bj = k.world_q.len();
    let kk = skin.k;
    let partials: Vec<JointGrads> = d_canonical_means
        .par_chunks_mut(3 * CHUNK)
        .zip(d_canonical_quats.par_chunks_mut(4 * CHUNK))
        .enumerate()
        .map(|(chunk, (dm_out, dq_out))| {
            let mut g = JointGrads::zeros(bj);
            for local in 0..dm_out.len() / 3 {
                let i = chunk * CHUNK + local;
                let Upstream { pc, gp, qc, gq } = upstream(means, quats, d_means, d_quats, i);
                let (m, _, u, signs) = blend(k, skin, i);
                // p = M p_c + c.
                let gpc = m.transpose() * gp;
                let outer = DMat3::from_cols(gp * pc.x, gp * pc.y, gp * pc.z);
                // q = q_b ⊗ q_c, q_b = u / |u|.
                let qb = from_v4(u / u.length());
                let (g_qb, g_qc) = mul_vjp(qb, qc, gq);
                let gu = normalise_vjp(u, g_qb);
                let total: f64 = skin.weights[kk * i..kk * (i + 1)]
                    .iter()
                    .map(|&w| w as f64)
                    .sum();
                for s in 0..kk {
                    let j = skin.indices[kk * i + s] as usize;
                    let wgt = skin.weights[kk * i + s] as f64 / total;
                    g.a[j] += outer * wgt;
                    g.b[j] += gp * wgt;
                    g.q[j] += gu * (wgt * signs[s]);
                }
                for c in 0..3 {
                    dm_out[3 * local + c] += gpc[c] as f32;
                }
                for (c, v) in [g_qc.x, g_qc.y, g_qc.z, g_qc.w].iter().enumerate() {
                    dq_out[4 * local + c] += *v as f32;
                }
            }
            g
        })
        .collect();
    partials
        .iter()
        .fold(JointGrads::zeros(bj), |acc, p| acc.add(p))
}

/// Writes the gradient with respect to the stored skinning weights `[N, K]`, given the
/// gradients `d_means [N, 3]`, `d_quats [N, 4]` of the deformed Gaussians. `blend` uses
/// `w_s / Σ w`, so this is that quotient's gradient: scaling all of a Gaussian's weights
/// alike changes nothing, and the gradient is orthogonal to them.
pub fn skin_weights_backward(
    k: &FrameKinematics,
    means: &[f32],
    quats: &[f32],
    skin: &SkinWeights,
    d_means: &[f32],
    d_quats: &[f32],
    d_weights: &mut [f32],
) {
    let kk = skin.k;
    assert_eq!(
        d_weights.len(),
        skin.weights.len(),
        "one gradient per weight"
    );
    d_weights
        .par_chunks_mut(kk)
        .enumerate()
        .for_each(|(i, out)| {
            let Upstream { pc, gp, qc, gq } = upstream(means, quats, d_means, d_quats, i);
            let (_, _, u, signs) = blend(k, skin, i);
            let (g_qb, _) = mul_vjp(from_v4(u / u.length()), qc, gq);
            let gu = normalise_vjp(u, g_qb);
            let row = &skin.weights[kk * i..kk * (i + 1)];
            let total: f64 = row.iter().map(|&w| w as f64).sum();
            // d loss / d (w_s / Σ w): where the joint alone would put the Gaussian.
            let mut g = [0.0f64; 16];
            for (s, gs) in g.iter_mut().enumerate().take(kk) {
                let j = skin.indices[kk * i + s] as usize;
                *gs =
                    gp.dot(k.world_a[j] * pc + k.world_b[j]) + gu.dot(v4(k.world_q[j]) * signs[s]);
            }
            let mean: f64 = (0..kk).map(|s| row[s] as f64 / total * g[s]).sum();
            for s in 0..kk {
                out[s] = ((g[s] - mean) / total) as f32;
            }
        });
}

/// Back-propagates joint gradients of one frame to `d_theta [T, B, 4]` and
/// `d_root [T, 3]` (added), through FK, normalisation and the smoothing window.
pub fn fk_backward(
    skeleton: &Skeleton,
    k: &FrameKinematics,
    grads: &JointGrads,
    frames: usize,
    w: usize,
    d_theta: &mut [f64],
    d_root: &mut [f64],
) {
    let bj = skeleton.len();
    let mut ga = grads.a.clone();
    let mut gb = grads.b.clone();
    let mut gq = grads.q.clone();
    let mut g_local = vec![DVec4::ZERO; bj];
    for j in (0..bj).rev() {
        // A_j = R(Q_j): fold the matrix gradient into the quaternion one.
        gq[j] += rotation_vjp(k.world_q[j], ga[j]);
        let rest = skeleton.positions[j].as_dvec3();
        let local = k.local[j];
        let r = rotation(local);
        match skeleton.parents[j] {
            p if p >= 0 => {
                let p = p as usize;
                // Q_j = Q_p ⊗ local.
                let (g_parent, g_own) = mul_vjp(k.world_q[p], local, gq[j]);
                gq[p] += g_parent;
                g_local[j] += g_own;
                // b_j = A_p (J − R J) + b_p.
                let v = rest - r * rest;
                ga[p] += DMat3::from_cols(gb[j] * v.x, gb[j] * v.y, gb[j] * v.z);
                let gb_j = gb[j];
                gb[p] += gb_j;
                let gv = k.world_a[p].transpose() * gb_j;
                let gr = -DMat3::from_cols(gv * rest.x, gv * rest.y, gv * rest.z);
                g_local[j] += rotation_vjp(local, gr);
            }
            _ => {
                // Q = local, b = J − R J + t_o.
                g_local[j] += gq[j];
                let gr = -DMat3::from_cols(gb[j] * rest.x, gb[j] * rest.y, gb[j] * rest.z);
                g_local[j] += rotation_vjp(local, gr);
                for c in 0..3 {
                    d_root[3 * k.frame + c] += gb[j][c];
                }
            }
        }
    }
    let win = window(k.frame, frames, w);
    let count = (win.end() - win.start() + 1) as f64;
    for j in 0..bj {
        let g_mean = normalise_vjp(k.mean[j], g_local[j]) / count;
        for s in win.clone() {
            let o = 4 * (s * bj + j);
            d_theta[o] += g_mean.x;
            d_theta[o + 1] += g_mean.y;
            d_theta[o + 2] += g_mean.z;
            d_theta[o + 3] += g_mean.w;
        }
    }
}

/// Identity rotations and zero translations: `θ [T, B, 4]`, `t_o [T, 3]`.
pub fn identity_poses(frames: usize, joints: usize) -> (Vec<f64>, Vec<f64>) {
    let mut theta = vec![0.0; frames * joints * 4];
    for q in theta.chunks_mut(4) {
        q[0] = 1.0;
    }
    (theta, vec![0.0; frames * 3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skinning::{skin, SkinningMode};
    use glam::Vec3;
    use rand::{Rng, SeedableRng};

    fn skeleton() -> Skeleton {
        // root → spine → {arm_l → hand_l, arm_r}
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

    fn cloud(n: usize, rng: &mut impl Rng) -> (Vec<f32>, Vec<f32>) {
        let means = (0..3 * n).map(|_| rng.random_range(-0.3..0.4f32)).collect();
        let quats = (0..4 * n).map(|_| rng.random_range(-1.0..1.0f32)).collect();
        (means, quats)
    }

    fn points(means: &[f32]) -> Vec<Vec3> {
        means.chunks(3).map(Vec3::from_slice).collect()
    }

    #[test]
    fn identity_poses_reproduce_the_canonical_gaussians_exactly() {
        let s = skeleton();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        let (means, quats) = cloud(300, &mut rng);
        let w = skin(&points(&means), &s, 4, SkinningMode::Idw);
        let (theta, root) = identity_poses(3, s.len());
        let k = forward(&s, &theta, &root, 3, 1, 1);
        let (mut m, mut q) = (vec![0.0; means.len()], vec![0.0; quats.len()]);
        deform(&k, &means, &quats, &w, &mut m, &mut q);
        assert_eq!(m, means);
        assert_eq!(q, quats);
    }

    #[test]
    fn a_joint_rotation_moves_only_its_subtree() {
        let s = skeleton();
        let (mut theta, root) = identity_poses(1, s.len());
        let q = DQuat::from_rotation_z(0.7);
        theta[4 * 2..4 * 2 + 4].copy_from_slice(&wxyz(q)); // arm_l
        let k = forward(&s, &theta, &root, 1, 0, 0);
        let joints = joint_positions(&s, &k);
        for (j, p) in joints.iter().enumerate() {
            let moved = (*p - s.positions[j].as_dvec3()).length() > 1e-12;
            assert_eq!(moved, j == 3, "joint {j}: only hand_l (below arm_l) moves");
        }
        // The hand turns about the arm's pivot.
        let pivot = s.positions[2].as_dvec3();
        let expected = pivot + q * (s.positions[3].as_dvec3() - pivot);
        assert!((joints[3] - expected).length() < 1e-12);
        // A Gaussian bound only to arm_r stays put.
        let w = SkinWeights {
            k: 1,
            indices: vec![4, 3],
            weights: vec![1.0, 1.0],
        };
        let means = [-0.15f32, 0.3, 0.0, 0.3, 0.3, 0.05];
        let quats = [1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
        let (mut m, mut qo) = ([0.0f32; 6], [0.0f32; 8]);
        deform(&k, &means, &quats, &w, &mut m, &mut qo);
        assert_eq!(&m[..3], &means[..3]);
        assert!((m[3] - means[3]).abs() > 1e-3, "the hand's Gaussian moves");
    }

    /// A scalar of the deformed Gaussians with fixed random weights, in float64.
    struct Probe {
        a: Vec<f64>,
        b: Vec<f64>,
    }

    /// The deformed cloud in float64 (the same maths as `deform`, without the f32 output).
    #[allow(clippy::too_many_arguments)]
    fn deformed64(
        s: &Skeleton,
        theta: &[f64],
        root: &[f64],
        frames: usize,
        frame: usize,
        w: usize,
        means: &[f64],
        quats: &[f64],
        skin: &SkinWeights,
    ) -> (Vec<f64>, Vec<f64>) {
        let k = forward(s, theta, root, frames, frame, w);
        let n = means.len() / 3;
        let (mut pm, mut pq) = (Vec::new(), Vec::new());
        for i in 0..n {
            let (m, c, u, _) = blend(&k, skin, i);
            let p = m * DVec3::from_slice(&means[3 * i..3 * i + 3]) + c;
            let q = from_v4(u / u.length()) * quat(&quats[4 * i..4 * i + 4]);
            pm.extend(p.to_array());
            pq.extend(wxyz(q));
        }
        (pm, pq)
    }

    /// `count` random unnormalised joint quaternions (turns up to 0.8 rad).
    fn random_poses(count: usize, rng: &mut impl Rng) -> Vec<f64> {
        (0..count)
            .flat_map(|_| {
                let axis = DVec3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                )
                .normalize();
                let q = DQuat::from_axis_angle(axis, rng.random_range(-0.8..0.8))
                    * rng.random_range(0.7..1.3);
                wxyz(q)
            })
            .collect()
    }

    #[test]
    fn gradients_match_finite_differences_through_fk_lbs_and_smoothing() {
        let s = skeleton();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
        let (frames, frame, w) = (4, 1, 1);
        let n = 40;
        let (mf, qf) = cloud(n, &mut rng);
        let skinw = skin(&points(&mf), &s, 3, SkinningMode::Idw);
        let means: Vec<f64> = mf.iter().map(|&v| v as f64).collect();
        let quats: Vec<f64> = qf.iter().map(|&v| v as f64).collect();
        let mut theta = random_poses(frames * s.len(), &mut rng);
        let root: Vec<f64> = (0..frames * 3)
            .map(|_| rng.random_range(-0.1..0.1))
            .collect();
        let probe = Probe {
            a: (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
            b: (0..4 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        };
        let loss = |theta: &[f64], root: &[f64], means: &[f64], quats: &[f64]| {
            let (pm, pq) = deformed64(&s, theta, root, frames, frame, w, means, quats, &skinw);
            pm.iter().zip(&probe.a).map(|(x, y)| x * y).sum::<f64>()
                + pq.iter().zip(&probe.b).map(|(x, y)| x * y).sum::<f64>()
        };

        // Analytic, through the f32 interface for the canonical parameters (exact here:
        // the inputs are f32 values).
        let k = forward(&s, &theta, &root, frames, frame, w);
        let dm: Vec<f32> = probe.a.iter().map(|&v| v as f32).collect();
        let dq: Vec<f32> = probe.b.iter().map(|&v| v as f32).collect();
        let (mut gm, mut gq) = (vec![0.0f32; 3 * n], vec![0.0f32; 4 * n]);
        let jg = deform_backward(&k, &mf, &qf, &skinw, &dm, &dq, &mut gm, &mut gq);
        let mut g_theta = vec![0.0; theta.len()];
        let mut g_root = vec![0.0; root.len()];
        fk_backward(&s, &k, &jg, frames, w, &mut g_theta, &mut g_root);

        let h = 1e-6;
        let check = |name: &str, analytic: f64, plus: f64, minus: f64| {
            let numeric = (plus - minus) / (2.0 * h);
            let tol = 1e-6 * (1.0 + numeric.abs());
            assert!(
                (analytic - numeric).abs() <= tol,
                "{name}: analytic {analytic} numeric {numeric}"
            );
        };
        for i in 0..theta.len() {
            let mut t = theta.clone();
            t[i] += h;
            let plus = loss(&t, &root, &means, &quats);
            t[i] -= 2.0 * h;
            let minus = loss(&t, &root, &means, &quats);
            check(&format!("theta[{i}]"), g_theta[i], plus, minus);
        }
        // Frames outside every window of `frame` get no gradient.
        assert!(g_theta[4 * 3 * s.len()..].iter().all(|&g| g == 0.0));
        for i in 0..root.len() {
            let mut r = root.clone();
            r[i] += h;
            let plus = loss(&theta, &r, &means, &quats);
            r[i] -= 2.0 * h;
            let minus = loss(&theta, &r, &means, &quats);
            check(&format!("root[{i}]"), g_root[i], plus, minus);
        }
        // Canonical means and rotations: gradients are accumulated in f32 (tolerance 1e-5).
        for i in (0..means.len()).step_by(5) {
            let mut m = means.clone();
            m[i] += h;
            let plus = loss(&theta, &root, &m, &quats);
            m[i] -= 2.0 * h;
            let minus = loss(&theta, &root, &m, &quats);
            let numeric = (plus - minus) / (2.0 * h);
            assert!(
                (gm[i] as f64 - numeric).abs() < 1e-5 * (1.0 + numeric.abs()),
                "means[{i}]: {} vs {numeric}",
                gm[i]
            );
        }
        for i in (0..quats.len()).step_by(5) {
            let mut q = quats.clone();
            q[i] += h;
            let plus = loss(&theta, &root, &means, &q);
            q[i] -= 2.0 * h;
            let minus = loss(&theta, &root, &means, &q);
            let numeric = (plus - minus) / (2.0 * h);
            assert!(
                (gq[i] as f64 - numeric).abs() < 1e-5 * (1.0 + numeric.abs()),
                "quats[{i}]: {} vs {numeric}",
                gq[i]
            );
        }
        theta.clear();
    }

    #[test]
    fn skin_weight_gradients_match_finite_differences() {
        let s = skeleton();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(11);
        let n = 30;
        let (mf, qf) = cloud(n, &mut rng);
        let mut skinw = skin(&points(&mf), &s, 3, SkinningMode::Idw);
        // Rows that do not sum to 1 exercise the renormalisation's part of the gradient.
        for w in &mut skinw.weights {
            *w *= rng.random_range(0.5..2.0);
        }
        let theta = random_poses(s.len(), &mut rng);
        let root = [0.05, -0.02, 0.03];
        let means: Vec<f64> = mf.iter().map(|&v| v as f64).collect();
        let quats: Vec<f64> = qf.iter().map(|&v| v as f64).collect();
        let (a, b): (Vec<f64>, Vec<f64>) = (
            (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
            (0..4 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        );
        let loss = |w: &SkinWeights| {
            let (pm, pq) = deformed64(&s, &theta, &root, 1, 0, 0, &means, &quats, w);
            pm.iter().zip(&a).map(|(x, y)| x * y).sum::<f64>()
                + pq.iter().zip(&b).map(|(x, y)| x * y).sum::<f64>()
        };
        let k = forward(&s, &theta, &root, 1, 0, 0);
        let (dm, dq): (Vec<f32>, Vec<f32>) = (
            a.iter().map(|&v| v as f32).collect(),
            b.iter().map(|&v| v as f32).collect(),
        );
        let mut gw = vec![0.0f32; skinw.weights.len()];
        skin_weights_backward(&k, &mf, &qf, &skinw, &dm, &dq, &mut gw);
        let mut largest = 0.0f64;
        for i in 0..gw.len() {
            // The weights are f32: difference over the step the f32 values really took.
            let (mut plus, mut minus) = (skinw.clone(), skinw.clone());
            plus.weights[i] += 1e-3;
            minus.weights[i] -= 1e-3;
            let step = plus.weights[i] as f64 - minus.weights[i] as f64;
            let numeric = (loss(&plus) - loss(&minus)) / step;
            largest = largest.max(numeric.abs());
            assert!(
                (gw[i] as f64 - numeric).abs() <= 1e-5 * (1.0 + numeric.abs()),
                "weight {i}: analytic {} numeric {numeric}",
                gw[i]
            );
        }
        assert!(largest > 0.05, "the probe reaches the weights ({largest})");
        // Scaling a Gaussian's weights alike changes nothing.
        for (g, w) in gw.chunks(3).zip(skinw.weights.chunks(3)) {
            let along: f64 = g.iter().zip(w).map(|(g, w)| *g as f64 * *w as f64).sum();
            assert!(along.abs() < 1e-5, "gradient along the weights: {along}");
        }
    }
}
