//! Where a projected Gaussian can pass the rule's `alpha ≥ 1/255`: inside the ellipse
//! `σ(dx, dy) ≤ limit` around its mean, `σ = ½ (a dx² + c dy²) + b dx dy` with the conic
//! `(a, b, c)` (positive definite after the dilation) and `limit` from
//! [`Projected::sigma_limits`](crate::project::Projected). Binning asks which tiles the
//! ellipse reaches (in f64), compositing which pixels of a row (in f32, with slack); both
//! only ever leave out pixels whose σ is above the limit, so the images and gradients are
//! those of the per-pixel rule.

use wide::f32x8;

/// One Gaussian's ellipse `σ ≤ limit`, in f64, asked whether it reaches rectangles (the
/// binning's candidate tiles): the slopes of σ's minimum along each axis are computed
/// once for all of them.
pub struct Ellipse {
    conic: [f64; 3],
    limit: f64,
    /// `−b/c`: on a vertical line `dx`, σ is least at `dy = dx·(−b/c)`.
    least_dy: f64,
    /// `−b/a`: on a horizontal line `dy`, σ is least at `dx = dy·(−b/a)`.
    least_dx: f64,
}

impl Ellipse {
    pub fn new(conic: [f32; 3], limit: f32) -> Ellipse {
        let [a, b, c] = conic.map(f64::from);
        Ellipse {
            conic: [a, b, c],
            limit: f64::from(limit),
            least_dy: -b / c,
            least_dx: -b / a,
        }
    }

    /// Whether some point of the rectangle `x × y` (offsets from the mean, inclusive) has
    /// `σ ≤ limit`. σ is convex, so its minimum is at the mean when the rectangle holds
    /// it, otherwise on an edge, where σ is a parabola in the free coordinate.
    pub fn reaches_rect(&self, x: (f64, f64), y: (f64, f64)) -> bool {
        if x.0 <= 0.0 && 0.0 <= x.1 && y.0 <= 0.0 && 0.0 <= y.1 {
            return true;
        }
        let [a, b, c] = self.conic;
        let sigma = |dx: f64, dy: f64| 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy;
        let on_vertical = |dx: f64| sigma(dx, (self.least_dy * dx).clamp(y.0, y.1));
        let on_horizontal = |dy: f64| sigma((self.least_dx * dy).clamp(x.0, x.1), dy);
        let least = on_vertical(x.0)
            .min(on_vertical(x.1))
            .min(on_horizontal(y.0))
            .min(on_horizontal(y.1));
        least <= self.limit
    }
}

/// The ellipse's chords along pixel rows, in f32 for the compositing loops: on the row at
/// offset `dy`, `σ ≤ limit` for `dx = slope·dy ± sqrt(reach − narrowing·dy²)`, with
/// `slope = −b/a`, `reach = 2 limit / a` and `narrowing = det / a²`. `reach` carries a
/// slack of 1e-5 of itself, more than the f32 rounding of the difference, so the chords
/// near the top and bottom rows are never short.
pub struct Chord {
    slope: f32,
    reach: f32,
    narrowing: f32,
}

impl Chord {
    pub fn new(conic: [f32; 3], limit: f32) -> Chord {
        let [a, b, c] = conic.map(f64::from);
        let reach = 2.0 * f64::from(limit) / a;
        Chord {
            slope: (-b / a) as f32,
            reach: (reach * (1.0 + 1e-5)) as f32,
            narrowing: ((a * c - b * b) / (a * a)) as f32,
        }
    }

    /// The offsets `dx` from the mean, on the row at offset `dy`, that can have
    /// `σ ≤ limit`: an interval, or None when the row misses the ellipse.
    #[inline(always)]
    pub fn span(&self, dy: f32) -> Option<(f32, f32)> {
        let disc = self.reach - self.narrowing * dy * dy;
        if !(disc >= 0.0) {
            return None;
        }
        let (centre, half) = (self.slope * dy, disc.sqrt());
        Some((centre - half, centre + half))
    }

