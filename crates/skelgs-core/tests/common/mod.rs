//! Shared harness of the reader mutation tests (`mutation_*.rs`): a counting global
//! allocator, the outcome of one mutated input, and the summary table.
//!
//! Every case runs in-process under `catch_unwind` while the allocator records the
//! largest single request; requests above [`REFUSE_ABOVE`] are refused (null), so a
//! reader that sizes an allocation from an unchecked count cannot take the machine
//! down. A refused request aborts the process (Rust's allocation-failure handler), so
//! for a "before" measurement set `SKELGS_MUTATION_ISOLATE=1`: each case then runs in a
//! child process of this test binary, and an abort or a hang is counted instead of
//! ending the run.
#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Requests above this are refused (the allocator returns null).
pub const REFUSE_ABOVE: usize = 1 << 30;
/// A case passes only if no single allocation exceeded this.
pub const BOUND: usize = 256 << 20;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

pub struct CountingAlloc;

fn note(size: usize) -> bool {
    LARGEST.fetch_max(size, Ordering::Relaxed);
    size <= REFUSE_ABOVE
}

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if note(layout.size()) {
            unsafe { System.alloc(layout) }
        } else {
            std::ptr::null_mut()
        }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if note(layout.size()) {
            unsafe { System.alloc_zeroed(layout) }
        } else {
            std::ptr::null_mut()
        }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if note(new_size) {
            unsafe { System.realloc(ptr, layout, new_size) }
        } else {
            std::ptr::null_mut()
        }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

/// Tests of one binary share the allocator's record, so they run one at a time.
pub static SERIAL: Mutex<()> = Mutex::new(());

pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// What a reader made of one input.
pub enum Verdict {
    /// Refused, with this message.
    Error(String),
    /// Accepted; `true` when the result is itself valid.
    Accepted { valid: bool },
}

/// One mutated input.
pub struct Case<T> {
    pub label: String,
    pub input: T,
    /// The mutation breaks the input for certain: accepting it is silent garbage.
    pub must_fail: bool,
}

impl<T> Case<T> {
    pub fn new(label: impl Into<String>, input: T, must_fail: bool) -> Self {
        Case {
            label: label.into(),
            input,
            must_fail,
        }
    }
}

#[derive(Default)]
pub struct Tally {
    pub cases: usize,
    pub named_errors: usize,
    pub unnamed_errors: usize,
    pub accepted_valid: usize,
    pub accepted_bad: usize,
    pub panics: usize,
    pub oversized: usize,
    pub aborted: usize,
    pub hung: usize,
    pub largest: usize,
    pub failures: Vec<String>,
}

enum Outcome {
    Named,
    Unnamed(String),
    Valid,
    Bad(String),
    Panic(String),
    Oversized(usize),
    Aborted(String),
    Hung,
}

impl Outcome {
    fn code(&self) -> String {
        match self {
            Outcome::Named => "named".into(),
            Outcome::Unnamed(m) => format!("unnamed {m}"),
            Outcome::Valid => "valid".into(),
            Outcome::Bad(m) => format!("bad {m}"),
            Outcome::Panic(m) => format!("panic {m}"),
            Outcome::Oversized(n) => format!("oversized {n}"),
            Outcome::Aborted(m) => format!("aborted {m}"),
            Outcome::Hung => "hung".into(),
        }
    }
    fn parse(line: &str) -> Outcome {
        let (head, rest) = line.split_once(' ').unwrap_or((line, ""));
        match head {
            "named" => Outcome::Named,
            "unnamed" => Outcome::Unnamed(rest.into()),
            "valid" => Outcome::Valid,
            "bad" => Outcome::Bad(rest.into()),
            "panic" => Outcome::Panic(rest.into()),
            "oversized" => Outcome::Oversized(rest.parse().unwrap_or(0)),
            _ => Outcome::Aborted(line.into()),
        }
    }
}

fn one_line(s: &str) -> String {
    let s = s.replace('\n', " | ");
    if s.len() > 300 {
        let mut end = 300;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        format!("{}…", &s[..end])
    } else {
        s
    }
}

fn run_in_process<T>(case: &Case<T>, names: &str, run: &dyn Fn(&T) -> Verdict) -> (Outcome, usize) {
    LARGEST.store(0, Ordering::Relaxed);
    let result = catch_unwind(AssertUnwindSafe(|| run(&case.input)));
    let largest = LARGEST.load(Ordering::Relaxed);
    let outcome = match result {
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            Outcome::Panic(one_line(&msg))
        }
        Ok(_) if largest > BOUND => Outcome::Oversized(largest),
        Ok(Verdict::Error(m)) if m.contains(names) => Outcome::Named,
        Ok(Verdict::Error(m)) => Outcome::Unnamed(one_line(&m)),
        Ok(Verdict::Accepted { valid: true }) if !case.must_fail => Outcome::Valid,
        Ok(Verdict::Accepted { valid }) => Outcome::Bad(format!(
            "accepted (result valid: {valid}, but the mutation must be refused)"
        )),
    };
    (outcome, largest)
}

