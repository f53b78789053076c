//! Shared by the reader mutation tests: a counting global allocator (largest single
//! request per thread; requests above [`REFUSE_ABOVE`] are refused), a harness that
//! runs one mutated input in-process (no panic, no oversized allocation, a named error
//! or a valid result) and tallies the outcomes into a table, and the mutations.
//!
//! Each test file is its own binary, so each installs this allocator once.

#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde_json::Value;

/// Requests above this are refused (the allocator returns null, which aborts).
pub const REFUSE_ABOVE: usize = 1 << 30;
/// A case whose largest single request exceeds this counts as an oversized allocation.
pub const CASE_BOUND: usize = 256 << 20;

pub struct CountingAlloc;

static REFUSED: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    static CASE_MAX: Cell<usize> = const { Cell::new(0) };
}

fn record(size: usize) -> bool {
    let _ = CASE_MAX.try_with(|m| {
        if size > m.get() {
            m.set(size)
        }
    });
    if size > REFUSE_ABOVE {
        REFUSED.fetch_add(1, Ordering::Relaxed);
        return false;
    }
    true
}

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !record(layout.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !record(layout.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if !record(new_size) {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

/// How one case ended.
#[derive(Debug, PartialEq)]
pub enum Outcome {
    Named,
    Valid,
    Panic(String),
    Oversized(usize),
    /// An error that does not name the file.
    Unnamed(String),
    /// `Ok` with a result that fails the validity check.
    Garbage(String),
    /// Skipped by `SKELGS_MUTATION_SKIP` (a case known to abort or hang).
    Skipped,
}

/// The outcomes of one reader's cases.
pub struct Tally {
    pub reader: String,
    pub cases: usize,
    pub named: usize,
    pub valid: usize,
    pub panics: usize,
    pub oversized: usize,
    pub unnamed: usize,
    pub garbage: usize,
    pub skipped: usize,
    pub max_alloc: usize,
    pub failures: Vec<String>,
    skip: Vec<String>,
    trace: bool,
}

static WATCH: Mutex<Option<(String, Instant)>> = Mutex::new(None);

/// A watchdog: a case running for more than 20 s is reported (label) and the process
/// aborted, so a hang shows which input hangs.
fn start_watchdog() {
    static STARTED: std::sync::Once = std::sync::Once::new();
    STARTED.call_once(|| {
        std::thread::spawn(|| loop {
            std::thread::sleep(Duration::from_millis(500));
            if let Some((label, since)) = WATCH.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
                if since.elapsed() > Duration::from_secs(20) {
                    eprintln!("HANG: case {label} ran for more than 20 s");
                    std::process::abort();
                }
            }
        });
    });
}

impl Tally {
    pub fn new(reader: &str) -> Tally {
        start_watchdog();
        Tally {
            reader: reader.to_string(),
            cases: 0,
            named: 0,
            valid: 0,
            panics: 0,
            oversized: 0,
            unnamed: 0,
            garbage: 0,
            skipped: 0,
            max_alloc: 0,
            failures: Vec::new(),
            skip: std::env::var("SKELGS_MUTATION_SKIP")
                .map(|s| s.split(',').map(str::to_string).collect())
                .unwrap_or_default(),
            trace: std::env::var_os("SKELGS_MUTATION_TRACE").is_some(),
        }
    }

    /// Runs one case: `read` must not panic or allocate above [`CASE_BOUND`] in one
    /// request, and must return an error naming `origin` or a result `valid` accepts
    /// (`valid` returns why a result is garbage).
    pub fn case<T, E: std::fmt::Display>(
        &mut self,
        label: &str,
        origin: &str,
        read: impl FnOnce() -> Result<T, E>,
        valid: impl FnOnce(&T) -> Result<(), String>,
    ) -> Outcome {
        self.cases += 1;
        if self.skip.iter().any(|s| s == label) {
            self.skipped += 1;
            self.failures
                .push(format!("{label}: skipped (known to abort or hang)"));
            return Outcome::Skipped;
        }
        if self.trace {
            eprintln!("case {label}");
        }
        *WATCH.lock().unwrap_or_else(|e| e.into_inner()) =
            Some((label.to_string(), Instant::now()));
        CASE_MAX.with(|m| m.set(0));
        let result = catch_unwind(AssertUnwindSafe(read));
        let max = CASE_MAX.with(|m| m.get());
        *WATCH.lock().unwrap_or_else(|e| e.into_inner()) = None;
        self.max_alloc = self.max_alloc.max(max);
        let outcome = match result {
            Err(payload) => {
                let msg = payload
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                Outcome::Panic(msg)
            }
            Ok(_) if max > CASE_BOUND => Outcome::Oversized(max),
            Ok(Err(e)) => {
                let text = e.to_string();
                if text.contains(origin) && text.len() > origin.len() + 4 {
                    Outcome::Named
                } else {
                    Outcome::Unnamed(text)
                }
            }
            Ok(Ok(value)) => match valid(&value) {
                Ok(()) => Outcome::Valid,
                Err(why) => Outcome::Garbage(why),
            },
        };
        match &outcome {
            Outcome::Named => self.named += 1,
            Outcome::Valid => self.valid += 1,
            Outcome::Panic(m) => {
                self.panics += 1;
                self.failures.push(format!("{label}: panic: {m}"));
            }
            Outcome::Oversized(n) => {
                self.oversized += 1;
                self.failures
                    .push(format!("{label}: single allocation of {n} bytes"));
            }
            Outcome::Unnamed(m) => {
                self.unnamed += 1;
                self.failures
                    .push(format!("{label}: error without the file's name: {m}"));
            }
            Outcome::Garbage(m) => {
                self.garbage += 1;
                self.failures
                    .push(format!("{label}: accepted garbage: {m}"));
            }
            Outcome::Skipped => {}
        }
        outcome
    }

    /// Prints the table (and the first failures), then asserts there are none.
    pub fn finish(self) {
        eprintln!(
            "\n| reader | cases | named errors | accepted valid | panics | oversized allocations | unnamed errors | accepted garbage | skipped (abort/hang) | largest single allocation |"
        );
        eprintln!("|---|---|---|---|---|---|---|---|---|---|");
        eprintln!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} MiB |",
            self.reader,
            self.cases,
            self.named,
            self.valid,
            self.panics,
            self.oversized,
            self.unnamed,
            self.garbage,
            self.skipped,
            self.max_alloc as f64 / (1 << 20) as f64
        );
        for f in self.failures.iter().take(60) {
            eprintln!("  {f}");
        }
        if self.failures.len() > 60 {
            eprintln!("  … and {} more", self.failures.len() - 60);
        }
        assert!(
            self.failures.is_empty(),
            "{}: {} of {} cases failed (see the table above)",
            self.reader,
            self.failures.len(),
            self.cases
        );
        assert!(
            self.cases >= 100,
            "{}: only {} cases",
            self.reader,
            self.cases
        );
    }
}

