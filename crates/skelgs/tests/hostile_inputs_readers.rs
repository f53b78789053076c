//! End-to-end regression tests of issue 48's reader cases, as a user meets them through
//! the `skelgs` command: `prepare` options outside their range, a GIF whose logical
//! screen is huge, a PLY cloud that does not fit in memory, and an io error printed
//! once. The memory cases run under an address-space limit (`ulimit -v`), so that an
//! allocation sized by the file fails there as it would on a smaller machine, and an
//! abort shows as a signal rather than taking the machine's memory.

use std::path::Path;
use std::process::{Command, Output};

mod common;
use common::skelgs;

/// Runs `skelgs args…` under `ulimit -v kib`.
fn skelgs_limited(kib: u64, args: &[&std::ffi::OsStr]) -> Output {
    Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -v {kib} && exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_skelgs"))
        .args(args)
        .output()
        .unwrap()
}

/// Exit status 1 (a named error, not a signal), and the error text.
fn named_failure(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(1), "{:?}: {stderr}", out.status);
    stderr
}

/// Writes straight RGBA PNG frames of a square moving over a transparent background.
fn frames(dir: &Path, n: u32) {
    std::fs::create_dir_all(dir).unwrap();
    for k in 0..n {
        let img = image::RgbaImage::from_fn(24, 24, |x, y| {
            if (8 + k..16 + k).contains(&x) && (8..16).contains(&y) {
                image::Rgba([200, 50, 50, 255])
            } else {
                image::Rgba([0, 0, 0, 0])
            }
        });
        img.save(dir.join(format!("{k}.png"))).unwrap();
    }
}

#[test]
fn prepare_refuses_border_and_rates_outside_their_range() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("frames");
    frames(&input, 2);
    let out = tmp.path().join("ds");
    for (args, needle) in [
        (vec!["--border", "nan"], "--border NaN is outside [0, 0.45]"),
        (vec!["--border", "100"], "--border 100 is outside [0, 0.45]"),
        (vec!["--border=-1"], "--border -1 is outside [0, 0.45]"),
        // A negative value after a space is a value, not an unknown flag.
        (vec!["--border", "-1"], "--border -1 is outside [0, 0.45]"),
        (vec!["--border", "0.5"], "--border 0.5 is outside [0, 0.45]"),
        (
            vec!["--folder-fps", "1e-30"],
            "--folder-fps 1e-30 is outside [0.001, 10000]",
        ),
        (vec!["--fps", "0"], "--fps 0 is outside [0.001, 10000]"),
        (vec!["--fps", "-5"], "--fps -5 is outside [0.001, 10000]"),
        (vec!["--size", "0"], "--size 0 is outside [1, 5792]"),
        // The frames are cropped to the size before the dataset is written: 40 GB.
        (
            vec!["--size", "100000"],
            "--size 100000 is outside [1, 5792]",
        ),
    ] {
        // Under a limit: without the checks, `--size 100000` would allocate 40 GB.
        let mut argv: Vec<&std::ffi::OsStr> = vec![
            "prepare".as_ref(),
            input.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ];
        argv.extend(args.iter().map(|a| std::ffi::OsStr::new(*a)));
        let o = skelgs_limited(4 << 20, &argv);
        let e = named_failure(&o);
        assert!(e.contains(needle), "{args:?}: {e}");
        assert!(!out.exists(), "{args:?} wrote the dataset");
    }
    // In range, both ends.
    for border in ["0", "0.45"] {
        let o = skelgs()
            .arg("prepare")
            .arg(&input)
            .arg("--out")
            .arg(&out)
            .args(["--border", border, "--size", "32"])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "--border {border}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

#[test]
fn prepare_gif_with_a_huge_logical_screen_is_a_named_error() {
    let tmp = tempfile::tempdir().unwrap();
    let gif = tmp.path().join("screen.gif");
    let mut bytes = Vec::new();
    {
        let mut e = image::codecs::gif::GifEncoder::new(&mut bytes);
        for k in 0..2u32 {
            let img = image::RgbaImage::from_fn(48, 48, |x, y| {
                if (16 + k..32 + k).contains(&x) && (16..32).contains(&y) {
                    image::Rgba([200, 50, 50, 255])
                } else {
                    image::Rgba([0, 0, 0, 0])
                }
            });
            e.encode_frame(image::Frame::new(img)).unwrap();
        }
    }
    // The logical screen: 65535x65535 (a 16 GiB canvas).
    bytes[6..10].copy_from_slice(&[0xff; 4]);
    std::fs::write(&gif, bytes).unwrap();
    let out = tmp.path().join("ds");
    let o = skelgs_limited(
        4 << 20,
        &[
            "prepare".as_ref(),
            gif.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    );
    let e = named_failure(&o);
    assert!(
        e.contains("screen.gif") && e.contains("65535x65535") && e.contains("MAX_FRAME_PIXELS"),
        "{e}"
    );
}

#[test]
fn render_ply_that_does_not_fit_in_memory_is_a_named_error() {
    // 2²⁴ rows of zeros (a sparse file of 1.1 GB, under the 2²⁸ row limit): read into
    // memory, its Gaussians need as much again, which the 1.7 GiB limit leaves no room
    // for.
    let tmp = tempfile::tempdir().unwrap();
    let ply = tmp.path().join("sparse.ply");
    let names = skelgs_core::ply::property_names(0);
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\n",
        1 << 24
    );
    for n in &names {
        header.push_str(&format!("property float {n}\n"));
    }
    header.push_str("end_header\n");
    let file = std::fs::File::create(&ply).unwrap();
    use std::io::Write;
    (&file).write_all(header.as_bytes()).unwrap();
    file.set_len(header.len() as u64 + (1u64 << 24) * 4 * names.len() as u64)
        .unwrap();
    drop(file);
    let out = tmp.path().join("r.png");
    let o = skelgs_limited(
        1_700_000,
        &[
            "render".as_ref(),
            "--ply".as_ref(),
            ply.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    );
    let e = named_failure(&o);
    assert!(e.contains("sparse.ply") && e.contains("memory"), "{e}");
}

#[test]
fn an_io_error_is_printed_once() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = tmp.path().join("cloud.ply");
    std::fs::create_dir(&folder).unwrap();
    let o = skelgs()
        .args(["render", "--ply"])
        .arg(&folder)
        .arg("--out")
        .arg(tmp.path().join("r.png"))
        .output()
        .unwrap();
    let e = named_failure(&o);
    assert!(e.contains("cloud.ply"), "{e}");
    assert_eq!(e.matches("os error").count(), 1, "{e}");
}