/// Runs every case and prints the summary table of `reader`. `names` is the text every
/// error must contain (the file name).
pub fn run_cases<T>(
    reader: &str,
    test_name: &str,
    names: &str,
    cases: &[Case<T>],
    run: &dyn Fn(&T) -> Verdict,
) -> Tally {
    let isolate = std::env::var_os("SKELGS_MUTATION_ISOLATE").is_some();
    if let Ok(i) = std::env::var("SKELGS_MUTATION_CASE") {
        // Child of an isolated run: one case, outcome on stdout.
        let i: usize = i.parse().unwrap();
        let (outcome, _) = run_in_process(&cases[i], names, run);
        println!("\nOUTCOME {}", outcome.code());
        std::process::exit(0);
    }
    let mut t = Tally::default();
    let started = Instant::now();
    for (i, case) in cases.iter().enumerate() {
        let outcome = if isolate {
            run_child(test_name, i)
        } else {
            let (o, largest) = run_in_process(case, names, run);
            t.largest = t.largest.max(largest);
            o
        };
        t.cases += 1;
        match outcome {
            Outcome::Named => t.named_errors += 1,
            Outcome::Valid => t.accepted_valid += 1,
            ref other => {
                match other {
                    Outcome::Unnamed(_) => t.unnamed_errors += 1,
                    Outcome::Bad(_) => t.accepted_bad += 1,
                    Outcome::Panic(_) => t.panics += 1,
                    Outcome::Oversized(_) => t.oversized += 1,
                    Outcome::Aborted(_) => t.aborted += 1,
                    Outcome::Hung => t.hung += 1,
                    _ => unreachable!(),
                }
                t.failures.push(format!("{}: {}", case.label, other.code()));
            }
        }
    }
    println!(
        "\n{reader} mutation summary ({}; {:.1} s)\n| reader | cases | named errors | accepted-valid | unnamed errors | accepted garbage | panics | oversized allocs | aborts | hangs | largest alloc |\n|---|---|---|---|---|---|---|---|---|---|---|\n| {reader} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
        if isolate { "isolated" } else { "in-process" },
        started.elapsed().as_secs_f64(),
        t.cases,
        t.named_errors,
        t.accepted_valid,
        t.unnamed_errors,
        t.accepted_bad,
        t.panics,
        t.oversized,
        t.aborted,
        t.hung,
        if isolate { "-".to_string() } else { format!("{:.1} MiB", t.largest as f64 / (1 << 20) as f64) },
    );
    for f in t.failures.iter().take(40) {
        println!("  FAIL {f}");
    }
    if t.failures.len() > 40 {
        println!("  … and {} more", t.failures.len() - 40);
    }
    t
}

fn run_child(test_name: &str, i: usize) -> Outcome {
    let exe = std::env::current_exe().unwrap();
    let mut child = std::process::Command::new(exe)
        .args([test_name, "--exact", "--nocapture", "--test-threads=1"])
        .env("SKELGS_MUTATION_CASE", i.to_string())
        .env_remove("SKELGS_MUTATION_ISOLATE")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        match child.try_wait().unwrap() {
            Some(_) => break,
            None if Instant::now() > deadline => {
                let _ = child.kill();
                let _ = child.wait();
                return Outcome::Hung;
            }
            None => std::thread::sleep(Duration::from_millis(2)),
        }
    }
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    match stdout.lines().find_map(|l| l.strip_prefix("OUTCOME ")) {
        Some(line) => Outcome::parse(line),
        None => {
            let stderr = String::from_utf8_lossy(&out.stderr);
            if stderr.contains("memory allocation of") {
                Outcome::Oversized(0)
            } else {
                Outcome::Aborted(one_line(stderr.lines().last().unwrap_or("")))
            }
        }
    }
}

/// Asserts the tally holds no failure.
pub fn assert_clean(t: &Tally) {
    assert!(
        t.failures.is_empty(),
        "{} of {} cases failed:\n{}",
        t.failures.len(),
        t.cases,
        t.failures.join("\n")
    );
}

// ---- mutations of bytes and text ----

/// Prefixes of `bytes` at many points (every `step` bytes, plus the last few).
pub fn truncations(bytes: &[u8], step: usize) -> Vec<(usize, Vec<u8>)> {
    let mut cuts: Vec<usize> = (0..bytes.len()).step_by(step.max(1)).collect();
    cuts.extend(bytes.len().saturating_sub(4)..bytes.len());
    cuts.sort_unstable();
    cuts.dedup();
    cuts.into_iter().map(|c| (c, bytes[..c].to_vec())).collect()
}

