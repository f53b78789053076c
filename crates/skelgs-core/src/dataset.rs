//! Datasets (`docs/formats.md`, "Datasets"): a folder with `dataset.json` and one
//! sub-folder of RGBA frames per view. Opening a dataset reads only the manifest; frames
//! are decoded on demand, so a long many-view clip never has to fit in memory.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use glam::Vec3;
use rayon::prelude::*;
use serde_json::{json, Value};

use crate::camera::Camera;
use crate::error::{CoreError, Result};
use crate::ground_truth::GroundTruth;
use crate::limits::{MAX_DATASET_IMAGES, MAX_FPS, MAX_FRAMES, MAX_NAME_LEN, MAX_VIEWS, MIN_FPS};
use crate::{image_io, io};

/// The `format` string of the dataset manifest.
pub const DATASET_FORMAT: &str = "skelgs-dataset/1";
/// The manifest's file name.
pub const MANIFEST: &str = "dataset.json";

/// The anchor views' layout, Zero123++ v1.2's six views: (azimuth, elevation) in degrees
/// relative to the reference view (`docs/formats.md`, "View roles"). The synthetic
/// datasets, `skelgs prepare` and the shape prior's pseudo views all use it.
pub const ANCHOR_VIEWS: [(f32, f32); 6] = [
    (30.0, 20.0),
    (90.0, -10.0),
    (150.0, 20.0),
    (210.0, -10.0),
    (270.0, 20.0),
    (330.0, -10.0),
];

/// What a view is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    /// The monocular input video: exactly one per dataset.
    Reference,
    /// Extra views that supervise the fit (true renders or multi-view diffusion output).
    Anchor,
    /// Held-out views, only for measuring novel-view quality.
    Eval,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Reference => "reference",
            Role::Anchor => "anchor",
            Role::Eval => "eval",
        }
    }

    fn parse(s: &str) -> Option<Role> {
        match s {
            "reference" => Some(Role::Reference),
            "anchor" => Some(Role::Anchor),
            "eval" => Some(Role::Eval),
            _ => None,
        }
    }
}

/// One camera of the dataset and the name of its frame folder.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    pub name: String,
    pub role: Role,
    pub camera: Camera,
}

/// The contents of `dataset.json`.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetInfo {
    pub name: String,
    pub frames: usize,
    pub fps: f32,
    /// The colour the frames are composited over before any comparison.
    pub background: Vec3,
    pub views: Vec<View>,
    /// Free text: where the frames came from, licence.
    pub source: String,
}

/// An opened dataset: the manifest plus the folder its frames are read from.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub dir: PathBuf,
    pub info: DatasetInfo,
}

/// One decoded frame, straight (not premultiplied) RGBA in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct RgbaImage {
    pub width: u32,
    pub height: u32,
    /// `[H, W, 4]`.
    pub rgba: Vec<f32>,
}

/// A frame as the fit compares it: colour composited over the dataset background, plus
/// the alpha channel as the object mask.
#[derive(Clone, Debug, PartialEq)]
pub struct Target {
    pub width: u32,
    pub height: u32,
    /// `[H, W, 3]`.
    pub rgb: Vec<f32>,
    /// `[H, W]`.
    pub alpha: Vec<f32>,
}

impl RgbaImage {
    /// Composites over `background`: `c a + b (1 − a)`.
    pub fn composite(&self, background: Vec3) -> Target {
        let n = self.width as usize * self.height as usize;
        let mut rgb = Vec::with_capacity(3 * n);
        let mut alpha = Vec::with_capacity(n);
        for px in self.rgba.chunks_exact(4) {
            let a = px[3];
            for c in 0..3 {
                rgb.push(px[c] * a + background[c] * (1.0 - a));
            }
            alpha.push(a);
        }
        Target {
            width: self.width,
            height: self.height,
            rgb,
            alpha,
        }
    }
}

impl DatasetInfo {
    /// The index of the reference view.
    pub fn reference(&self) -> usize {
        self.views
            .iter()
            .position(|v| v.role == Role::Reference)
            .expect("a validated dataset has a reference view")
    }

    /// Indices of the views with `role`, in manifest order.
    pub fn views_with_role(&self, role: Role) -> Vec<usize> {
        (0..self.views.len())
            .filter(|&i| self.views[i].role == role)
            .collect()
    }

    /// The view called `name`.
    pub fn view_index(&self, name: &str) -> Option<usize> {
        self.views.iter().position(|v| v.name == name)
    }

