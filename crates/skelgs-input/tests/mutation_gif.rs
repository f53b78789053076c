//! Mutation test of `skelgs prepare`'s GIF input (`skelgs_input::clip::open`), with the
//! core readers' harness (a counting allocator, `catch_unwind`, a summary table): a
//! valid animated GIF written by the `image` crate, then truncated, byte-flipped, and
//! with every header field set to edge values: the logical screen's size, each frame
//! descriptor's position, size and flags, the LZW code size, the graphic control
//! extension's delay and disposal, and more frames than the limit. No case may panic,
//! abort or allocate above the bound; an error names the file; an accepted clip must
//! have frames with pixels and a usable rate.
//!
//! (A video's header is read by ffprobe, not by skelgs, so there is no video header path
//! to mutate here.)

#[path = "../../skelgs-core/tests/common/mod.rs"]
mod common;

use common::{Case, Verdict};
use image::{Delay, Frame, Rgba, RgbaImage};
use skelgs_input::clip::{self, Selection};

const NAME: &str = "mutated.gif";

/// Three 16x12 frames of a square moving over a transparent background, 100 ms each.
fn base() -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut e = image::codecs::gif::GifEncoder::new(&mut out);
        e.set_repeat(image::codecs::gif::Repeat::Infinite).unwrap();
        for k in 0..3u32 {
            let img = RgbaImage::from_fn(16, 12, |x, y| {
                if (4 + k..10 + k).contains(&x) && (3..9).contains(&y) {
                    Rgba([200, 40 * k as u8, 60, 255])
                } else {
                    Rgba([0, 0, 0, 0])
                }
            });
            let delay = Delay::from_numer_denom_ms(100, 1);
            e.encode_frame(Frame::from_parts(img, 0, 0, delay)).unwrap();
        }
    }
    out
}

/// Where the fields of a GIF are: the logical screen descriptor at 6, and per frame its
/// graphic control extension (if any), image descriptor and LZW code size, and the
/// byte range of the whole frame (extension to last sub-block).
#[derive(Debug, Default)]
struct FrameAt {
    control: Option<usize>,
    descriptor: usize,
    lzw: usize,
    start: usize,
    end: usize,
}

fn layout(b: &[u8]) -> (usize, Vec<FrameAt>) {
    let flags = b[10];
    let mut at = 13;
    if flags & 0x80 != 0 {
        at += 3 << ((flags & 7) + 1);
    }
    let blocks_end = |mut at: usize| {
        while b[at] != 0 {
            at += 1 + b[at] as usize;
        }
        at + 1
    };
    let first_block = at;
    let mut frames = Vec::new();
    let mut control = None;
    let mut start = at;
    loop {
        match b[at] {
            0x21 => {
                if control.is_none() {
                    start = at;
                }
                if b[at + 1] == 0xF9 {
                    control = Some(at);
                }
                at = blocks_end(at + 2);
            }
            0x2C => {
                let descriptor = at;
                if control.is_none() {
                    start = at;
                }
                let f = b[at + 9];
                at += 10;
                if f & 0x80 != 0 {
                    at += 3 << ((f & 7) + 1);
                }
                let lzw = at;
                at = blocks_end(at + 1);
                frames.push(FrameAt {
                    control: control.take(),
                    descriptor,
                    lzw,
                    start,
                    end: at,
                });
            }
            _ => break,
        }
    }
    (first_block, frames)
}

fn with_u16(b: &[u8], at: usize, v: u16) -> Vec<u8> {
    let mut m = b.to_vec();
    m[at..at + 2].copy_from_slice(&v.to_le_bytes());
    m
}

fn with_u8(b: &[u8], at: usize, v: u8) -> Vec<u8> {
    let mut m = b.to_vec();
    m[at] = v;
    m
}

