//! Poison values through the deformation field: `apply` / `apply_backward` at NaN,
//! infinite, huge and denormal positions, at times outside [−1, 1] (and NaN), and the
//! field's box from positions that include such values.
//!
//! The rule: nothing panics; the field's offsets (and so the rotations and log-scales it
//! writes) stay finite for every query; a poisoned Gaussian changes nothing for the
//! others (their outputs and position gradients are bit for bit those without it) and the
//! field's gradients stay finite; a time outside [−1, 1] is the clamped time, bit for bit.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use skelgs_deform::apply::{apply, apply_backward, Bounds};
use skelgs_deform::field::{Field, FieldConfig, FieldGrad, OUTPUTS};
use skelgs_deform::hexplane::HexPlaneConfig;

const NAN: f32 = f32::NAN;
const INF: f32 = f32::INFINITY;
const DENORMAL: f32 = f32::MIN_POSITIVE / 2.0;

/// A small field with every parameter random (the heads too, so it is not the identity).
fn field() -> Field {
    let cfg = FieldConfig {
        hexplane: HexPlaneConfig {
            features: 3,
            resolution: 4,
            time_resolution: 5,
            multires: vec![1, 2],
        },
        hidden: 8,
    };
    let mut f = Field::new(&cfg, 4);
    let mut rng = Pcg64Mcg::seed_from_u64(8);
    for p in f.planes.planes.iter_mut().flatten() {
        p.data
            .iter_mut()
            .for_each(|v| *v = rng.random_range(0.3..1.2));
    }
    for v in f
        .heads
        .weight
        .iter_mut()
        .chain(f.heads.bias.iter_mut())
        .chain(f.hidden.bias.iter_mut())
    {
        *v = rng.random_range(-0.5..0.5);
    }
    f
}

struct Cloud {
    means: Vec<f32>,
    quats: Vec<f32>,
    log_scales: Vec<f32>,
}

