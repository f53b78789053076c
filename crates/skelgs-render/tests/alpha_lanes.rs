//! The compositing forward (eight lanes) and backward (one pixel at a time) share one
//! implementation of the per-pixel alpha (`composite::pixel_alpha`, generic over
//! `composite::Lanes`). These tests pin down what that buys: on many random pixels and
//! on the edge cases (the 1/255 threshold, the 0.99 clamp, σ = 0, σ < 0, exp's range
//! ends, NaN and infinite inputs) the eight-lane and the one-lane alpha are bit for bit
//! the same, with the same verdict on whether the Gaussian is composited; and a scalar
//! replay of the forward's per-pixel rule with the one-lane alpha reproduces the
//! forward's image, transmittance and where each pixel stops bit for bit, so the
//! (pixel, Gaussian) pairs the backward replays are those the forward saw.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use skelgs_core::gaussians::logit;
use skelgs_core::{Camera, Gaussians, Orbit};
use skelgs_render::composite::{
    exp_nonpositive, exp_nonpositive_lanes, pixel_alpha, Lanes, ALPHA_MAX, T_STOP,
};
#[cfg(target_arch = "x86_64")]
use skelgs_render::f32x8::Avx2;
use skelgs_render::f32x8::{F32x8, Portable};
use skelgs_render::project::ALPHA_MIN;
use skelgs_render::tiles::TILE;
use skelgs_render::Rasterizer;

/// One pixel's inputs: dx, dy, conic (a, b, c), opacity.
type Input = (f32, f32, [f32; 3], f32);

/// Checks eight inputs: the eight-lane result equals the one-lane result in every lane,
/// with both implementations of the lanes (the AVX2 one where the CPU has it).
fn check_lanes(inputs: &[Input; 8]) {
    check_lanes_with::<Portable>(inputs);
    skelgs_core::simd!(V, Avx2, Portable => check_lanes_with::<V>(inputs));
}

#[inline(always)]
fn check_lanes_with<V: F32x8>(inputs: &[Input; 8]) {
    let lane = |f: fn(&Input) -> f32| V::from_array(std::array::from_fn(|i| f(&inputs[i])));
    let v = pixel_alpha(
        lane(|p| p.0),
        lane(|p| p.1),
        [lane(|p| p.2[0]), lane(|p| p.2[1]), lane(|p| p.2[2])],
        lane(|p| p.3),
    );
    let (sigma, falloff, raw, alpha) = (
        v.sigma.to_array(),
        v.falloff.to_array(),
        v.raw.to_array(),
        v.alpha.to_array(),
    );
    let passes = v.passes.bitmask();
    for (i, &(dx, dy, conic, o)) in inputs.iter().enumerate() {
        let s = pixel_alpha(dx, dy, conic, o);
        let what = format!("dx {dx:e} dy {dy:e} conic {conic:?} opacity {o:e}");
        assert_eq!(sigma[i].to_bits(), s.sigma.to_bits(), "σ: {what}");
        assert_eq!(falloff[i].to_bits(), s.falloff.to_bits(), "e^-σ: {what}");
        assert_eq!(raw[i].to_bits(), s.raw.to_bits(), "raw: {what}");
        assert_eq!(alpha[i].to_bits(), s.alpha.to_bits(), "alpha: {what}");
        assert_eq!(passes >> i & 1 == 1, s.passes, "verdict: {what}");
        assert!(
            s.alpha.is_finite() && s.falloff.is_finite(),
            "a finite alpha for any input: {what} gives {} / {}",
            s.alpha,
            s.falloff
        );
    }
}

/// A random conic: the inverse of a dilated 2D covariance, at scales from sub-pixel to
/// the whole image.
fn conic(rng: &mut impl Rng) -> [f32; 3] {
    let (sx, sy) = (
        10f32.powf(rng.random_range(-1.0..2.5)),
        10f32.powf(rng.random_range(-1.0..2.5)),
    );
    let angle: f32 = rng.random_range(0.0..std::f32::consts::PI);
    let (c, s) = (angle.cos(), angle.sin());
    let s00 = c * c * sx * sx + s * s * sy * sy + 0.3;
    let s11 = s * s * sx * sx + c * c * sy * sy + 0.3;
    let s01 = c * s * (sx * sx - sy * sy);
    let det = s00 * s11 - s01 * s01;
    [s11 / det, -s01 / det, s00 / det]
}

#[test]
fn random_pixels_give_the_same_alpha_on_both_paths() {
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    let mut passed = 0usize;
    for _ in 0..200_000 {
        let inputs: [Input; 8] = std::array::from_fn(|_| {
            let c = conic(&mut rng);
            let reach = 3.0 / c[0].min(c[2]).sqrt();
            (
                rng.random_range(-reach..reach),
                rng.random_range(-reach..reach),
                c,
                rng.random_range(0.0..1.0),
            )
        });
        check_lanes(&inputs);
        passed += inputs
            .iter()
            .filter(|p| pixel_alpha(p.0, p.1, p.2, p.3).passes)
            .count();
    }
    // Both verdicts are well represented.
    assert!(
        passed > 200_000 && passed < 1_400_000,
        "{passed} of 1.6M composited"
    );
}

