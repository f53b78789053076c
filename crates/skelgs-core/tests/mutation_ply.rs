//! Mutation test of the 3DGS PLY reader (`skelgs_core::ply`): a valid file written by
//! the crate's writer (and the same cloud as ASCII), then truncated, byte-flipped, with
//! counts inflated, types changed, properties dropped and duplicated, values set to
//! NaN/±inf, trailing data. No case may panic, allocate above the bound, or be accepted
//! when it must be refused; every error names the file.

mod common;
use common::{ply_join as join, ply_split as split};

use std::path::Path;

use common::{Case, Verdict};
use skelgs_core::{ply, scene, Gaussians};

const NAME: &str = "mutated.ply";

fn base() -> Gaussians {
    scene::random_ball(6, 1, 3)
}

/// The same cloud as an ASCII PLY.
fn ascii_of(binary: &[u8]) -> Vec<u8> {
    let (mut lines, body) = split(binary);
    lines[1] = "format ascii 1.0".into();
    let np = lines.iter().filter(|l| l.starts_with("property")).count();
    let mut text = String::new();
    for row in body.chunks_exact(4 * np) {
        let vals: Vec<String> = row
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()).to_string())
            .collect();
        text.push_str(&vals.join(" "));
        text.push('\n');
    }
    join(&lines, text.as_bytes())
}

fn property_names(lines: &[String]) -> Vec<String> {
    lines
        .iter()
        .filter_map(|l| l.strip_prefix("property float "))
        .map(str::to_string)
        .collect()
}

const REQUIRED: [&str; 14] = [
    "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
    "rot_0", "rot_1", "rot_2", "rot_3",
];

