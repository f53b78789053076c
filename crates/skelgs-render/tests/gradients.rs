//! Finite-difference checks of every gradient of the tiled rasterizer, and edge cases,
//! against the float64 dense reference (`skelgs_render::reference`).
//!
//! The float32 backward is compared with central differences (h = 1e-5) of the float64
//! reference loss; entries whose ±h renders take another branch (a skip, stop or order
//! decision changes) are left out and counted. Tolerance: relative L2 error ≤ 1e-4 per
//! tensor (float32 rounding is about 1e-6 here).

use glam::{Mat3, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use skelgs_core::gaussians::{logit, sh_coeffs};
use skelgs_core::{Camera, Gaussians, Orbit};
use skelgs_render::reference::{self, Params64};
use skelgs_render::{Gradients, Rasterizer};

/// A few large, overlapping Gaussians in front of the camera, all SH coefficients random.
fn scene(n: usize, degree: u32, seed: u64) -> Gaussians {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut g = Gaussians::new(degree);
    let k = sh_coeffs(degree);
    for _ in 0..n {
        let mean = Vec3::new(
            rng.random_range(-0.4..0.4),
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.3..0.3),
        );
        let ls = Vec3::new(
            rng.random_range(-2.8..-1.6),
            rng.random_range(-2.8..-1.6),
            rng.random_range(-2.8..-1.6),
        );
        let q = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ];
        let sh: Vec<f32> = (0..3 * k)
            .map(|j| {
                if j < 3 {
                    rng.random_range(-1.5..1.5)
                } else {
                    rng.random_range(-0.3..0.3)
                }
            })
            .collect();
        g.push(mean, q, ls, logit(rng.random_range(0.2..0.95)), &sh);
    }
    g
}

fn camera(width: u32, height: u32) -> Camera {
    let mut cam = Camera::orbit(
        Orbit {
            azimuth_deg: 25.0,
            elevation_deg: 15.0,
            radius: 2.2,
        },
        width,
        height,
        40.0,
    );
    cam.cx += 3.7; // off-centre principal point
    cam.cy -= 2.1;
    cam.fx *= 1.07; // fx != fy
    cam
}

fn weights(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
}

fn check_gradients(g: &Gaussians, cam: &Camera, bg: Vec3) {
    let npx = cam.pixel_count();
    let (w_img, w_a) = (weights(3 * npx, 11), weights(npx, 12));
    let mut r = Rasterizer::new();
    r.forward(g, cam, bg);
    let mut grads = Gradients::zeros_like(g);
    r.backward(g, &w_img, &w_a, &mut grads);

    let bg64 = bg.to_array().map(|v| v as f64);
    let base = Params64::from(g);
    let h = 1e-5;
    let mut skipped = 0;
    let mut total = 0;
    type Field = fn(&mut Params64) -> &mut Vec<f64>;
    let groups: [(&str, Field, &Vec<f32>); 5] = [
        ("means", |p| &mut p.means, &grads.means),
        ("quats", |p| &mut p.quats, &grads.quats),
        ("log_scales", |p| &mut p.log_scales, &grads.log_scales),
        (
            "opacity_logits",
            |p| &mut p.opacity_logits,
            &grads.opacity_logits,
        ),
        ("sh", |p| &mut p.sh, &grads.sh),
    ];
    for (name, field, analytic) in groups {
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for (j, &value) in analytic.iter().enumerate() {
            let mut plus = base.clone();
            field(&mut plus)[j] += h;
            let mut minus = base.clone();
            field(&mut minus)[j] -= h;
            let (dp, dm) = (
                reference::render(&plus, cam, bg64),
                reference::render(&minus, cam, bg64),
            );
            total += 1;
            if (dp.composited, dp.stopped) != (dm.composited, dm.stopped) {
                skipped += 1;
                continue;
            }
            let fd = (reference::weighted_sum(&dp, &w_img, &w_a)
                - reference::weighted_sum(&dm, &w_img, &w_a))
                / (2.0 * h);
            num += (value as f64 - fd).powi(2);
            den += fd * fd;
        }
        let rel = num.sqrt() / den.sqrt().max(1e-12);
        println!("{name}: relative L2 error {rel:.2e}");
        assert!(rel <= 1e-4, "{name}: relative L2 error {rel:.2e}");
        assert!(
            den > 0.0,
            "{name}: gradient is identically zero, the test would prove nothing"
        );
    }
    assert!(
        skipped * 20 <= total,
        "{skipped} of {total} entries crossed a branch"
    );
}

#[test]
fn finite_differences_sh3_non_square_off_centre() {
    check_gradients(&scene(10, 3, 1), &camera(40, 28), Vec3::new(1.0, 1.0, 1.0));
}

