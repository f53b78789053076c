//! A clip as a user has it: a folder of PNG/JPEG frames (in natural order: `frame2`
//! before `frame10`), an animated GIF, or a video file decoded by the `ffmpeg` program.
//! The frames are selected by time (`start`, `end`, a sampling rate) and count before
//! they are kept in memory, and the clip's size is checked before anything is decoded.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use image::RgbaImage;

use skelgs_core::limits::{MAX_FPS, MIN_FPS};

use crate::InputError;

type Result<T> = std::result::Result<T, InputError>;

/// The most pixels (all selected frames together; for a GIF, all its frames, since they
/// are decoded before the selection) a clip may hold in memory: 2³⁰ RGBA pixels is
/// 4 GiB, and their masks (a float each) as much again. Select fewer frames (`frames`,
/// `fps`, `start`/`end`) for more.
pub const MAX_CLIP_PIXELS: u64 = 1 << 30;

/// The most pixels of one frame (for a GIF, of its logical screen, the canvas every
/// frame is drawn on): 2²⁶ is 8192 × 8192, 256 MiB as RGBA. Checked from the header,
/// before anything is decoded.
pub const MAX_FRAME_PIXELS: u64 = 1 << 26;

/// Which frames of a clip to keep.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Selection {
    /// From this time (seconds).
    pub start: Option<f32>,
    /// Up to this time (seconds, exclusive).
    pub end: Option<f32>,
    /// Sample at this rate (frames per second); the source's own rate when `None`.
    pub fps: Option<f32>,
    /// Then keep this many frames, spread evenly over the selected span.
    pub frames: Option<usize>,
    /// The rate of a folder of frames (a folder says nothing of its own).
    pub folder_fps: Option<f32>,
}

/// One frame and where it came from.
#[derive(Clone, Debug)]
pub struct Frame {
    pub image: RgbaImage,
    /// For messages: the file, or the video and the frame's time.
    pub name: String,
    /// The file of a folder's frame (to match a mask file by name).
    pub file: Option<PathBuf>,
}

/// The selected frames of a clip, all of one size.
#[derive(Clone, Debug)]
pub struct Clip {
    pub frames: Vec<Frame>,
    /// Frames per second of the selected frames.
    pub fps: f32,
    /// What the clip was read from, for the dataset's `source`.
    pub source: String,
    /// Whether any frame's alpha channel is below opaque somewhere: the alpha is a mask.
    pub has_alpha: bool,
}

/// The default rate of a folder of frames.
pub const FOLDER_FPS: f32 = 16.0;

const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg"];
const VIDEO_EXTENSIONS: &[&str] = &[
    "mp4", "m4v", "mov", "webm", "mkv", "avi", "mpg", "mpeg", "ogv", "wmv", "flv",
];

/// Reads the selected frames of a folder, GIF or video.
pub fn open(path: &Path, selection: &Selection) -> Result<Clip> {
    check_selection(path, selection)?;
    let ext = extension(path);
    let clip = if path.is_dir() {
        read_folder(path, selection)?
    } else if !path.exists() {
        return Err(InputError::new(path, "no such file or folder"));
    } else if ext == "gif" {
        read_gif(path, selection)?
    } else if VIDEO_EXTENSIONS.contains(&ext.as_str()) {
        read_video(path, selection)?
    } else if IMAGE_EXTENSIONS.contains(&ext.as_str()) {
        return Err(InputError::new(
            path,
            "one image is not a clip: give the folder that holds the frames",
        ));
    } else {
        return Err(InputError::new(
            path,
            format!(
                "not a folder of frames, a GIF or a video file ({})",
                VIDEO_EXTENSIONS.join(", ")
            ),
        ));
    };
    if clip.frames.is_empty() {
        return Err(InputError::new(path, "the selection holds no frames"));
    }
    if !(MIN_FPS..=MAX_FPS).contains(&clip.fps) {
        return Err(InputError::new(
            path,
            format!(
                "the selected frames' rate is {} fps, outside [{MIN_FPS}, {MAX_FPS}] \
                 (MIN_FPS, MAX_FPS in skelgs_core::limits): select them with --fps",
                crate::number_text(clip.fps)
            ),
        ));
    }
    same_size(
        path,
        clip.frames
            .iter()
            .map(|f| (f.name.as_str(), f.image.dimensions())),
    )?;
    Ok(clip)
}