    /// The manifest as `docs/formats.md` writes it.
    pub fn to_json(&self) -> Value {
        let views: Vec<Value> = self
            .views
            .iter()
            .map(|v| json!({"name": v.name, "role": v.role.as_str(), "camera": v.camera.to_json_value()}))
            .collect();
        json!({
            "format": DATASET_FORMAT,
            "name": self.name,
            "frames": self.frames,
            "fps": self.fps,
            "background": [self.background.x, self.background.y, self.background.z],
            "views": views,
            "source": self.source,
        })
    }

    /// Parses a manifest, collecting every problem instead of stopping at the first.
    /// Returns the manifest when no problem is an error.
    fn from_json(value: &Value, path: &Path, report: &mut Report) -> Option<DatasetInfo> {
        let errors_before = report.error_count();
        let Some(obj) = value.as_object() else {
            report.error(path, "the top level is not a JSON object");
            return None;
        };
        const KNOWN: [&str; 7] = [
            "format",
            "name",
            "frames",
            "fps",
            "background",
            "views",
            "source",
        ];
        for key in obj.keys().filter(|k| !KNOWN.contains(&k.as_str())) {
            report.warning(path, format!("unknown key \"{key}\" is ignored"));
        }
        match obj.get("format").and_then(Value::as_str) {
            Some(DATASET_FORMAT) => {}
            Some(other) => report.error(
                path,
                format!("format is \"{other}\", expected \"{DATASET_FORMAT}\""),
            ),
            None => report.error(
                path,
                format!("\"format\" is missing or not a string (expected \"{DATASET_FORMAT}\")"),
            ),
        }
        let name = match obj.get("name") {
            None => String::new(),
            Some(Value::String(s)) => s.clone(),
            Some(_) => {
                report.error(path, "\"name\" is not a string");
                String::new()
            }
        };
        let frames = match obj.get("frames").and_then(Value::as_u64) {
            Some(n) if n > MAX_FRAMES as u64 => {
                report.error(
                    path,
                    format!(
                        "\"frames\" = {n} is above {}",
                        crate::limit_text!(MAX_FRAMES)
                    ),
                );
                0
            }
            Some(n) if n > 0 => n as usize,
            _ => {
                report.error(path, "\"frames\" is missing or not a positive integer");
                0
            }
        };
        let fps = match obj.get("fps").and_then(Value::as_f64) {
            Some(f) if (MIN_FPS..=MAX_FPS).contains(&(f as f32)) => f as f32,
            Some(f) if f > 0.0 => {
                report.error(
                    path,
                    format!(
                        "\"fps\" = {f} is outside [{MIN_FPS}, {MAX_FPS}] (MIN_FPS, MAX_FPS in skelgs_core::limits)"
                    ),
                );
                0.0
            }
            _ => {
                report.error(path, "\"fps\" is missing or not a positive number");
                0.0
            }
        };
        let background = match obj.get("background").map(parse_colour) {
            Some(Some(c)) => c,
            None => Vec3::ONE,
            Some(None) => {
                report.error(
                    path,
                    "\"background\" must be three numbers in [0, 1], e.g. [1.0, 1.0, 1.0]",
                );
                Vec3::ONE
            }
        };
        let source = obj
            .get("source")
            .and_then(Value::as_str)
            .unwrap_or_default()
            .to_string();

        let mut views = Vec::new();
        // The entries that were read, for the role check below: none when the list as a
        // whole was refused, so that refusal is not followed by an untrue "no reference".
        let mut entries: &[Value] = &[];
        match obj.get("views").and_then(Value::as_array) {
            None => report.error(path, "\"views\" is missing or not an array"),
            Some(list) if list.is_empty() => report.error(path, "\"views\" is empty"),
            Some(list) if list.len() > MAX_VIEWS => report.error(
                path,
                format!(
                    "\"views\" has {} entries, more than {}",
                    list.len(),
                    crate::limit_text!(MAX_VIEWS)
                ),
            ),
            Some(list) if frames.saturating_mul(list.len()) > MAX_DATASET_IMAGES => report.error(
                path,
                format!(
                    "{frames} frames of {} views are {} frame images, more than {}",
                    list.len(),
                    frames.saturating_mul(list.len()),
                    crate::limit_text!(MAX_DATASET_IMAGES)
                ),
            ),
            Some(list) => {
                entries = list;
                for (i, entry) in list.iter().enumerate() {
                    if let Some(view) = parse_view(entry, i, path, report) {
                        views.push(view);
                    }
                }
            }
        }
        let mut seen = std::collections::HashSet::new();
        for v in &views {
            if !seen.insert(v.name.as_str()) {
                report.error(path, format!("view name \"{}\" is used twice", v.name));
            }
        }
        // Counted over the entries' roles, not the views that parsed: a reference view
        // refused for its camera is still the one reference.
        let references: Vec<&str> = entries
            .iter()
            .filter(|e| e.get("role").and_then(Value::as_str) == Some(Role::Reference.as_str()))
            .map(|e| e.get("name").and_then(Value::as_str).unwrap_or("(unnamed)"))
            .collect();
        match references.len() {
            1 => {}
            0 if !entries.is_empty() => {
                report.error(path, "no view has role \"reference\" (exactly one must)")
            }
            0 => {}
            _ => report.error(
                path,
                format!(
                    "{} views have role \"reference\" ({}); exactly one must",
                    references.len(),
                    references.join(", ")
                ),
            ),
        }
        (report.error_count() == errors_before).then_some(DatasetInfo {
            name,
            frames,
            fps,
            background,
            views,
            source,
        })
    }
}

