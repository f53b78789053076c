//! Mutation test of `skelgs prepare`'s folder input (`skelgs_input::clip::open` on a
//! folder of PNG frames), with the core readers' harness: one frame of a valid folder
//! truncated, byte-flipped, and with its header fields set to edge values (IHDR's size,
//! bit depth, colour type and methods, with the chunk's CRC made right so the field
//! itself is what the reader meets), chunks of huge declared length, a palette frame
//! with short palettes, and a large text chunk. No case may panic, abort or allocate
//! above the bound; an error names the folder or the file; an accepted clip must have
//! frames of one size with pixels.

#[path = "../../skelgs-core/tests/common/mod.rs"]
mod common;

use common::{Case, Verdict};
use image::{Rgba, RgbaImage};
use skelgs_input::clip::{self, Selection};

const FOLDER: &str = "mutated_frames";

fn frame(k: u32) -> Vec<u8> {
    let img = RgbaImage::from_fn(24, 20, |x, y| {
        if (6 + k..14 + k).contains(&x) && (6..14).contains(&y) {
            Rgba([200, 50, 50, 255])
        } else {
            Rgba([0, 0, 0, 0])
        }
    });
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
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

fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let mut body = kind.to_vec();
    body.extend_from_slice(data);
    let mut out = (data.len() as u32).to_be_bytes().to_vec();
    out.extend_from_slice(&body);
    out.extend_from_slice(&crc32(&body).to_be_bytes());
    out
}

/// `png` (signature, then IHDR at 8) with IHDR's data byte `at` (0..13) set by `set`,
/// and the CRC made right.
fn with_ihdr(png: &[u8], set: impl Fn(&mut [u8])) -> Vec<u8> {
    let mut data = png[16..29].to_vec();
    set(&mut data);
    [&png[..8], &chunk(b"IHDR", &data)[..], &png[33..]].concat()
}

/// `png` with `extra` inserted after IHDR.
fn after_ihdr(png: &[u8], extra: &[u8]) -> Vec<u8> {
    [&png[..33], extra, &png[33..]].concat()
}

/// A 24x20 palette frame of `entries` palette entries (with tRNS) whose pixels use
/// indices up to `top`.
fn palette_frame(entries: usize, top: u8) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut e = png::Encoder::new(&mut out, 24, 20);
        e.set_color(png::ColorType::Indexed);
        e.set_depth(png::BitDepth::Eight);
        e.set_palette((0..entries * 3).map(|i| (i * 37) as u8).collect::<Vec<_>>());
        let mut trns = vec![255u8; entries];
        trns[0] = 0;
        e.set_trns(trns);
        let mut w = e.write_header().unwrap();
        let px: Vec<u8> = (0..24 * 20)
            .map(|i| {
                let (x, y) = (i % 24, i / 24);
                if (6..14).contains(&x) && (6..14).contains(&y) {
                    1 + (i % top.max(1) as usize) as u8
                } else {
                    0
                }
            })
            .collect();
        w.write_image_data(&px).unwrap();
    }
    out
}

/// Whether PNG allows `depth` with `colour` (PNG, table 11.1): others must be refused;
/// an allowed one is another layout of the same bytes, which a reader cannot tell wrong.
fn valid_layout(depth: u8, colour: u8) -> bool {
    match colour {
        0 => [1, 2, 4, 8, 16].contains(&depth),
        3 => [1, 2, 4, 8].contains(&depth),
        2 | 4 | 6 => [8, 16].contains(&depth),
        _ => false,
    }
}