/// Pixels placed on the 1/255 threshold: along a ray from the mean, the offsets where
/// `o e^{−σ}` crosses 1/255, and the neighbouring floats on each side.
#[test]
fn pixels_on_the_threshold_and_the_clamp() {
    let mut rng = Pcg64Mcg::seed_from_u64(2);
    let mut batch: Vec<Input> = Vec::new();
    let mut flips = 0;
    for _ in 0..20_000 {
        let c = conic(&mut rng);
        let o: f32 = rng.random_range(ALPHA_MIN..1.0);
        let angle: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        let (ux, uy) = (angle.cos(), angle.sin());
        // σ along the ray is q r² / 2 with q = a ux² + 2 b ux uy + c uy².
        let q = c[0] * ux * ux + 2.0 * c[1] * ux * uy + c[2] * uy * uy;
        let r = (2.0 * (o / ALPHA_MIN).ln() / q).sqrt();
        let mut verdicts = Vec::new();
        for k in -6i32..=6 {
            let rr = f32::from_bits((r.to_bits() as i32 + k) as u32);
            let p = (rr * ux, rr * uy, c, o);
            verdicts.push(pixel_alpha(p.0, p.1, p.2, p.3).passes);
            batch.push(p);
        }
        flips += verdicts.windows(2).filter(|w| w[0] != w[1]).count();
    }
    assert!(
        flips > 5_000,
        "the threshold must be hit ({flips} verdict changes)"
    );
    // Opacities on either side of the 0.99 clamp, at and near the mean.
    for k in -20i32..=20 {
        let o = f32::from_bits((ALPHA_MAX.to_bits() as i32 + k) as u32);
        for (dx, dy) in [
            (0.0, 0.0),
            (-0.0, 0.0),
            (1e-4, 0.0),
            (0.0, -1e-3),
            (1e-20, 1e-20),
        ] {
            batch.push((dx, dy, [1.0, 0.1, 2.0], o));
        }
    }
    // σ exactly 0, slightly negative (a conic that is not positive semi-definite), exp's
    // range ends (σ near 87), and non-finite or degenerate inputs.
    let specials: Vec<Input> = vec![
        (0.0, 0.0, [1.0, 0.0, 1.0], 0.5),
        (1.0, 1.0, [1.0, -1.0, 1.0], 0.5),
        (1.0, 1.0, [1.0, -1.000_001, 1.0], 0.5),
        (1.0, 0.0, [-1e-7, 0.0, 1.0], 0.9),
        (13.19, 0.0, [1.0, 0.0, 1.0], 1.0),
        (13.2, 0.0, [1.0, 0.0, 1.0], 1.0),
        (13.3, 0.0, [1.0, 0.0, 1.0], 1.0),
        (1e3, 1e3, [1.0, 0.0, 1.0], 1.0),
        (1e20, 1e20, [1.0, 0.0, 1.0], 1.0),
        (f32::NAN, 0.0, [1.0, 0.0, 1.0], 0.5),
        (0.0, f32::NAN, [1.0, 0.0, 1.0], 0.5),
        (1.0, 1.0, [f32::NAN, 0.0, 1.0], 0.5),
        (1.0, 1.0, [f32::INFINITY, 0.0, 1.0], 0.5),
        (1.0, 1.0, [f32::INFINITY, f32::NEG_INFINITY, 1.0], 0.5),
        (0.0, 0.0, [f32::INFINITY, 0.0, 1.0], 0.5),
        (1.0, 1.0, [1.0, 0.0, 1.0], f32::NAN),
        (0.0, 0.0, [1.0, 0.0, 1.0], 0.0),
        (0.0, 0.0, [1.0, 0.0, 1.0], 1.0),
        (0.0, 0.0, [1.0, 0.0, 1.0], f32::MIN_POSITIVE / 2.0),
        (f32::MAX, 0.0, [1.0, 0.0, 1.0], 0.5),
        (1e-30, 1e-30, [f32::MIN_POSITIVE / 2.0, 0.0, 0.0], 0.5),
    ];
    batch.extend(specials);
    while batch.len() % 8 != 0 {
        batch.push((0.5, 0.5, [1.0, 0.0, 1.0], 0.5));
    }
    for chunk in batch.chunks_exact(8) {
        check_lanes(chunk.try_into().unwrap());
    }
}