fn parse_colour(v: &Value) -> Option<Vec3> {
    let a = v.as_array()?;
    if a.len() != 3 {
        return None;
    }
    let mut c = [0.0f32; 3];
    for (ci, x) in c.iter_mut().zip(a) {
        let f = x.as_f64()?;
        if !(0.0..=1.0).contains(&f) || !(f as f32).is_finite() {
            return None;
        }
        *ci = f as f32;
    }
    Some(Vec3::from(c))
}

fn parse_view(entry: &Value, index: usize, path: &Path, report: &mut Report) -> Option<View> {
    let Some(obj) = entry.as_object() else {
        report.error(path, format!("views[{index}] is not an object"));
        return None;
    };
    let name = match obj.get("name").and_then(Value::as_str) {
        Some(n) if n.len() > MAX_NAME_LEN => {
            report.error(
                path,
                format!(
                    "views[{index}] name is {} bytes long, more than {}",
                    n.len(),
                    crate::limit_text!(MAX_NAME_LEN)
                ),
            );
            return None;
        }
        Some(n) if is_safe_view_name(n) => n.to_string(),
        Some(n) => {
            report.error(
                path,
                format!(
                    "views[{index}] name \"{n}\" is not a plain folder name (letters, digits, '_', '-', '.')"
                ),
            );
            return None;
        }
        None => {
            report.error(path, format!("views[{index}] has no \"name\" string"));
            return None;
        }
    };
    let role = match obj.get("role").and_then(Value::as_str) {
        Some(r) => match Role::parse(r) {
            Some(role) => Some(role),
            None => {
                report.error(
                    path,
                    format!("view \"{name}\": role \"{r}\" is not one of reference, anchor, eval"),
                );
                None
            }
        },
        None => {
            report.error(path, format!("view \"{name}\" has no \"role\" string"));
            None
        }
    };
    let camera = match obj.get("camera") {
        None => {
            report.error(path, format!("view \"{name}\" has no \"camera\""));
            None
        }
        Some(c) => match Camera::from_json_value(c, &format!("view \"{name}\"")) {
            Ok(camera) => {
                // Datasets are normalised around the world origin (`docs/formats.md`,
                // "World frame"), so a camera that has the origin behind it cannot see
                // the object.
                let centre = camera.to_camera(Vec3::ZERO);
                if centre.z <= 0.0 {
                    report.error(
                        path,
                        format!(
                            "view \"{name}\": the object centre (world origin) is behind the camera (camera-space z = {:.3})",
                            centre.z
                        ),
                    );
                    None
                } else {
                    let u = camera.fx * centre.x / centre.z + camera.cx;
                    let v = camera.fy * centre.y / centre.z + camera.cy;
                    if !(0.0..=camera.width as f32).contains(&u)
                        || !(0.0..=camera.height as f32).contains(&v)
                    {
                        report.warning(
                            path,
                            format!(
                                "view \"{name}\": the object centre projects outside the image, at ({u:.1}, {v:.1})"
                            ),
                        );
                    }
                    Some(camera)
                }
            }
            Err(e) => {
                report.error(path, e.to_string());
                None
            }
        },
    };
    Some(View {
        name,
        role: role?,
        camera: camera?,
    })
}

