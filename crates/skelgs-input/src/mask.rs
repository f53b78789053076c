//! Object masks of one clip: the binary clean-up every mask source shares (one threshold
//! over the clip, opening, the largest component, small holes filled), soft edges, the
//! IoU that scores them, and the built-in estimate for plain, static backgrounds.

use image::RgbaImage;

/// A per-pixel value in [0, 1] (a probability or an alpha), row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Mask {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl Mask {
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Mask {
        assert_eq!(data.len(), (width * height) as usize, "mask size");
        Mask {
            width,
            height,
            data,
        }
    }

    /// The alpha channel of an RGBA image.
    pub fn from_alpha(image: &RgbaImage) -> Mask {
        let data = image.pixels().map(|p| p[3] as f32 / 255.0).collect();
        Mask::new(image.width(), image.height(), data)
    }

    /// A greyscale (or colour: its luma) mask image.
    pub fn from_image(image: &image::DynamicImage) -> Mask {
        let grey = image.to_luma8();
        let data = grey.pixels().map(|p| p[0] as f32 / 255.0).collect();
        Mask::new(grey.width(), grey.height(), data)
    }

    pub fn binary(&self, threshold: f32) -> Binary {
        Binary {
            width: self.width as usize,
            height: self.height as usize,
            data: self.data.iter().map(|&v| v > threshold).collect(),
        }
    }

    /// Share of the pixels above one half.
    pub fn coverage(&self) -> f32 {
        self.data.iter().filter(|&&v| v > 0.5).count() as f32 / self.data.len().max(1) as f32
    }
}

/// A binary mask.
#[derive(Clone, Debug, PartialEq)]
pub struct Binary {
    pub width: usize,
    pub height: usize,
    pub data: Vec<bool>,
}

