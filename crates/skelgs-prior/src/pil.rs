//! Pillow's bicubic resize, reproduced exactly: CLIP's image processor resizes 8-bit
//! images with it, and the Consistent4D FVD evaluation resizes float planes with it,
//! so a metric matches the reference only if the resized pixels do.
//!
//! The kernel is the cubic with a = −0.5; a pass maps `in` pixels to `out` with
//! `scale = in/out`, support `2 · max(scale, 1)` input pixels, weights normalised to
//! sum 1; the horizontal pass runs first. For 8 bits the weights are rounded to 22-bit
//! fixed point and each pass rounds to 8 bits (accumulating from 2²¹, shifting by 22,
//! clamping); for floats ('F' images) each pass sums in f64 and stores f32.

const PRECISION_BITS: u32 = 22;

fn cubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Normalised taps of each output pixel: (first input pixel, weights).
fn taps(input: usize, output: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = input as f64 / output as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    (0..output)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            // C's (int) truncates toward zero.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(input as i64) as usize;
            let w: Vec<f64> = (lo..hi)
                .map(|x| cubic((x as f64 - center + 0.5) / filterscale))
                .collect();
            let sum: f64 = w.iter().sum();
            (
                lo,
                w.iter()
                    .map(|&v| if sum != 0.0 { v / sum } else { v })
                    .collect(),
            )
        })
        .collect()
}

/// The taps in 22-bit fixed point, rounded half away from zero as Pillow does.
fn fixed_taps(input: usize, output: usize) -> Vec<(usize, Vec<i32>)> {
    let one = (1u64 << PRECISION_BITS) as f64;
    taps(input, output)
        .into_iter()
        .map(|(lo, w)| {
            let fixed = w
                .iter()
                .map(|&v| (v * one + if v < 0.0 { -0.5 } else { 0.5 }) as i32)
                .collect();
            (lo, fixed)
        })
        .collect()
}

/// Resizes a single-channel float image (Pillow mode 'F') from `w × h` to `ow × oh`.
pub fn resize_bicubic_f32(src: &[f32], w: usize, h: usize, ow: usize, oh: usize) -> Vec<f32> {
    assert_eq!(src.len(), w * h, "image size");
    let horizontal = if ow == w {
        src.to_vec()
    } else {
        let t = taps(w, ow);
        let mut out = vec![0f32; ow * h];
        for y in 0..h {
            let row = &src[y * w..(y + 1) * w];
            for (x, (lo, k)) in t.iter().enumerate() {
                let acc: f64 = k
                    .iter()
                    .enumerate()
                    .map(|(j, &kk)| row[lo + j] as f64 * kk)
                    .sum();
                out[y * ow + x] = acc as f32;
            }
        }
        out
    };
    if oh == h {
        return horizontal;
    }
    let t = taps(h, oh);
    let mut out = vec![0f32; ow * oh];
    for (y, (lo, k)) in t.iter().enumerate() {
        for x in 0..ow {
            let acc: f64 = k
                .iter()
                .enumerate()
                .map(|(j, &kk)| horizontal[(lo + j) * ow + x] as f64 * kk)
                .sum();
            out[y * ow + x] = acc as f32;
        }
    }
    out
}

fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes an 8-bit HWC image with `channels` channels from `w × h` to `ow × oh`.
pub fn resize_bicubic_u8(
    src: &[u8],
    w: usize,
    h: usize,
    channels: usize,
    ow: usize,
    oh: usize,
) -> Vec<u8> {
    assert_eq!(src.len(), w * h * channels, "image size");
    let half = 1i64 << (PRECISION_BITS - 1);
    // Horizontal pass (skipped when the width does not change).
    let horizontal = if ow == w {
        src.to_vec()
    } else {
        let t = fixed_taps(w, ow);
        let mut out = vec![0u8; ow * h * channels];
        for y in 0..h {
            for (x, (lo, k)) in t.iter().enumerate() {
                for c in 0..channels {
                    let mut acc = half;
                    for (j, &kk) in k.iter().enumerate() {
                        acc += src[(y * w + lo + j) * channels + c] as i64 * kk as i64;
                    }
                    out[(y * ow + x) * channels + c] = clip8(acc);
                }
            }
        }
        out
    };
    if oh == h {
        return horizontal;
    }
    let t = fixed_taps(h, oh);
    let mut out = vec![0u8; ow * oh * channels];
    for (y, (lo, k)) in t.iter().enumerate() {
        for x in 0..ow {
            for c in 0..channels {
                let mut acc = half;
                for (j, &kk) in k.iter().enumerate() {
                    acc += horizontal[((lo + j) * ow + x) * channels + c] as i64 * kk as i64;
                }
                out[(y * ow + x) * channels + c] = clip8(acc);
            }
        }
    }
    out
}