fn is_safe_view_name(n: &str) -> bool {
    !n.is_empty()
        && n != "."
        && n != ".."
        && n.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

/// The file of `frame` within a view folder: four digits from 0000.
pub fn frame_file_name(frame: usize) -> String {
    format!("{frame:04}.png")
}

fn read_manifest(dir: &Path, report: &mut Report) -> Option<DatasetInfo> {
    let path = dir.join(MANIFEST);
    if !dir.is_dir() {
        report.error(dir, "is not a folder");
        return None;
    }
    if !path.exists() {
        report.error(
            &path,
            "missing: a dataset folder needs a dataset.json manifest",
        );
        return None;
    }
    if !path.is_file() {
        report.error(
            &path,
            "is not a file (a dataset.json manifest must be a file)",
        );
        return None;
    }
    let bytes = match io::read_file_limited(&path, crate::limits::MAX_JSON_BYTES) {
        Ok(b) => b,
        Err(CoreError::Io { error, .. }) => {
            report.error(&path, format!("unreadable: {error}"));
            return None;
        }
        Err(e) => {
            report.error(&path, format!("unreadable: {e}"));
            return None;
        }
    };
    let value: Value = match crate::json::parse(&bytes) {
        Ok(v) => v,
        Err(e) => {
            report.error(&path, format!("invalid JSON: {e}"));
            return None;
        }
    };
    DatasetInfo::from_json(&value, &path, report)
}

impl Dataset {
    /// Reads and validates the manifest. Frames are not touched: use [`check`] for the full
    /// validation, and [`Dataset::load`] to read a frame.
    pub fn open(dir: &Path) -> Result<Dataset> {
        let mut report = Report::default();
        match read_manifest(dir, &mut report) {
            Some(info) => Ok(Dataset {
                dir: dir.to_path_buf(),
                info,
            }),
            None => Err(CoreError::Dataset {
                path: dir.to_path_buf(),
                message: report.errors_text(),
            }),
        }
    }

    /// The file of `frame` in `view`.
    pub fn frame_path(&self, view: usize, frame: usize) -> PathBuf {
        self.dir
            .join(&self.info.views[view].name)
            .join(frame_file_name(frame))
    }

    /// Decodes one frame as straight RGBA, checking its size against the view's camera.
    pub fn load_rgba(&self, view: usize, frame: usize) -> Result<RgbaImage> {
        assert!(
            view < self.info.views.len(),
            "view index {view} out of range"
        );
        let path = self.frame_path(view, frame);
        if frame >= self.info.frames {
            return Err(CoreError::Dataset {
                path,
                message: format!(
                    "frame {frame} is out of range: the dataset has {} frames",
                    self.info.frames
                ),
            });
        }
        let decoded =
            decode_frame(&path, &self.info.views[view]).map_err(|message| CoreError::Dataset {
                path: path.clone(),
                message,
            })?;
        Ok(decoded.image)
    }

    /// One frame composited over the dataset background, with its mask.
    pub fn load(&self, view: usize, frame: usize) -> Result<Target> {
        Ok(self.load_rgba(view, frame)?.composite(self.info.background))
    }

    /// `ground_truth.json` beside the manifest, when there is one.
    pub fn ground_truth(&self) -> Result<Option<GroundTruth>> {
        let path = self.dir.join(crate::ground_truth::GROUND_TRUTH);
        if !path.exists() {
            return Ok(None);
        }
        GroundTruth::load(&path).map(Some)
    }
}

fn size_mismatch(width: u32, height: u32, view: &View) -> String {
    format!(
        "the frame is {width}x{height}, but the camera of view \"{}\" is {}x{}",
        view.name, view.camera.width, view.camera.height
    )
}

/// A decoded frame and what was converted on the way.
struct Decoded {
    image: RgbaImage,
    /// Set when the file was not 8-bit RGBA but could be converted without losing the mask.
    converted_from: Option<&'static str>,
    opaque: bool,
}

/// Decodes a PNG frame. 8-bit RGBA is the format of `docs/formats.md`; 16-bit RGBA is
/// converted (nothing is lost in float); anything without an alpha channel is rejected
/// because the alpha channel is the object mask.
///
/// The size in the PNG header is compared with the view's camera before anything is
/// decoded, so a header that claims a huge image never sizes an allocation.
fn decode_frame(path: &Path, view: &View) -> std::result::Result<Decoded, String> {
    use image::ImageDecoder;
    // What the entry is, before it is opened: reading a FIFO would wait for a writer.
    frame_entry_kind(path).map_err(|why| why.message())?;
    let bytes = std::fs::read(path).map_err(|e| format!("unreadable: {e}"))?;
    // Every pixel allocation of the decoder is bounded by the camera's image: 16-bit
    // RGBA, the widest accepted layout, twice (image and conversion), plus a margin; the
    // file's metadata chunks come on top (`png_limits`).
    let limits = image_io::png_limits(&bytes, 16 * view.camera.pixel_count() as u64 + (1 << 20));
    let decoder =
        image::codecs::png::PngDecoder::with_limits(std::io::Cursor::new(&bytes[..]), limits)
            .map_err(|e| format!("not a readable PNG: {e}"))?;
    let (width, height) = decoder.dimensions();
    if (width, height) != (view.camera.width, view.camera.height) {
        return Err(size_mismatch(width, height, view));
    }
    let image = image::DynamicImage::from_decoder(decoder)
        .map_err(|e| format!("not a readable PNG: {e}"))?;
    image_io::check_png_palette(&bytes)?;
    let (rgba, converted_from) = match image {
        image::DynamicImage::ImageRgba8(img) => (
            img.into_raw()
                .into_iter()
                .map(|v| v as f32 / 255.0)
                .collect::<Vec<f32>>(),
            None,
        ),
        image::DynamicImage::ImageRgba16(img) => (
            img.into_raw()
                .into_iter()
                .map(|v| v as f32 / 65535.0)
                .collect(),
            Some("16-bit RGBA"),
        ),
        other => {
            let kind = match other.color() {
                image::ColorType::L8 => "8-bit grey",
                image::ColorType::La8 => "8-bit grey + alpha",
                image::ColorType::Rgb8 => "8-bit RGB",
                image::ColorType::L16 => "16-bit grey",
                image::ColorType::La16 => "16-bit grey + alpha",
                image::ColorType::Rgb16 => "16-bit RGB",
                _ => "an unsupported colour type",
            };
            return Err(format!(
                "is {kind}, not RGBA: rejected (frames must be 8-bit RGBA; the alpha channel is the object mask)"
            ));
        }
    };
    let mut any = false;
    let mut opaque = true;
    for px in rgba.chunks_exact(4) {
        any |= px[3] > 0.0;
        opaque &= px[3] >= 1.0;
    }
    if !any {
        return Err("the alpha mask is empty (alpha is 0 in every pixel)".into());
    }
    Ok(Decoded {
        image: RgbaImage {
            width,
            height,
            rgba,
        },
        converted_from,
        opaque,
    })
}

/// Why an entry named like a frame file is not one.
enum NotAFrame {
    Missing,
    /// What it is instead: "a folder", "a FIFO (named pipe)", "a symbolic link …".
    Is(String),
    Unreadable(std::io::Error),
}

impl NotAFrame {
    /// The message for the entry's own path.
    fn message(&self) -> String {
        match self {
            NotAFrame::Missing => "missing frame file".into(),
            NotAFrame::Is(kind) => format!("is {kind}, not a frame file (PNG)"),
            NotAFrame::Unreadable(e) => format!("unreadable: {e}"),
        }
    }
}

/// Whether the entry at `path` is a file: links are followed (a link to a frame file is
/// a frame file); otherwise it is missing, a folder, a FIFO or another special file, or
/// a link that does not resolve (dangling, or a loop).
fn frame_entry_kind(path: &Path) -> std::result::Result<(), NotAFrame> {
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink()) => {
            return Err(NotAFrame::Is(format!(
                "a symbolic link that does not resolve ({e})"
            )))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(NotAFrame::Missing),
        Err(e) => return Err(NotAFrame::Unreadable(e)),
    };
    if meta.is_file() {
        Ok(())
    } else if meta.is_dir() {
        Err(NotAFrame::Is("a folder".into()))
    } else {
        Err(NotAFrame::Is(special_file_kind(&meta.file_type()).into()))
    }
}