/// Silences the default panic message while cases run (panics are counted instead).
pub fn quiet_panics() {
    std::panic::set_hook(Box::new(|_| {}));
}

/// A small deterministic generator (xorshift64*).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed.max(1))
    }
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Truncation points: every length below 40, then about `n` spread over the rest.
pub fn truncation_points(len: usize, n: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..len.min(40)).collect();
    let step = (len / n.max(1)).max(1);
    v.extend((40..len).step_by(step));
    v.push(len.saturating_sub(1));
    v.sort();
    v.dedup();
    v
}

/// JSON paths (as index lists into objects' keys / arrays) of every leaf number.
#[derive(Clone, Debug)]
pub enum Step {
    Key(String),
    Index(usize),
}

/// Every value of `v` with its path, depth first, each before its children.
fn walk(v: &Value) -> Vec<(Vec<Step>, &Value)> {
    fn go<'v>(v: &'v Value, path: &mut Vec<Step>, out: &mut Vec<(Vec<Step>, &'v Value)>) {
        out.push((path.clone(), v));
        let children: Vec<(Step, &Value)> = match v {
            Value::Array(a) => a
                .iter()
                .enumerate()
                .map(|(i, x)| (Step::Index(i), x))
                .collect(),
            Value::Object(o) => o.iter().map(|(k, x)| (Step::Key(k.clone()), x)).collect(),
            _ => Vec::new(),
        };
        for (step, x) in children {
            path.push(step);
            go(x, path, out);
            path.pop();
        }
    }
    let mut out = Vec::new();
    go(v, &mut Vec::new(), &mut out);
    out
}

