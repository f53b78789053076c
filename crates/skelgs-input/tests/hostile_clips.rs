//! Regression tests of `skelgs prepare`'s inputs from issue 48: a GIF whose logical
//! screen is far larger than its frames (it used to allocate the 16 GiB canvas and
//! abort), frame rates outside the range, and PNG frames of a folder that are valid
//! but were refused (a large tEXt chunk) or malformed but were accepted (palette
//! indices past the palette).

use std::path::Path;

use image::{Delay, Frame, Rgba, RgbaImage};
use skelgs_input::clip::{self, Selection};

/// A 48x48 two-frame GIF whose logical screen says `screen`.
fn gif_with_screen(path: &Path, screen: (u16, u16)) {
    let mut out = Vec::new();
    {
        let mut e = image::codecs::gif::GifEncoder::new(&mut out);
        for k in 0..2u32 {
            let img = RgbaImage::from_fn(48, 48, |x, y| {
                if (16 + k..32 + k).contains(&x) && (16..32).contains(&y) {
                    Rgba([200, 50, 50, 255])
                } else {
                    Rgba([0, 0, 0, 0])
                }
            });
            e.encode_frame(Frame::from_parts(
                img,
                0,
                0,
                Delay::from_numer_denom_ms(100, 1),
            ))
            .unwrap();
        }
    }
    out[6..8].copy_from_slice(&screen.0.to_le_bytes());
    out[8..10].copy_from_slice(&screen.1.to_le_bytes());
    std::fs::write(path, out).unwrap();
}

#[test]
fn gif_logical_screen_above_the_frame_limit_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("screen.gif");
    gif_with_screen(&path, (65535, 65535));
    let e = clip::open(&path, &Selection::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("screen.gif")
            && e.contains("logical screen is 65535x65535")
            && e.contains("MAX_FRAME_PIXELS"),
        "{e}"
    );
    // A screen larger than the frames, within the limit, is a valid GIF.
    gif_with_screen(&path, (64, 50));
    let c = clip::open(&path, &Selection::default()).unwrap();
    assert_eq!(c.frames.len(), 2);
    assert_eq!(c.frames[0].image.dimensions(), (64, 50));
    gif_with_screen(&path, (0, 48));
    let e = clip::open(&path, &Selection::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("screen.gif") && e.contains("no pixels"), "{e}");
}

fn folder_of_frames(dir: &Path, n: u32) {
    std::fs::create_dir_all(dir).unwrap();
    for k in 0..n {
        let img = RgbaImage::from_fn(24, 24, |x, y| {
            if (8 + k..16 + k).contains(&x) && (8..16).contains(&y) {
                Rgba([200, 50, 50, 255])
            } else {
                Rgba([0, 0, 0, 0])
            }
        });
        img.save(dir.join(format!("{k}.png"))).unwrap();
    }
}

#[test]
fn frame_rates_outside_the_range_are_refused_naming_the_option() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("frames");
    folder_of_frames(&dir, 3);
    for (fps, folder_fps) in [
        (None, Some(1e-30)),
        (None, Some(0.0)),
        (None, Some(f32::NAN)),
        (None, Some(1e5)),
        (Some(1e-30), None),
        (Some(f32::INFINITY), None),
    ] {
        let s = Selection {
            fps,
            folder_fps,
            ..Selection::default()
        };
        let e = clip::open(&dir, &s).unwrap_err().to_string();
        let option = if fps.is_some() {
            "--fps"
        } else {
            "--folder-fps"
        };
        let value = match fps.or(folder_fps).unwrap() {
            v if v == 1e-30 => "1e-30".to_string(),
            v if v == 1e5 => "100000".to_string(),
            v => v.to_string(),
        };
        assert!(
            e.contains("frames")
                && e.contains(&format!("{option} {value} is outside [0.001, 10000]")),
            "{e}"
        );
    }
    for folder_fps in [0.001, 16.0, 10000.0] {
        let s = Selection {
            folder_fps: Some(folder_fps),
            ..Selection::default()
        };
        let c = clip::open(&dir, &s).unwrap();
        assert_eq!(c.fps, folder_fps);
    }
    // A rate in range that the selection spreads below the least.
    let s = Selection {
        folder_fps: Some(0.001),
        frames: Some(2),
        ..Selection::default()
    };
    let e = clip::open(&dir, &s).unwrap_err().to_string();
    assert!(e.contains("MIN_FPS"), "{e}");
    let e = clip::open(
        &dir,
        &Selection {
            end: Some(f32::NAN),
            ..Selection::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("--end"), "{e}");
}

/// `bytes` (a PNG) with a tEXt chunk of `len` bytes of text after its header chunk.
fn with_text_chunk(bytes: &[u8], len: usize) -> Vec<u8> {
    let mut data = b"Comment\0".to_vec();
    data.extend(std::iter::repeat_n(b'x', len));
    let mut chunk = (data.len() as u32).to_be_bytes().to_vec();
    let mut body = b"tEXt".to_vec();
    body.extend_from_slice(&data);
    chunk.extend_from_slice(&body);
    chunk.extend_from_slice(&crc32(&body).to_be_bytes());
    // The signature (8) and IHDR (4 + 4 + 13 + 4).
    [&bytes[..33], &chunk[..], &bytes[33..]].concat()
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

#[test]
fn folder_frame_with_a_large_text_chunk_is_read() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("frames");
    folder_of_frames(&dir, 2);
    let f = dir.join("1.png");
    let big = with_text_chunk(&std::fs::read(&f).unwrap(), 8 << 20);
    std::fs::write(&f, big).unwrap();
    let c = clip::open(&dir, &Selection::default()).unwrap();
    assert_eq!(c.frames.len(), 2);
    assert_eq!(c.frames[1].image.get_pixel(9, 9), &Rgba([200, 50, 50, 255]));
}

#[test]
fn folder_frame_indexing_past_its_palette_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("frames");
    folder_of_frames(&dir, 2);
    // A 24x24 palette frame of two entries, one pixel at index 9.
    let mut out = Vec::new();
    {
        let mut e = png::Encoder::new(&mut out, 24, 24);
        e.set_color(png::ColorType::Indexed);
        e.set_depth(png::BitDepth::Eight);
        e.set_palette(vec![0, 0, 0, 200, 50, 50]);
        e.set_trns(vec![0, 255]);
        let mut w = e.write_header().unwrap();
        let mut px = vec![0u8; 24 * 24];
        for y in 8..16 {
            for x in 8..16 {
                px[y * 24 + x] = 1;
            }
        }
        px[2 * 24 + 3] = 9;
        w.write_image_data(&px).unwrap();
    }
    std::fs::write(dir.join("1.png"), out).unwrap();
    let e = clip::open(&dir, &Selection::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("1.png") && e.contains("pixel (3, 2) has palette index 9"),
        "{e}"
    );
}
