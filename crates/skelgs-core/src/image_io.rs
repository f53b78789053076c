//! 8-bit PNG output of rendered float images, written atomically; and what the PNG
//! readers (dataset frames, `skelgs prepare`'s inputs) check beyond the `image` crate.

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

/// The PNG chunks that the png decoder keeps in memory, and counts against its allocation
/// limit, though they hold no pixels: text, the ICC profile and Exif.
const PNG_METADATA_CHUNKS: [&[u8; 4]; 5] = [b"tEXt", b"zTXt", b"iTXt", b"iCCP", b"eXIf"];

/// Walks the chunks of PNG `bytes`: `(type, data length)` of each, in order, up to the
/// first one that does not fit (the decoder reports a malformed file itself).
fn png_chunks(bytes: &[u8]) -> impl Iterator<Item = ([u8; 4], u64)> + '_ {
    const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
    let mut at = if bytes.starts_with(SIGNATURE) {
        SIGNATURE.len()
    } else {
        bytes.len()
    };
    std::iter::from_fn(move || {
        let head = bytes.get(at..at + 8)?;
        let len = u32::from_be_bytes(head[..4].try_into().expect("4 bytes")) as usize;
        let kind: [u8; 4] = head[4..8].try_into().expect("4 bytes");
        at = at.checked_add(12 + len).filter(|&end| end <= bytes.len())?;
        Some((kind, len as u64))
    })
}

/// The `image` crate's limits for decoding PNG `bytes` whose pixels (with conversions)
/// take at most `pixel_bytes`.
///
/// The png decoder counts the metadata chunks it keeps (text, ICC profile, Exif) against
/// the same budget as the pixels, so with a budget sized for the pixels alone a valid
/// file with a large tEXt chunk is refused ("Memory limit exceeded"). The budget is
/// therefore raised by what those chunks hold (three times: the decoder buffers a chunk
/// while growing it, then copies it), which the file, already in memory, bounds, and by
/// [`crate::limits::MAX_PNG_ICC_PROFILE_BYTES`] for a compressed ICC profile. The pixel
/// allocation stays bounded by the caller's check of the header's size.
pub fn png_limits(bytes: &[u8], pixel_bytes: u64) -> image::Limits {
    let mut metadata = 0u64;
    let mut icc = false;
    for (kind, len) in png_chunks(bytes) {
        if PNG_METADATA_CHUNKS.contains(&&kind) {
            metadata += len;
            icc |= &kind == b"iCCP";
        }
    }
    let icc_room = if icc {
        crate::limits::MAX_PNG_ICC_PROFILE_BYTES
    } else {
        0
    };
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(pixel_bytes.saturating_add(3 * metadata + icc_room));
    limits
}

/// Refuses a palette PNG whose pixels index past its palette (PLTE): the png decoder
/// shows such pixels as opaque black without a word, which would silently become part
/// of a frame or its mask. `bytes` must have decoded already (its size checked), so
/// only the palette is in question; the indices are read only when the palette is
/// shorter than the bit depth can index. The message names the first such pixel.
pub fn check_png_palette(bytes: &[u8]) -> std::result::Result<(), String> {
    let mut decoder =
        png::Decoder::new_with_limits(Cursor::new(bytes), png::Limits { bytes: usize::MAX });
    decoder.set_ignore_text_chunk(true);
    decoder.set_ignore_iccp_chunk(true);
    decoder.set_transformations(png::Transformations::IDENTITY);
    let unreadable = |e: png::DecodingError| format!("not a readable PNG: {e}");
    let mut reader = decoder.read_info().map_err(unreadable)?;
    let info = reader.info();
    if info.color_type != png::ColorType::Indexed {
        return Ok(());
    }
    let entries = info.palette.as_ref().map_or(0, |p| p.len() / 3);
    let depth = info.bit_depth as usize;
    if entries >= 1 << depth {
        return Ok(());
    }
    let width = info.width as usize;
    let (Some(size), Some(line)) = (
        reader.output_buffer_size(),
        reader.output_line_size(info.width),
    ) else {
        return Err("not a readable PNG: its size does not fit in memory".into());
    };
    let mut indices = vec![0u8; size];
    reader.next_frame(&mut indices).map_err(unreadable)?;
    for (y, row) in indices.chunks_exact(line.max(1)).enumerate() {
        for x in 0..width {
            // Samples are packed from the high bits of each byte (PNG, 11.2.2).
            let bit = x * depth;
            let index = (row[bit / 8] >> (8 - depth - bit % 8)) as usize & ((1 << depth) - 1);
            if index >= entries {
                return Err(format!(
                    "pixel ({x}, {y}) has palette index {index}, but the palette (PLTE) has \
                     {entries} entries: the PNG is malformed (rejected rather than shown as black)"
                ));
            }
        }
    }
    Ok(())
}