#[test]
fn exp_is_the_same_on_both_paths_everywhere() {
    let mut xs: Vec<f32> = vec![
        0.0,
        -0.0,
        1.0,
        1e30,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        -f32::NAN,
        -87.0,
        -87.000_01,
        -86.999_99,
        -88.0,
        -103.0,
        -1e30,
        f32::MIN_POSITIVE / 2.0,
        -f32::MIN_POSITIVE / 2.0,
        -f32::MIN_POSITIVE,
        -f32::EPSILON,
    ];
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    xs.extend((0..80_000).map(|_| -rng.random_range(0.0f32..90.0)));
    xs.extend((0..8_000).map(|_| f32::from_bits(rng.random::<u32>())));
    while xs.len() % 8 != 0 {
        xs.push(-1.0);
    }
    for chunk in xs.chunks_exact(8) {
        let x = <[f32; 8]>::try_from(chunk).unwrap();
        let v = exp_nonpositive_lanes(Portable::from_array(x)).to_array();
        let fast = skelgs_core::simd!(V, Avx2, Portable => exp_nonpositive_lanes(V::from_array(x)).to_array());
        assert_eq!(v.map(f32::to_bits), fast.map(f32::to_bits), "e^{x:?}");
        for (i, &x) in chunk.iter().enumerate() {
            let s = exp_nonpositive(x);
            assert_eq!(v[i].to_bits(), s.to_bits(), "e^{x}");
            assert!(s.is_finite() && s > 0.0 && s <= 1.0, "e^{x} = {s}");
        }
    }
}

/// The forward's per-pixel rule replayed one pixel and one Gaussian at a time with the
/// one-lane alpha; returns (image, transmittance, last) as the forward stores them.
fn scalar_replay(r: &Rasterizer, cam: &Camera, bg: Vec3) -> (Vec<f32>, Vec<f32>, Vec<u32>) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let p = &r.projected;
    let (mut image, mut trans, mut last) = (vec![0.0; 3 * w * h], vec![0.0; w * h], vec![0; w * h]);
    for y in 0..h {
        for x in 0..w {
            let (tx, ty) = (x / TILE, y / TILE);
            let (x0, y0) = (tx * TILE, ty * TILE);
            let mut t = 1.0f32;
            let mut colour = [0.0f32; 3];
            // Where the pixel stops, or the list's end (`Rendered::last`).
            let list = r.bins.tile(ty * r.bins.tiles_x + tx);
            let mut end = list.len() as u32;
            for (k, &id) in list.iter().enumerate() {
                let id = id as usize;
                let b = &p.bounds[4 * id..4 * id + 4];
                // Outside its box no pixel passes the rule (docs/formats.md). The
                // forward also evaluates the rows its last block adds past the box and
                // leaves them to the rule, so skipping them here checks that claim.
                if (y as i32) < b[1] || (y as i32) > b[3] {
                    continue;
                }
                // The forward's offsets: the tile's first pixel centre, then the lane.
                let dx = (x0 as f32 + 0.5 - p.means2d[2 * id]) + (x - x0) as f32;
                let dy = (y0 + (y - y0)) as f32 + 0.5 - p.means2d[2 * id + 1];
                let conic = [p.conics[3 * id], p.conics[3 * id + 1], p.conics[3 * id + 2]];
                let px = pixel_alpha(dx, dy, conic, p.opacities[id]);
                if !px.passes {
                    continue;
                }
                // The forward's fused operations, through the same `Lanes` method.
                let t_next = Lanes::mul_add(-px.alpha, t, t);
                if t_next <= T_STOP {
                    end = k as u32;
                    break;
                }
                let wgt = px.alpha * t;
                for c in 0..3 {
                    colour[c] = Lanes::mul_add(wgt, p.colours[3 * id + c], colour[c]);
                }
                t = t_next;
            }
            let q = y * w + x;
            for c in 0..3 {
                image[3 * q + c] = colour[c] + t * bg[c];
            }
            trans[q] = t;
            last[q] = end;
        }
    }
    (image, trans, last)
}

#[test]
fn the_forward_composites_exactly_the_pairs_the_scalar_rule_does() {
    let mut stops = 0;
    for (seed, n, opaque) in [(1u64, 400usize, false), (2, 150, true), (3, 1500, false)] {
        let mut g: Gaussians = skelgs_core::scene::random_ball(n, 1, seed);
        g.log_scales.iter_mut().for_each(|s| *s += 1.0);
        if opaque {
            // Opacities at and around the clamp, so that pixels stop early.
            let mut rng = Pcg64Mcg::seed_from_u64(seed);
            for l in g.opacity_logits.iter_mut() {
                *l = logit(rng.random_range(0.95..0.999_999));
            }
        }
        for (w, h) in [(64u32, 48u32), (37, 29)] {
            let cam = Camera::orbit(
                Orbit {
                    azimuth_deg: 40.0 * seed as f32,
                    elevation_deg: 20.0,
                    radius: 1.8,
                },
                w,
                h,
                50.0,
            );
            let bg = Vec3::new(0.1, 0.6, 0.3);
            let mut r = Rasterizer::new();
            r.forward(&g, &cam, bg);
            let (image, trans, last) = scalar_replay(&r, &cam, bg);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                last, r.rendered.last,
                "seed {seed} {w}x{h}: where each pixel stops"
            );
            assert_eq!(
                bits(&trans),
                bits(&r.rendered.transmittance),
                "seed {seed}: T"
            );
            assert_eq!(bits(&image), bits(&r.rendered.image), "seed {seed}: image");
            stops += trans.iter().filter(|&&t| t < 0.01).count();
        }
    }
    assert!(
        stops > 100,
        "the scenes must exercise the stop rule ({stops} pixels)"
    );
}