/// Paths of every number.
pub fn number_paths(v: &Value) -> Vec<Vec<Step>> {
    walk(v)
        .into_iter()
        .filter(|(_, x)| x.is_number())
        .map(|(p, _)| p)
        .collect()
}

/// Paths of every object key (for dropping and duplicating keys).
pub fn key_paths(v: &Value) -> Vec<Vec<Step>> {
    walk(v)
        .into_iter()
        .filter(|(p, _)| matches!(p.last(), Some(Step::Key(_))))
        .map(|(p, _)| p)
        .collect()
}

/// Paths of every leaf (anything but an array or object).
pub fn leaf_paths(v: &Value) -> Vec<Vec<Step>> {
    walk(v)
        .into_iter()
        .filter(|(_, x)| !x.is_array() && !x.is_object())
        .map(|(p, _)| p)
        .collect()
}

pub fn path_text(path: &[Step]) -> String {
    path.iter()
        .map(|s| match s {
            Step::Key(k) => format!(".{k}"),
            Step::Index(i) => format!("[{i}]"),
        })
        .collect()
}

pub fn get_mut<'a>(v: &'a mut Value, path: &[Step]) -> Option<&'a mut Value> {
    let mut at = v;
    for s in path {
        at = match s {
            Step::Key(k) => at.get_mut(k.as_str())?,
            Step::Index(i) => at.get_mut(*i)?,
        };
    }
    Some(at)
}

/// The value with the key at `path` removed.
pub fn drop_key(v: &Value, path: &[Step]) -> Value {
    let mut v = v.clone();
    if let (Some(Step::Key(k)), Some(parent)) =
        (path.last(), get_mut(&mut v, &path[..path.len() - 1]))
    {
        if let Some(o) = parent.as_object_mut() {
            o.remove(k);
        }
    }
    v
}

/// JSON text of `v` with the key at `path` written twice (the second time with
/// `second` as its value).
pub fn duplicate_key_text(v: &Value, path: &[Step], second: &Value) -> String {
    fn write(
        v: &Value,
        here: &mut Vec<String>,
        target: &[String],
        second: &Value,
        out: &mut String,
    ) {
        match v {
            Value::Object(o) => {
                out.push('{');
                let mut first = true;
                for (k, x) in o {
                    if !first {
                        out.push(',');
                    }
                    first = false;
                    out.push_str(&serde_json::to_string(k).unwrap());
                    out.push(':');
                    here.push(format!(".{k}"));
                    write(x, here, target, second, out);
                    if here.as_slice() == target {
                        out.push(',');
                        out.push_str(&serde_json::to_string(k).unwrap());
                        out.push(':');
                        out.push_str(&serde_json::to_string(second).unwrap());
                    }
                    here.pop();
                }
                out.push('}');
            }
            Value::Array(a) => {
                out.push('[');
                for (i, x) in a.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    here.push(format!("[{i}]"));
                    write(x, here, target, second, out);
                    here.pop();
                }
                out.push(']');
            }
            other => out.push_str(&serde_json::to_string(other).unwrap()),
        }
    }
    let target: Vec<String> = path
        .iter()
        .map(|s| match s {
            Step::Key(k) => format!(".{k}"),
            Step::Index(i) => format!("[{i}]"),
        })
        .collect();
    let mut out = String::new();
    write(v, &mut Vec::new(), &target, second, &mut out);
    out
}

/// The JSON and BIN chunks of a GLB (as written by the crate's writers).
pub fn split_glb(bytes: &[u8]) -> (Value, Vec<u8>) {
    let json_len = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let json: Value = serde_json::from_slice(&bytes[20..20 + json_len]).unwrap();
    let rest = &bytes[20 + json_len..];
    let bin = if rest.len() >= 8 {
        let bin_len = u32::from_le_bytes(rest[0..4].try_into().unwrap()) as usize;
        rest[8..8 + bin_len].to_vec()
    } else {
        Vec::new()
    };
    (json, bin)
}

