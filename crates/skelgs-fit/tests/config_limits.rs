//! Every numeric key of the fit configuration has a stated range (`FitConfig::limits`),
//! which a `--config` file and a stored configuration (asset.json, a checkpoint) are both
//! held to: a value just outside it is refused with the key, the value as written and the
//! range; its ends are accepted; the presets and the repository's configurations pass.

use std::collections::BTreeSet;

use skelgs_fit::asset::{Asset, ASSET_FORMAT};
use skelgs_fit::config::{FitConfig, Number, Preset, Range, StoredConfigError};

/// The numeric leaves of `value` as configuration keys (`rigid.window`,
/// `nonrigid.multires[1]`).
fn numeric_keys(value: &serde_json::Value, prefix: &str, out: &mut BTreeSet<String>) {
    match value {
        serde_json::Value::Number(_) => {
            out.insert(prefix.to_string());
        }
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                numeric_keys(v, &key, out);
            }
        }
        serde_json::Value::Array(a) => {
            for (i, v) in a.iter().enumerate() {
                numeric_keys(v, &format!("{prefix}[{i}]"), out);
            }
        }
        _ => {}
    }
}

fn presets() -> Vec<FitConfig> {
    let mut fixed = Preset::Quick.config();
    fixed.rigid.steps = Some(40);
    vec![
        Preset::Paper.config(),
        Preset::Quick.config(),
        Preset::CpuPrior.config(),
        fixed,
    ]
}

#[test]
fn every_numeric_key_has_a_stated_range() {
    for config in presets() {
        let mut keys = BTreeSet::new();
        numeric_keys(&serde_json::to_value(&config).unwrap(), "", &mut keys);
        let limited: Vec<String> = config.limits().into_iter().map(|l| l.key).collect();
        let unique: BTreeSet<String> = limited.iter().cloned().collect();
        assert_eq!(unique.len(), limited.len(), "a key listed twice");
        assert_eq!(unique, keys, "keys without a range, or ranges of no key");
    }
}

/// The TOML that sets `key` to the literal `v` in `config` (an entry of `multires`
/// rewrites the whole list).
fn toml_setting(config: &FitConfig, key: &str, v: &str) -> String {
    if let Some(i) = key
        .strip_prefix("nonrigid.multires[")
        .and_then(|s| s.strip_suffix(']'))
    {
        let i: usize = i.parse().unwrap();
        let mut list: Vec<String> = config
            .nonrigid
            .multires
            .iter()
            .map(|m| m.to_string())
            .collect();
        list[i] = v.to_string();
        return format!("[nonrigid]\nmultires = [{}]\n", list.join(", "));
    }
    match key.rsplit_once('.') {
        Some((table, leaf)) => format!("[{table}]\n{leaf} = {v}\n"),
        None => format!("{key} = {v}\n"),
    }
}

/// A TOML literal that reads back as exactly `v`.
fn literal(v: Number) -> String {
    match v {
        Number::Count(n) => n.to_string(),
        Number::Real(x) if x.is_nan() => "nan".into(),
        Number::Real(x) if x.is_infinite() => if x > 0.0 { "inf" } else { "-inf" }.into(),
        Number::Real(x) => format!("{x:?}"),
    }
}

/// Values just outside `range`, and far outside it.
fn outside(range: Range) -> Vec<Number> {
    match range {
        Range::Count(lo, hi) => {
            let mut v = Vec::new();
            if lo > 0 {
                v.push(lo - 1);
            }
            if hi < i64::MAX as u64 {
                v.push(hi + 1);
            }
            if hi < 4_000_000_000 {
                v.push(4_000_000_000);
            }
            v.into_iter().map(Number::Count).collect()
        }
        Range::Real {
            lo,
            lo_open,
            hi,
            hi_open,
        } => {
            let mut v = vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
            v.push(if lo_open { lo } else { lo - lo.abs().max(1.0) });
            v.push(if hi_open { hi } else { hi + hi.abs().max(1.0) });
            if hi < 1e30 {
                v.push(1e30);
            }
            v.into_iter().map(Number::Real).collect()
        }
    }
}

/// The value an error message shows for `key`: the word after `key: `.
fn shown<'a>(message: &'a str, key: &str) -> &'a str {
    let at = message.find(&format!("{key}: ")).unwrap() + key.len() + 2;
    message[at..].split(' ').next().unwrap()
}