impl Binary {
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&b| b).count()
    }

    /// Intersection over union with another mask of the same size (1 when both are empty).
    pub fn iou(&self, other: &Binary) -> f32 {
        assert_eq!(
            (self.width, self.height),
            (other.width, other.height),
            "mask sizes"
        );
        let (mut inter, mut union) = (0usize, 0usize);
        for (&a, &b) in self.data.iter().zip(&other.data) {
            inter += (a && b) as usize;
            union += (a || b) as usize;
        }
        if union == 0 {
            1.0
        } else {
            inter as f32 / union as f32
        }
    }

    /// Erosion (`grow = false`) or dilation by a square of side `2r + 1`, separably.
    fn morph(&self, r: usize, grow: bool) -> Binary {
        let (w, h) = (self.width, self.height);
        let pass = |src: &[bool], len: usize, stride: usize, lines: usize, step: usize| {
            let mut out = src.to_vec();
            for line in 0..lines {
                let base = line * step;
                // A running count of set pixels in the window.
                let at = |i: usize| src[base + i * stride];
                let mut set = 0usize;
                for i in 0..r.min(len) {
                    set += at(i) as usize;
                }
                for i in 0..len {
                    if i + r < len {
                        set += at(i + r) as usize;
                    }
                    if i > r {
                        set -= at(i - r - 1) as usize;
                    }
                    let window = (i + r).min(len - 1) + 1 - i.saturating_sub(r);
                    out[base + i * stride] = if grow { set > 0 } else { set == window };
                }
            }
            out
        };
        let rows = pass(&self.data, w, 1, h, w);
        let data = pass(&rows, h, w, w, 1);
        Binary {
            width: w,
            height: h,
            data,
        }
    }

    pub fn eroded(&self, r: usize) -> Binary {
        self.morph(r, false)
    }

    pub fn dilated(&self, r: usize) -> Binary {
        self.morph(r, true)
    }

    /// Opening: removes specks and threads thinner than `2r + 1`.
    pub fn opened(&self, r: usize) -> Binary {
        self.eroded(r).dilated(r)
    }

    /// 4-connected components of the pixels equal to `value`: a label per pixel (0 for
    /// the others, components from 1) and each component's size and whether it touches
    /// the image border.
    fn components(&self, value: bool) -> (Vec<u32>, Vec<(usize, bool)>) {
        let (w, h) = (self.width, self.height);
        let mut label = vec![0u32; w * h];
        let mut info = Vec::new();
        let mut stack = Vec::new();
        for start in 0..w * h {
            if self.data[start] != value || label[start] != 0 {
                continue;
            }
            let id = info.len() as u32 + 1;
            let (mut size, mut border) = (0usize, false);
            label[start] = id;
            stack.push(start);
            while let Some(i) = stack.pop() {
                size += 1;
                let (x, y) = (i % w, i / w);
                border |= x == 0 || y == 0 || x + 1 == w || y + 1 == h;
                let mut visit = |j: usize| {
                    if self.data[j] == value && label[j] == 0 {
                        label[j] = id;
                        stack.push(j);
                    }
                };
                if x > 0 {
                    visit(i - 1);
                }
                if x + 1 < w {
                    visit(i + 1);
                }
                if y > 0 {
                    visit(i - w);
                }
                if y + 1 < h {
                    visit(i + w);
                }
            }
            info.push((size, border));
        }
        (label, info)
    }

    /// Only the largest connected component.
    pub fn largest_component(&self) -> Binary {
        let (label, info) = self.components(true);
        let Some(best) = (0..info.len()).max_by_key(|&i| info[i].0) else {
            return self.clone();
        };
        let data = label.iter().map(|&l| l == best as u32 + 1).collect();
        Binary {
            width: self.width,
            height: self.height,
            data,
        }
    }

    /// Fills the holes (background regions not touching the border) of at most
    /// `max_area` pixels.
    pub fn holes_filled(&self, max_area: usize) -> Binary {
        let (label, info) = self.components(false);
        let data = self
            .data
            .iter()
            .zip(&label)
            .map(|(&set, &l)| {
                set || (l > 0 && !info[l as usize - 1].1 && info[l as usize - 1].0 <= max_area)
            })
            .collect();
        Binary {
            width: self.width,
            height: self.height,
            data,
        }
    }

    pub fn to_mask(&self) -> Mask {
        Mask::new(
            self.width as u32,
            self.height as u32,
            self.data.iter().map(|&b| b as u8 as f32).collect(),
        )
    }
}

/// How a clip's soft masks become clean ones.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cleanup {
    /// Opening radius in pixels, as a share of the frame's shorter side.
    pub open: f32,
    /// Holes up to this share of the frame are filled.
    pub hole_area: f32,
}

impl Default for Cleanup {
    fn default() -> Cleanup {
        Cleanup {
            open: 0.004,
            hole_area: 0.002,
        }
    }
}

/// The threshold that best separates the values of every mask of a clip into two
/// classes (Otsu's, on a 256-bin histogram), kept within [0.2, 0.8] so a clip whose
/// masks are already binary gets one half.
pub fn clip_threshold(masks: &[Mask]) -> f32 {
    let mut hist = [0u64; 256];
    for m in masks {
        for &v in &m.data {
            hist[(v.clamp(0.0, 1.0) * 255.0).round() as usize] += 1;
        }
    }
    let total: u64 = hist.iter().sum();
    let sum: f64 = hist
        .iter()
        .enumerate()
        .map(|(i, &n)| i as f64 * n as f64)
        .sum();
    let (mut best, mut best_t) = (-1.0f64, 127usize);
    let (mut w0, mut sum0) = (0u64, 0f64);
    for (t, &n) in hist.iter().enumerate() {
        w0 += n;
        sum0 += t as f64 * n as f64;
        let w1 = total - w0;
        if w0 == 0 || w1 == 0 {
            continue;
        }
        let (m0, m1) = (sum0 / w0 as f64, (sum - sum0) / w1 as f64);
        let between = w0 as f64 * w1 as f64 * (m0 - m1).powi(2);
        if between > best {
            (best, best_t) = (between, t);
        }
    }
    ((best_t as f32 + 0.5) / 255.0).clamp(0.2, 0.8)
}