/// Byte ranges in BIN of the first and last element of every accessor (float data).
pub fn accessor_elements(json: &Value) -> Vec<(usize, String, usize, usize)> {
    let mut out = Vec::new();
    let views = json["bufferViews"].as_array().cloned().unwrap_or_default();
    for (i, a) in json["accessors"]
        .as_array()
        .cloned()
        .unwrap_or_default()
        .iter()
        .enumerate()
    {
        let Some(view) = a["bufferView"].as_u64().and_then(|v| views.get(v as usize)) else {
            continue;
        };
        if a["componentType"].as_u64() != Some(5126) {
            continue;
        }
        let width = match a["type"].as_str().unwrap_or("") {
            "SCALAR" => 1,
            "VEC2" => 2,
            "VEC3" => 3,
            "VEC4" => 4,
            "MAT4" => 16,
            _ => continue,
        };
        let base = view["byteOffset"].as_u64().unwrap_or(0) as usize
            + a["byteOffset"].as_u64().unwrap_or(0) as usize;
        let stride = view["byteStride"]
            .as_u64()
            .map_or(4 * width, |s| s as usize);
        let count = a["count"].as_u64().unwrap_or(0) as usize;
        if count == 0 {
            continue;
        }
        out.push((i, "first".into(), base, 4 * width));
        out.push((i, "last".into(), base + stride * (count - 1), 4 * width));
    }
    out
}

/// The number values every numeric leaf is set to.
pub fn json_numbers() -> Vec<(&'static str, Value)> {
    vec![
        ("0", serde_json::json!(0)),
        ("-1", serde_json::json!(-1)),
        ("999", serde_json::json!(999)),
        ("2^32", serde_json::json!(4294967296u64)),
        ("1e30", serde_json::json!(1e30)),
        ("-1e30", serde_json::json!(-1e30)),
        ("0.5", serde_json::json!(0.5)),
    ]
}

/// The f32 values written over binary data.
pub fn float_poison() -> Vec<(&'static str, f32)> {
    vec![
        ("NaN", f32::NAN),
        ("+inf", f32::INFINITY),
        ("-inf", f32::NEG_INFINITY),
        ("0", 0.0),
        ("-1", -1.0),
        ("1e30", 1e30),
        ("1e6", 1e6),
    ]
}