#[cfg(unix)]
fn special_file_kind(t: &std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_block_device() || t.is_char_device() {
        "a device"
    } else {
        "neither a file nor a folder"
    }
}

#[cfg(not(unix))]
fn special_file_kind(_: &std::fs::FileType) -> &'static str {
    "neither a file nor a folder"
}

/// How bad a problem is: errors make a dataset unusable, warnings are worth knowing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Severity {
    Error,
    Warning,
}

/// One finding of [`check`], naming the file it is about.
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    pub severity: Severity,
    pub path: PathBuf,
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let level = match self.severity {
            Severity::Error => "error",
            Severity::Warning => "warning",
        };
        write!(f, "{level}: {}: {}", self.path.display(), self.message)
    }
}

/// Everything [`check`] found.
#[derive(Clone, Debug, Default)]
pub struct Report {
    pub problems: Vec<Problem>,
    /// The manifest, when it was valid.
    pub info: Option<DatasetInfo>,
    /// Frame files decoded.
    pub frames_checked: usize,
    /// Joint count of `ground_truth.json`, when there is a valid one.
    pub ground_truth_joints: Option<usize>,
}

impl Report {
    fn error(&mut self, path: &Path, message: impl Into<String>) {
        self.push(Severity::Error, path, message);
    }

    fn warning(&mut self, path: &Path, message: impl Into<String>) {
        self.push(Severity::Warning, path, message);
    }

