//! An asset folder as a careless or hostile user leaves it: file names in its manifest
//! that lead outside it, data files that a stopped command left unlike the manifest, a
//! later stage asked for on another dataset, and commands that change an asset in place
//! killed between their writes.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use skelgs_core::tensors::{self, NamedTensor, TensorFile};

mod common;
use common::{computed_files, output, run_err, run_ok, skelgs};

const CONFIG: &str = "[static]\nsteps = 40\nnum_points = 400\n[rig]\nresolution = 40\n\
                      [rigid]\nsteps = 12\n[nonrigid]\nsteps = 12\n";

/// A synth worm of `frames` frames at 40 px.
fn dataset(tmp: &Path, name: &str, frames: u32) -> PathBuf {
    let data = tmp.join(name);
    run_ok(
        skelgs()
            .args([
                "synth",
                "worm",
                "--frames",
                &frames.to_string(),
                "--size",
                "40",
            ])
            .arg("--out")
            .arg(&data),
    );
    data
}

/// `skelgs fit DATA --preset quick --config CONFIG --out OUT` and `extra`.
fn fit(tmp: &Path, data: &Path, out: &Path, extra: &[&str]) -> Command {
    let config = tmp.join("c.toml");
    std::fs::write(&config, CONFIG).unwrap();
    let mut c = skelgs();
    c.arg("fit")
        .arg(data)
        .args(["--preset", "quick", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(out)
        .args(extra);
    c
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let p = entry.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
        }
    }
}

fn manifest(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("asset.json")).unwrap()).unwrap()
}

fn set_manifest(dir: &Path, m: &serde_json::Value) {
    std::fs::write(
        dir.join("asset.json"),
        serde_json::to_vec_pretty(m).unwrap(),
    )
    .unwrap();
}

fn assert_same_files(a: &Path, b: &Path, what: &str) {
    let (fa, fb) = (computed_files(a), computed_files(b));
    assert_eq!(
        fa.iter().map(|f| &f.0).collect::<Vec<_>>(),
        fb.iter().map(|f| &f.0).collect::<Vec<_>>(),
        "{what}"
    );
    for ((name, x), (_, y)) in fa.iter().zip(&fb) {
        assert!(x == y, "{what}: {name} differs");
    }
}

#[test]
fn a_manifest_cannot_make_a_command_read_or_write_outside_its_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), "worm", 3);
    let good = tmp.path().join("good");
    run_ok(&mut fit(tmp.path(), &data, &good, &[]));
    let bvh = tmp.path().join("motion.bvh");
    run_ok(skelgs().arg("export").arg(&good).arg("--bvh").arg(&bvh));

    let victim = tmp.path().join("victim");
    std::fs::create_dir(&victim).unwrap();
    let precious = b"not yours to overwrite".to_vec();
    let victim_file = victim.join("rig.safetensors");
    std::fs::write(&victim_file, &precious).unwrap();
    let absolute = victim_file.display().to_string();

    for (key, name) in [
        ("skinning.file", "../victim/rig.safetensors"),
        ("skinning.file", absolute.as_str()),
        ("deformation.file", "../victim/rig.safetensors"),
        ("rig.surface", "../victim/rig.safetensors"),
    ] {
        let evil = tmp.path().join("evil");
        let _ = std::fs::remove_dir_all(&evil);
        copy_dir(&good, &evil);
        let mut m = manifest(&evil);
        let (section, field) = key.split_once('.').unwrap();
        m[section][field] = serde_json::json!(name);
        set_manifest(&evil, &m);
        let err = run_err(skelgs().args(["asset", "check"]).arg(&evil));
        assert!(
            err.contains(key) && (err.contains("leaves the folder") || err.contains("absolute")),
            "{key} = {name}: {err}"
        );
        let edited = tmp.path().join("edited");
        let err = run_err(
            skelgs()
                .arg("edit")
                .arg(&evil)
                .args(["--speed", "2", "--out"])
                .arg(&edited),
        );
        assert!(err.contains(key), "edit, {key} = {name}: {err}");
        assert!(!edited.exists(), "a refused edit writes nothing");
        let imported = tmp.path().join("imported");
        let err = run_err(
            skelgs()
                .arg("import-motion")
                .arg(&evil)
                .arg(&bvh)
                .arg("--out")
                .arg(&imported),
        );
        assert!(err.contains(key), "import-motion, {key} = {name}: {err}");
        assert_eq!(
            std::fs::read(&victim_file).unwrap(),
            precious,
            "{key} = {name}"
        );
    }

    // A data file that is a link out of the folder is refused too, by every reader.
    #[cfg(unix)]
    {
        let evil = tmp.path().join("linked");
        copy_dir(&good, &evil);
        std::fs::remove_file(evil.join("rig.safetensors")).unwrap();
        std::os::unix::fs::symlink(&victim_file, evil.join("rig.safetensors")).unwrap();
        let err = run_err(skelgs().args(["asset", "check"]).arg(&evil));
        assert!(err.contains("outside the folder"), "{err}");
        let err = run_err(
            skelgs()
                .arg("edit")
                .arg(&evil)
                .args(["--speed", "2", "--out"])
                .arg(tmp.path().join("e2")),
        );
        assert!(err.contains("outside the folder"), "{err}");
        assert_eq!(std::fs::read(&victim_file).unwrap(), precious);
    }
}