/// Every frame must have the first one's size; the message names both.
fn same_size<'a>(
    path: &Path,
    mut sizes: impl Iterator<Item = (&'a str, (u32, u32))>,
) -> Result<()> {
    let Some((first, (w, h))) = sizes.next() else {
        return Ok(());
    };
    match sizes.find(|(_, size)| *size != (w, h)) {
        Some((name, (fw, fh))) => Err(InputError::new(
            path,
            format!(
                "{name} is {fw}x{fh}, but {first} is {w}x{h}: every frame must have the same size"
            ),
        )),
        None => Ok(()),
    }
}

fn extension(path: &Path) -> String {
    path.extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default()
}

fn check_selection(path: &Path, s: &Selection) -> Result<()> {
    let rate = |v: Option<f32>, what: &str| match v {
        Some(v) if !(MIN_FPS..=MAX_FPS).contains(&v) => Err(InputError::new(
            path,
            format!(
                "{what} {} is outside [{MIN_FPS}, {MAX_FPS}] frames per second \
                 (MIN_FPS, MAX_FPS in skelgs_core::limits)",
                crate::number_text(v)
            ),
        )),
        _ => Ok(()),
    };
    rate(s.fps, "--fps")?;
    rate(s.folder_fps, "--folder-fps")?;
    if let Some(t) = s.start.filter(|t| !(t.is_finite() && *t >= 0.0)) {
        return Err(InputError::new(
            path,
            format!("--start must be a time ≥ 0 s, got {t}"),
        ));
    }
    if let Some(t) = s.end.filter(|t| !(t.is_finite() && *t > 0.0)) {
        return Err(InputError::new(
            path,
            format!("--end must be a time > 0 s, got {t}"),
        ));
    }
    if let (Some(a), Some(b)) = (s.start, s.end) {
        if b <= a {
            return Err(InputError::new(
                path,
                format!("--end {b} s is not after --start {a} s"),
            ));
        }
    }
    if s.frames == Some(0) {
        return Err(InputError::new(path, "--frames must be at least 1"));
    }
    if s.frames
        .is_some_and(|n| n > skelgs_core::limits::MAX_FRAMES)
    {
        return Err(InputError::new(
            path,
            format!(
                "--frames is above the limit MAX_FRAMES = {}",
                skelgs_core::limits::MAX_FRAMES
            ),
        ));
    }
    Ok(())
}

/// The indices of the source frames (at times `times`, seconds) that the selection
/// keeps, in order.
pub fn select(times: &[f32], s: &Selection) -> Vec<usize> {
    let start = s.start.unwrap_or(0.0);
    let end = s.end.unwrap_or(f32::INFINITY);
    let span: Vec<usize> = (0..times.len())
        .filter(|&i| times[i] >= start - 1e-4 && times[i] < end - 1e-4)
        .collect();
    let sampled: Vec<usize> = match s.fps {
        None => span,
        Some(fps) => {
            // The frame showing at each sample time start + k/fps (the last one at or
            // before it).
            let mut out = Vec::new();
            let Some(&first) = span.first() else {
                return out;
            };
            let last_time = times[*span.last().unwrap()];
            let t0 = times[first];
            let mut k = 0usize;
            loop {
                let t = t0 + k as f32 / fps;
                if t > last_time + 1e-4 {
                    break;
                }
                let i = span
                    .iter()
                    .rev()
                    .find(|&&i| times[i] <= t + 1e-4)
                    .copied()
                    .unwrap_or(first);
                if out.last() != Some(&i) {
                    out.push(i);
                }
                k += 1;
            }
            out
        }
    };
    match s.frames {
        Some(n) if n < sampled.len() => (0..n)
            .map(|k| {
                let at = if n == 1 {
                    0
                } else {
                    (k * (sampled.len() - 1) + (n - 1) / 2) / (n - 1)
                };
                sampled[at]
            })
            .collect(),
        _ => sampled,
    }
}