#[test]
fn finite_differences_sh1_dark_background() {
    check_gradients(&scene(14, 1, 2), &camera(36, 36), Vec3::new(0.1, 0.4, 0.2));
}

#[test]
fn finite_differences_saturated_pixels() {
    // Opaque Gaussians stacked so that most pixels stop early and some hit the 0.99 clamp.
    let mut g = scene(12, 0, 3);
    for l in g.opacity_logits.iter_mut() {
        *l = 4.0;
    }
    for m in g.means.iter_mut() {
        *m *= 0.25;
    }
    let cam = camera(32, 32);
    let dense = reference::render(&Params64::from(&g), &cam, [0.0; 3]);
    assert!(
        dense.stopped >= 10,
        "the scene must exercise the stop rule ({} pixels stop)",
        dense.stopped
    );
    check_gradients(&g, &cam, Vec3::ZERO);
}

/// Max |tiled − dense| over image and alpha.
fn max_error_vs_reference(g: &Gaussians, cam: &Camera, bg: Vec3) -> f64 {
    let mut r = Rasterizer::new();
    r.forward(g, cam, bg);
    let d = reference::render(&Params64::from(g), cam, bg.to_array().map(|v| v as f64));
    let e1 = r
        .rendered
        .image
        .iter()
        .zip(&d.image)
        .map(|(a, b)| (*a as f64 - b).abs())
        .fold(0.0, f64::max);
    let e2 = r
        .rendered
        .alpha
        .iter()
        .zip(&d.alpha)
        .map(|(a, b)| (*a as f64 - b).abs())
        .fold(0.0, f64::max);
    e1.max(e2)
}

#[test]
fn tiled_matches_dense_on_random_scenes() {
    for (seed, (w, h)) in [
        (1u64, (64u32, 48u32)),
        (2, (33, 70)),
        (3, (16, 16)),
        (4, (1, 1)),
        (5, (100, 17)),
    ] {
        let g = skelgs_core::scene::random_ball(300, 2, seed);
        let cam = camera(w, h);
        let e = max_error_vs_reference(&g, &cam, Vec3::new(0.3, 0.6, 0.9));
        assert!(e < 1e-5, "seed {seed} {w}x{h}: error {e:.2e}");
    }
}

#[test]
fn gaussians_straddling_tile_borders() {
    // Small Gaussians centred on tile corners and edges of a 64x64 image.
    let cam = Camera::from_fov_y(
        64,
        64,
        50.0,
        Mat3::from_diagonal(Vec3::new(1.0, -1.0, -1.0)),
        Vec3::new(0.0, 0.0, 2.0),
    );
    let mut g = Gaussians::new(0);
    for &(px, py) in &[
        (16.0f32, 16.0f32),
        (32.0, 16.0),
        (16.0, 40.0),
        (48.0, 48.0),
        (31.5, 32.5),
        (0.0, 0.0),
        (64.0, 10.0),
    ] {
        // Back-project the pixel position at depth 2.
        let x = (px - cam.cx) / cam.fx * 2.0;
        let y = -(py - cam.cy) / cam.fy * 2.0;
        g.push(
            Vec3::new(x, y, 0.0),
            [1.0, 0.0, 0.0, 0.0],
            Vec3::splat(-3.5),
            logit(0.8),
            &[1.0, -0.5, 0.2],
        );
    }
    let mut r = Rasterizer::new();
    r.forward(&g, &cam, Vec3::ONE);
    assert!(
        r.bins.intersections() > g.len(),
        "footprints must cross tile borders"
    );
    assert!(max_error_vs_reference(&g, &cam, Vec3::ONE) < 1e-5);
}

#[test]
fn one_gaussian_covering_the_whole_image() {
    let cam = camera(50, 40);
    let mut g = Gaussians::new(0);
    g.push(
        Vec3::ZERO,
        [1.0, 0.2, 0.1, 0.0],
        Vec3::new(0.5, 0.2, 0.8),
        logit(0.7),
        &[0.3, 0.2, 0.1],
    );
    let mut r = Rasterizer::new();
    r.forward(&g, &cam, Vec3::ZERO);
    let tiles = r.bins.tiles_x * r.bins.tiles_y;
    assert_eq!(r.bins.intersections(), tiles);
    let min_alpha = r.rendered.alpha.iter().fold(1.0f32, |m, &a| m.min(a));
    assert!(min_alpha > 0.3, "min alpha {min_alpha}");
    assert!(max_error_vs_reference(&g, &cam, Vec3::ZERO) < 1e-5);
    check_gradients(&g, &cam, Vec3::ZERO);
}