/// A re-rig stopped between its writes (simulated exactly: the new rig's files with the
/// old manifest) is refused by the check, naming the file; `rig` runs again over it, and
/// `fit --resume` redoes the rig and what was fitted on it, ending equal to an
/// uninterrupted fit.
#[test]
fn a_half_landed_rig_is_caught_and_mended() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), "worm", 3);
    let whole = tmp.path().join("whole");
    run_ok(&mut fit(tmp.path(), &data, &whole, &[]));
    // Another rig of the same model: fewer joints.
    let rerigged = tmp.path().join("rerigged");
    copy_dir(&whole, &rerigged);
    run_ok(
        skelgs()
            .arg("rig")
            .arg(&rerigged)
            .args(["--max-joints", "3"]),
    );
    assert_ne!(
        std::fs::read(rerigged.join("rig.safetensors")).unwrap(),
        std::fs::read(whole.join("rig.safetensors")).unwrap()
    );
    for partial in [
        &["rig.safetensors"][..],
        &["rig.safetensors", "surface.ply"],
    ] {
        let torn = tmp.path().join("torn");
        let _ = std::fs::remove_dir_all(&torn);
        copy_dir(&whole, &torn);
        for f in partial {
            std::fs::copy(rerigged.join(f), torn.join(f)).unwrap();
        }
        let err = run_err(skelgs().args(["asset", "check"]).arg(&torn));
        assert!(
            err.contains("rig.safetensors") && err.contains("is not what asset.json recorded"),
            "{err}"
        );
        // Nothing reads it as if it were whole.
        let err = run_err(
            skelgs()
                .arg("render")
                .arg(&torn)
                .args(["--frame", "1", "--size", "24x24", "--out"])
                .arg(tmp.path().join("r.png")),
        );
        assert!(err.contains("rig.safetensors"), "{err}");
        let (ok, out) = output(&mut fit(tmp.path(), &data, &torn, &["--resume"]));
        assert!(
            ok && out.contains("static: kept")
                && out.contains("rig: redone (rig.safetensors changed)"),
            "{out}"
        );
        run_ok(skelgs().args(["asset", "check"]).arg(&torn));
        assert_same_files(&torn, &whole, "resumed after a torn rig");
    }
    // The same re-rig run again over the torn folder lands whole.
    let torn = tmp.path().join("torn_again");
    copy_dir(&whole, &torn);
    std::fs::copy(
        rerigged.join("rig.safetensors"),
        torn.join("rig.safetensors"),
    )
    .unwrap();
    run_ok(skelgs().arg("rig").arg(&torn).args(["--max-joints", "3"]));
    run_ok(skelgs().args(["asset", "check"]).arg(&torn));
    assert_same_files(&torn, &rerigged, "the re-rig run again");
}

#[test]
fn a_later_stage_on_another_dataset_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let d1 = dataset(tmp.path(), "two", 2);
    let d2 = dataset(tmp.path(), "three", 3);
    let asset = tmp.path().join("asset");
    run_ok(&mut fit(tmp.path(), &d1, &asset, &[]));
    let before = computed_files(&asset);
    let err = run_err(&mut fit(tmp.path(), &d2, &asset, &["--stages", "rigid"]));
    assert!(
        err.contains("2 frames") && err.contains("3 frames") && err.contains("three"),
        "{err}"
    );
    assert!(computed_files(&asset) == before, "the asset is untouched");
    run_ok(skelgs().args(["asset", "check"]).arg(&asset));
    // With --resume the other dataset's stages are not "kept" either: they are redone.
    let (ok, out) = output(&mut fit(tmp.path(), &d2, &asset, &["--resume"]));
    assert!(
        ok && !out.contains(": kept (") && out.contains("the static stage starts afresh"),
        "{out}"
    );
    run_ok(skelgs().args(["asset", "check"]).arg(&asset));
    assert_eq!(manifest(&asset)["frames"], 3);
}

