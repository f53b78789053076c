//! The BVH reader (`bvh::read`, and `motion_import::import_motion` on `.bvh`) under
//! deterministic mutations of a file written by `bvh::to_string`: truncations, byte
//! flips, every token replaced by NaN/±inf/0/−1/1e30/a huge count/a word, deleted and
//! duplicated, every line deleted and duplicated, an extra value on every line. No
//! panic, no single allocation above `common::CASE_BOUND`, and either an error naming
//! the file or a consistent BVH.

mod common;

use common::*;
use skelgs_rig::bvh::{self, Bvh};
use skelgs_rig::motion_import::import_motion;

fn check_bvh(b: &Bvh) -> Result<(), String> {
    let n = b.names.len();
    if n == 0 || b.parents.len() != n || b.offsets.len() != n || b.channels.len() != n {
        return Err("inconsistent joint lists".into());
    }
    for j in 0..n {
        if b.parents[j] < -1 || b.parents[j] >= j as i32 {
            return Err(format!("joint {j} has parent {}", b.parents[j]));
        }
        if !b.offsets[j].is_finite() {
            return Err(format!("joint {j} offset {}", b.offsets[j]));
        }
    }
    if !(b.frame_time.is_finite() && b.frame_time > 0.0) {
        return Err(format!("frame time {}", b.frame_time));
    }
    let per_frame: usize = b.channels.iter().map(|c| c.len()).sum();
    for (f, row) in b.values.iter().enumerate() {
        if row.len() != per_frame {
            return Err(format!(
                "frame {f} has {} values, not {per_frame}",
                row.len()
            ));
        }
        if let Some(v) = row.iter().find(|v| !v.is_finite()) {
            return Err(format!("frame {f} has value {v}"));
        }
    }
    Ok(())
}

/// Byte spans of the whitespace-separated tokens.
fn tokens(text: &str) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, c) in text.char_indices() {
        match (c.is_whitespace(), start) {
            (false, None) => start = Some(i),
            (true, Some(s)) => {
                out.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, text.len()));
    }
    out
}

#[test]
fn bvh_mutations() {
    let dir = tempfile::tempdir().unwrap();
    let sk = four_joints();
    let text = bvh::to_string(&sk, &small_motion(5), 24.0);
    let path = dir.path().join("case.bvh");
    std::fs::write(&path, &text).unwrap();
    check_bvh(&bvh::read(&path).unwrap()).unwrap();

    let mut cases: Vec<(String, Vec<u8>)> = Vec::new();
    for n in truncation_points(text.len(), 80) {
        cases.push((format!("truncated to {n}"), text.as_bytes()[..n].to_vec()));
    }
    let mut rng = Rng::new(77);
    for _ in 0..40 {
        let at = rng.below(text.len());
        let mut b = text.as_bytes().to_vec();
        b[at] ^= 0xff;
        cases.push((format!("byte {at} flipped"), b));
    }
    for (t, (s, e)) in tokens(&text).into_iter().enumerate() {
        let with = |new: &str| format!("{}{new}{}", &text[..s], &text[e..]).into_bytes();
        for v in [
            "NaN",
            "inf",
            "-inf",
            "0",
            "-1",
            "1e30",
            "99999999999",
            "4000000000",
            "x",
        ] {
            cases.push((format!("token {t} = {v}"), with(v)));
        }
        cases.push((format!("token {t} deleted"), with("")));
        let tok = &text[s..e];
        cases.push((
            format!("token {t} duplicated"),
            with(&format!("{tok} {tok}")),
        ));
    }
    let lines: Vec<&str> = text.lines().collect();
    for i in 0..lines.len() {
        let join = |v: Vec<&str>| (v.join("\n") + "\n").into_bytes();
        let mut del = lines.clone();
        del.remove(i);
        cases.push((format!("line {} deleted", i + 1), join(del)));
        let mut dup = lines.clone();
        dup.insert(i, lines[i]);
        cases.push((format!("line {} duplicated", i + 1), join(dup)));
        let mut extra = lines.clone();
        let longer = format!("{} 1.0", lines[i]);
        extra[i] = &longer;
        cases.push((format!("line {} with an extra value", i + 1), join(extra)));
    }
    for frames in ["0", "4", "6", "100000000", "1e30"] {
        let t = text.replace("Frames: 5", &format!("Frames: {frames}"));
        cases.push((format!("Frames: {frames}"), t.into_bytes()));
    }

    quiet_panics();
    let mut read = Tally::new("BVH (bvh::read)");
    let mut motion = Tally::new("BVH motion (import_motion .bvh)");
    for (label, bytes) in &cases {
        std::fs::write(&path, bytes).unwrap();
        read.case(label, "case.bvh", || bvh::read(&path), check_bvh);
        motion.case(
            label,
            "case.bvh",
            || import_motion(&path, &sk, 24.0),
            |m| check_motion(m, sk.len()),
        );
    }
    let _ = std::panic::take_hook();
    let mut failed = Vec::new();
    for t in [read, motion] {
        let name = t.reader.clone();
        if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| t.finish())).is_err() {
            failed.push(name);
        }
    }
    assert!(failed.is_empty(), "failed: {failed:?}");
}