/// `bytes` with the byte at each of many positions flipped (xor 0xff, and +1).
pub fn flips(bytes: &[u8], step: usize) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for (k, p) in (0..bytes.len()).step_by(step.max(1)).enumerate() {
        let mut b = bytes.to_vec();
        if k % 2 == 0 {
            b[p] ^= 0xff;
        } else {
            b[p] = b[p].wrapping_add(1);
        }
        out.push((format!("flip byte {p}"), b));
    }
    out
}

/// Replacement texts for a JSON number.
pub const JSON_NUMBER_SPECIALS: [&str; 12] = [
    "NaN",
    "Infinity",
    "-Infinity",
    "0",
    "-1",
    "1e30",
    "-1e30",
    "1e-30",
    "1e400",
    "4000000000",
    "18446744073709551616",
    "null",
];

/// Byte ranges of every JSON number token in `text` (outside strings).
pub fn json_number_spans(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let mut spans = Vec::new();
    let mut i = 0;
    let mut in_string = false;
    while i < b.len() {
        let c = b[i];
        if in_string {
            if c == b'\\' {
                i += 1;
            } else if c == b'"' {
                in_string = false;
            }
            i += 1;
            continue;
        }
        if c == b'"' {
            in_string = true;
            i += 1;
            continue;
        }
        if c == b'-' || c.is_ascii_digit() {
            let start = i;
            while i < b.len() && matches!(b[i], b'0'..=b'9' | b'-' | b'+' | b'.' | b'e' | b'E') {
                i += 1;
            }
            spans.push((start, i));
            continue;
        }
        i += 1;
    }
    spans
}

/// Every key path of a JSON object tree (objects only, arrays by index).
pub fn json_key_paths(v: &serde_json::Value) -> Vec<Vec<String>> {
    fn walk(v: &serde_json::Value, prefix: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
        match v {
            serde_json::Value::Object(m) => {
                for (k, child) in m {
                    prefix.push(k.clone());
                    out.push(prefix.clone());
                    walk(child, prefix, out);
                    prefix.pop();
                }
            }
            serde_json::Value::Array(a) => {
                for (i, child) in a.iter().enumerate() {
                    prefix.push(format!("#{i}"));
                    walk(child, prefix, out);
                    prefix.pop();
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(v, &mut Vec::new(), &mut out);
    out
}

fn parent_mut<'a>(
    v: &'a mut serde_json::Value,
    path: &[String],
) -> Option<&'a mut serde_json::Map<String, serde_json::Value>> {
    let mut cur = v;
    for step in &path[..path.len() - 1] {
        cur = match step.strip_prefix('#') {
            Some(i) => cur.get_mut(i.parse::<usize>().ok()?)?,
            None => cur.get_mut(step)?,
        };
    }
    cur.as_object_mut()
}

/// `v` without the key at `path`.
pub fn json_drop(v: &serde_json::Value, path: &[String]) -> serde_json::Value {
    let mut out = v.clone();
    if let Some(m) = parent_mut(&mut out, path) {
        m.remove(path.last().unwrap());
    }
    out
}

/// `v` with the value at `path` replaced.
pub fn json_set(
    v: &serde_json::Value,
    path: &[String],
    value: serde_json::Value,
) -> serde_json::Value {
    let mut out = v.clone();
    if let Some(m) = parent_mut(&mut out, path) {
        m.insert(path.last().unwrap().clone(), value);
    }
    out
}

/// JSON text of `v` in which the key at `path` appears twice: first with `value`, then
/// with its own value (so "last wins" silently takes the original).
pub fn json_duplicate_text(v: &serde_json::Value, path: &[String], value: &str) -> String {
    let marker = "\"__skelgs_duplicate_marker__\"";
    let mut out = v.clone();
    if let Some(m) = parent_mut(&mut out, path) {
        // Insert a marker key just before the original (preserve_order is not assumed:
        // the marker is replaced textually, wherever it lands in the object).
        m.insert(
            "__skelgs_duplicate_marker__".into(),
            serde_json::Value::Null,
        );
    }
    let text = serde_json::to_string_pretty(&out).unwrap();
    text.replacen(
        &format!("{marker}: null"),
        &format!("\"{}\": {value}", path.last().unwrap()),
        1,
    )
}

/// The largest single request since the last call, and resets the record.
pub fn largest_reset() -> usize {
    LARGEST.swap(0, Ordering::Relaxed)
}

/// A PLY file's header lines and its body.
#[allow(dead_code)]
pub fn ply_split(bytes: &[u8]) -> (Vec<String>, Vec<u8>) {
    let marker = b"end_header\n";
    let end = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .unwrap()
        + marker.len();
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    (
        header.lines().map(str::to_string).collect(),
        bytes[end..].to_vec(),
    )
}

/// [`ply_split`]'s inverse.
#[allow(dead_code)]
pub fn ply_join(lines: &[String], body: &[u8]) -> Vec<u8> {
    let mut out = lines.join("\n").into_bytes();
    out.push(b'\n');
    out.extend_from_slice(body);
    out
}
