//! Poison values through the rasterizer, forward and backward: NaN, ±inf, denormals, zero
//! and huge scales, zero and non-finite quaternions, huge values and points at the near
//! plane, in every raw parameter of one Gaussian added to a healthy scene.
//!
//! The rule: nothing panics; the image, alpha, transmittance and every gradient stay
//! finite; a Gaussian with a non-finite parameter that has no defined meaning is culled
//! (the image and the other Gaussians' gradients are bit for bit those of the scene
//! without it), one whose poison has a documented meaning (a zero or non-finite
//! quaternion is "no rotation", a zero scale is a point) renders exactly as that meaning;
//! and whatever the poisoned Gaussian does, pixels outside its bounding box are bit for
//! bit those of the healthy scene.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use skelgs_core::gaussians::logit;
use skelgs_core::{Camera, Gaussians, Orbit};
use skelgs_render::project::NEAR_PLANE;
use skelgs_render::{Gradients, Rasterizer};

const NAN: f32 = f32::NAN;
const INF: f32 = f32::INFINITY;
const DENORMAL: f32 = f32::MIN_POSITIVE / 2.0;

fn camera() -> Camera {
    // 40x35: partial tiles on both axes.
    Camera::orbit(
        Orbit {
            azimuth_deg: 30.0,
            elevation_deg: 10.0,
            radius: 2.0,
        },
        40,
        35,
        45.0,
    )
}

fn healthy(sh_degree: u32) -> Gaussians {
    let mut g = skelgs_core::scene::random_ball(60, sh_degree, 5);
    // Larger than the benchmark ball's, so that they overlap and cover most pixels.
    g.log_scales.iter_mut().for_each(|s| *s += 1.5);
    g
}

/// The Gaussian that gets poisoned: in the middle of the view, visible, rotated.
fn template(sh_degree: u32) -> Gaussians {
    let k = skelgs_core::gaussians::sh_coeffs(sh_degree);
    let mut t = Gaussians::new(sh_degree);
    let sh: Vec<f32> = (0..3 * k)
        .map(|j| if j < 3 { 0.4 - 0.3 * j as f32 } else { 0.05 })
        .collect();
    t.push(
        Vec3::new(0.05, -0.02, 0.03),
        [0.9, 0.3, -0.2, 0.1],
        Vec3::new(-2.3, -2.9, -2.6),
        logit(0.7),
        &sh,
    );
    t
}

fn append(a: &Gaussians, b: &Gaussians) -> Gaussians {
    let mut g = a.clone();
    g.means.extend_from_slice(&b.means);
    g.quats.extend_from_slice(&b.quats);
    g.log_scales.extend_from_slice(&b.log_scales);
    g.opacity_logits.extend_from_slice(&b.opacity_logits);
    g.sh.extend_from_slice(&b.sh);
    g
}

struct Render {
    image: Vec<f32>,
    alpha: Vec<f32>,
    transmittance: Vec<f32>,
    grads: Gradients,
    /// Inclusive pixel box of the last Gaussian (`x0 > x1` when it touches nothing).
    last_bounds: [i32; 4],
}

fn render(g: &Gaussians, cam: &Camera) -> Render {
    let npx = cam.pixel_count();
    let mut rng = Pcg64Mcg::seed_from_u64(99);
    let d_image: Vec<f32> = (0..3 * npx).map(|_| rng.random_range(-1.0..1.0)).collect();
    let d_alpha: Vec<f32> = (0..npx).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut r = Rasterizer::new();
    r.forward(g, cam, Vec3::new(0.2, 0.5, 0.9));
    let mut grads = Gradients::zeros_like(g);
    r.backward(g, &d_image, &d_alpha, &mut grads);
    let n = g.len();
    let b = &r.projected.bounds[4 * (n - 1)..4 * n];
    Render {
        image: r.rendered.image.clone(),
        alpha: r.rendered.alpha.clone(),
        transmittance: r.rendered.transmittance.clone(),
        grads,
        last_bounds: [b[0], b[1], b[2], b[3]],
    }
}