fn healthy(n: usize) -> Cloud {
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    Cloud {
        means: (0..3 * n).map(|_| rng.random_range(-0.5..0.5)).collect(),
        quats: (0..4 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        log_scales: (0..3 * n).map(|_| rng.random_range(-4.0..-2.0)).collect(),
    }
}

fn poisoned_positions() -> Vec<[f32; 3]> {
    let mut v = Vec::new();
    for a in 0..3 {
        for x in [NAN, INF, -INF, 1e30, -1e30, f32::MAX, DENORMAL, -DENORMAL] {
            let mut p = [0.1f32, -0.2, 0.3];
            p[a] = x;
            v.push(p);
        }
    }
    v.push([NAN; 3]);
    v.push([INF; 3]);
    v.push([-INF, INF, NAN]);
    v
}

/// Applies the field at `t`; returns the offset Gaussians, the caches' backward with
/// upstream gradients `d` (`[N, 10]` in the field's output order) and the field gradient.
fn run(f: &Field, b: &Bounds, t: f32, c: &Cloud, d: &[f32]) -> (Cloud, Vec<f32>, FieldGrad) {
    let n = c.means.len() / 3;
    let (mut m, mut q, mut s) = (c.means.clone(), c.quats.clone(), c.log_scales.clone());
    let caches = apply(f, b, t, &mut m, &mut q, &mut s);
    let mut d_means: Vec<f32> = (0..n)
        .flat_map(|i| d[OUTPUTS * i..OUTPUTS * i + 3].to_vec())
        .collect();
    let d_quats: Vec<f32> = (0..n)
        .flat_map(|i| d[OUTPUTS * i + 3..OUTPUTS * i + 7].to_vec())
        .collect();
    let d_scales: Vec<f32> = (0..n)
        .flat_map(|i| d[OUTPUTS * i + 7..OUTPUTS * i + 10].to_vec())
        .collect();
    let mut grad = f.zero_grad();
    apply_backward(
        f,
        b,
        t,
        &c.means,
        &caches,
        &mut d_means,
        &d_quats,
        &d_scales,
        &mut grad,
    );
    (
        Cloud {
            means: m,
            quats: q,
            log_scales: s,
        },
        d_means,
        grad,
    )
}

fn flat_grad(f: &Field, g: &FieldGrad) -> Vec<f32> {
    let mut planes = vec![0.0; f.flat_planes().len()];
    let mut mlp = vec![0.0; f.flat_mlp().len()];
    g.write_flat_planes(&mut planes);
    g.write_flat_mlp(&mut mlp);
    planes.into_iter().chain(mlp).collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn poisoned_positions_touch_only_themselves() {
    let f = field();
    let n = 30;
    let base = healthy(n);
    let bounds = Bounds::of(&base.means, 0.1);
    let mut rng = Pcg64Mcg::seed_from_u64(5);
    let poison = poisoned_positions();
    let total = n + poison.len();
    let d: Vec<f32> = (0..OUTPUTS * total)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    // The poisoned Gaussians come first, so that the healthy ones share no position with
    // a run without them; their rotations and scales are healthy values.
    let mut cloud = Cloud {
        means: poison.iter().flatten().copied().collect(),
        quats: (0..4 * poison.len()).map(|i| 0.1 * i as f32).collect(),
        log_scales: vec![-3.0; 3 * poison.len()],
    };
    cloud.means.extend_from_slice(&base.means);
    cloud.quats.extend_from_slice(&base.quats);
    cloud.log_scales.extend_from_slice(&base.log_scales);
    let k = poison.len();
    for t in [-1.0f32, -0.3, 0.0, 0.77, 1.0] {
        let (out, d_means, grad) = run(&f, &bounds, t, &cloud, &d);
        let (healthy_out, healthy_d_means, _) = run(&f, &bounds, t, &base, &d[OUTPUTS * k..]);
        // The others: bit for bit.
        assert_eq!(bits(&out.means[3 * k..]), bits(&healthy_out.means));
        assert_eq!(bits(&out.quats[4 * k..]), bits(&healthy_out.quats));
        assert_eq!(
            bits(&out.log_scales[3 * k..]),
            bits(&healthy_out.log_scales)
        );
        assert_eq!(bits(&d_means[3 * k..]), bits(&healthy_d_means));
        // The poisoned ones: finite offsets of their rotation and scale, finite position
        // gradients (the upstream ones are finite), and a finite field gradient.
        for i in 0..k {
            let p = poison[i];
            for a in 0..4 {
                let dq = out.quats[4 * i + a] - cloud.quats[4 * i + a];
                assert!(dq.is_finite(), "t {t}, position {p:?}: Δq = {dq}");
            }
            for a in 0..3 {
                let ds = out.log_scales[3 * i + a] - cloud.log_scales[3 * i + a];
                assert!(ds.is_finite(), "t {t}, position {p:?}: Δlog s = {ds}");
                if p[a].is_finite() {
                    let dm = out.means[3 * i + a] - p[a];
                    assert!(dm.is_finite(), "t {t}, position {p:?}: Δp = {dm}");
                }
                assert!(
                    d_means[3 * i + a].is_finite(),
                    "t {t}, position {p:?}: d_means = {}",
                    d_means[3 * i + a]
                );
            }
        }
        let g = flat_grad(&f, &grad);
        if let Some(i) = g.iter().position(|v| !v.is_finite()) {
            panic!("t {t}: field gradient [{i}] = {}", g[i]);
        }
    }
}

#[test]
fn times_outside_the_clip_are_the_clamped_time() {
    let f = field();
    let base = healthy(20);
    let bounds = Bounds::of(&base.means, 0.1);
    let mut rng = Pcg64Mcg::seed_from_u64(6);
    let d: Vec<f32> = (0..OUTPUTS * 20)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    for (t, clamped) in [
        (1.0 + f32::EPSILON, 1.0f32),
        (1.5, 1.0),
        (1e30, 1.0),
        (INF, 1.0),
        (f32::MAX, 1.0),
        (-1.0 - f32::EPSILON, -1.0),
        (-2.0, -1.0),
        (-INF, -1.0),
        (-f32::MAX, -1.0),
    ] {
        let (out, d_means, grad) = run(&f, &bounds, t, &base, &d);
        let (want, want_d, want_grad) = run(&f, &bounds, clamped, &base, &d);
        assert_eq!(bits(&out.means), bits(&want.means), "t = {t}");
        assert_eq!(bits(&out.quats), bits(&want.quats), "t = {t}");
        assert_eq!(bits(&out.log_scales), bits(&want.log_scales), "t = {t}");
        assert_eq!(bits(&d_means), bits(&want_d), "t = {t}");
        assert_eq!(
            bits(&flat_grad(&f, &grad)),
            bits(&flat_grad(&f, &want_grad)),
            "t = {t}"
        );
    }
    // NaN and denormal times: finite, whatever they sample.
    for t in [NAN, -NAN, DENORMAL, -DENORMAL] {
        let (out, d_means, grad) = run(&f, &bounds, t, &base, &d);
        assert!(out.means.iter().all(|v| v.is_finite()), "t = {t}");
        assert!(out.quats.iter().all(|v| v.is_finite()), "t = {t}");
        assert!(out.log_scales.iter().all(|v| v.is_finite()), "t = {t}");
        assert!(d_means.iter().all(|v| v.is_finite()), "t = {t}");
        assert!(
            flat_grad(&f, &grad).iter().all(|v| v.is_finite()),
            "t = {t}"
        );
    }
}

#[test]
fn the_box_ignores_positions_that_are_not_finite() {
    let base = healthy(25);
    let want = Bounds::of(&base.means, 0.1);
    for p in poisoned_positions() {
        if p.iter().all(|v| v.is_finite()) {
            continue;
        }
        let mut means = base.means.clone();
        means.splice(9..9, p);
        let b = Bounds::of(&means, 0.1);
        assert_eq!(b, want, "a point at {p:?} changed the field's box");
    }
    // Only poison, or nothing: the box is degenerate but nothing panics and the field
    // still answers finite offsets.
    let f = field();
    for means in [vec![], vec![NAN; 6], vec![INF, -INF, NAN]] {
        let b = Bounds::of(&means, 0.1);
        let c = healthy(4);
        let (out, d_means, grad) = run(&f, &b, 0.2, &c, &[0.5; 4 * OUTPUTS]);
        assert!(out.quats.iter().all(|v| v.is_finite()));
        assert!(out.log_scales.iter().all(|v| v.is_finite()));
        assert!(d_means.iter().all(|v| v.is_finite()));
        assert!(flat_grad(&f, &grad).iter().all(|v| v.is_finite()));
    }
}