    fn push(&mut self, severity: Severity, path: &Path, message: impl Into<String>) {
        self.problems.push(Problem {
            severity,
            path: path.to_path_buf(),
            message: message.into(),
        });
    }

    pub fn error_count(&self) -> usize {
        self.problems
            .iter()
            .filter(|p| p.severity == Severity::Error)
            .count()
    }

    pub fn warning_count(&self) -> usize {
        self.problems.len() - self.error_count()
    }

    /// True when nothing is an error.
    pub fn is_valid(&self) -> bool {
        self.error_count() == 0
    }

    /// The errors, one per line.
    pub fn errors_text(&self) -> String {
        self.problems
            .iter()
            .filter(|p| p.severity == Severity::Error)
            .map(|p| format!("{}: {}", p.path.display(), p.message))
            .collect::<Vec<_>>()
            .join("\n")
    }
}

/// Validates a dataset completely: the manifest, every frame of every view (decoded one
/// at a time, in parallel), and `ground_truth.json` when present. Reports every problem.
pub fn check(dir: &Path) -> Report {
    let mut report = Report::default();
    let Some(info) = read_manifest(dir, &mut report) else {
        return report;
    };
    // Decode every present frame file (found by listing the folders, so the work is
    // sized by the files present, not by the manifest); each task holds one image.
    let mut tasks: Vec<(usize, usize)> = Vec::new();
    for (v, view) in info.views.iter().enumerate() {
        for f in check_view_folder(dir, view, info.frames, &mut report) {
            tasks.push((v, f));
        }
    }
    let findings: Vec<Vec<Problem>> = tasks
        .par_iter()
        .map(|&(v, f)| {
            let view = &info.views[v];
            let path = dir.join(&view.name).join(frame_file_name(f));
            let mut found = Vec::new();
            let mut note = |severity, message: String| {
                found.push(Problem {
                    severity,
                    path: path.clone(),
                    message,
                })
            };
            match decode_frame(&path, view) {
                Err(message) => note(Severity::Error, message),
                Ok(d) => {
                    if let Some(kind) = d.converted_from {
                        note(
                            Severity::Warning,
                            format!("is {kind}: converted to float on load (SPEC.md frames are 8-bit RGBA)"),
                        );
                    }
                    if d.opaque {
                        note(
                            Severity::Warning,
                            "alpha is 1 everywhere: the mask does not separate the object from the background".into(),
                        );
                    }
                }
            }
            found
        })
        .collect();
    report.frames_checked = tasks.len();
    report.problems.extend(findings.into_iter().flatten());

    let gt_path = dir.join(crate::ground_truth::GROUND_TRUTH);
    if gt_path.exists() {
        match GroundTruth::load(&gt_path) {
            Ok(gt) if gt.frames != info.frames => report.error(
                &gt_path,
                format!(
                    "has {} frames, but dataset.json says {}",
                    gt.frames, info.frames
                ),
            ),
            Ok(gt) => report.ground_truth_joints = Some(gt.joints.names.len()),
            Err(e) => report.error(&gt_path, e.to_string()),
        }
    }
    report.info = Some(info);
    report
}