fn grad_fields(g: &Gradients) -> [(&'static str, &[f32]); 6] {
    [
        ("means", &g.means),
        ("quats", &g.quats),
        ("log_scales", &g.log_scales),
        ("opacity_logits", &g.opacity_logits),
        ("sh", &g.sh),
        ("means2d_abs", &g.means2d_abs),
    ]
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// What a poisoned Gaussian must do besides keeping everything finite.
#[derive(Clone, Copy)]
enum Expect {
    /// Culled: no pixel and no other Gaussian's gradient changes; its gradients are zero.
    Culled,
    /// Renders bit for bit like the template with this edit (the poison's defined meaning).
    Means(fn(&mut Gaussians)),
    /// Only finiteness and the untouched pixels outside its box.
    Finite,
}

/// Renders `healthy + poisoned` and checks the rule; returns whether it was culled.
fn check(name: &str, base: &Gaussians, base_render: &Render, poisoned: &Gaussians, expect: Expect) {
    let cam = camera();
    let g = append(base, poisoned);
    let out = render(&g, &cam);
    let n = base.len();
    let (w, h) = (cam.width as i32, cam.height as i32);

    for (what, v) in [
        ("image", &out.image),
        ("alpha", &out.alpha),
        ("transmittance", &out.transmittance),
    ] {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            panic!("{name}: {what}[{i}] = {}", v[i]);
        }
    }
    assert!(
        out.alpha.iter().all(|a| (0.0..=1.0).contains(a)),
        "{name}: alpha outside [0, 1]"
    );
    for (field, v) in grad_fields(&out.grads) {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            panic!("{name}: gradient {field}[{i}] = {}", v[i]);
        }
    }

    // Pixels outside the poisoned Gaussian's box are those of the healthy scene.
    let [x0, y0, x1, y1] = out.last_bounds;
    for y in 0..h {
        for x in 0..w {
            if x >= x0 && x <= x1 && y >= y0 && y <= y1 {
                continue;
            }
            let q = (y * w + x) as usize;
            for c in 0..3 {
                assert_eq!(
                    out.image[3 * q + c].to_bits(),
                    base_render.image[3 * q + c].to_bits(),
                    "{name}: pixel ({x}, {y}) outside the poisoned Gaussian's box changed"
                );
            }
            assert_eq!(out.alpha[q].to_bits(), base_render.alpha[q].to_bits());
        }
    }

    match expect {
        Expect::Culled => {
            assert!(
                x0 > x1 || y0 > y1,
                "{name}: expected the Gaussian to be culled"
            );
            assert_eq!(bits(&out.image), bits(&base_render.image), "{name}: image");
            for ((field, v), (_, b)) in grad_fields(&out.grads)
                .into_iter()
                .zip(grad_fields(&base_render.grads))
            {
                let per = b.len() / n;
                assert_eq!(
                    bits(&v[..per * n]),
                    bits(b),
                    "{name}: the healthy Gaussians' {field} gradients changed"
                );
                assert!(
                    v[per * n..].iter().all(|&x| x == 0.0),
                    "{name}: a culled Gaussian got a {field} gradient"
                );
            }
        }
        Expect::Means(edit) => {
            let mut meant = template(poisoned.sh_degree);
            edit(&mut meant);
            let reference = render(&append(base, &meant), &cam);
            assert_eq!(
                bits(&out.image),
                bits(&reference.image),
                "{name}: image differs from the poison's defined meaning"
            );
            assert_eq!(bits(&out.alpha), bits(&reference.alpha), "{name}: alpha");
        }
        Expect::Finite => {}
    }
}

type Edit = Box<dyn Fn(&mut Gaussians)>;