/// The clip's soft masks made clean with one threshold: opened, the largest component
/// kept, small holes filled. The soft values are kept on a one-pixel band along the
/// edge (anti-aliasing); inside is 1 and outside 0.
pub fn clean_clip(masks: &[Mask], cleanup: Cleanup) -> Vec<Mask> {
    let threshold = clip_threshold(masks);
    masks
        .iter()
        .map(|m| {
            let side = m.width.min(m.height) as f32;
            let r = (cleanup.open * side).round() as usize;
            let area = (cleanup.hole_area * (m.width * m.height) as f32) as usize;
            let mut b = m.binary(threshold);
            if r > 0 {
                b = b.opened(r);
            }
            let b = b.largest_component().holes_filled(area);
            let (inner, outer) = (b.eroded(1), b.dilated(1));
            let data = (0..m.data.len())
                .map(|i| {
                    if inner.data[i] {
                        1.0
                    } else if outer.data[i] {
                        // The soft value, rescaled so the threshold maps to one half.
                        let v = m.data[i];
                        if b.data[i] {
                            (0.5 + 0.5 * (v - threshold) / (1.0 - threshold)).clamp(0.5, 1.0)
                        } else {
                            (0.5 * v / threshold).clamp(0.0, 0.5)
                        }
                    } else {
                        0.0
                    }
                })
                .collect();
            Mask::new(m.width, m.height, data)
        })
        .collect()
}

/// The colour statistics of a plain background seen on the frames' borders.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlainBackground {
    /// The median border colour (0..255).
    pub colour: [f32; 3],
    /// The colour distance below which a pixel counts as background.
    pub tolerance: f32,
    /// The share of border pixels farther than the tolerance from the colour: objects
    /// touching the border, or a background that is not plain.
    pub outliers: f32,
}

/// The width of the border band the background is sampled from, in pixels.
fn band(width: u32, height: u32) -> u32 {
    (width.min(height) / 50).max(2)
}