#[test]
fn tiny_and_huge_scales_stay_finite() {
    let cam = camera(32, 32);
    let mut g = Gaussians::new(1);
    let sh = [0.5; 12];
    g.push(
        Vec3::new(0.1, 0.0, 0.0),
        [1.0, 0.0, 0.0, 0.0],
        Vec3::splat(-14.0),
        logit(0.9),
        &sh,
    );
    g.push(
        Vec3::new(-0.1, 0.0, 0.0),
        [0.0, 1.0, 0.0, 0.0],
        Vec3::new(4.0, -14.0, 2.0),
        logit(0.9),
        &sh,
    );
    g.push(
        Vec3::new(0.0, 0.1, 0.0),
        [0.3, 0.0, 0.4, 0.0],
        Vec3::splat(3.0),
        logit(0.5),
        &sh,
    );
    let mut r = Rasterizer::new();
    r.forward(&g, &cam, Vec3::ONE);
    assert!(r
        .rendered
        .image
        .iter()
        .chain(&r.rendered.alpha)
        .all(|v| v.is_finite()));
    let mut grads = Gradients::zeros_like(&g);
    r.backward(&g, &vec![1.0; 3 * 32 * 32], &vec![1.0; 32 * 32], &mut grads);
    assert!(grads
        .means
        .iter()
        .chain(&grads.quats)
        .chain(&grads.log_scales)
        .chain(&grads.sh)
        .all(|v| v.is_finite()));
    assert!(max_error_vs_reference(&g, &cam, Vec3::ONE) < 1e-5);
}

#[test]
fn zero_length_quaternion_means_no_rotation() {
    let cam = camera(32, 32);
    let mut zero = Gaussians::new(0);
    zero.push(
        Vec3::ZERO,
        [0.0; 4],
        Vec3::new(-1.5, -2.5, -2.0),
        logit(0.8),
        &[1.0, 0.0, 0.0],
    );
    let mut ident = zero.clone();
    ident.quats.copy_from_slice(&[1.0, 0.0, 0.0, 0.0]);
    let (mut a, mut b) = (Rasterizer::new(), Rasterizer::new());
    assert_eq!(
        a.forward(&zero, &cam, Vec3::ONE).image,
        b.forward(&ident, &cam, Vec3::ONE).image
    );
    let mut grads = Gradients::zeros_like(&zero);
    a.backward(
        &zero,
        &vec![1.0; 3 * 32 * 32],
        &vec![0.5; 32 * 32],
        &mut grads,
    );
    assert_eq!(grads.quats, vec![0.0; 4]);
    assert!(grads.means.iter().any(|v| *v != 0.0) && grads.means.iter().all(|v| v.is_finite()));
}

#[test]
fn empty_and_fully_culled_scenes() {
    let cam = camera(20, 12);
    let bg = Vec3::new(0.2, 0.5, 0.7);
    let mut r = Rasterizer::new();
    let empty = Gaussians::new(0);
    r.forward(&empty, &cam, bg);
    assert!(r.rendered.image.chunks(3).all(|c| c == [0.2, 0.5, 0.7]));
    assert!(r.rendered.alpha.iter().all(|&a| a == 0.0));
    let mut grads = Gradients::zeros_like(&empty);
    r.backward(&empty, &vec![1.0; 3 * 240], &vec![1.0; 240], &mut grads);
    assert!(grads.means.is_empty());

    // Behind the camera, inside the near plane, far outside the image, NaN position,
    // and too transparent to reach 1/255 anywhere.
    let mut g = Gaussians::new(0);
    let behind = cam.centre() * 2.0;
    let near = cam.centre() * 0.999;
    for (p, o) in [
        (behind, 0.9),
        (near, 0.9),
        (Vec3::new(50.0, 0.0, 0.0), 0.9),
        (Vec3::NAN, 0.9),
        (Vec3::ZERO, 0.003),
    ] {
        g.push(
            p,
            [1.0, 0.0, 0.0, 0.0],
            Vec3::splat(-3.0),
            logit(o),
            &[1.0, 1.0, 1.0],
        );
    }
    r.forward(&g, &cam, bg);
    assert_eq!(r.bins.intersections(), 0);
    assert!(r.rendered.image.chunks(3).all(|c| c == [0.2, 0.5, 0.7]));
    let mut grads = Gradients::zeros_like(&g);
    r.backward(&g, &vec![1.0; 3 * 240], &vec![1.0; 240], &mut grads);
    assert!(grads
        .means
        .iter()
        .chain(&grads.opacity_logits)
        .chain(&grads.sh)
        .all(|&v| v == 0.0));
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let g = skelgs_core::scene::random_ball(2000, 1, 9);
    let cam = camera(96, 80);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut r = Rasterizer::new();
            r.forward(&g, &cam, Vec3::ONE);
            let mut grads = Gradients::zeros_like(&g);
            r.backward(
                &g,
                &weights(3 * 96 * 80, 1),
                &weights(96 * 80, 2),
                &mut grads,
            );
            (r.rendered.image.clone(), grads)
        })
    };
    assert_eq!(run(1), run(3));
}