/// Every case: a name, an edit of the template and what it must do.
fn cases() -> Vec<(String, Edit, Expect)> {
    let mut cases: Vec<(String, Edit, Expect)> = Vec::new();
    let mut add = |name: String, edit: Edit, expect: Expect| cases.push((name, edit, expect));

    // Means: a non-finite coordinate has no position; denormal, huge-but-outside and huge
    // depth are finite.
    for a in 0..3 {
        for (label, v) in [("NaN", NAN), ("+inf", INF), ("-inf", -INF)] {
            add(
                format!("means[{a}] = {label}"),
                Box::new(move |g| g.means[a] = v),
                Expect::Culled,
            );
        }
        for v in [DENORMAL, -DENORMAL, 1e30, -1e30, f32::MAX, -f32::MAX] {
            add(
                format!("means[{a}] = {v:e}"),
                Box::new(move |g| g.means[a] = v),
                Expect::Finite,
            );
        }
    }
    for v in [1e30f32, 1e20, f32::MAX] {
        add(
            format!("means = {v:e} (all)"),
            Box::new(move |g| g.means.fill(v)),
            Expect::Finite,
        );
    }

    // Quaternions: zero-length or non-finite means no rotation (`Gaussians::rotation`).
    let identity: fn(&mut Gaussians) = |g| g.quats.copy_from_slice(&[1.0, 0.0, 0.0, 0.0]);
    add(
        "quats = 0".into(),
        Box::new(|g| g.quats.fill(0.0)),
        Expect::Means(identity),
    );
    add(
        "quats = denormal".into(),
        Box::new(|g| g.quats.fill(DENORMAL)),
        Expect::Means(identity),
    );
    for j in 0..4 {
        for (label, v) in [("NaN", NAN), ("+inf", INF), ("-inf", -INF)] {
            add(
                format!("quats[{j}] = {label}"),
                Box::new(move |g| g.quats[j] = v),
                Expect::Means(identity),
            );
        }
    }
    for v in [1e-20f32, 1e-30, 1e30, f32::MAX, -f32::MAX] {
        add(
            format!("quats *= {v:e}"),
            Box::new(move |g| g.quats.iter_mut().for_each(|q| *q *= v)),
            Expect::Finite,
        );
    }

    // Log-scales: -inf is a zero scale (a point, dilated to the 0.3 px² low-pass); NaN
    // and scales that overflow the covariance are culled; large ones are finite.
    for a in 0..3 {
        add(
            format!("log_scales[{a}] = NaN"),
            Box::new(move |g| g.log_scales[a] = NAN),
            Expect::Culled,
        );
        add(
            format!("log_scales[{a}] = +inf"),
            Box::new(move |g| g.log_scales[a] = INF),
            Expect::Culled,
        );
        for v in [-INF, -1e30, -100.0, -30.0, 10.0, 15.0, 20.0, 30.0, 1e30] {
            add(
                format!("log_scales[{a}] = {v:e}"),
                Box::new(move |g| g.log_scales[a] = v),
                Expect::Finite,
            );
        }
    }
    for v in [-INF, -1e30, -87.0, DENORMAL] {
        add(
            format!("log_scales = {v:e} (all)"),
            Box::new(move |g| g.log_scales.fill(v)),
            Expect::Finite,
        );
    }
    for v in [12.0f32, 20.0, 44.0, 88.0, 89.0, 1e30, INF] {
        add(
            format!("log_scales = {v:e} (all)"),
            Box::new(move |g| g.log_scales.fill(v)),
            Expect::Finite,
        );
    }

    // Opacity: NaN and 0 (logit -inf) are culled, +inf is opacity 1.
    add(
        "opacity_logit = NaN".into(),
        Box::new(|g| g.opacity_logits[0] = NAN),
        Expect::Culled,
    );
    for v in [-INF, -1e30, -200.0] {
        add(
            format!("opacity_logit = {v:e}"),
            Box::new(move |g| g.opacity_logits[0] = v),
            Expect::Culled,
        );
    }
    for v in [INF, 1e30, 200.0, DENORMAL, -DENORMAL] {
        add(
            format!("opacity_logit = {v:e}"),
            Box::new(move |g| g.opacity_logits[0] = v),
            Expect::Finite,
        );
    }

    // SH: a non-finite coefficient gives no colour (culled); huge-but-finite ones give a
    // huge, finite colour.
    let coeffs = template(1).sh.len();
    for j in [0usize, 1, 2, 3, coeffs - 1] {
        for (label, v) in [("NaN", NAN), ("+inf", INF), ("-inf", -INF)] {
            add(
                format!("sh[{j}] = {label}"),
                Box::new(move |g| g.sh[j] = v),
                Expect::Culled,
            );
        }
        for v in [DENORMAL, 1e30, -1e30] {
            add(
                format!("sh[{j}] = {v:e}"),
                Box::new(move |g| g.sh[j] = v),
                Expect::Finite,
            );
        }
    }
    cases
}

#[test]
fn poisoned_parameters_are_culled_or_stay_finite() {
    let mut failed = Vec::new();
    for degree in [0u32, 1] {
        let base = healthy(degree);
        let base_render = render(&base, &camera());
        let covered = base_render.alpha.iter().filter(|&&a| a > 0.5).count();
        assert!(
            covered > 200,
            "the healthy scene must cover the view ({covered} pixels)"
        );
        let mut tried = 0;
        for (name, edit, expect) in cases() {
            let mut t = template(degree);
            if name.starts_with("sh[") {
                // Coefficient indices of degree 1 only.
                let j: usize = name[3..name.find(']').unwrap()].parse().unwrap();
                if j >= t.sh.len() {
                    continue;
                }
            }
            edit(&mut t);
            let name = format!("SH degree {degree}, {name}");
            // Every case runs; the failures are listed together at the end.
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                check(&name, &base, &base_render, &t, expect)
            }));
            if run.is_err() {
                failed.push(name);
            }
            tried += 1;
        }
        assert!(tried > 100);
    }
    assert!(
        failed.is_empty(),
        "{} cases failed: {failed:#?}",
        failed.len()
    );
}

