//! 8-bit PNG output of rendered float images, written atomically.

use std::io::Cursor;
use std::path::Path;

use crate::error::{CoreError, Result};
use crate::io;

/// Float in [0, 1] to an 8-bit value, rounding to nearest.
pub fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// Encodes an `[H,W,3]` RGB image (plus an optional `[H,W]` alpha) as PNG bytes.
pub fn encode_png(width: u32, height: u32, rgb: &[f32], alpha: Option<&[f32]>) -> Result<Vec<u8>> {
    let n = width as usize * height as usize;
    assert_eq!(
        rgb.len(),
        3 * n,
        "RGB buffer does not match {width}x{height}"
    );
    match alpha {
        None => {
            let bytes: Vec<u8> = rgb.iter().map(|&v| to_u8(v)).collect();
            encode(image::RgbImage::from_raw(width, height, bytes).expect("size checked"))
        }
        Some(a) => {
            assert_eq!(a.len(), n, "alpha buffer does not match {width}x{height}");
            let mut bytes = Vec::with_capacity(4 * n);
            for (c, &al) in rgb.chunks_exact(3).zip(a) {
                bytes.extend(c.iter().map(|&v| to_u8(v)));
                bytes.push(to_u8(al));
            }
            encode_png_rgba8(width, height, &bytes)
        }
    }
}

/// Encodes straight 8-bit RGBA (`[H,W,4]`) as PNG bytes.
pub fn encode_png_rgba8(width: u32, height: u32, rgba: &[u8]) -> Result<Vec<u8>> {
    assert_eq!(
        rgba.len(),
        4 * width as usize * height as usize,
        "RGBA buffer does not match {width}x{height}"
    );
    encode(image::RgbaImage::from_raw(width, height, rgba.to_vec()).expect("size checked"))
}

/// Encodes 8-bit RGB (`[H,W,3]`) as PNG bytes.
pub fn encode_png_rgb8(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>> {
    assert_eq!(
        rgb.len(),
        3 * width as usize * height as usize,
        "RGB buffer does not match {width}x{height}"
    );
    encode(image::RgbImage::from_raw(width, height, rgb.to_vec()).expect("size checked"))
}

fn encode<P, C>(img: image::ImageBuffer<P, C>) -> Result<Vec<u8>>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(|e| CoreError::Image {
            path: "<memory>".into(),
            message: e.to_string(),
        })?;
    Ok(out)
}

/// Writes an RGB (or RGBA when `alpha` is given) PNG atomically.
pub fn save_png(
    path: &Path,
    width: u32,
    height: u32,
    rgb: &[f32],
    alpha: Option<&[f32]>,
) -> Result<()> {
    io::write_atomic(path, &encode_png(width, height, rgb, alpha)?)
}