fn cases() -> Vec<Case<Vec<u8>>> {
    let binary = ply::encode_ply(&base()).unwrap();
    let ascii = ascii_of(&binary);
    let (lines, body) = split(&binary);
    let (alines, abody) = split(&ascii);
    let names = property_names(&lines);
    let np = names.len();
    let n = 6usize;
    let vertex_line = lines
        .iter()
        .position(|l| l.starts_with("element vertex"))
        .unwrap();
    let mut cases = Vec::new();

    cases.push(Case::new("binary as written", binary.clone(), false));
    cases.push(Case::new("ascii as written", ascii.clone(), false));
    for (cut, b) in common::truncations(&binary, 3) {
        cases.push(Case::new(format!("binary truncated at {cut}"), b, true));
    }
    for (cut, b) in common::truncations(&ascii, 9) {
        cases.push(Case::new(format!("ascii truncated at {cut}"), b, false));
    }
    for (label, b) in common::flips(&binary, 4) {
        cases.push(Case::new(format!("binary {label}"), b, false));
    }
    for (label, b) in common::flips(&ascii, 13) {
        cases.push(Case::new(format!("ascii {label}"), b, false));
    }
    // Every count field: the vertex count, an element before it, list counts.
    for count in [
        "0",
        "1",
        "5",
        "7",
        "12",
        "1000",
        "1048576",
        "4000000000",
        "18446744073709551615",
        "18446744073709551616",
        "-1",
        "1e9",
        "0x10",
        "6.0",
    ] {
        for (kind, ls, b) in [("binary", &lines, &body), ("ascii", &alines, &abody)] {
            let mut l = ls.clone();
            l[vertex_line] = format!("element vertex {count}");
            cases.push(Case::new(
                format!("{kind} vertex count {count}"),
                join(&l, b),
                true,
            ));
        }
    }
    for count in ["1", "3", "1000000", "4000000000", "18446744073709551615"] {
        for (kind, ls, b) in [("binary", &lines, &body), ("ascii", &alines, &abody)] {
            let mut l = ls.clone();
            l.insert(vertex_line, format!("element face {count}"));
            l.insert(
                vertex_line + 1,
                "property list uchar int vertex_indices".into(),
            );
            cases.push(Case::new(
                format!("{kind} face element {count} before vertex"),
                join(&l, b),
                true,
            ));
            let mut l = ls.clone();
            l.insert(vertex_line, format!("element empty {count}"));
            cases.push(Case::new(
                format!("{kind} property-less element {count} before vertex"),
                join(&l, b),
                false,
            ));
            let mut l = ls.clone();
            l.push(String::new());
            l.pop();
            let end = l.len() - 1;
            l.insert(end, format!("element face {count}"));
            l.insert(end + 1, "property list uint int vertex_indices".into());
            cases.push(Case::new(
                format!("{kind} face element {count} after vertex"),
                join(&l, b),
                true,
            ));
        }
    }
    // A list property in the vertex whose counts are huge, negative or fractional.
    for (ty, bytes) in [
        ("uint", u32::MAX.to_le_bytes().to_vec()),
        ("int", (-1i32).to_le_bytes().to_vec()),
        ("float", 1e30f32.to_le_bytes().to_vec()),
        ("float", f32::NAN.to_le_bytes().to_vec()),
        ("double", 1e300f64.to_le_bytes().to_vec()),
    ] {
        let mut l = lines.clone();
        l.insert(vertex_line + 1, format!("property list {ty} float tags"));
        let mut b = Vec::new();
        for row in body.chunks_exact(4 * np) {
            b.extend_from_slice(&bytes);
            b.extend_from_slice(row);
        }
        cases.push(Case::new(
            format!("binary list count {ty} {:?}", bytes),
            join(&l, &b),
            true,
        ));
    }
    // Types, drops and duplicates of every property line.
    for (i, name) in names.iter().enumerate() {
        let line = vertex_line + 1 + i;
        for ty in [
            "uchar",
            "short",
            "double",
            "int",
            "uint",
            "char",
            "bogus",
            "list uchar float",
            "list int int",
        ] {
            let mut l = lines.clone();
            l[line] = format!("property {ty} {name}");
            let same_size = matches!(ty, "int" | "uint");
            let must = !ty.starts_with("list") && (!same_size || REQUIRED.contains(&name.as_str()));
            cases.push(Case::new(
                format!("binary '{name}' as {ty}"),
                join(&l, &body),
                must,
            ));
        }
        let mut l = alines.clone();
        l[line] = format!("property uchar {name}");
        cases.push(Case::new(
            format!("ascii '{name}' as uchar"),
            join(&l, &abody),
            REQUIRED.contains(&name.as_str()),
        ));
        let mut l = lines.clone();
        l.remove(line);
        cases.push(Case::new(
            format!("binary '{name}' dropped"),
            join(&l, &body),
            true,
        ));
        let mut l = lines.clone();
        l.insert(line, lines[line].clone());
        cases.push(Case::new(
            format!("binary '{name}' duplicated"),
            join(&l, &body),
            true,
        ));
        let mut l = alines.clone();
        l.insert(line, alines[line].clone());
        cases.push(Case::new(
            format!("ascii '{name}' duplicated"),
            join(&l, &abody),
            true,
        ));
    }
    // Values.
    for (i, name) in names.iter().enumerate() {
        for (label, v) in [
            ("NaN", f32::NAN),
            ("+inf", f32::INFINITY),
            ("-inf", f32::NEG_INFINITY),
            ("max", f32::MAX),
            ("0", 0.0),
            ("-1", -1.0),
            ("1e30", 1e30),
        ] {
            let mut b = body.clone();
            let at = 2 * 4 * np + 4 * i;
            b[at..at + 4].copy_from_slice(&v.to_le_bytes());
            let ignored = name.starts_with('n');
            let must = !v.is_finite() && !ignored && !(name == "opacity" && v.is_infinite());
            cases.push(Case::new(
                format!("binary vertex 2 '{name}' = {label}"),
                join(&lines, &b),
                must,
            ));
        }
    }
    // Doubles out of float32 range.
    {
        let mut l = lines.clone();
        for line in l.iter_mut().filter(|l| l.starts_with("property float ")) {
            *line = line.replace("property float ", "property double ");
        }
        let values: Vec<f64> = body
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64)
            .collect();
        let encode =
            |vals: &[f64]| -> Vec<u8> { vals.iter().flat_map(|v| v.to_le_bytes()).collect() };
        cases.push(Case::new(
            "binary as double",
            join(&l, &encode(&values)),
            false,
        ));
        for (i, name) in names.iter().enumerate() {
            let mut v = values.clone();
            v[np + i] = 1e300;
            cases.push(Case::new(
                format!("binary double '{name}' = 1e300"),
                join(&l, &encode(&v)),
                !name.starts_with('n'),
            ));
        }
    }
    // Trailing data after the last element.
    for extra in [1usize, 3, 4, 4 * np, 4 * np * 1000] {
        let mut b = body.clone();
        b.extend(std::iter::repeat_n(0u8, extra));
        cases.push(Case::new(
            format!("binary {extra} trailing bytes"),
            join(&lines, &b),
            true,
        ));
    }
    {
        let last = abody
            .split(|&c| c == b'\n')
            .find(|l| !l.is_empty())
            .unwrap()
            .to_vec();
        let mut b = abody.clone();
        b.extend_from_slice(&last);
        b.push(b'\n');
        cases.push(Case::new("ascii an extra row", join(&alines, &b), true));
        let mut b = abody.clone();
        let first_end = b.iter().position(|&c| c == b'\n').unwrap();
        b.splice(first_end..first_end, b" 1.0".iter().copied());
        cases.push(Case::new(
            "ascii a row with an extra value",
            join(&alines, &b),
            true,
        ));
    }
    // Format and header lines.
    for fmt in [
        "binary_big_endian 1.0",
        "ascii 1.0",
        "binary_little_endian",
        "utf8 1.0",
        "",
    ] {
        let mut l = lines.clone();
        l[1] = format!("format {fmt}");
        cases.push(Case::new(
            format!("binary with format '{fmt}'"),
            join(&l, &body),
            true,
        ));
    }
    for (i, _) in lines.iter().enumerate() {
        let mut l = lines.clone();
        l.remove(i);
        let must = !lines[i].starts_with("comment");
        cases.push(Case::new(
            format!("binary header line {i} dropped"),
            join(&l, &body),
            must,
        ));
    }
    {
        let mut l = lines.clone();
        l.insert(2, format!("comment {}", "x".repeat(1 << 20)));
        cases.push(Case::new(
            "binary with a 1 MiB comment",
            join(&l, &body),
            false,
        ));
        let mut b = binary.clone();
        b.extend(std::iter::repeat_n(b'a', 0));
        cases.push(Case::new(
            "no end_header",
            b"ply\nformat ascii 1.0\nelement vertex 1\n".to_vec(),
            true,
        ));
        cases.push(Case::new("empty file", Vec::new(), true));
        let _ = n;
    }
    cases
}

fn run(bytes: &Vec<u8>) -> Verdict {
    match ply::parse_ply(Path::new(NAME), bytes) {
        Ok(g) => Verdict::Accepted {
            valid: g.validate().is_ok(),
        },
        Err(e) => Verdict::Error(e.to_string()),
    }
}

#[test]
fn ply_reader_survives_mutations() {
    let _guard = common::serial();
    let cases = cases();
    let tally = common::run_cases("PLY", "ply_reader_survives_mutations", NAME, &cases, &run);
    assert!(tally.cases >= 300, "only {} cases", tally.cases);
    common::assert_clean(&tally);
}