#[test]
fn a_value_outside_its_range_is_refused_naming_key_value_and_range() {
    let base = Preset::Paper.config();
    let mut tried = 0;
    for limit in base.limits() {
        for v in outside(limit.range) {
            let text = toml_setting(&base, &limit.key, &literal(v));
            let e = FitConfig::from_toml(Preset::Paper, &text, "x.toml")
                .expect_err(&text)
                .to_string();
            let range = limit.range.to_string();
            assert!(
                e.starts_with(&format!("config x.toml: {}: ", limit.key))
                    && e.contains(&format!("is outside {range}")),
                "{text}: {e}"
            );
            // The value as written: it reads back as itself, in its shortest form
            // (0.2, not 0.20000000298023224).
            let word = shown(&e, &limit.key);
            match v {
                Number::Count(n) => assert_eq!(word, n.to_string(), "{e}"),
                Number::Real(x) => {
                    let back: f32 = word.parse().unwrap_or_else(|_| panic!("{e}"));
                    assert!(back == x || (back.is_nan() && x.is_nan()), "{e}");
                    if x.is_finite() {
                        let shortest = format!("{x}").len().min(format!("{x:e}").len());
                        assert!(word.len() <= shortest, "{e}");
                    }
                }
            }
            tried += 1;
        }
    }
    assert!(tried > 300, "{tried} cases");
}

#[test]
fn a_range_s_ends_are_accepted() {
    let base = Preset::Paper.config();
    // Ends that the rules between keys refuse: a position rate of 0 at one end of the
    // schedule only, densification starting after it stops.
    let coupled = |key: &str, lo: bool| {
        (lo && (key.ends_with(".lr.position_init") || key.ends_with(".lr.position_final")))
            || (!lo && key == "static.densify.from")
            || (lo && key == "static.densify.until")
    };
    for limit in base.limits() {
        let ends = match limit.range {
            Range::Count(lo, hi) => vec![
                (true, Some(Number::Count(lo))),
                (false, (hi <= i64::MAX as u64).then_some(Number::Count(hi))),
            ],
            Range::Real {
                lo,
                lo_open,
                hi,
                hi_open,
            } => vec![
                (true, (!lo_open).then_some(Number::Real(lo))),
                (false, (!hi_open).then_some(Number::Real(hi))),
            ],
        };
        for (is_lo, end) in ends {
            let Some(v) = end else { continue };
            if coupled(&limit.key, is_lo) {
                continue;
            }
            let text = toml_setting(&base, &limit.key, &literal(v));
            let c = FitConfig::from_toml(Preset::Paper, &text, "x.toml")
                .unwrap_or_else(|e| panic!("{text}: {e}"));
            let read = c.limits().into_iter().find(|l| l.key == limit.key).unwrap();
            assert_eq!(read.value, v, "{text}");
        }
    }
}

