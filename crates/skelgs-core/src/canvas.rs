//! An 8-bit RGB canvas for the pictures the tools write (contact sheets, overlays): blit
//! images, fill rectangles, and label them with an 8×8 bitmap font.

use std::path::Path;

use crate::error::Result;
use crate::{image_io, io};

/// Height of one line of text at scale 1, in pixels.
pub const GLYPH: u32 = 8;

/// An RGB image, row-major `[H, W, 3]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Canvas {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

impl Canvas {
    pub fn new(width: u32, height: u32, colour: [u8; 3]) -> Canvas {
        let pixels = colour
            .iter()
            .copied()
            .cycle()
            .take(3 * width as usize * height as usize)
            .collect();
        Canvas {
            width,
            height,
            pixels,
        }
    }

    /// Sets one pixel; coordinates outside the canvas are ignored.
    pub fn put(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let i = 3 * (y as usize * self.width as usize + x as usize);
        self.pixels[i..i + 3].copy_from_slice(&colour);
    }

    /// Fills the rectangle `[x, x + w) × [y, y + h)`, clipped to the canvas.
    pub fn fill_rect(&mut self, x: i64, y: i64, w: u32, h: u32, colour: [u8; 3]) {
        for yy in y..y + h as i64 {
            for xx in x..x + w as i64 {
                self.put(xx, yy, colour);
            }
        }
    }

    /// A one-pixel line from `a` to `b` (Bresenham), clipped to the canvas.
    pub fn line(&mut self, a: (i64, i64), b: (i64, i64), colour: [u8; 3]) {
        let (mut x, mut y) = a;
        let (dx, dy) = ((b.0 - x).abs(), -(b.1 - y).abs());
        let (sx, sy) = ((b.0 - x).signum(), (b.1 - y).signum());
        let mut err = dx + dy;
        loop {
            self.put(x, y, colour);
            if (x, y) == b {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// A filled disc of radius `r` pixels centred at `(x, y)`.
    pub fn disc(&mut self, x: i64, y: i64, r: i64, colour: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r {
                    self.put(x + dx, y + dy, colour);
                }
            }
        }
    }

    /// Copies an `[h, w, 3]` RGB8 image with its top-left corner at `(x, y)`.
    pub fn blit(&mut self, x: i64, y: i64, w: u32, h: u32, rgb: &[u8]) {
        assert_eq!(rgb.len(), 3 * w as usize * h as usize, "blit size mismatch");
        for (row, line) in rgb.chunks_exact(3 * w as usize).enumerate() {
            for (col, px) in line.chunks_exact(3).enumerate() {
                self.put(x + col as i64, y + row as i64, [px[0], px[1], px[2]]);
            }
        }
    }

    /// Width in pixels of `text` at `scale` (printable ASCII; anything else is a box).
    pub fn text_width(text: &str, scale: u32) -> u32 {
        text.chars().count() as u32 * GLYPH * scale
    }

    /// Draws `text` with its top-left corner at `(x, y)`, each font pixel `scale` wide.
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: u32, colour: [u8; 3]) {
        let s = scale as i64;
        for (k, ch) in text.chars().enumerate() {
            let glyph = glyph(ch);
            let x0 = x + k as i64 * GLYPH as i64 * s;
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.fill_rect(x0 + col * s, y + row as i64 * s, scale, scale, colour);
                    }
                }
            }
        }
    }

    /// Writes the canvas as a PNG, atomically.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        io::write_atomic(
            path,
            &image_io::encode_png_rgb8(self.width, self.height, &self.pixels)?,
        )
    }
}

/// The 8×8 bitmap of a character: row bytes, least significant bit leftmost.
fn glyph(ch: char) -> [u8; 8] {
    const BOX: [u8; 8] = [0xFF, 0x81, 0x81, 0x81, 0x81, 0x81, 0x81, 0xFF];
    match ch as u32 {
        c @ 0x20..=0x7E => font8x8::legacy::BASIC_LEGACY[c as usize],
        _ => BOX,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_marks_pixels_only_inside_its_box() {
        let mut c = Canvas::new(40, 12, [0, 0, 0]);
        c.text(2, 2, "A1", 1, [255, 255, 255]);
        let lit: Vec<(u32, u32)> = (0..12)
            .flat_map(|y| (0..40).map(move |x| (x, y)))
            .filter(|&(x, y)| c.pixels[3 * (y * 40 + x) as usize] == 255)
            .collect();
        assert!(lit.len() > 10, "glyphs draw pixels");
        assert!(lit
            .iter()
            .all(|&(x, y)| (2..2 + 16).contains(&x) && (2..10).contains(&y)));
        assert_eq!(Canvas::text_width("A1", 2), 32);
    }

    #[test]
    fn lines_join_their_end_points() {
        let mut c = Canvas::new(10, 10, [0, 0, 0]);
        c.line((1, 1), (8, 4), [255, 0, 0]);
        let lit = c.pixels.chunks(3).filter(|p| p[0] == 255).count();
        assert_eq!(lit, 8, "one pixel per column of the steeper axis");
        assert_eq!(c.pixels[3 * (10 + 1)], 255);
        assert_eq!(c.pixels[3 * (4 * 10 + 8)], 255);
    }

    #[test]
    fn blit_clips_at_the_border() {
        let mut c = Canvas::new(4, 4, [0, 0, 0]);
        c.blit(3, 3, 2, 2, &[9; 12]);
        assert_eq!(&c.pixels[3 * 15..3 * 16], &[9, 9, 9]);
        assert_eq!(c.pixels.iter().filter(|&&v| v == 9).count(), 3);
    }
}
