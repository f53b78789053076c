//! Which mask a clip's frames get, in order of preference: the frames' own alpha; a
//! folder of masks; the ISNet segmentation; the estimate for a plain background. Every
//! frame's mask must show an object that neither vanishes nor fills the frame.

use std::path::{Path, PathBuf};

use crate::clip::{self, Clip};
use crate::isnet::Isnet;
use crate::mask::{self, Cleanup, Mask};
use crate::InputError;

/// What the user asked for (`--segment`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// The first available of: alpha, --masks, ISNet (--segment-model), plain background.
    Auto,
    /// The frames' alpha channel.
    Alpha,
    /// The files of --masks (white = object).
    #[value(name = "masks")]
    Folder,
    /// ISNet from the @imgly/background-removal-data package (--segment-model).
    Isnet,
    /// The border colour of a plain, static background.
    Plain,
}

/// Where masks may come from.
#[derive(Clone, Debug, Default)]
pub struct Sources {
    pub folder: Option<PathBuf>,
    pub isnet: Option<PathBuf>,
}

/// The method `Auto` resolves to for `clip`.
pub fn resolve(method: Method, clip: &Clip, sources: &Sources) -> Method {
    match method {
        Method::Auto if clip.has_alpha => Method::Alpha,
        Method::Auto if sources.folder.is_some() => Method::Folder,
        Method::Auto if sources.isnet.is_some() => Method::Isnet,
        Method::Auto => Method::Plain,
        m => m,
    }
}

impl Method {
    pub fn describe(self) -> &'static str {
        match self {
            Method::Auto => "automatic",
            Method::Alpha => "the frames' alpha channel",
            Method::Folder => "the given mask files",
            Method::Isnet => "ISNet segmentation",
            Method::Plain => "the plain-background estimate",
        }
    }
}

/// The largest share of border pixels that may differ from the background colour for
/// the plain-background estimate to be trusted.
pub const MAX_PLAIN_OUTLIERS: f32 = 0.25;

/// The masks of every frame by `method` (resolved already). `on_frame` is called after
/// each frame's segmentation (for a progress bar).
pub fn masks(
    clip: &Clip,
    method: Method,
    sources: &Sources,
    source_path: &Path,
    mut on_frame: impl FnMut(),
) -> Result<Vec<Mask>, InputError> {
    let (w, h) = clip.frames[0].image.dimensions();
    let masks = match method {
        Method::Auto => unreachable!("resolve() first"),
        Method::Alpha => {
            if !clip.has_alpha {
                return Err(InputError::new(
                    source_path,
                    "--segment alpha, but no frame has an alpha channel below opaque",
                ));
            }
            clip.frames
                .iter()
                .map(|f| Mask::from_alpha(&f.image))
                .collect()
        }
        Method::Folder => {
            let dir = sources
                .folder
                .as_ref()
                .ok_or_else(|| InputError::new(source_path, "--segment masks needs --masks DIR"))?;
            clip::companions(clip, dir, "masks")?
                .iter()
                .map(|p| clip::read_companion(p, w, h).map(|i| Mask::from_image(&i)))
                .collect::<Result<Vec<_>, _>>()?
        }
        Method::Isnet => {
            let model = sources.isnet.as_ref().ok_or_else(|| {
                InputError::new(source_path, "--segment isnet needs --segment-model (the @imgly/background-removal-data folder)")
            })?;
            let net = Isnet::load(model)?;
            let mut soft = Vec::with_capacity(clip.frames.len());
            for f in &clip.frames {
                soft.push(net.probability(&f.image)?);
                on_frame();
            }
            mask::clean_clip(&soft, Cleanup::default())
        }
        Method::Plain => {
            let background = mask::plain_background(clip.frames.iter().map(|f| &f.image));
            if background.outliers > MAX_PLAIN_OUTLIERS {
                return Err(InputError::new(
                    source_path,
                    format!(
                        "the frames' borders are not a plain background ({:.0} % of border pixels differ from their median colour): \
                         give --masks DIR or --segment-model (ISNet)",
                        100.0 * background.outliers
                    ),
                ));
            }
            let soft: Vec<Mask> = clip
                .frames
                .iter()
                .map(|f| background.mask(&f.image))
                .collect();
            mask::clean_clip(&soft, Cleanup::default())
        }
    };
    check(clip, &masks)?;
    Ok(masks)
}

/// The least and most of a frame a mask may cover.
pub const MIN_COVERAGE: f32 = 5e-4;
pub const MAX_COVERAGE: f32 = 0.98;

fn check(clip: &Clip, masks: &[Mask]) -> Result<(), InputError> {
    for (f, m) in clip.frames.iter().zip(masks) {
        let c = m.coverage();
        let at = f.file.clone().unwrap_or_else(|| PathBuf::from(&f.name));
        if c < MIN_COVERAGE {
            return Err(InputError::new(
                &at,
                format!(
                    "the mask of this frame is empty (covers {:.3} % of it)",
                    100.0 * c
                ),
            ));
        }
        if c > MAX_COVERAGE {
            return Err(InputError::new(
                &at,
                format!(
                    "the mask of this frame covers the whole frame ({:.1} %)",
                    100.0 * c
                ),
            ));
        }
    }
    Ok(())
}