/// The template Gaussian moved to camera-space `p`.
fn at_camera_point(cam: &Camera, p: Vec3) -> Gaussians {
    let mut t = template(1);
    let world = cam.rotation.transpose() * (p - cam.translation);
    t.means.copy_from_slice(&world.to_array());
    t
}

#[test]
fn points_at_the_near_plane() {
    let cam = camera();
    let base = healthy(1);
    let base_render = render(&base, &cam);
    let near = NEAR_PLANE;
    for (z, expect) in [
        (near * (1.0 + 1e-6), Expect::Finite),
        (near * 1.01, Expect::Finite),
        (0.02, Expect::Finite),
        (0.1, Expect::Finite),
        (near, Expect::Culled),
        (near * (1.0 - 1e-6), Expect::Culled),
        (DENORMAL, Expect::Culled),
        (0.0, Expect::Culled),
        (-0.0, Expect::Culled),
        (-0.5, Expect::Culled),
    ] {
        for (x, y) in [
            (0.0, 0.0),
            (1e-3, -2e-3),
            (0.05, 0.0),
            (3.0, 1.0),
            (-1e4, 0.0),
        ] {
            let t = at_camera_point(&cam, Vec3::new(x, y, z));
            check(
                &format!("camera-space ({x}, {y}, {z:e})"),
                &base,
                &base_render,
                &t,
                expect,
            );
        }
    }
    // The camera centre itself, and a tiny Gaussian right in front of it.
    let mut t = at_camera_point(&cam, Vec3::ZERO);
    check(
        "at the camera centre",
        &base,
        &base_render,
        &t,
        Expect::Culled,
    );
    t = at_camera_point(&cam, Vec3::new(0.0, 0.0, near * 1.5));
    t.log_scales.fill(-20.0);
    check(
        "tiny, at the near plane",
        &base,
        &base_render,
        &t,
        Expect::Finite,
    );
}

#[test]
fn a_whole_scene_of_poison_renders_the_background() {
    let cam = camera();
    let bg = Vec3::new(0.2, 0.5, 0.9);
    for value in [NAN, INF, -INF] {
        for field in 0..5 {
            let mut g = healthy(1);
            match field {
                0 => g.means.fill(value),
                1 => g.log_scales.iter_mut().for_each(|s| *s = value.abs()),
                2 => g
                    .opacity_logits
                    .fill(if value.is_nan() { value } else { -INF }),
                3 => g.sh.fill(value),
                _ => {
                    g.means.fill(value);
                    g.quats.fill(value);
                    g.log_scales.fill(value);
                    g.opacity_logits.fill(value);
                    g.sh.fill(value);
                }
            }
            let out = render(&g, &cam);
            for px in out.image.chunks_exact(3) {
                assert_eq!(px, bg.to_array(), "{value} in field {field}");
            }
            assert!(out.alpha.iter().all(|&a| a == 0.0));
            for (name, v) in grad_fields(&out.grads) {
                assert!(
                    v.iter().all(|&x| x == 0.0),
                    "{value} in field {field}: {name}"
                );
            }
        }
    }
}

#[test]
fn empty_scene_and_degenerate_images() {
    // No Gaussians at all, and 1x1 / 1xN images: nothing to composite, nothing panics.
    for (w, h) in [(1u32, 1u32), (1, 40), (40, 1), (16, 16), (17, 17)] {
        let mut cam = camera();
        cam.width = w;
        cam.height = h;
        cam.cx = 0.5 * w as f32;
        cam.cy = 0.5 * h as f32;
        let g = Gaussians::new(0);
        let mut r = Rasterizer::new();
        r.forward(&g, &cam, Vec3::ONE);
        assert!(r.rendered.image.iter().all(|&v| v == 1.0));
        let mut grads = Gradients::zeros_like(&g);
        let n = cam.pixel_count();
        r.backward(&g, &vec![1.0; 3 * n], &vec![1.0; n], &mut grads);
        // And the healthy scene on the same image.
        let g = healthy(0);
        r.forward(&g, &cam, Vec3::ONE);
        assert!(r.rendered.image.iter().all(|v| v.is_finite()));
        let mut grads = Gradients::zeros_like(&g);
        r.backward(&g, &vec![1.0; 3 * n], &vec![1.0; n], &mut grads);
        assert!(grads.means.iter().all(|v| v.is_finite()));
    }
}