#[test]
fn the_issue_s_silent_accepts_are_refused() {
    for (toml, message) in [
        (
            "[rigid]\nsteps_per_frame = 0\n",
            "rigid.steps_per_frame: 0 is outside 1..=10000",
        ),
        (
            "[nonrigid]\nsteps = 0\n",
            "nonrigid.steps: 0 is outside 1..=1000000",
        ),
        (
            "[static]\nsteps = 0\n",
            "static.steps: 0 is outside 1..=1000000",
        ),
        (
            "[static]\ninit_radius = 1e7\n",
            "static.init_radius: 1e7 is outside [0, 1e6]",
        ),
        (
            "[nonrigid]\nbounds_padding = 1e9\n",
            "nonrigid.bounds_padding: 1e9 is outside [0, 10]",
        ),
        (
            "[rigid]\nwindow = 10000\n",
            "rigid.window: 10000 is outside 0..=16",
        ),
        (
            "[static.lr]\nopacity = 1.2\n",
            "static.lr.opacity: 1.2 is outside [0, 1)",
        ),
        (
            "[rigid]\nsweep = 1.1\n",
            "rigid.sweep: 1.1 is outside [0, 1]",
        ),
        (
            "[prior]\nviews_per_step = 4000000000\n",
            "prior.views_per_step: 4000000000 is outside 1..=16",
        ),
        (
            "[static.loss]\nlambda_rgb = 1e38\n",
            "static.loss.lambda_rgb: 1e38 is outside [0, 1e6]",
        ),
        // Beyond f32, where it would read as ±inf.
        (
            "[static]\ninit_radius = 1e39\n",
            "static.init_radius: 1e39 is outside [0, 1e6]",
        ),
        (
            "[shape_prior]\ndepth_offset = -2.5e300\n",
            "shape_prior.depth_offset: -2.5e300 is outside [-1e6, 1e6]",
        ),
        (
            "[shape_prior]\ndepth_offset = nan\n",
            "shape_prior.depth_offset: NaN is outside [-1e6, 1e6]",
        ),
        (
            "[rigid.refine_skin]\nlambda_prior = -0.5\n",
            "rigid.refine_skin.lambda_prior: -0.5 is outside [0, 1e6]",
        ),
        (
            "[nonrigid]\nlr_mlp_final = -1.6e-9\n",
            "nonrigid.lr_mlp_final: -1.6e-9 is outside (0, 1)",
        ),
        (
            "[nonrigid]\nmultires = []\n",
            "nonrigid.multires: [] has 0 scales",
        ),
    ] {
        let e = FitConfig::from_toml(Preset::Quick, toml, "c.toml")
            .expect_err(toml)
            .to_string();
        assert_eq!(
            e.strip_prefix("config c.toml: ")
                .map(|m| m.starts_with(message)),
            Some(true),
            "{toml}: {e}"
        );
    }
    // A value of the wrong type or sign names its key too.
    for (toml, message) in [
        (
            "[rigid]\nwindow = -1\n",
            "rigid.window: invalid value: integer `-1`, expected u32",
        ),
        (
            "seed = 2\n[static]\nsteps = 5000000000\n",
            "static.steps: invalid value: integer `5000000000`, expected u32",
        ),
        (
            "[nonrigid]\nsteps = 9\n[static.loss]\nrgb_loss = \"l7\"\n",
            "static.loss.rgb_loss: unknown variant `l7`",
        ),
        (
            "[rigid]\nwindow = 1\nwidow = 2\n",
            "rigid.widow: unknown field `widow`",
        ),
        ("static = 3\n", "static: invalid type: integer `3`"),
    ] {
        let e = FitConfig::from_toml(Preset::Quick, toml, "c.toml")
            .expect_err(toml)
            .to_string();
        assert_eq!(
            e.strip_prefix("config c.toml: ")
                .map(|m| m.starts_with(message)),
            Some(true),
            "{toml}: {e}"
        );
    }
    // A stage of no step is asked for by its whole count: the rest pose kept.
    let c = FitConfig::from_toml(Preset::Quick, "[rigid]\nsteps = 0\n", "c.toml").unwrap();
    assert_eq!(c.rigid.steps(8), 0);
}

#[test]
fn the_presets_and_the_repository_s_configurations_pass() {
    for c in presets() {
        c.validate().unwrap();
        let back = FitConfig::from_json(serde_json::to_value(&c).unwrap()).unwrap();
        assert_eq!(back, c);
    }
    // The --config files of crates/skelgs/tests/cli.rs, the studio's tests,
    // tools/shape_prior_table.sh and docs/performance.md.
    for text in [
        "seed = 3\n[static]\nsteps = 40\nnum_points = 600\ncheckpoint_every = 20\n",
        "[static]\nsteps = 60\nnum_points = 800\n[rigid]\nsteps = 40\n[nonrigid]\nsteps = 30\n",
        "[rigid]\nsteps = 0\n",
        "[static]\nsteps = 40\nnum_points = 600\n[rigid]\nsteps = 20\n[nonrigid]\nsteps = 10\n",
        "[static]\nsteps = 12\nnum_points = 400\n[rigid]\nsteps = 6\n[nonrigid]\nsteps = 5\n\
         [prior]\nviews_per_step = 1\n",
        "[static]\nsteps = 60\nnum_points = 500\ncheckpoint_every = 7\n[rig]\nresolution = 48\n\
         [rigid]\nsteps = 40\ncheckpoint_every = 7\n[nonrigid]\nsteps = 40\ncheckpoint_every = 7\n",
        "[static]\nsteps = 80\nnum_points = 1500\n[rigid]\nsteps = 40\n[rigid.simplify]\n\
         enabled = false\n[nonrigid]\nsteps = 30\n",
        "[shape_prior]\ndepth_offset = -0.237\n",
        "[nonrigid]\nsteps = 1000\n",
    ] {
        for preset in [Preset::Quick, Preset::Paper, Preset::CpuPrior] {
            FitConfig::from_toml(preset, text, "t.toml").unwrap_or_else(|e| panic!("{text}: {e}"));
        }
    }
    // The configurations the crate's own tests fit with.
    let mut c = Preset::Quick.config();
    c.static_stage.steps = 20;
    c.static_stage.num_points = 200;
    c.static_stage.checkpoint_every = 10;
    let d = &mut c.static_stage.densify;
    (d.from, d.until, d.every, d.opacity_reset_every) = (10, 50, 10, 30);
    c.rig.resolution = 32;
    c.rigid.steps = Some(4);
    c.rigid.checkpoint_every = 7;
    c.rigid.simplify.refit_steps_per_frame = 10;
    c.rigid.refine_skin.from = 0.4;
    c.rigid.sweep = 1.0;
    c.nonrigid.steps = 4;
    c.nonrigid.resolution = 4;
    c.prior.views_per_step = 2;
    c.validate().unwrap();
}