    /// [`Chord::span`] on eight rows at once, with the same bits: `(lo, hi, reached)`,
    /// where `reached` masks the rows that meet the ellipse (`lo`, `hi` are meaningless
    /// in the others).
    #[inline(always)]
    pub fn spans(&self, dy: f32x8) -> (f32x8, f32x8, f32x8) {
        let disc = f32x8::splat(self.reach) - f32x8::splat(self.narrowing) * dy * dy;
        let reached = disc.simd_ge(f32x8::ZERO);
        let centre = f32x8::splat(self.slope) * dy;
        let half = disc.max(f32x8::ZERO).sqrt();
        (centre - half, centre + half, reached)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sigma(conic: [f32; 3], dx: f64, dy: f64) -> f64 {
        let [a, b, c] = conic.map(f64::from);
        0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    }

    /// Conics from round to very elongated and tilted, limits from small to large.
    fn cases() -> Vec<([f32; 3], f32)> {
        let mut v = Vec::new();
        for (a, b, c) in [
            (1.0, 0.0, 1.0),
            (0.2, 0.15, 0.2),
            (3.0, -2.9, 3.0),
            (0.01, 0.002, 2.0),
        ] {
            for limit in [0.5, 5.5, 40.0] {
                v.push(([a, b, c], limit));
            }
        }
        v
    }

    /// Sampled densely, the rectangle test agrees with the samples wherever they are
    /// decisive, and never says no where a sample is inside.
    #[test]
    fn rectangle_test_matches_sampling() {
        for (conic, limit) in cases() {
            for i in 0..200 {
                let x0 = -30.0 + (i % 20) as f64 * 3.1;
                let y0 = -30.0 + (i / 20) as f64 * 6.3;
                let (x, y) = ((x0, x0 + 4.0), (y0, y0 + 2.5));
                let mut inside = false;
                let mut least = f64::INFINITY;
                for sx in 0..=40 {
                    for sy in 0..=40 {
                        let dx = x.0 + (x.1 - x.0) * sx as f64 / 40.0;
                        let dy = y.0 + (y.1 - y.0) * sy as f64 / 40.0;
                        let s = sigma(conic, dx, dy);
                        least = least.min(s);
                        inside |= s <= limit as f64;
                    }
                }
                let got = Ellipse::new(conic, limit).reaches_rect(x, y);
                if inside {
                    assert!(got, "{conic:?} {limit} {x:?} {y:?}: a sample is inside");
                }
                // The sampling's minimum is at most a grid step's worth above the true one.
                if least > limit as f64 * 1.05 + 0.05 {
                    assert!(!got, "{conic:?} {limit} {x:?} {y:?}: least sample {least}");
                }
            }
        }
    }

    /// The chord holds every point of the row with `σ ≤ limit` (checked in f64 on a fine
    /// sampling) and reaches at most a little beyond; rows beyond the ellipse have none.
    #[test]
    fn chords_hold_the_ellipse_rows() {
        for (conic, limit) in cases() {
            let [a, b, c] = conic.map(f64::from);
            let chord = Chord::new(conic, limit);
            // The ellipse's extent in y is sqrt(2 limit a / det), in x sqrt(2 limit c / det).
            let det = a * c - b * b;
            let ymax = (2.0 * limit as f64 * a / det).sqrt();
            let xmax = (2.0 * limit as f64 * c / det).sqrt();
            for j in -40..=40 {
                let dy = (ymax * j as f64 / 39.0) as f32;
                let inside: Vec<f64> = (-2000..=2000)
                    .map(|i| xmax * 1.01 * i as f64 / 2000.0)
                    .filter(|&dx| sigma(conic, dx, dy as f64) <= limit as f64)
                    .collect();
                // The eight-row form agrees bit for bit.
                let (lo8, hi8, reached) = chord.spans(f32x8::splat(dy));
                let vector =
                    (reached.to_bitmask() == 0xff).then(|| (lo8.to_array()[3], hi8.to_array()[3]));
                let bits = |v: Option<(f32, f32)>| v.map(|(a, b)| (a.to_bits(), b.to_bits()));
                assert_eq!(bits(vector), bits(chord.span(dy)), "{conic:?} row {dy}");
                match chord.span(dy) {
                    Some((lo, hi)) => {
                        for &dx in &inside {
                            assert!(
                                lo as f64 <= dx && dx <= hi as f64,
                                "{conic:?}: {dx} not in {lo}..{hi}"
                            );
                        }
                        // Beyond the chord by more than 1e-3 of the ellipse's width, σ is above the limit.
                        let pad = 1e-3 * xmax + 1e-4;
                        assert!(sigma(conic, lo as f64 - pad, dy as f64) > limit as f64);
                        assert!(sigma(conic, hi as f64 + pad, dy as f64) > limit as f64);
                    }
                    None => assert!(
                        inside.is_empty(),
                        "{conic:?}: row {dy} has {}",
                        inside.len()
                    ),
                }
            }
        }
    }
}
