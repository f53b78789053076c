//! Animated output: GIF with the `image` crate, MP4 through an installed ffmpeg.

use std::path::Path;
use std::process::Command;

use anyhow::{bail, Context, Result};
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbaImage};
use skelgs_core::{image_io, io};

/// One RGB8 frame: width, height, `[H, W, 3]` pixels.
pub type RgbFrame = (u32, u32, Vec<u8>);

/// Writes a looping GIF atomically.
pub fn write_gif(path: &Path, frames: &[RgbFrame], fps: u32) -> Result<()> {
    let mut bytes = Vec::new();
    {
        let mut encoder = GifEncoder::new_with_speed(&mut bytes, 10);
        encoder.set_repeat(Repeat::Infinite)?;
        for (w, h, rgb) in frames {
            let rgba: Vec<u8> = rgb
                .chunks_exact(3)
                .flat_map(|p| [p[0], p[1], p[2], 255])
                .collect();
            let img = RgbaImage::from_raw(*w, *h, rgba).expect("frame size");
            encoder.encode_frame(Frame::from_parts(
                img,
                0,
                0,
                Delay::from_numer_denom_ms(1000, fps),
            ))?;
        }
    }
    io::write_atomic(path, &bytes)?;
    Ok(())
}

/// Writes an H.264 MP4 with ffmpeg (frames go through a temporary folder of PNGs), or
/// says clearly that ffmpeg is missing.
pub fn write_mp4(path: &Path, frames: &[RgbFrame], fps: u32) -> Result<()> {
    if Command::new("ffmpeg").arg("-version").output().is_err() {
        bail!(
            "writing {} needs ffmpeg, which is not installed (Debian: apt-get install ffmpeg); write a .gif instead",
            path.display()
        );
    }
    let tmp = std::env::temp_dir().join(format!("skelgs-frames-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let result = (|| -> Result<()> {
        for (k, (w, h, rgb)) in frames.iter().enumerate() {
            io::write_atomic(
                &tmp.join(format!("{k:05}.png")),
                &image_io::encode_png_rgb8(*w, *h, rgb)?,
            )?;
        }
        let partial = path.with_extension("partial.mp4");
        let out = Command::new("ffmpeg")
            .args([
                "-y",
                "-loglevel",
                "error",
                "-framerate",
                &fps.to_string(),
                "-i",
            ])
            .arg(tmp.join("%05d.png"))
            .args([
                "-vf",
                "pad=ceil(iw/2)*2:ceil(ih/2)*2",
                "-pix_fmt",
                "yuv420p",
                "-c:v",
                "libx264",
            ])
            .arg(&partial)
            .output()
            .context("running ffmpeg")?;
        if !out.status.success() {
            let _ = std::fs::remove_file(&partial);
            bail!(
                "ffmpeg failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        std::fs::rename(&partial, path)
            .with_context(|| format!("moving the video to {}", path.display()))?;
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&tmp);
    result
}

/// Writes `.gif` or `.mp4` by the extension of `path`.
pub fn write_by_extension(path: &Path, frames: &[RgbFrame], fps: u32) -> Result<()> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("gif") => write_gif(path, frames, fps),
        Some("mp4") => write_mp4(path, frames, fps),
        _ => bail!(
            "animations are written as .gif or .mp4, not {}",
            path.display()
        ),
    }
}
