//! The deformation field's loops run in `skelgs_core::simd!`, compiled for AVX2 + FMA
//! and for the baseline; both copies must give the same bits. This applies a random
//! field to random Gaussians forward and backward, and runs the regularisers, with each
//! copy, and compares every output and gradient bit for bit.
//!
//! One test in its own binary: it switches the process-wide kernel choice.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use skelgs_core::simd;
use skelgs_deform::apply::{apply, apply_backward, Bounds};
use skelgs_deform::field::{Field, FieldConfig};
use skelgs_deform::hexplane::HexPlaneConfig;
use skelgs_deform::regularise::{plane_tv, time_smoothness};

#[test]
fn avx2_and_portable_copies_give_the_same_bits() {
    assert!(
        simd::cpu_has_avx2_fma(),
        "this CPU lacks AVX2 or FMA, so the two kernel copies cannot be compared"
    );
    let cfg = FieldConfig {
        hexplane: HexPlaneConfig {
            // A whole group of eight features and a remainder.
            features: 11,
            resolution: 6,
            time_resolution: 5,
            multires: vec![1, 2],
        },
        hidden: 20,
    };
    let mut rng = Pcg64Mcg::seed_from_u64(8);
    let mut field = Field::new(&cfg, 3);
    let planes: Vec<f32> = (0..field.flat_planes().len())
        .map(|_| rng.random_range(0.5..1.5))
        .collect();
    let mlp: Vec<f32> = (0..field.flat_mlp().len())
        .map(|_| rng.random_range(-0.5..0.5))
        .collect();
    field.set_flat_planes(&planes);
    field.set_flat_mlp(&mlp);
    let n = 3000;
    let mut random = |len: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..len).map(|_| rng.random_range(lo..hi)).collect()
    };
    let (means, quats, log_scales) = (
        random(3 * n, -1.0, 1.0),
        random(4 * n, -1.0, 1.0),
        random(3 * n, -3.0, 0.0),
    );
    let (d_means, d_quats, d_log_scales) = (
        random(3 * n, -1.0, 1.0),
        random(4 * n, -1.0, 1.0),
        random(3 * n, -1.0, 1.0),
    );
    let bounds = Bounds::of(&means, 0.1);
    let run = |portable: bool| {
        simd::force_portable(portable);
        let (mut m, mut q, mut s) = (means.clone(), quats.clone(), log_scales.clone());
        let cache = apply(&field, &bounds, 0.3, &mut m, &mut q, &mut s);
        let mut grad = field.zero_grad();
        let mut dm = d_means.clone();
        apply_backward(
            &field,
            &bounds,
            0.3,
            &means,
            &cache,
            &mut dm,
            &d_quats,
            &d_log_scales,
            &mut grad,
        );
        let tv = plane_tv(&field.planes, 0.7, &mut grad.planes);
        let smooth = time_smoothness(&field.planes, 0.4, &mut grad.planes);
        let mut out = [m, q, s, dm].concat();
        out.extend(grad.planes.iter().flatten().flatten());
        out.extend(&grad.hidden.weight);
        out.extend(&grad.hidden.bias);
        out.extend(&grad.heads.weight);
        out.extend(&grad.heads.bias);
        (out, tv.to_bits(), smooth.to_bits())
    };
    let fast = run(false);
    let portable = run(true);
    simd::force_portable(false);
    assert_eq!(fast.0.len(), portable.0.len());
    for (i, (a, b)) in fast.0.iter().zip(&portable.0).enumerate() {
        assert_eq!(a.to_bits(), b.to_bits(), "output {i}: {a:e} vs {b:e}");
    }
    assert_eq!(
        (fast.1, fast.2),
        (portable.1, portable.2),
        "regulariser values"
    );
}
