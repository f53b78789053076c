//! The rasterizer against the oracle fixtures in `testdata/raster/` (gsplat's
//! reference maths in float64 plus a dense compositor; see that folder's README).
//!
//! Tolerances (from the issue): image and alpha max abs error ≤ 1e-4 outside the
//! fixture's near-threshold pixels; means2d, conics and depths relative error ≤ 1e-4;
//! every gradient tensor relative L2 error ≤ 1e-3 asked, 1e-4 asserted (reached: ≤ 1.4e-5).

use std::path::{Path, PathBuf};

use glam::Vec3;
use safetensors::SafeTensors;
use skelgs_core::{ply, Camera};
use skelgs_render::{Gradients, Rasterizer};

/// A case folder of the repository's `testdata/raster/`; panics, naming the path, when it
/// is missing.
fn case_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .expect("crates/<name> is two levels below the repository root")
        .join("testdata/raster")
        .join(name);
    assert!(
        dir.is_dir(),
        "the rasterizer test fixture {} is missing (it is part of the repository)",
        dir.display()
    );
    dir
}

fn tensor(st: &SafeTensors, name: &str) -> Vec<f32> {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    match t.dtype() {
        safetensors::Dtype::F32 => t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        safetensors::Dtype::I32 => t
            .data()
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32)
            .collect(),
        other => panic!("{name}: unexpected dtype {other:?}"),
    }
}

/// ‖a − b‖ / ‖b‖ (or ‖a‖ when b is zero).
fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt();
    if den == 0.0 {
        num
    } else {
        num / den
    }
}

fn check_case(dir: &Path) {
    let name = dir.file_name().unwrap().to_string_lossy().to_string();
    let case: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("case.json")).unwrap()).unwrap();
    let bg: Vec<f32> = case["background"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    let bg = Vec3::new(bg[0], bg[1], bg[2]);
    let g = ply::read_ply(&dir.join("gaussians.ply")).unwrap();
    let cam = Camera::load(&dir.join("camera.json")).unwrap();
    let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let n = g.len();

    let mut r = Rasterizer::new();
    r.forward(&g, &cam, bg);

    // Image and alpha outside near-threshold pixels.
    let near = tensor(&st, "near_threshold");
    let (image, alpha) = (tensor(&st, "image"), tensor(&st, "alpha"));
    let (mut err_img, mut err_alpha) = (0.0f32, 0.0f32);
    for (p, &flag) in near.iter().enumerate() {
        if flag != 0.0 {
            continue;
        }
        for c in 0..3 {
            err_img = err_img.max((r.rendered.image[3 * p + c] - image[3 * p + c]).abs());
        }
        err_alpha = err_alpha.max((r.rendered.alpha[p] - alpha[p]).abs());
    }

    // Projection of every Gaussian that the oracle keeps.
    let (means2d, conics, depths, radii) = (
        tensor(&st, "means2d"),
        tensor(&st, "conics"),
        tensor(&st, "depths"),
        tensor(&st, "radii"),
    );
    let proj = &r.projected;
    let (mut err_mean, mut err_conic, mut err_depth, mut radii_off) =
        (0.0f32, 0.0f32, 0.0f32, 0usize);
    for i in 0..n {
        err_depth = err_depth.max((proj.depths[i] - depths[i]).abs() / depths[i].abs().max(1e-6));
        let kept = radii[2 * i] > 0.0 || radii[2 * i + 1] > 0.0;
        let ours = proj.radii[2 * i] > 0 || proj.radii[2 * i + 1] > 0;
        assert_eq!(kept, ours, "{name}: Gaussian {i} culled differently");
        for a in 0..2 {
            radii_off += (proj.radii[2 * i + a] as f32 != radii[2 * i + a]) as usize;
        }
        if !kept {
            continue;
        }
        for a in 0..2 {
            let e = means2d[2 * i + a];
            err_mean = err_mean.max((proj.means2d[2 * i + a] - e).abs() / e.abs().max(1.0));
        }
        let scale = conics[3 * i..3 * i + 3]
            .iter()
            .fold(0.0f32, |m, v| m.max(v.abs()));
        for a in 0..3 {
            err_conic = err_conic.max((proj.conics[3 * i + a] - conics[3 * i + a]).abs() / scale);
        }
    }

    // Gradients of sum(image * w_image) + sum(alpha * w_alpha).
    let mut grads = Gradients::zeros_like(&g);
    r.backward(
        &g,
        &tensor(&st, "w_image"),
        &tensor(&st, "w_alpha"),
        &mut grads,
    );
    let errs = [
        ("means", rel_l2(&grads.means, &tensor(&st, "grad_means"))),
        ("quats", rel_l2(&grads.quats, &tensor(&st, "grad_quats"))),
        (
            "log_scales",
            rel_l2(&grads.log_scales, &tensor(&st, "grad_log_scales")),
        ),
        (
            "opacity_logits",
            rel_l2(&grads.opacity_logits, &tensor(&st, "grad_opacity_logits")),
        ),
        ("sh", rel_l2(&grads.sh, &tensor(&st, "grad_sh"))),
    ];
    println!(
        "{name}: image {err_img:.1e} alpha {err_alpha:.1e} means2d {err_mean:.1e} conics {err_conic:.1e} \
         depths {err_depth:.1e} radii-off {radii_off} | grads {}",
        errs.iter().map(|(k, e)| format!("{k} {e:.1e}")).collect::<Vec<_>>().join(" ")
    );
    assert!(err_img <= 1e-4, "{name}: image error {err_img}");
    assert!(err_alpha <= 1e-4, "{name}: alpha error {err_alpha}");
    assert!(
        err_mean <= 1e-4 && err_conic <= 1e-4 && err_depth <= 1e-4,
        "{name}: projection"
    );
    for (k, e) in errs {
        assert!(e <= 1e-4, "{name}: grad_{k} relative L2 error {e:.2e}");
    }
}

macro_rules! fixture_tests {
    ($($case:ident),*) => {$(
        #[test]
        fn $case() {
            check_case(&case_dir(stringify!($case)));
        }
    )*};
}

fixture_tests!(
    single,
    overlap8,
    random200_sh1,
    random400_sh3,
    culling,
    saturate,
    donut128
);