/// The rate of the kept frames: the mean of their spacing, or the given `fallback`.
fn kept_rate(times: &[f32], kept: &[usize], fallback: f32) -> f32 {
    if kept.len() < 2 {
        return fallback;
    }
    let span = times[*kept.last().unwrap()] - times[kept[0]];
    if span > 0.0 {
        (kept.len() - 1) as f32 / span
    } else {
        fallback
    }
}

/// One frame (or a GIF's canvas) of `w`×`h`, named `what` in the message, must have
/// pixels, and at most [`MAX_FRAME_PIXELS`].
fn check_frame_size(path: &Path, what: &str, w: u32, h: u32) -> Result<()> {
    let pixels = w as u64 * h as u64;
    if pixels == 0 {
        return Err(InputError::new(
            path,
            format!("{what} is {w}x{h}: it has no pixels"),
        ));
    }
    if pixels > MAX_FRAME_PIXELS {
        return Err(InputError::new(
            path,
            format!(
                "{what} is {w}x{h} = {pixels} pixels, above the limit MAX_FRAME_PIXELS = \
                 {MAX_FRAME_PIXELS} (skelgs_input::clip)"
            ),
        ));
    }
    Ok(())
}

fn check_pixels(path: &Path, count: usize, w: u32, h: u32) -> Result<()> {
    let total = count as u64 * w as u64 * h as u64;
    if total > MAX_CLIP_PIXELS {
        return Err(InputError::new(
            path,
            format!(
                "{count} frames of {w}x{h} are {total} pixels, above the limit MAX_CLIP_PIXELS = \
                 {MAX_CLIP_PIXELS}: select fewer with --frames, --fps or --start/--end"
            ),
        ));
    }
    Ok(())
}

/// Natural order of names: digit runs compare as numbers (`f2` < `f10`).
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    fn chunks(s: &str) -> Vec<(bool, String)> {
        let mut out: Vec<(bool, String)> = Vec::new();
        for c in s.chars() {
            let digit = c.is_ascii_digit();
            match out.last_mut() {
                Some((d, text)) if *d == digit => text.push(c),
                _ => out.push((digit, c.to_string())),
            }
        }
        out
    }
    let (ca, cb) = (chunks(a), chunks(b));
    for (x, y) in ca.iter().zip(&cb) {
        let ord = match (x.0, y.0) {
            (true, true) => {
                let (tx, ty) = (x.1.trim_start_matches('0'), y.1.trim_start_matches('0'));
                tx.len().cmp(&ty.len()).then_with(|| tx.cmp(ty))
            }
            _ => x.1.to_lowercase().cmp(&y.1.to_lowercase()),
        };
        if ord != std::cmp::Ordering::Equal {
            return ord;
        }
    }
    ca.len().cmp(&cb.len()).then_with(|| a.cmp(b))
}

/// The image files of a folder (PNG, JPEG), in natural order.
pub fn image_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| InputError::io(dir, e))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && IMAGE_EXTENSIONS.contains(&extension(p).as_str()))
        .collect();
    files.sort_by(|a, b| {
        natural_cmp(
            &a.file_name().unwrap_or_default().to_string_lossy(),
            &b.file_name().unwrap_or_default().to_string_lossy(),
        )
    });
    Ok(files)
}

/// The size of an image file from its header. The decoder may keep a PNG's metadata
/// chunks (text, ICC profile, Exif) while it reads the header, so its allocations are
/// bounded by the file's length, plus room for a compressed ICC profile, rather than by
/// the `image` crate's default (which refuses a valid file with a large text chunk).
pub fn image_size(path: &Path) -> Result<(u32, u32)> {
    let unreadable =
        |e: image::ImageError| InputError::new(path, format!("not a readable image: {e}"));
    let len = std::fs::metadata(path)
        .map_err(|e| InputError::io(path, e))?
        .len();
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(3 * len + skelgs_core::limits::MAX_PNG_ICC_PROFILE_BYTES + (1 << 20));
    let mut reader = image::ImageReader::open(path)
        .map_err(|e| InputError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| InputError::io(path, e))?;
    reader.limits(limits);
    reader.into_dimensions().map_err(unreadable)
}

