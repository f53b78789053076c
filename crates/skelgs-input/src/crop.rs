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

impl Crop {
    /// The crop around the masks' box over the whole clip (mask > 0.5), squared, with
    /// `border` of the side free on each side; `None` when every mask is empty.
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
        let border = border.clamp(0.0, 0.45);
        let side = ((x1 - x0 + 1).max(y1 - y0 + 1) as f32 / (1.0 - 2.0 * border)).ceil() as i64;
        let (cx, cy) = ((x0 + x1) as i64 / 2, (y0 + y1) as i64 / 2);
        Some(Crop {
            left: cx - side / 2,
            top: cy - side / 2,
            side,
        })
    }

    /// `frame` with `mask` as its alpha, cropped and resized to `size`².
    pub fn apply(&self, frame: &RgbaImage, mask: &Mask, size: u32) -> RgbaImage {
        let (w, h) = frame.dimensions();
        let mut square = RgbaImage::new(self.side as u32, self.side as u32);
        for (x, y, px) in square.enumerate_pixels_mut() {
            let (sx, sy) = (self.left + x as i64, self.top + y as i64);
            if sx >= 0 && sy >= 0 && (sx as u32) < w && (sy as u32) < h {
                let mut p = *frame.get_pixel(sx as u32, sy as u32);
                p[3] = (mask.data[(sy as u32 * w + sx as u32) as usize] * 255.0).round() as u8;
                *px = p;
            }
        }
        image::imageops::resize(&square, size, size, image::imageops::FilterType::CatmullRom)
    }
}