/// Deterministic mutations of a GLB: truncations, byte flips, inflated chunk lengths,
/// every numeric leaf of the JSON chunk set to each of [`json_numbers`] (at most
/// `max_leaves` leaves, spread over the document), every key dropped and duplicated,
/// the first and last element of every float accessor set to each of
/// [`float_poison`], and a few structural changes (cubic-spline samplers, strides,
/// sparse accessors, degenerate node transforms, a node cycle).
pub fn glb_mutations(name: &str, bytes: &[u8], max_leaves: usize) -> Vec<(String, Vec<u8>)> {
    use serde_json::json;
    let mut out: Vec<(String, Vec<u8>)> = Vec::new();
    for n in truncation_points(bytes.len(), 60) {
        out.push((format!("{name} truncated to {n}"), bytes[..n].to_vec()));
    }
    let mut rng = Rng::new(0x5eed ^ bytes.len() as u64);
    for _ in 0..60 {
        let at = rng.below(bytes.len());
        let mut b = bytes.to_vec();
        b[at] ^= 0xff;
        out.push((format!("{name} byte {at} flipped"), b));
    }
    for (what, at) in [("total length", 8), ("JSON chunk length", 12)] {
        for v in [0u32, 1, 0x7fff_fff0, u32::MAX] {
            let mut b = bytes.to_vec();
            b[at..at + 4].copy_from_slice(&v.to_le_bytes());
            out.push((format!("{name} {what} = {v}"), b));
        }
    }
    let (doc, bin) = split_glb(bytes);
    let json_len = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    if bytes.len() >= 20 + json_len + 8 {
        for v in [0u32, 1, 0x7fff_fff0, u32::MAX] {
            let mut b = bytes.to_vec();
            b[20 + json_len..24 + json_len].copy_from_slice(&v.to_le_bytes());
            out.push((format!("{name} BIN chunk length = {v}"), b));
        }
    }
    let pack =
        |doc: &Value, bin: &[u8]| skelgs_rig::gltf_io::glb(&serde_json::to_vec(doc).unwrap(), bin);
    let leaves = number_paths(&doc);
    let stride = leaves.len().div_ceil(max_leaves.max(1)).max(1);
    for path in leaves.iter().step_by(stride) {
        for (label, value) in json_numbers() {
            let mut d = doc.clone();
            *get_mut(&mut d, path).unwrap() = value;
            out.push((
                format!("{name} {} = {label}", path_text(path)),
                pack(&d, &bin),
            ));
        }
    }
    let keys = key_paths(&doc);
    let stride = keys.len().div_ceil(max_leaves.max(1)).max(1);
    for path in keys.iter().step_by(stride) {
        out.push((
            format!("{name} {} dropped", path_text(path)),
            pack(&drop_key(&doc, path), &bin),
        ));
        let mut at = doc.clone();
        let second = get_mut(&mut at, path).unwrap().clone();
        let text = duplicate_key_text(&doc, path, &second);
        out.push((
            format!("{name} {} duplicated", path_text(path)),
            skelgs_rig::gltf_io::glb(text.as_bytes(), &bin),
        ));
    }
    for (accessor, which, at, len) in accessor_elements(&doc) {
        for (label, v) in float_poison() {
            let mut b = bin.clone();
            if at + len > b.len() {
                continue;
            }
            for k in (at..at + len).step_by(4) {
                b[k..k + 4].copy_from_slice(&v.to_le_bytes());
            }
            out.push((
                format!("{name} accessor {accessor} {which} element = {label}"),
                pack(&doc, &b),
            ));
        }
    }
    // Structural changes.
    let mut structural: Vec<(String, Value)> = Vec::new();
    let count = |key: &str| doc[key].as_array().map_or(0, |a| a.len());
    for i in 0..count("animations") {
        for s in 0..doc["animations"][i]["samplers"]
            .as_array()
            .map_or(0, |a| a.len())
        {
            let mut d = doc.clone();
            d["animations"][i]["samplers"][s]["interpolation"] = json!("CUBICSPLINE");
            structural.push((format!("animation {i} sampler {s} CUBICSPLINE"), d.clone()));
            d["animations"][i]["samplers"][s]["interpolation"] = json!("BEZIER");
            structural.push((format!("animation {i} sampler {s} BEZIER"), d));
        }
        let mut d = doc.clone();
        d["animations"][i]["channels"][0]["target"]["path"] = json!("weights");
        structural.push((format!("animation {i} channel 0 path weights"), d.clone()));
        d["animations"][i]["channels"][0]["target"]["path"] = json!("bogus");
        structural.push((format!("animation {i} channel 0 path bogus"), d));
    }
    for v in 0..count("bufferViews").min(8) {
        for s in [1, 2, 3, 255, 1000] {
            let mut d = doc.clone();
            d["bufferViews"][v]["byteStride"] = json!(s);
            structural.push((format!("bufferView {v} byteStride {s}"), d));
        }
    }
    for a in 0..count("accessors").min(8) {
        for (label, kind, component) in [
            ("SCALAR u8", "SCALAR", 5121),
            ("VEC2 f32", "VEC2", 5126),
            ("MAT4 f32", "MAT4", 5126),
            ("VEC4 i16", "VEC4", 5122),
            ("VEC3 bogus", "VEC3", 1234),
        ] {
            let mut d = doc.clone();
            d["accessors"][a]["type"] = json!(kind);
            d["accessors"][a]["componentType"] = json!(component);
            structural.push((format!("accessor {a} as {label}"), d));
        }
        let mut d = doc.clone();
        d["accessors"][a]["sparse"] = json!({"count": 1, "indices": {"bufferView": 0, "componentType": 5125}, "values": {"bufferView": 0}});
        structural.push((format!("accessor {a} sparse"), d.clone()));
        d["accessors"][a]
            .as_object_mut()
            .unwrap()
            .remove("bufferView");
        structural.push((format!("accessor {a} sparse without bufferView"), d));
    }
    let nodes = count("nodes");
    for n in 0..nodes.min(6) {
        for (label, key, value) in [
            ("scale 0", "scale", json!([0.0, 0.0, 0.0])),
            ("scale 1e30", "scale", json!([1e30, 1e30, 1e30])),
            ("rotation 0", "rotation", json!([0.0, 0.0, 0.0, 0.0])),
            ("rotation 1e30", "rotation", json!([1e30, 0.0, 0.0, 1.0])),
            ("matrix 0", "matrix", json!(vec![0.0; 16])),
            ("translation 1e30", "translation", json!([1e30, 0.0, 0.0])),
            ("children self", "children", json!([n])),
            ("children 0", "children", json!([0])),
            ("children 999", "children", json!([999])),
        ] {
            let mut d = doc.clone();
            d["nodes"][n][key] = value;
            structural.push((format!("node {n} {label}"), d));
        }
    }
    if nodes > 1 {
        let mut d = doc.clone();
        d["nodes"][nodes - 1]["children"] = json!([0]);
        structural.push(("last node's child is node 0 (cycle)".into(), d));
        let mut d = doc.clone();
        d["nodes"][nodes - 1]["children"] = json!([1]);
        structural.push(("node 1 has two parents".into(), d));
    }
    for s in 0..count("skins") {
        let mut d = doc.clone();
        d["skins"][s]["joints"] = json!([]);
        structural.push((format!("skin {s} no joints"), d.clone()));
        d["skins"][s]["joints"] = json!([0, 0]);
        structural.push((format!("skin {s} joint listed twice"), d));
    }
    for b in 0..count("buffers") {
        let mut d = doc.clone();
        d["buffers"][b]["uri"] = json!("missing.bin");
        structural.push((format!("buffer {b} external missing"), d.clone()));
        d["buffers"][b]["uri"] = json!("data:application/octet-stream;base64,AAAA");
        structural.push((format!("buffer {b} data uri"), d));
    }
    for (label, d) in structural {
        out.push((format!("{name} {label}"), pack(&d, &bin)));
    }
    out
}