/// Decodes an image file (PNG, JPEG), its size checked from the header first
/// ([`MAX_FRAME_PIXELS`]). The decoder's allocations are bounded by that size (16-bit
/// RGBA and a conversion), plus a PNG's metadata chunks, which its file bounds
/// (`skelgs_core::image_io::png_limits`); a palette PNG must not index past its palette.
pub fn decode_image(path: &Path) -> Result<image::DynamicImage> {
    let unreadable =
        |e: image::ImageError| InputError::new(path, format!("not a readable image: {e}"));
    let (w, h) = image_size(path)?;
    check_frame_size(path, "the image", w, h)?;
    let bytes = std::fs::read(path).map_err(|e| InputError::io(path, e))?;
    let mut reader = image::ImageReader::new(std::io::Cursor::new(&bytes[..]))
        .with_guessed_format()
        .map_err(|e| InputError::io(path, e))?;
    let png = reader.format() == Some(image::ImageFormat::Png);
    let pixels = 16 * w as u64 * h as u64 + (1 << 20);
    reader.limits(if png {
        skelgs_core::image_io::png_limits(&bytes, pixels)
    } else {
        let mut l = image::Limits::default();
        l.max_alloc = Some(pixels);
        l
    });
    let image = reader.decode().map_err(unreadable)?;
    if (image.width(), image.height()) != (w, h) {
        return Err(InputError::new(
            path,
            format!(
                "not a readable image: its header says {w}x{h}, its pixels are {}x{}",
                image.width(),
                image.height()
            ),
        ));
    }
    if png {
        skelgs_core::image_io::check_png_palette(&bytes).map_err(|m| InputError::new(path, m))?;
    }
    Ok(image)
}

fn decode_file(path: &Path) -> Result<RgbaImage> {
    decode_image(path).map(|i| i.to_rgba8())
}

