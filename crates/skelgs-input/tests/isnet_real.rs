//! ISNet on real footage: frames of the two real clips in `testdata/real/` composited
//! over generated cluttered backgrounds, segmented with the medium model of the user's
//! `@imgly/background-removal-data` (never part of this repository), and scored
//! against the clips' true alpha.
//!
//! The package is found at `$SKELGS_ISNET` (the package folder, its `dist/`, or an
//! assembled `.onnx`). CI installs it with npm and sets the variable; under CI a
//! missing package fails the test, elsewhere it is skipped with a message.

use std::path::{Path, PathBuf};

use image::RgbaImage;
use skelgs_input::isnet::Isnet;
use skelgs_input::mask::{self, Cleanup, Mask};

fn testdata(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../testdata")
        .join(rel)
}

fn model() -> Option<PathBuf> {
    match std::env::var_os("SKELGS_ISNET") {
        Some(p) => Some(PathBuf::from(p)),
        None if std::env::var_os("CI").is_some() => {
            panic!("SKELGS_ISNET is not set: CI must install @imgly/background-removal-data (see .ci/run)")
        }
        None => {
            eprintln!("skipped: set SKELGS_ISNET to an @imgly/background-removal-data folder");
            None
        }
    }
}

/// A cluttered natural-looking background: fractal value noise (five octaves, from a
/// few blobs across the frame down to 8-pixel texture) through a palette of foliage,
/// earth and stone colours, with a second noise field shifting the hue and pixel
/// noise on top (xorshift, seeded per clip). Texture at every scale, but no shape that
/// is itself a salient object.
fn clutter(w: u32, h: u32, seed: u64) -> RgbaImage {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f32 / (1u64 << 53) as f32
    };
    let mut field = |octaves: &[u32]| -> Vec<f32> {
        let mut out = vec![0f32; (w * h) as usize];
        let mut amplitude = 1.0;
        for &cells in octaves {
            let lattice: Vec<f32> = (0..(cells + 1) * (cells + 1)).map(|_| next()).collect();
            for y in 0..h {
                for x in 0..w {
                    let (u, v) = (
                        x as f32 / w as f32 * cells as f32,
                        y as f32 / h as f32 * cells as f32,
                    );
                    let (i, j) = ((u as u32).min(cells - 1), (v as u32).min(cells - 1));
                    let (fu, fv) = (u - i as f32, v - j as f32);
                    let (fu, fv) = (fu * fu * (3.0 - 2.0 * fu), fv * fv * (3.0 - 2.0 * fv));
                    let at = |a: u32, b: u32| lattice[(b * (cells + 1) + a) as usize];
                    let top = at(i, j) + (at(i + 1, j) - at(i, j)) * fu;
                    let bottom = at(i, j + 1) + (at(i + 1, j + 1) - at(i, j + 1)) * fu;
                    out[(y * w + x) as usize] += amplitude * (top + (bottom - top) * fv);
                }
            }
            amplitude *= 0.55;
        }
        let (lo, hi) = out
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        out.iter().map(|v| (v - lo) / (hi - lo).max(1e-6)).collect()
    };
    let tone = field(&[3, 6, 12, 24, 64]);
    let hue = field(&[2, 5]);
    let palette = [
        [46.0, 74.0, 38.0],
        [92.0, 120.0, 60.0],
        [120.0, 96.0, 66.0],
        [160.0, 150.0, 130.0],
        [70.0, 60.0, 52.0],
        [180.0, 170.0, 110.0],
    ];
    let mut img = RgbaImage::new(w, h);
    for (i, p) in img.pixels_mut().enumerate() {
        let t = (tone[i] * 0.6 + hue[i] * 0.4) * (palette.len() - 1) as f32;
        let k = (t as usize).min(palette.len() - 2);
        let f = t - k as f32;
        let shade = 0.6 + 0.8 * tone[i];
        for c in 0..3 {
            let v =
                (palette[k][c] * (1.0 - f) + palette[k + 1][c] * f) * shade + (next() - 0.5) * 16.0;
            p[c] = v.clamp(0.0, 255.0) as u8;
        }
        p[3] = 255;
    }
    img
}

fn over(frame: &RgbaImage, background: &RgbaImage) -> RgbaImage {
    let mut out = background.clone();
    for (o, f) in out.pixels_mut().zip(frame.pixels()) {
        let a = f[3] as f32 / 255.0;
        for c in 0..3 {
            o[c] = (f[c] as f32 * a + o[c] as f32 * (1.0 - a)).round() as u8;
        }
    }
    out
}

#[test]
fn isnet_segments_the_real_clips_over_clutter() {
    let Some(path) = model() else { return };
    let net = Isnet::load(&path).unwrap();
    for (k, clip) in ["pecking_blue_jay", "blooming_rose"].iter().enumerate() {
        let mut truths = Vec::new();
        let mut probabilities = Vec::new();
        for frame in ["0.png", "1.png", "2.png"] {
            let file = testdata(&format!("real/{clip}/{frame}"));
            let rgba = image::open(&file)
                .unwrap_or_else(|e| panic!("{}: {e}", file.display()))
                .to_rgba8();
            let background = clutter(rgba.width(), rgba.height(), 17 + k as u64);
            let start = std::time::Instant::now();
            let composite = over(&rgba, &background);
            let prob = net.probability(&composite).unwrap();
            probabilities.push(prob);
            eprintln!(
                "{clip}/{frame}: ISNet {:.2} s",
                start.elapsed().as_secs_f32()
            );
            truths.push(Mask::from_alpha(&rgba).binary(0.5));
        }
        let masks = mask::clean_clip(&probabilities, Cleanup::default());
        let ious: Vec<f32> = masks
            .iter()
            .zip(&truths)
            .map(|(m, t)| m.binary(0.5).iou(t))
            .collect();
        let mean = ious.iter().sum::<f32>() / ious.len() as f32;
        eprintln!("{clip}: IoU per frame {ious:?}, mean {mean:.4}");
        assert!(
            mean >= 0.97,
            "{clip}: mean IoU {mean} below 0.97 ({ious:?})"
        );
    }
}
