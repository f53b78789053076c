//! The compositing kernels exist twice, for AVX2 + FMA and for the build's baseline
//! (`skelgs_core::simd`, `skelgs_render::f32x8`), and must give the same bits. This
//! renders random SH-2 Gaussians forward and backward with each and compares the images,
//! the state the backward replays and every gradient, and D-SSIM with its gradient, bit
//! for bit. 101×70 pixels leaves tiles cut by the image's edge in both directions, so
//! the kernels' part halves run too.
//!
//! One test in its own binary: it switches the process-wide kernel choice.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use skelgs_core::simd::{self, Kernels};
use skelgs_core::{Camera, Orbit};
use skelgs_render::ssim::ssim;
use skelgs_render::{Gradients, Rasterizer};

#[test]
fn avx2_and_portable_kernels_render_the_same_bits() {
    assert!(
        simd::cpu_has_avx2_fma(),
        "this CPU lacks AVX2 or FMA, so the two kernel copies cannot be compared"
    );
    let g = skelgs_core::scene::random_ball(3000, 2, 17);
    let cam = Camera::orbit(
        Orbit {
            azimuth_deg: 30.0,
            elevation_deg: 10.0,
            radius: 2.4,
        },
        101,
        70,
        45.0,
    );
    let mut rng = Pcg64Mcg::seed_from_u64(5);
    let n = cam.pixel_count();
    let d_image: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let d_alpha: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let target: Vec<f32> = (0..3 * n).map(|_| rng.random_range(0.0..1.0)).collect();
    let run = |portable: bool| {
        simd::force_portable(portable);
        let expected = if portable {
            Kernels::Portable
        } else {
            Kernels::Avx2Fma
        };
        assert_eq!(simd::kernels(), expected);
        let mut r = Rasterizer::new();
        r.forward(&g, &cam, Vec3::new(0.2, 0.5, 0.9));
        let mut grads = Gradients::zeros_like(&g);
        r.backward(&g, &d_image, &d_alpha, &mut grads);
        // D-SSIM against a random target, with its gradient.
        let mut d_ssim = vec![0.0f32; 3 * n];
        let value = ssim(
            &r.rendered.image,
            &target,
            101,
            70,
            3,
            Some((&mut d_ssim, 0.7)),
        );
        (r.rendered.clone(), grads, (value, d_ssim))
    };
    let (fast, fast_grads, fast_ssim) = run(false);
    let (portable, portable_grads, portable_ssim) = run(true);
    simd::force_portable(false);
    assert_eq!(fast_ssim.0.to_bits(), portable_ssim.0.to_bits(), "SSIM");
    same_bits("SSIM gradient", &fast_ssim.1, &portable_ssim.1);
    assert!(
        fast.alpha.iter().any(|&a| a > 0.5),
        "the scene covers the image"
    );
    same_bits("image", &fast.image, &portable.image);
    same_bits("alpha", &fast.alpha, &portable.alpha);
    same_bits(
        "transmittance",
        &fast.transmittance,
        &portable.transmittance,
    );
    assert_eq!(fast.last, portable.last, "where each pixel stops");
    for (name, a, b) in [
        ("means", &fast_grads.means, &portable_grads.means),
        ("quats", &fast_grads.quats, &portable_grads.quats),
        (
            "log scales",
            &fast_grads.log_scales,
            &portable_grads.log_scales,
        ),
        (
            "opacities",
            &fast_grads.opacity_logits,
            &portable_grads.opacity_logits,
        ),
        ("sh", &fast_grads.sh, &portable_grads.sh),
        (
            "means2d",
            &fast_grads.means2d_abs,
            &portable_grads.means2d_abs,
        ),
    ] {
        assert!(a.iter().any(|&v| v != 0.0), "{name}: some gradient");
        same_bits(name, a, b);
    }
}

/// Asserts that `a` and `b` hold the same bits, naming the first element that differs.
fn same_bits(what: &str, a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    if let Some(i) = (0..a.len()).find(|&i| a[i].to_bits() != b[i].to_bits()) {
        panic!("{what}[{i}]: {:e} (AVX2) vs {:e} (portable)", a[i], b[i]);
    }
}