fn read_folder(dir: &Path, s: &Selection) -> Result<Clip> {
    let files = image_files(dir)?;
    if files.is_empty() {
        return Err(InputError::new(dir, "no PNG or JPEG frames in this folder"));
    }
    check_numbering(dir, &files)?;
    let rate = s.folder_fps.unwrap_or(FOLDER_FPS);
    let times: Vec<f32> = (0..files.len()).map(|i| i as f32 / rate).collect();
    let kept = select(&times, s);
    // Headers only, before any pixel is decoded: sizes must agree and fit the limit.
    let names: Vec<String> = kept
        .iter()
        .map(|&i| files[i].display().to_string())
        .collect();
    let sizes: Vec<(u32, u32)> = kept
        .iter()
        .map(|&i| image_size(&files[i]))
        .collect::<Result<_>>()?;
    same_size(
        dir,
        names.iter().map(String::as_str).zip(sizes.iter().copied()),
    )?;
    if let (Some(&(w, h)), Some(&first)) = (sizes.first(), kept.first()) {
        check_frame_size(&files[first], "the frame", w, h)?;
        check_pixels(dir, kept.len(), w, h)?;
    }
    let frames = kept
        .iter()
        .zip(names)
        .map(|(&i, name)| {
            Ok(Frame {
                image: decode_file(&files[i])?,
                name,
                file: Some(files[i].clone()),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(finish(
        frames,
        kept_rate(&times, &kept, rate),
        dir.display().to_string(),
    ))
}

/// Frames numbered with one prefix (`0.png`, `1.png`, … or `frame_0001.jpg`, …) must be
/// consecutive: a gap is a lost frame, which would shift the clip's timing.
fn check_numbering(dir: &Path, files: &[PathBuf]) -> Result<()> {
    let split = |p: &PathBuf| -> Option<(String, u64)> {
        let stem = p.file_stem()?.to_str()?;
        let digits = stem.len()
            - stem
                .chars()
                .rev()
                .take_while(|c| c.is_ascii_digit())
                .count();
        let number = stem[digits..].parse().ok()?;
        Some((stem[..digits].to_string(), number))
    };
    let Some(parts) = files.iter().map(split).collect::<Option<Vec<_>>>() else {
        return Ok(());
    };
    if parts.iter().any(|(prefix, _)| prefix != &parts[0].0) {
        return Ok(());
    }
    for (i, (_, n)) in parts.iter().enumerate().skip(1) {
        let expected = parts[0].1 + i as u64;
        if *n != expected {
            return Err(InputError::new(
                dir,
                format!(
                    "frame {expected} is missing (found {} next)",
                    files[i].display()
                ),
            ));
        }
    }
    Ok(())
}

/// The files of `dir` that go with each frame of `clip` (masks, Zero123++ grids): for
/// a folder's frames the file of the same stem; otherwise one per selected frame, in
/// natural order.
pub fn companions(clip: &Clip, dir: &Path, what: &str) -> Result<Vec<PathBuf>> {
    let files = image_files(dir)?;
    if files.is_empty() {
        return Err(InputError::new(
            dir,
            format!("no PNG or JPEG {what} in this folder"),
        ));
    }
    if clip.frames.iter().all(|f| f.file.is_some()) {
        return clip
            .frames
            .iter()
            .map(|f| {
                let stem = f
                    .file
                    .as_ref()
                    .and_then(|p| p.file_stem())
                    .unwrap_or_default();
                files
                    .iter()
                    .find(|p| p.file_stem() == Some(stem))
                    .cloned()
                    .ok_or_else(|| {
                        InputError::new(
                            dir,
                            format!(
                                "no {what} named {}.png (or .jpg) for {}",
                                stem.to_string_lossy(),
                                f.name
                            ),
                        )
                    })
            })
            .collect();
    }
    if files.len() != clip.frames.len() {
        return Err(InputError::new(
            dir,
            format!(
                "{} {what} for {} selected frames: give one per frame, in order",
                files.len(),
                clip.frames.len()
            ),
        ));
    }
    Ok(files)
}

/// Decodes a companion file (checking its size against its frame's).
pub fn read_companion(path: &Path, width: u32, height: u32) -> Result<image::DynamicImage> {
    let (w, h) = image_size(path)?;
    if (w, h) != (width, height) {
        return Err(InputError::new(
            path,
            format!("{w}x{h}, but its frame is {width}x{height}"),
        ));
    }
    decode_image(path)
}

fn finish(frames: Vec<Frame>, fps: f32, source: String) -> Clip {
    let has_alpha = frames.iter().any(|f| f.image.pixels().any(|p| p[3] < 255));
    Clip {
        frames,
        fps,
        source,
        has_alpha,
    }
}

fn read_gif(path: &Path, s: &Selection) -> Result<Clip> {
    use image::AnimationDecoder;
    let file = std::fs::File::open(path).map_err(|e| InputError::io(path, e))?;
    let mut decoder = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(file))
        .map_err(|e| InputError::new(path, format!("not a readable GIF: {e}")))?;
    let (w, h) = image::ImageDecoder::dimensions(&decoder);
    // Every frame is drawn on a canvas of the logical screen's size, which the header
    // states apart from the frames' own: a small GIF may claim 65535x65535 (16 GiB).
    check_frame_size(path, "the GIF's logical screen", w, h)?;
    // And the decoder's own allocations, per frame: the canvas, the previous one, the
    // frame's buffer and its composite, each at most the screen's size as RGBA.
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(4 * 4 * MAX_FRAME_PIXELS);
    image::ImageDecoder::set_limits(&mut decoder, limits)
        .map_err(|e| InputError::new(path, format!("not a readable GIF: {e}")))?;
    // GIF frames are composited onto the canvas in order, so all are decoded (the clip's
    // size is checked as they come), then the selection is kept.
    let mut all = Vec::new();
    let mut times = Vec::new();
    let mut t = 0f32;
    for (i, frame) in decoder.into_frames().enumerate() {
        let frame = frame.map_err(|e| InputError::new(path, format!("frame {i}: {e}")))?;
        times.push(t);
        let (num, den) = frame.delay().numer_denom_ms();
        // Browsers show a delay of 0 (or 10 ms) as 100 ms.
        let ms = num as f32 / den.max(1) as f32;
        t += if ms <= 10.0 { 100.0 } else { ms } / 1000.0;
        all.push(frame);
        if all.len() > skelgs_core::limits::MAX_FRAMES {
            return Err(InputError::new(
                path,
                format!(
                    "more than MAX_FRAMES = {} frames",
                    skelgs_core::limits::MAX_FRAMES
                ),
            ));
        }
        check_pixels(path, all.len(), w, h)?;
    }
    let kept = select(&times, s);
    let mean_rate = kept_rate(&times, &(0..times.len()).collect::<Vec<_>>(), 10.0);
    let fps = kept_rate(&times, &kept, mean_rate);
    let frames = kept
        .iter()
        .map(|&i| Frame {
            image: all[i].buffer().clone(),
            name: format!("{} frame {i}", path.display()),
            file: None,
        })
        .collect();
    Ok(finish(frames, fps, path.display().to_string()))
}

/// Whether `program -version` runs.
fn have(program: &str) -> bool {
    Command::new(program)
        .arg("-version")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// How to install ffmpeg, for the message when it is missing.
pub const FFMPEG_HELP: &str =
    "install ffmpeg (Debian/Ubuntu: apt install ffmpeg; macOS: brew install ffmpeg; \
     Windows: winget install ffmpeg), or give a folder of frames or a GIF";

/// What ffprobe says of the first video stream: size, rate and duration.
struct Probe {
    width: u32,
    height: u32,
    fps: f32,
    duration: Option<f32>,
}

fn probe(path: &Path) -> Result<Probe> {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries"])
        .arg("stream=width,height,avg_frame_rate,r_frame_rate,duration:format=duration")
        .args(["-of", "json"])
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| InputError::new(path, format!("ffprobe did not run ({e}): {FFMPEG_HELP}")))?;
    let text = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() {
        return Err(InputError::new(
            path,
            format!("not a readable video: {}", text.trim()),
        ));
    }
    let json: serde_json::Value = serde_json::from_slice(&out.stdout)
        .map_err(|e| InputError::new(path, format!("ffprobe's answer is not JSON: {e}")))?;
    let stream = json["streams"]
        .get(0)
        .ok_or_else(|| InputError::new(path, "the file has no video stream"))?;
    let rate = |key: &str| -> Option<f32> {
        let r = stream[key].as_str()?;
        let (n, d) = r.split_once('/').unwrap_or((r, "1"));
        let (n, d) = (n.parse::<f32>().ok()?, d.parse::<f32>().ok()?);
        (d > 0.0 && n > 0.0).then_some(n / d)
    };
    let seconds = |v: &serde_json::Value| v.as_str().and_then(|s| s.parse::<f32>().ok());
    let dim = |key: &str| {
        stream[key]
            .as_u64()
            .filter(|&v| v > 0 && v <= 1 << 15)
            .map(|v| v as u32)
    };
    let (Some(width), Some(height)) = (dim("width"), dim("height")) else {
        return Err(InputError::new(path, "the video stream has no valid size"));
    };
    check_frame_size(path, "a frame of the video", width, height)?;
    Ok(Probe {
        width,
        height,
        fps: rate("avg_frame_rate")
            .or_else(|| rate("r_frame_rate"))
            .unwrap_or(25.0),
        duration: seconds(&stream["duration"]).or_else(|| seconds(&json["format"]["duration"])),
    })
}

fn read_video(path: &Path, s: &Selection) -> Result<Clip> {
    if !have("ffmpeg") || !have("ffprobe") {
        return Err(InputError::new(
            path,
            format!("reading a video needs the ffmpeg program: {FFMPEG_HELP}"),
        ));
    }
    let p = probe(path)?;
    let rate = s.fps.unwrap_or(p.fps);
    // The frames ffmpeg will give (start, end and rate applied), bounded before decoding.
    let start = s.start.unwrap_or(0.0);
    let span = match (s.end, p.duration) {
        (Some(e), Some(d)) => e.min(d) - start,
        (Some(e), None) => e - start,
        (None, Some(d)) => d - start,
        (None, None) => f32::INFINITY,
    };
    let expected = (span * rate).ceil().max(1.0);
    let cap = (skelgs_core::limits::MAX_FRAMES as f32).min(expected + 2.0) as usize;
    let keep = s.frames.map_or(cap, |n| n.min(cap));
    check_pixels(path, keep, p.width, p.height)?;
    let tmp = tempfile::Builder::new()
        .prefix("skelgs-frames-")
        .tempdir()
        .map_err(|e| InputError::io(Path::new("temporary folder"), e))?;
    let mut cmd = Command::new("ffmpeg");
    cmd.args(["-nostdin", "-v", "error", "-y"]);
    if start > 0.0 {
        cmd.args(["-ss", &format!("{start}")]);
    }
    cmd.arg("-i").arg(path);
    if let Some(e) = s.end {
        cmd.args(["-t", &format!("{}", e - start)]);
    }
    if let Some(f) = s.fps {
        cmd.args(["-vf", &format!("fps={f}")]);
    } else {
        cmd.args(["-fps_mode", "passthrough"]);
    }
    cmd.args(["-frames:v", &cap.to_string(), "-pix_fmt", "rgba"])
        .arg(tmp.path().join("%06d.png"))
        .stdin(Stdio::null())
        .stdout(Stdio::null());
    let out = cmd
        .output()
        .map_err(|e| InputError::new(path, format!("ffmpeg did not run ({e}): {FFMPEG_HELP}")))?;
    if !out.status.success() {
        return Err(InputError::new(
            path,
            format!(
                "ffmpeg could not decode it: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ));
    }
    let files = image_files(tmp.path())?;
    if files.is_empty() {
        return Err(InputError::new(
            path,
            "ffmpeg decoded no frames in the selected span",
        ));
    }
    let times: Vec<f32> = (0..files.len()).map(|i| start + i as f32 / rate).collect();
    let kept = select(
        &times,
        &Selection {
            frames: s.frames,
            ..Selection::default()
        },
    );
    let frames = kept
        .iter()
        .map(|&i| {
            Ok(Frame {
                image: decode_file(&files[i])?,
                name: format!("{} at {:.3} s", path.display(), times[i]),
                file: None,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(finish(
        frames,
        kept_rate(&times, &kept, rate),
        path.display().to_string(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut names = vec!["f10.png", "f2.png", "f1.png", "F3.png", "f02b.png", "a.png"];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            names,
            vec!["a.png", "f1.png", "f2.png", "f02b.png", "F3.png", "f10.png"]
        );
    }

    #[test]
    fn selection_by_time_rate_and_count() {
        let times: Vec<f32> = (0..30).map(|i| i as f32 / 10.0).collect(); // 10 fps, 3 s
        let all = Selection::default();
        assert_eq!(select(&times, &all), (0..30).collect::<Vec<_>>());
        let span = Selection {
            start: Some(1.0),
            end: Some(2.0),
            ..all
        };
        assert_eq!(select(&times, &span), (10..20).collect::<Vec<_>>());
        let half = Selection {
            fps: Some(5.0),
            ..all
        };
        assert_eq!(
            select(&times, &half),
            (0..30).step_by(2).collect::<Vec<_>>()
        );
        let four = Selection {
            frames: Some(4),
            ..all
        };
        assert_eq!(select(&times, &four), vec![0, 10, 19, 29]);
        let one = Selection {
            frames: Some(1),
            ..all
        };
        assert_eq!(select(&times, &one), vec![0]);
        // More frames than there are keeps them all.
        let many = Selection {
            frames: Some(100),
            ..span
        };
        assert_eq!(select(&times, &many).len(), 10);
        assert_eq!(kept_rate(&times, &select(&times, &half), 1.0), 5.0);
    }
}