/// CLIP's image processor settings.
#[derive(Clone, Debug, PartialEq)]
pub struct ClipProcessor {
    pub shortest_edge: usize,
    /// Crop height and width; `None`: no centre crop.
    pub crop: Option<(usize, usize)>,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl ClipProcessor {
    /// OpenAI's CLIP settings (every released CLIP checkpoint uses them).
    pub const OPENAI: ClipProcessor = ClipProcessor {
        shortest_edge: 224,
        crop: Some((224, 224)),
        mean: [0.48145466, 0.4578275, 0.40821073],
        std: [0.26862954, 0.26130258, 0.27577711],
    };

    /// Reads `preprocessor_config.json` (sizes as numbers or as `{shortest_edge}` /
    /// `{height, width}` objects, as transformers writes either).
    pub fn read(path: &std::path::Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("unreadable: {e}"))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format!("not JSON: {e}"))?;
        let bad = |what: &str| format!("{what} is missing or not understood");
        let num = |x: &serde_json::Value| x.as_u64().map(|n| n as usize);
        let shortest_edge = match &v["size"] {
            s if s.is_number() => num(s),
            s => num(&s["shortest_edge"]),
        }
        .ok_or_else(|| bad("size.shortest_edge"))?;
        let crop = if v["do_center_crop"].as_bool().unwrap_or(true) {
            Some(
                match &v["crop_size"] {
                    s if s.is_number() => num(s).map(|n| (n, n)),
                    s => num(&s["height"]).zip(num(&s["width"])),
                }
                .ok_or_else(|| bad("crop_size"))?,
            )
        } else {
            None
        };
        let triple = |key: &str| -> Result<[f32; 3], String> {
            let a = v[key]
                .as_array()
                .filter(|a| a.len() == 3)
                .ok_or_else(|| bad(key))?;
            let mut out = [0f32; 3];
            for (o, x) in out.iter_mut().zip(a) {
                *o = x.as_f64().ok_or_else(|| bad(key))? as f32;
            }
            Ok(out)
        };
        if v["resample"].as_u64().is_some_and(|r| r != 3) {
            return Err("resample is not 3 (bicubic), the only filter CLIP uses".into());
        }
        Ok(Self {
            shortest_edge,
            crop,
            mean: triple("image_mean")?,
            std: triple("image_std")?,
        })
    }

    /// Pixel values `[3, H, W]` (planar) and their width and height, of an 8-bit RGB
    /// image (HWC) of `w × h`, as CLIPImageProcessor (the Pillow one) makes them.
    pub fn pixels(&self, rgb: &[u8], w: usize, h: usize) -> (Vec<f32>, usize, usize) {
        // Resize so the short side is `shortest_edge`, the long one truncated.
        let (short, long) = if w <= h { (w, h) } else { (h, w) };
        let new_long = (self.shortest_edge as f64 * long as f64 / short as f64) as usize;
        let (rw, rh) = if w <= h {
            (self.shortest_edge, new_long)
        } else {
            (new_long, self.shortest_edge)
        };
        let resized = if (rw, rh) == (w, h) {
            rgb.to_vec()
        } else {
            resize_bicubic_u8(rgb, w, h, 3, rw, rh)
        };
        let (ch, cw) = self.crop.unwrap_or((rh, rw));
        // transformers pads where the crop exceeds the image; the crop is centred with
        // the offsets truncated.
        let top = (rh as i64 - ch as i64) / 2;
        let left = (rw as i64 - cw as i64) / 2;
        let mut out = vec![0f32; 3 * ch * cw];
        for y in 0..ch {
            for x in 0..cw {
                let (sy, sx) = (y as i64 + top, x as i64 + left);
                let inside = sy >= 0 && sx >= 0 && (sy as usize) < rh && (sx as usize) < rw;
                for c in 0..3 {
                    let v = if inside {
                        resized[(sy as usize * rw + sx as usize) * 3 + c]
                    } else {
                        0
                    };
                    // rescale in f64 then f32, normalise in f32, as the processor does.
                    let scaled = (v as f64 * (1.0 / 255.0)) as f32;
                    out[c * ch * cw + y * cw + x] = (scaled - self.mean[c]) / self.std[c];
                }
            }
        }
        (out, cw, ch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_size_is_the_identity_and_flat_stays_flat() {
        let img: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_bicubic_u8(&img, 4, 3, 3, 4, 3), img);
        let flat = vec![77u8; 10 * 10 * 3];
        assert!(resize_bicubic_u8(&flat, 10, 10, 3, 7, 7)
            .iter()
            .all(|&v| v == 77));
    }

    /// Bit-exact against Pillow on the fixture's 256² → 224² image.
    #[test]
    fn matches_pillow_on_the_fixture() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .ancestors()
            .nth(2)
            .expect("crates/<name> is two levels below the repository root")
            .join("testdata/zero123/tiny_ashawkey/expected.safetensors");
        let bytes = std::fs::read(&path).unwrap_or_else(|e| {
            panic!(
                "the test fixture {} is missing or unreadable (it is part of the repository): {e}",
                path.display()
            )
        });
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let src = st.tensor("clip_b.image_u8_hwc").unwrap();
        let want = st.tensor("clip_b.resized_u8_hwc").unwrap();
        let got = resize_bicubic_u8(src.data(), 256, 256, 3, 224, 224);
        let diff = got.iter().zip(want.data()).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "{diff} pixels differ from Pillow");
    }
}