/// Four joints: hips → spine → head, hips → leg (as the crate's unit tests).
pub fn four_joints() -> skelgs_rig::skeleton::Skeleton {
    use glam::Vec3;
    skelgs_rig::skeleton::Skeleton {
        names: vec!["hips".into(), "spine".into(), "head".into(), "leg".into()],
        parents: vec![-1, 0, 1, 0],
        positions: vec![
            Vec3::new(0.0, 0.1, 0.0),
            Vec3::new(0.0, 0.3, 0.0),
            Vec3::new(0.0, 0.5, 0.05),
            Vec3::new(0.1, -0.2, 0.0),
        ],
    }
}

/// A small motion on [`four_joints`].
pub fn small_motion(frames: usize) -> skelgs_rig::motion::Motion {
    use glam::{EulerRot, Quat, Vec3};
    let mut m = skelgs_rig::motion::Motion::rest(frames, 4);
    for t in 0..frames {
        let a = 0.2 * t as f32;
        m.set_rotation(
            1,
            t..=t,
            Quat::from_euler(EulerRot::XYZ, a, -0.5 * a, 0.1),
            0,
        )
        .unwrap();
        m.set_rotation(3, t..=t, Quat::from_rotation_z(-a), 0)
            .unwrap();
        m.set_root_translation(t..=t, Vec3::new(0.02 * t as f32, 0.0, -0.01), 0)
            .unwrap();
    }
    m
}

/// Why a skeleton is not a usable rig, if it is not.
pub fn check_skeleton(s: &skelgs_rig::skeleton::Skeleton) -> Result<(), String> {
    let n = s.names.len();
    if n == 0 || s.parents.len() != n || s.positions.len() != n {
        return Err(format!(
            "{n} names, {} parents, {} positions",
            s.parents.len(),
            s.positions.len()
        ));
    }
    for j in 0..n {
        let p = s.parents[j];
        if p >= j as i32 || p < -1 || (p == -1) != (j == 0) {
            return Err(format!("joint {j} has parent {p}"));
        }
        if !s.positions[j].is_finite() || s.positions[j].abs().max_element() > 1e7 {
            return Err(format!("joint {j} at {}", s.positions[j]));
        }
    }
    Ok(())
}

/// Why a motion is not usable on `joints` joints, if it is not.
pub fn check_motion(m: &skelgs_rig::motion::Motion, joints: usize) -> Result<(), String> {
    if m.frames == 0 || m.frames > 1_000_000 {
        return Err(format!("{} frames", m.frames));
    }
    if m.theta.len() != 4 * joints * m.frames || m.root.len() != 3 * m.frames {
        return Err(format!(
            "{} rotations values and {} root values for {} frames",
            m.theta.len(),
            m.root.len(),
            m.frames
        ));
    }
    for (i, q) in m.theta.chunks_exact(4).enumerate() {
        let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
        if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
            return Err(format!("rotation {i} has norm {n}"));
        }
    }
    if let Some(v) = m.root.iter().find(|v| !v.is_finite() || v.abs() > 1e7) {
        return Err(format!("root translation value {v}"));
    }
    Ok(())
}

/// `testdata/<rel>` of the repository.
pub fn testdata(rel: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .unwrap()
        .join("testdata")
        .join(rel)
}