/// The background colour of frames whose borders show a plain background: the median
/// of the border band's colours, and a tolerance of three times the median distance
/// to it (at least 12 and at most 60 levels).
pub fn plain_background<'a>(frames: impl IntoIterator<Item = &'a RgbaImage>) -> PlainBackground {
    let mut samples: Vec<[f32; 3]> = Vec::new();
    for f in frames {
        let (w, h) = f.dimensions();
        let b = band(w, h);
        for (x, y, p) in f.enumerate_pixels() {
            if x < b || y < b || x + b >= w || y + b >= h {
                samples.push([p[0] as f32, p[1] as f32, p[2] as f32]);
            }
        }
    }
    let median = |k: usize| {
        let mut v: Vec<f32> = samples.iter().map(|s| s[k]).collect();
        v.sort_by(f32::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    let colour = [median(0), median(1), median(2)];
    let mut dist: Vec<f32> = samples.iter().map(|s| distance(s, &colour)).collect();
    dist.sort_by(f32::total_cmp);
    let spread = dist.get(dist.len() / 2).copied().unwrap_or(0.0);
    let tolerance = (3.0 * spread).clamp(12.0, 60.0);
    let outliers =
        dist.iter().filter(|&&d| d > tolerance).count() as f32 / dist.len().max(1) as f32;
    PlainBackground {
        colour,
        tolerance,
        outliers,
    }
}

fn distance(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

impl PlainBackground {
    /// A soft mask of `frame`: 0 within the tolerance of the background colour, rising
    /// to 1 at twice the tolerance.
    pub fn mask(&self, frame: &RgbaImage) -> Mask {
        let data = frame
            .pixels()
            .map(|p| {
                let d = distance(&[p[0] as f32, p[1] as f32, p[2] as f32], &self.colour);
                ((d - self.tolerance) / self.tolerance).clamp(0.0, 1.0)
            })
            .collect();
        Mask::new(frame.width(), frame.height(), data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(w: usize, h: usize, cx: f32, cy: f32, r: f32) -> Binary {
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                (x - cx).powi(2) + (y - cy).powi(2) <= r * r
            })
            .collect();
        Binary {
            width: w,
            height: h,
            data,
        }
    }

    #[test]
    fn morphology_matches_the_definition() {
        let mut b = disc(23, 17, 9.0, 8.0, 5.0);
        b.data[2] = true; // a speck
        for r in [1, 2] {
            let er = b.eroded(r);
            let di = b.dilated(r);
            for y in 0..17i64 {
                for x in 0..23i64 {
                    let window = (-(r as i64)..=r as i64)
                        .flat_map(|dy| (-(r as i64)..=r as i64).map(move |dx| (dx, dy)));
                    let inside: Vec<bool> = window
                        .filter_map(|(dx, dy)| {
                            let (u, v) = (x + dx, y + dy);
                            (u >= 0 && v >= 0 && u < 23 && v < 17)
                                .then(|| b.data[(v * 23 + u) as usize])
                        })
                        .collect();
                    let i = (y * 23 + x) as usize;
                    assert_eq!(
                        er.data[i],
                        inside.iter().all(|&s| s),
                        "erode r={r} at {x},{y}"
                    );
                    assert_eq!(
                        di.data[i],
                        inside.iter().any(|&s| s),
                        "dilate r={r} at {x},{y}"
                    );
                }
            }
        }
        assert!(!b.opened(1).data[2], "opening removes the speck");
    }

    #[test]
    fn components_and_holes() {
        let mut b = disc(40, 30, 12.0, 15.0, 8.0);
        let small = disc(40, 30, 33.0, 15.0, 3.0);
        for (d, s) in b.data.iter_mut().zip(&small.data) {
            *d |= s;
        }
        // A hole of 9 pixels in the big disc.
        for y in 14..17 {
            for x in 11..14 {
                b.data[y * 40 + x] = false;
            }
        }
        let big = b.largest_component();
        assert!(!big.data[15 * 40 + 33], "the small disc is dropped");
        assert!(!big.data[15 * 40 + 12], "the hole is still there");
        assert!(
            big.holes_filled(9).data[15 * 40 + 12],
            "a 9-pixel hole is filled"
        );
        assert!(
            !big.holes_filled(8).data[15 * 40 + 12],
            "but not with an 8-pixel limit"
        );
        assert_eq!(
            disc(10, 10, 4.0, 4.0, 3.0).iou(&disc(10, 10, 4.0, 4.0, 3.0)),
            1.0
        );
    }

    #[test]
    fn one_threshold_splits_the_clip() {
        let values: Vec<f32> = (0..100)
            .map(|i| if i < 60 { 0.05 + 0.001 * i as f32 } else { 0.9 })
            .collect();
        let t = clip_threshold(&[Mask::new(10, 10, values)]);
        assert!(t > 0.11 && t < 0.9, "{t}");
    }

    #[test]
    fn a_plain_background_is_found() {
        let frame = RgbaImage::from_fn(60, 40, |x, y| {
            if (20..40).contains(&x) && (10..30).contains(&y) {
                image::Rgba([200, 30, 30, 255])
            } else {
                // Grey with a little noise.
                image::Rgba([120 + ((x * 7 + y * 3) % 5) as u8, 120, 121, 255])
            }
        });
        let bg = plain_background([&frame]);
        assert!(bg.outliers < 0.01, "{bg:?}");
        let m = clean_clip(&[bg.mask(&frame)], Cleanup::default()).remove(0);
        let truth = RgbaImage::from_fn(60, 40, |x, y| {
            let inside = (20..40).contains(&x) && (10..30).contains(&y);
            image::Rgba([0, 0, 0, if inside { 255 } else { 0 }])
        });
        assert_eq!(
            m.binary(0.5).iou(&Mask::from_alpha(&truth).binary(0.5)),
            1.0
        );
    }
}