/// The data files of `dir` with their bytes, to see which a running command has changed.
fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| {
            let p = e.ok()?.path();
            let name = p.file_name()?.to_string_lossy().to_string();
            let data =
                name == "asset.json" || name.ends_with(".ply") || name.ends_with(".safetensors");
            (data && !name.starts_with('.') && !name.starts_with("checkpoint_"))
                .then(|| Some((name, std::fs::read(&p).ok()?)))
                .flatten()
        })
        .collect();
    files.sort();
    files
}

/// Runs `cmd` on a copy of `base` at `dir` and kills it (SIGKILL) as soon as it has
/// changed `after` of the files it writes (0: at its first write), polling the folder;
/// returns whether the command finished before it could be killed.
fn kill_after_writes(base: &Path, dir: &Path, mut cmd: Command, after: usize) -> bool {
    let _ = std::fs::remove_dir_all(dir);
    copy_dir(base, dir);
    let start = snapshot(dir);
    let mut child = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    loop {
        if child.try_wait().unwrap().is_some() {
            return true;
        }
        let now = snapshot(dir);
        let changed = now.iter().filter(|f| !start.contains(f)).count();
        if changed > after {
            let _ = child.kill();
            child.wait().unwrap();
            return false;
        }
        std::thread::sleep(std::time::Duration::from_micros(200));
    }
}

/// What a manifest says its data files hold (their digests), to tell which asset a
/// folder is.
fn recorded(dir: &Path) -> serde_json::Value {
    manifest(dir)["digests"].clone()
}