/// Missing and extra frame files of one view folder, and entries named like frame files
/// that are not files; returns the frames present as files, in order.
fn check_view_folder(dir: &Path, view: &View, frames: usize, report: &mut Report) -> Vec<usize> {
    let folder = dir.join(&view.name);
    let entries = match std::fs::read_dir(&folder) {
        Ok(e) => e,
        Err(e) => {
            let why = if e.kind() == std::io::ErrorKind::NotFound {
                "missing".to_string()
            } else {
                format!("unreadable: {e}")
            };
            report.error(
                &folder,
                format!("the folder of view \"{}\" is {why}", view.name),
            );
            return Vec::new();
        }
    };
    // Per frame: whether an entry of its name is there, and whether it is a file.
    let mut named = vec![false; frames];
    let mut present = vec![false; frames];
    let mut extra = Vec::new();
    let mut surplus = Vec::new();
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let index = name
            .strip_suffix(".png")
            .filter(|stem| stem.len() == 4 && stem.bytes().all(|b| b.is_ascii_digit()))
            .map(|stem| stem.parse::<usize>().expect("four digits"));
        let Some(index) = index else {
            if looks_like_frame(&name) {
                surplus.push(name);
            }
            continue;
        };
        if let Err(why) = frame_entry_kind(&entry.path()) {
            // Reported as what it is, not also as a missing frame.
            let message = match why {
                NotAFrame::Is(kind) => {
                    format!("is named like a frame file but is {kind}, not a file")
                }
                other => other.message(),
            };
            report.error(&entry.path(), message);
            if index < frames {
                named[index] = true;
            }
            continue;
        }
        if index < frames {
            named[index] = true;
            present[index] = true;
        } else {
            extra.push(index);
        }
    }
    if !surplus.is_empty() {
        surplus.sort_by(|a, b| a.cmp(b));
        report.warning(
            &folder,
            format!(
                "{} image file{} not named as a frame of dataset.json ({}), ignored: {}",
                surplus.len(),
                if surplus.len() == 1 { "" } else { "s" },
                if frames == 1 {
                    frame_file_name(0)
                } else {
                    format!("{}–{}", frame_file_name(0), frame_file_name(frames - 1))
                },
                list_text(&surplus)
            ),
        );
    }
    let missing: Vec<usize> = (0..frames).filter(|&f| !named[f]).collect();
    if !missing.is_empty() {
        report.error(
            &folder,
            format!(
                "missing frame file{}: {}",
                if missing.len() == 1 { "" } else { "s" },
                ranges_text(&missing)
            ),
        );
    }
    if !extra.is_empty() {
        extra.sort_unstable();
        let files = frames - missing.len() + extra.len();
        report.error(
            &folder,
            format!(
                "frames count mismatch: dataset.json says {frames} frames, but the folder holds {files} frame files (beyond the last: {})",
                ranges_text(&extra)
            ),
        );
    }
    (0..frames).filter(|&f| present[f]).collect()
}

/// Whether a folder entry that is not named `NNNN.png` looks like an image meant as a
/// frame (`00001.png`, `0001.PNG`, `frame.jpg`, …): such a file is reported, since the
/// readers ignore it. Hidden files (`.DS_Store`, editors' backups) are not.
fn looks_like_frame(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    !name.starts_with('.')
        && [
            ".png", ".jpg", ".jpeg", ".gif", ".webp", ".tif", ".tiff", ".bmp",
        ]
        .iter()
        .any(|ext| lower.ends_with(ext))
}

/// The first few of `names`, and how many more.
fn list_text(names: &[String]) -> String {
    const SHOWN: usize = 5;
    let mut text = names[..names.len().min(SHOWN)].join(", ");
    if names.len() > SHOWN {
        text.push_str(&format!(" and {} more", names.len() - SHOWN));
    }
    text
}

/// `[1, 2, 3, 7]` → `"0001.png–0003.png, 0007.png"`.
fn ranges_text(sorted: &[usize]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < sorted.len() {
        let mut j = i;
        while j + 1 < sorted.len() && sorted[j + 1] == sorted[j] + 1 {
            j += 1;
        }
        parts.push(if i == j {
            frame_file_name(sorted[i])
        } else {
            format!(
                "{}–{}",
                frame_file_name(sorted[i]),
                frame_file_name(sorted[j])
            )
        });
        i = j + 1;
    }
    parts.join(", ")
}

/// Writes a dataset into a staging folder beside the target and moves it into place in
/// [`DatasetWriter::finish`], so an interrupted write never leaves a half dataset under
/// the final name. Frames may be written from several threads.
pub struct DatasetWriter {
    target: PathBuf,
    staging: PathBuf,
    info: DatasetInfo,
    written: Vec<AtomicBool>,
    finished: bool,
}