fn cases() -> Vec<Case<Vec<u8>>> {
    let png = frame(1);
    let mut cases = vec![Case::new("as written", png.clone(), false)];
    for (cut, b) in common::truncations(&png, 5) {
        cases.push(Case::new(format!("truncated at {cut}"), b, false));
    }
    for (label, b) in common::flips(&png, 2) {
        cases.push(Case::new(label, b, false));
    }
    for v in [0u32, 1, 19, 20, 23, 24, 25, 8192, 65535, 1 << 31, u32::MAX] {
        cases.push(Case::new(
            format!("width {v}"),
            with_ihdr(&png, |d| d[0..4].copy_from_slice(&v.to_be_bytes())),
            v != 24,
        ));
        cases.push(Case::new(
            format!("height {v}"),
            with_ihdr(&png, |d| d[4..8].copy_from_slice(&v.to_be_bytes())),
            v != 20,
        ));
    }
    for depth in [0u8, 1, 2, 4, 8, 16, 255] {
        for colour in [0u8, 2, 3, 4, 6, 7, 255] {
            cases.push(Case::new(
                format!("bit depth {depth}, colour type {colour}"),
                with_ihdr(&png, |d| {
                    d[8] = depth;
                    d[9] = colour;
                }),
                !valid_layout(depth, colour),
            ));
        }
    }
    for (field, at) in [("compression", 10), ("filter", 11), ("interlace", 12)] {
        for v in [1u8, 2, 255] {
            // Adam7 (interlace 1) is a valid method, the data then not.
            let must = !(field == "interlace" && v == 1);
            cases.push(Case::new(
                format!("{field} method {v}"),
                with_ihdr(&png, |d| d[at] = v),
                must,
            ));
        }
    }
    // Chunks of huge declared length, with and without the bytes.
    for kind in [b"tEXt", b"zTXt", b"iTXt", b"iCCP", b"eXIf", b"abCd"] {
        let mut lying = (0x7fff_ffffu32).to_be_bytes().to_vec();
        lying.extend_from_slice(kind);
        lying.extend_from_slice(b"key\0value");
        cases.push(Case::new(
            format!("{} declaring 2^31 bytes", String::from_utf8_lossy(kind)),
            after_ihdr(&png, &lying),
            true,
        ));
    }
    let mut text = b"Comment\0".to_vec();
    text.extend(std::iter::repeat_n(b'x', 4 << 20));
    cases.push(Case::new(
        "4 MiB tEXt chunk",
        after_ihdr(&png, &chunk(b"tEXt", &text)),
        false,
    ));
    // A compressed ICC profile that inflates far beyond the file.
    cases.push(Case::new(
        "iCCP that is not deflate data",
        after_ihdr(&png, &chunk(b"iCCP", b"icc\0\0\x78\x9c\xff\xff\xff")),
        false,
    ));
    // Palette frames: in range, and indexing past short palettes.
    for (entries, top) in [(2usize, 1u8), (4, 3), (2, 2), (4, 9), (1, 1), (16, 200)] {
        let must = top as usize >= entries;
        cases.push(Case::new(
            format!("palette of {entries}, indices up to {top}"),
            palette_frame(entries, top),
            must,
        ));
    }
    cases.push(Case::new("empty file", Vec::new(), true));
    cases.push(Case::new("signature only", png[..8].to_vec(), true));
    cases
}

fn run(bytes: &Vec<u8>) -> Verdict {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join(FOLDER);
    std::fs::create_dir(&dir).unwrap();
    std::fs::write(dir.join("0.png"), frame(0)).unwrap();
    std::fs::write(dir.join("1.png"), bytes).unwrap();
    std::fs::write(dir.join("2.png"), frame(2)).unwrap();
    match clip::open(&dir, &Selection::default()) {
        Ok(c) => Verdict::Accepted {
            valid: c.frames.len() == 3 && c.frames.iter().all(|f| f.image.dimensions() == (24, 20)),
        },
        Err(e) => Verdict::Error(e.to_string()),
    }
}

#[test]
fn folder_frame_reader_survives_mutations() {
    let _guard = common::serial();
    let cases = cases();
    let tally = common::run_cases(
        "PNG frame",
        "folder_frame_reader_survives_mutations",
        FOLDER,
        &cases,
        &run,
    );
    assert!(tally.cases >= 200, "only {} cases", tally.cases);
    common::assert_clean(&tally);
    assert!(tally.accepted_valid > 0);
}