/// Every command that changes an asset in place, killed right after each of its writes
/// and at random moments, leaves a folder that either fails `asset check` or passes it,
/// renders and is the old asset or the new one; `fit --resume` then lands it whole, and
/// a killed `rig` can also simply be run again.
#[test]
fn commands_that_change_an_asset_in_place_survive_a_kill_between_their_writes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), "worm", 3);
    let base = tmp.path().join("base");
    run_ok(&mut fit(tmp.path(), &data, &base, &[]));
    // The motion played twice as fast: an import that changes the asset.
    let fast = tmp.path().join("fast");
    run_ok(
        skelgs()
            .arg("edit")
            .arg(&base)
            .args(["--speed", "2", "--out"])
            .arg(&fast),
    );
    let fast_bvh = tmp.path().join("fast.bvh");
    run_ok(
        skelgs()
            .arg("export")
            .arg(&fast)
            .arg("--bvh")
            .arg(&fast_bvh),
    );

    let work = tmp.path().join("work");
    let rig = |dir: &Path| {
        let mut c = skelgs();
        c.arg("rig").arg(dir).args(["--max-joints", "3"]);
        c
    };
    // The rigid stage refitted with fewer steps: other poses than the fit's.
    let other = tmp.path().join("other.toml");
    std::fs::write(
        &other,
        CONFIG.replace("[rigid]\nsteps = 12", "[rigid]\nsteps = 6"),
    )
    .unwrap();
    let rigid = |dir: &Path, resume: bool| {
        let mut c = skelgs();
        c.arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--stages", "rigid", "--config"])
            .arg(&other)
            .arg("--out")
            .arg(dir);
        if resume {
            c.arg("--resume");
        }
        c
    };
    let import = |dir: &Path| {
        let mut c = skelgs();
        c.arg("import-motion")
            .arg(dir)
            .arg(&fast_bvh)
            .arg("--out")
            .arg(dir);
        c
    };
    let resume_fit = |dir: &Path| fit(tmp.path(), &data, dir, &["--resume"]);
    // Each command, and how a user mends a folder it was killed in: with what result
    // (true: the command's own, false: the fit's).
    type Make<'a> = &'a dyn Fn(&Path) -> Command;
    let commands: [(&str, Make, Make, bool); 3] = [
        ("rig", &rig, &rig, true),
        (
            "fit --stages rigid",
            &|d: &Path| rigid(d, false),
            &|d: &Path| rigid(d, false),
            true,
        ),
        ("import-motion in place", &import, &resume_fit, false),
    ];
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    for (label, make, mend, own) in commands {
        let reference = tmp.path().join("reference");
        let _ = std::fs::remove_dir_all(&reference);
        copy_dir(&base, &reference);
        run_ok(&mut make(&reference));
        run_ok(skelgs().args(["asset", "check"]).arg(&reference));
        let old = snapshot(&base);
        let writes = snapshot(&reference)
            .iter()
            .filter(|f| !old.contains(f))
            .count();
        assert!(writes >= 2, "{label} changes {writes} file(s)");
        let mut points: Vec<Option<usize>> = (0..writes).map(Some).collect();
        points.extend([None, None]);
        for (i, point) in points.iter().enumerate() {
            let finished = match point {
                Some(after) => kill_after_writes(&base, &work, make(&work), *after),
                None => {
                    rng ^= rng << 13;
                    rng ^= rng >> 7;
                    rng ^= rng << 17;
                    let _ = std::fs::remove_dir_all(&work);
                    copy_dir(&base, &work);
                    let mut child = make(&work)
                        .stdout(Stdio::null())
                        .stderr(Stdio::null())
                        .spawn()
                        .unwrap();
                    std::thread::sleep(std::time::Duration::from_millis(rng % 1500));
                    let done = child.try_wait().unwrap().is_some();
                    let _ = child.kill();
                    child.wait().unwrap();
                    done
                }
            };
            let what = format!("{label}, kill point {i} ({point:?}, finished: {finished})");
            let (valid, report) = output(skelgs().args(["asset", "check"]).arg(&work));
            if valid {
                run_ok(
                    skelgs()
                        .arg("render")
                        .arg(&work)
                        .args(["--frame", "1", "--size", "24x24", "--out"])
                        .arg(tmp.path().join("k.png")),
                );
                let now = recorded(&work);
                assert!(
                    now == recorded(&base) || now == recorded(&reference),
                    "{what}: passes the check, but is neither the old asset nor the new one"
                );
            } else {
                assert!(
                    report.contains("is not what asset.json recorded"),
                    "{what}: {report}"
                );
            }
            // Mended, it is the command's result (or the fit's, which keeps an import
            // that landed whole) again.
            let landed = valid && recorded(&work) == recorded(&reference);
            run_ok(&mut mend(&work));
            run_ok(skelgs().args(["asset", "check"]).arg(&work));
            let want = if own || landed { &reference } else { &base };
            assert_eq!(
                recorded(&work),
                recorded(want),
                "{what}: mended to something else"
            );
        }
    }
}

/// `--resume` without `--frame` continues the fit at the canonical frame it was started
/// with, not at the default middle frame (which would redo every stage).
#[test]
fn a_resumed_fit_keeps_its_canonical_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), "worm", 3);
    let asset = tmp.path().join("asset");
    run_ok(&mut fit(tmp.path(), &data, &asset, &["--frame", "0"]));
    let (ok, out) = output(&mut fit(tmp.path(), &data, &asset, &["--resume"]));
    assert!(ok, "{out}");
    for stage in ["static", "rig", "rigid", "nonrigid"] {
        assert!(out.contains(&format!("{stage}: kept (")), "{stage}: {out}");
    }
    assert_eq!(manifest(&asset)["canonical_frame"], 0);
}

/// A negative skin index is named as the number it is, not as a wrapped u32.
#[test]
fn a_negative_skin_index_is_shown_as_written() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), "worm", 2);
    let asset = tmp.path().join("asset");
    run_ok(&mut fit(
        tmp.path(),
        &data,
        &asset,
        &["--stages", "static,rig"],
    ));
    let path = asset.join("rig.safetensors");
    let file = TensorFile::open(&path).unwrap();
    let (ishape, wshape) = (
        file.shape("skin_indices").unwrap(),
        file.shape("skin_weights").unwrap(),
    );
    let mut indices = file.i32("skin_indices", &ishape).unwrap();
    let weights = file.f32("skin_weights", &wshape).unwrap();
    indices[0] = -1;
    tensors::write(
        &path,
        &[
            NamedTensor::i32("skin_indices", &ishape, &indices),
            NamedTensor::f32("skin_weights", &wshape, &weights),
        ],
    )
    .unwrap();
    let err = run_err(skelgs().args(["asset", "check"]).arg(&asset));
    assert!(
        err.contains("skin_indices[0, 0] is -1") && !err.contains("4294967295"),
        "{err}"
    );
}
