//! One square crop for the whole clip: around the box of every frame's mask together
//! (so the object's motion inside the frame is kept), with a border, then resized.

use image::RgbaImage;

use crate::mask::Mask;

/// A square window in frame pixels (it may reach outside the frame: outside is
/// transparent).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Crop {
    pub left: i64,
    pub top: i64,
    pub side: i64,
}

/// The share of the output the object's box leaves free on each side by default, as
/// the single-image-to-3D peers prepare their inputs (the object spans 60 % of the
/// frame, so generated side views keep it inside).
pub const DEFAULT_BORDER: f32 = 0.2;

/// The largest border: at 0.45 the object's box spans a tenth of the output; at 0.5 it
/// would span none of it.
pub const MAX_BORDER: f32 = 0.45;

/// Why `border` (the share of the output left free on each side of the object's box)
/// cannot be used: it must be a number in `[0, MAX_BORDER]`. NaN would make an empty
/// crop (every frame transparent), and a value outside the range was clamped silently.
pub fn check_border(border: f32) -> Result<(), String> {
    if (0.0..=MAX_BORDER).contains(&border) {
        Ok(())
    } else {
        Err(format!(
            "--border {} is outside [0, {MAX_BORDER}]: it is the share of the output \
             left free on each side of the object's box ({DEFAULT_BORDER} by default)",
            crate::number_text(border)
        ))
    }
}

impl Crop {
    /// The crop around the masks' box over the whole clip (mask > 0.5), squared, with
    /// `border` of the side free on each side; `None` when every mask is empty. `border`
    /// is one [`check_border`] accepts (another is clamped into its range).
    pub fn around(masks: &[Mask], border: f32) -> Option<Crop> {
        let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0u32, 0u32);
        for m in masks {
            for (i, &v) in m.data.iter().enumerate() {
                if v > 0.5 {
                    let (x, y) = (i as u32 % m.width, i as u32 / m.width);
                    (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
                }
            }
        }
        if x0 > x1 {
            return None;
        }
        let border = if border.is_nan() {
            DEFAULT_BORDER
        } else {
            border.clamp(0.0, MAX_BORDER)
        };
        let side = ((x1 - x0 + 1).max(y1 - y0 + 1) as f32 / (1.0 - 2.0 * border)).ceil() as i64;
        let (cx, cy) = ((x0 + x1) as i64 / 2, (y0 + y1) as i64 / 2);
        Some(Crop {
            left: cx - side / 2,
            top: cy - side / 2,
            side,
        })
    }

    /// `frame` with `mask` as its alpha, cropped and resized to `size`².
    ///
    /// The square may be up to ten times the frame's side (at [`MAX_BORDER`]), and
    /// outside the frame it is transparent, so only its part inside the frame is cut
    /// out and resized, into the output pixels that part covers: the memory is that of
    /// the frame, not of the square. When the square lies inside the frame this is the
    /// square resized whole.
    pub fn apply(&self, frame: &RgbaImage, mask: &Mask, size: u32) -> RgbaImage {
        let (w, h) = frame.dimensions();
        let mut out = RgbaImage::new(size, size);
        // The square's part inside the frame, in frame pixels: [x0, x1) × [y0, y1).
        let (x0, x1) = (self.left.max(0), (self.left + self.side).min(w as i64));
        let (y0, y1) = (self.top.max(0), (self.top + self.side).min(h as i64));
        if x0 >= x1 || y0 >= y1 || self.side <= 0 || size == 0 {
            return out;
        }
        // The output pixels it covers, rounded outwards.
        let scale = size as f64 / self.side as f64;
        let span = |a: i64, b: i64, origin: i64| {
            let lo = (((a - origin) as f64 * scale).floor() as i64).clamp(0, size as i64 - 1);
            let hi = (((b - origin) as f64 * scale).ceil() as i64).clamp(lo + 1, size as i64);
            (lo as u32, (hi - lo) as u32)
        };
        let (ox, ow) = span(x0, x1, self.left);
        let (oy, oh) = span(y0, y1, self.top);
        let part = RgbaImage::from_fn((x1 - x0) as u32, (y1 - y0) as u32, |x, y| {
            let (sx, sy) = (x0 as u32 + x, y0 as u32 + y);
            let mut p = *frame.get_pixel(sx, sy);
            p[3] = (mask.data[(sy * w + sx) as usize] * 255.0).round() as u8;
            p
        });
        let resized = if (part.width(), part.height()) == (ow, oh) {
            part
        } else {
            image::imageops::resize(&part, ow, oh, image::imageops::FilterType::CatmullRom)
        };
        image::imageops::replace(&mut out, &resized, ox as i64, oy as i64);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame_and_mask(w: u32, h: u32) -> (RgbaImage, Mask) {
        let frame = RgbaImage::from_fn(w, h, |x, y| image::Rgba([x as u8, y as u8, 7, 255]));
        let data = (0..w * h)
            .map(|i| {
                if i % w >= w / 4 && i / w >= h / 4 {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        (
            frame,
            Mask {
                width: w,
                height: h,
                data,
            },
        )
    }

    #[test]
    fn a_square_inside_the_frame_is_the_square_resized() {
        let (frame, mask) = frame_and_mask(40, 40);
        let crop = Crop {
            left: 4,
            top: 6,
            side: 30,
        };
        let square = RgbaImage::from_fn(30, 30, |x, y| {
            let (sx, sy) = (4 + x, 6 + y);
            let mut p = *frame.get_pixel(sx, sy);
            p[3] = (mask.data[(sy * 40 + sx) as usize] * 255.0).round() as u8;
            p
        });
        let expected =
            image::imageops::resize(&square, 16, 16, image::imageops::FilterType::CatmullRom);
        assert_eq!(crop.apply(&frame, &mask, 16), expected);
    }

    #[test]
    fn a_square_far_larger_than_the_frame_keeps_the_frame_in_its_place() {
        // The widest border on a frame filled by its object: the square is ten frames
        // wide, the frame lands in the middle tenth of the output.
        let (frame, mask) = frame_and_mask(20, 20);
        let full = Mask {
            data: vec![1.0; 400],
            ..mask
        };
        let crop = Crop::around(std::slice::from_ref(&full), MAX_BORDER).unwrap();
        assert_eq!(crop.side, 200);
        let out = crop.apply(&frame, &full, 100);
        let opaque: Vec<(u32, u32)> = out
            .enumerate_pixels()
            .filter(|p| p.2[3] > 0)
            .map(|p| (p.0, p.1))
            .collect();
        let (xs, ys): (Vec<u32>, Vec<u32>) = opaque.iter().copied().unzip();
        assert_eq!(
            (xs.iter().min(), xs.iter().max()),
            (Some(&45), Some(&55)),
            "{opaque:?}"
        );
        assert_eq!((ys.iter().min(), ys.iter().max()), (Some(&45), Some(&55)));
        // A square entirely outside the frame is all transparent.
        let away = Crop {
            left: 100,
            top: 0,
            side: 10,
        };
        assert!(away.apply(&frame, &full, 8).pixels().all(|p| p[3] == 0));
    }

    #[test]
    fn border_outside_its_range_is_refused() {
        for b in [0.0, DEFAULT_BORDER, MAX_BORDER] {
            check_border(b).unwrap();
        }
        for b in [f32::NAN, -1.0, 0.46, 100.0, f32::INFINITY] {
            let e = check_border(b).unwrap_err();
            assert!(
                e.contains(&format!("--border {}", crate::number_text(b)))
                    && e.contains("[0, 0.45]"),
                "{e}"
            );
        }
    }
}