impl DatasetWriter {
    /// Starts a dataset at `dir`. An existing `dir` is replaced at the end only if it is
    /// empty or a dataset (it has a `dataset.json`), so nothing else is ever deleted.
    pub fn create(dir: &Path, info: DatasetInfo) -> Result<DatasetWriter> {
        let mut report = Report::default();
        let manifest_path = dir.join(MANIFEST);
        DatasetInfo::from_json(&info.to_json(), &manifest_path, &mut report).ok_or_else(|| {
            CoreError::Dataset {
                path: dir.to_path_buf(),
                message: report.errors_text(),
            }
        })?;
        ensure_replaceable(dir)?;
        let parent = match dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| CoreError::io(&parent, e))?;
        let base = dir
            .file_name()
            .ok_or_else(|| CoreError::Dataset {
                path: dir.to_path_buf(),
                message: "the output path has no folder name".into(),
            })?
            .to_string_lossy()
            .into_owned();
        let staging = parent.join(format!(".{base}.partial-{}", std::process::id()));
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| CoreError::io(&staging, e))?;
        }
        for view in &info.views {
            let folder = staging.join(&view.name);
            std::fs::create_dir_all(&folder).map_err(|e| CoreError::io(&folder, e))?;
        }
        let written = (0..info.views.len() * info.frames)
            .map(|_| AtomicBool::new(false))
            .collect();
        Ok(DatasetWriter {
            target: dir.to_path_buf(),
            staging,
            info,
            written,
            finished: false,
        })
    }

    pub fn info(&self) -> &DatasetInfo {
        &self.info
    }

    /// Writes one frame from straight 8-bit RGBA (`[H, W, 4]`) at the view's camera size.
    pub fn write_frame(&self, view: usize, frame: usize, rgba: &[u8]) -> Result<()> {
        let v = &self.info.views[view];
        assert!(frame < self.info.frames, "frame {frame} out of range");
        let expected = 4 * v.camera.pixel_count();
        let path = self.staging.join(&v.name).join(frame_file_name(frame));
        if rgba.len() != expected {
            return Err(CoreError::Dataset {
                path,
                message: format!(
                    "frame buffer has {} bytes, the {}x{} camera of view \"{}\" needs {expected}",
                    rgba.len(),
                    v.camera.width,
                    v.camera.height,
                    v.name
                ),
            });
        }
        let png = image_io::encode_png_rgba8(v.camera.width, v.camera.height, rgba)?;
        io::write_atomic(&path, &png)?;
        self.written[view * self.info.frames + frame].store(true, Ordering::Release);
        Ok(())
    }

    /// Writes an extra file (e.g. `ground_truth.json`) into the dataset folder.
    pub fn write_file(&self, name: &str, bytes: &[u8]) -> Result<()> {
        io::write_atomic(&self.staging.join(name), bytes)
    }

    /// Checks that every frame was written, writes `dataset.json` and moves the dataset
    /// into place.
    pub fn finish(mut self) -> Result<Dataset> {
        if let Some(i) = self.written.iter().position(|w| !w.load(Ordering::Acquire)) {
            let (view, frame) = (i / self.info.frames, i % self.info.frames);
            return Err(CoreError::Dataset {
                path: self.target.clone(),
                message: format!(
                    "frame {frame} of view \"{}\" was never written",
                    self.info.views[view].name
                ),
            });
        }
        let text = serde_json::to_string_pretty(&self.info.to_json()).expect("serialisable");
        io::write_atomic(&self.staging.join(MANIFEST), text.as_bytes())?;
        ensure_replaceable(&self.target)?;
        if self.target.exists() {
            std::fs::remove_dir_all(&self.target).map_err(|e| CoreError::io(&self.target, e))?;
        }
        std::fs::rename(&self.staging, &self.target).map_err(|e| CoreError::io(&self.target, e))?;
        self.finished = true;
        Ok(Dataset {
            dir: self.target.clone(),
            info: self.info.clone(),
        })
    }
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        if !self.finished {
            let _ = std::fs::remove_dir_all(&self.staging);
        }
    }
}

/// An existing output folder may be replaced only when it is empty or a dataset.
fn ensure_replaceable(dir: &Path) -> Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    let refuse = |why: &str| CoreError::Dataset {
        path: dir.to_path_buf(),
        message: format!("refusing to replace it: {why}"),
    };
    if !dir.is_dir() {
        return Err(refuse("it is a file, not a folder"));
    }
    let empty = std::fs::read_dir(dir)
        .map_err(|e| CoreError::io(dir, e))?
        .next()
        .is_none();
    if empty || dir.join(MANIFEST).is_file() {
        Ok(())
    } else {
        Err(refuse("it exists and is neither empty nor a dataset"))
    }
}