/// The paper preset as stored JSON, with `edit` applied.
fn stored(edit: impl FnOnce(&mut serde_json::Value)) -> serde_json::Value {
    let mut v = serde_json::to_value(Preset::Paper.config()).unwrap();
    edit(&mut v);
    v
}

#[test]
fn a_stored_configuration_is_held_to_the_same_ranges() {
    for (edit, key, message) in [
        (
            stored(|v| v["rigid"]["window"] = 10000.into()),
            "rigid.window",
            "10000 is outside 0..=16",
        ),
        (
            stored(|v| v["static"]["steps"] = 0.into()),
            "static.steps",
            "0 is outside 1..=1000000",
        ),
        (
            stored(|v| v["nonrigid"]["bounds_padding"] = 1e9.into()),
            "nonrigid.bounds_padding",
            "1e9 is outside [0, 10]",
        ),
        (
            stored(|v| v["static"]["densify"]["from"] = 5000.into()),
            "static.densify.from",
            "5000 is after densify.until (1000)",
        ),
    ] {
        match FitConfig::from_json(edit.clone()) {
            Err(StoredConfigError::Invalid { key: k, message: m }) => {
                assert_eq!((k.as_str(), m.starts_with(message)), (key, true), "{m}")
            }
            other => panic!("{key}: {other:?}"),
        }
        // Through the asset reader (asset check, render, fit --resume …): the manifest
        // is named with the key.
        let dir = tempfile::tempdir().unwrap();
        let manifest = serde_json::json!({"format": ASSET_FORMAT, "config": edit});
        std::fs::write(
            dir.path().join("asset.json"),
            serde_json::to_vec(&manifest).unwrap(),
        )
        .unwrap();
        let e = Asset::load(dir.path()).err().unwrap().to_string();
        assert!(
            e.contains("asset.json") && e.contains(&format!("{key}: {message}")),
            "{e}"
        );
    }
    // A layout error stays one.
    let e = FitConfig::from_json(stored(|v| v["rigid"]["window"] = "wide".into())).unwrap_err();
    assert!(matches!(e, StoredConfigError::Layout(_)), "{e}");
}

/// `a.{b,c}_{d,e}` as the names it stands for.
fn expand(pattern: &str) -> Vec<String> {
    let Some(open) = pattern.find('{') else {
        return vec![pattern.to_string()];
    };
    let close = open + pattern[open..].find('}').unwrap();
    pattern[open + 1..close]
        .split(',')
        .flat_map(|alt| {
            expand(&format!(
                "{}{alt}{}",
                &pattern[..open],
                &pattern[close + 1..]
            ))
        })
        .collect()
}

#[test]
fn docs_state_every_key_s_range() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/formats.md");
    let text = std::fs::read_to_string(path).unwrap();
    let section = text.split("### Configuration ranges").nth(1).unwrap();
    // Each row: the names its first cell stands for, and its range cell.
    let rows: Vec<(Vec<String>, &str)> = section
        .lines()
        .take_while(|l| !l.starts_with('#'))
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            let cells: Vec<&str> = l.split('|').collect();
            let names = cells[1]
                .split('`')
                .skip(1)
                .step_by(2)
                .flat_map(expand)
                .collect();
            (names, cells[2])
        })
        .collect();
    let matches = |name: &str, key: &str| match name.strip_prefix('*') {
        Some(tail) => key.ends_with(tail),
        None => name == key,
    };
    for limit in Preset::Paper.config().limits() {
        if limit.key == "seed" {
            continue;
        }
        let key = limit.key.split('[').next().unwrap();
        let range = limit.range.to_string();
        assert!(
            rows.iter()
                .any(|(names, cell)| names.iter().any(|n| matches(n, key))
                    && cell.contains(&range)),
            "docs/formats.md states no range {range} for {key}"
        );
    }
}