fn cases() -> Vec<Case<Vec<u8>>> {
    let gif = base();
    let (_, frames) = layout(&gif);
    assert_eq!(frames.len(), 3, "{frames:?}");
    let mut cases = vec![Case::new("as written", gif.clone(), false)];
    for (cut, b) in common::truncations(&gif, 7) {
        cases.push(Case::new(format!("truncated at {cut}"), b, false));
    }
    for (label, b) in common::flips(&gif, 3) {
        cases.push(Case::new(label, b, false));
    }
    // The logical screen: the canvas every frame is drawn on.
    let sides = [0u16, 1, 11, 12, 16, 17, 255, 4096, 8193, 65535];
    for &w in &sides {
        for &h in &sides {
            let b = with_u16(&with_u16(&gif, 6, w), 8, h);
            let must = w == 0 || h == 0 || w as u64 * h as u64 > clip::MAX_FRAME_PIXELS;
            cases.push(Case::new(format!("logical screen {w}x{h}"), b, must));
        }
    }
    for flags in [0x00u8, 0x07, 0x70, 0x80, 0xF7, 0xFF] {
        cases.push(Case::new(
            format!("screen flags {flags:#04x}"),
            with_u8(&gif, 10, flags),
            false,
        ));
    }
    cases.push(Case::new(
        "background index 255",
        with_u8(&gif, 11, 255),
        false,
    ));
    // Each frame's descriptor: left, top, width, height, flags; its LZW code size; its
    // graphic control extension's flags (disposal, transparency), delay and index.
    for (i, f) in frames.iter().enumerate() {
        let d = f.descriptor;
        for (field, off) in [("left", 1), ("top", 3), ("width", 5), ("height", 7)] {
            for v in [0u16, 1, 15, 16, 17, 255, 4096, 65535] {
                cases.push(Case::new(
                    format!("frame {i} {field} {v}"),
                    with_u16(&gif, d + off, v),
                    false,
                ));
            }
        }
        for flags in [0x00u8, 0x40, 0x80, 0x87, 0xC7, 0xFF] {
            cases.push(Case::new(
                format!("frame {i} descriptor flags {flags:#04x}"),
                with_u8(&gif, d + 9, flags),
                false,
            ));
        }
        for size in [0u8, 1, 2, 7, 8, 11, 12, 13, 255] {
            cases.push(Case::new(
                format!("frame {i} LZW code size {size}"),
                with_u8(&gif, f.lzw, size),
                false,
            ));
        }
        if let Some(c) = f.control {
            for flags in [0x00u8, 0x01, 0x04, 0x08, 0x0C, 0x1C, 0xFF] {
                cases.push(Case::new(
                    format!("frame {i} control flags {flags:#04x}"),
                    with_u8(&gif, c + 3, flags),
                    false,
                ));
            }
            for delay in [0u16, 1, 2, 10, 11, 65535] {
                cases.push(Case::new(
                    format!("frame {i} delay {delay}"),
                    with_u16(&gif, c + 4, delay),
                    false,
                ));
            }
            cases.push(Case::new(
                format!("frame {i} transparent index 255"),
                with_u8(&gif, c + 6, 255),
                false,
            ));
        }
        // The frame dropped, and twice over.
        let mut dropped = gif[..f.start].to_vec();
        dropped.extend_from_slice(&gif[f.end..]);
        cases.push(Case::new(format!("frame {i} dropped"), dropped, false));
        let mut twice = gif[..f.end].to_vec();
        twice.extend_from_slice(&gif[f.start..]);
        cases.push(Case::new(format!("frame {i} twice"), twice, false));
    }
    // More frames than MAX_FRAMES, each tiny: refused by count, not by memory.
    let f = &frames[1];
    let mut many = gif[..f.start].to_vec();
    for _ in 0..skelgs_core::limits::MAX_FRAMES + 1 {
        many.extend_from_slice(&gif[f.start..f.end]);
    }
    many.push(0x3B);
    cases.push(Case::new("MAX_FRAMES + 1 frames", many, true));
    let mut no_trailer = gif.clone();
    no_trailer.pop();
    cases.push(Case::new("no trailer", no_trailer, false));
    cases.push(Case::new("GIF87a", [b"GIF87a", &gif[6..]].concat(), false));
    cases.push(Case::new("header only", gif[..13].to_vec(), true));
    cases.push(Case::new("empty file", Vec::new(), true));
    cases
}

fn run(bytes: &Vec<u8>) -> Verdict {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join(NAME);
    std::fs::write(&path, bytes).unwrap();
    match clip::open(&path, &Selection::default()) {
        Ok(c) => Verdict::Accepted {
            valid: !c.frames.is_empty()
                && c.frames
                    .iter()
                    .all(|f| f.image.width() > 0 && f.image.height() > 0)
                && (skelgs_core::limits::MIN_FPS..=skelgs_core::limits::MAX_FPS).contains(&c.fps),
        },
        Err(e) => Verdict::Error(e.to_string()),
    }
}

#[test]
fn gif_reader_survives_mutations() {
    let _guard = common::serial();
    let cases = cases();
    let tally = common::run_cases("GIF", "gif_reader_survives_mutations", NAME, &cases, &run);
    assert!(tally.cases >= 350, "only {} cases", tally.cases);
    common::assert_clean(&tally);
    // The base GIF itself is read.
    assert!(tally.accepted_valid > 0);
}
