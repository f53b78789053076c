//! Where a projected Gaussian can pass the rule's `alpha ≥ 1/255`: inside the ellipse
//! `σ(dx, dy) ≤ limit` around its mean, `σ = ½ (a dx² + c dy²) + b dx dy` with the conic
//! `(a, b, c)` (positive definite after the dilation) and `limit` from
//! [`Projected::sigma_limits`](crate::project::Projected). Binning asks which tiles the
//! ellipse reaches (in f64), compositing which pixels of a row (in f32, with slack); both
//! only ever leave out pixels whose σ is above the limit, so the images and gradients are
//! those of the per-pixel rule.

use crate::f32x8::F32x8;

/// One Gaussian's ellipse `σ ≤ limit`, in f64, asked which offsets `dx` it reaches within
/// horizontal bands (the binning's tile rows): its extremes are found once for all of
/// them.
pub struct Ellipse {
    /// `−b/a`: the middle of the chord on the row `dy` is at `dx = dy·(−b/a)`.
    slope: f64,
    /// `2 a limit`, `det = ac − b²` and `1/a`: the chord's half-width is
    /// `sqrt(2 a limit − det dy²) / a`.
    reach: f64,
    det: f64,
    inv_a: f64,
    /// The ellipse's extent in `dy`, `sqrt(2 a limit / det)`.
    y_extent: f64,
    /// `dy` of its rightmost point, `−(b/c)·sqrt(2 c limit / det)` (the leftmost is at
    /// minus this).
    y_of_right: f64,
}

impl Ellipse {
    #[inline(always)]
    pub fn new(conic: [f32; 3], limit: f32) -> Ellipse {
        let [a, b, c] = conic.map(f64::from);
        let limit = f64::from(limit);
        let det = a * c - b * b;
        Ellipse {
            slope: -b / a,
            reach: 2.0 * a * limit,
            det,
            inv_a: 1.0 / a,
            y_extent: (2.0 * a * limit / det).sqrt(),
            y_of_right: -(b / c) * (2.0 * c * limit / det).sqrt(),
        }
    }

    /// The offsets `dx` (an interval) at which the ellipse meets the band of rows
    /// `y.0 ≤ dy ≤ y.1`, or None where it misses the band. The chord's right end is
    /// concave in `dy` and its left end convex, so over the band they are furthest out at
    /// the ellipse's own extremes, or at the band's edge nearest them.
    #[inline(always)]
    pub fn band_span(&self, y: (f64, f64)) -> Option<(f64, f64)> {
        let (y0, y1) = (y.0.max(-self.y_extent), y.1.min(self.y_extent));
        if !(y0 <= y1) {
            return None;
        }
        let half = |dy: f64| (self.reach - self.det * dy * dy).max(0.0).sqrt() * self.inv_a;
        let right = self.y_of_right.clamp(y0, y1);
        let left = (-self.y_of_right).clamp(y0, y1);
        Some((
            self.slope * left - half(left),
            self.slope * right + half(right),
        ))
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
    #[inline(always)]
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
    pub fn spans<V: F32x8>(&self, dy: V) -> (V, V, V) {
        let disc = V::splat(self.reach) - V::splat(self.narrowing) * dy * dy;
        let reached = disc.ge(V::splat(0.0));
        let centre = V::splat(self.slope) * dy;
        let half = disc.max(V::splat(0.0)).sqrt();
        (centre - half, centre + half, reached)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::f32x8::Portable;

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

    /// Sampled densely, the band's span holds every sample inside the ellipse, and
    /// reaches at most a little beyond it; bands that no sample reaches have none.
    #[test]
    fn band_spans_match_sampling() {
        for (conic, limit) in cases() {
            for i in 0..30 {
                let y0 = -33.0 + i as f64 * 2.1;
                let y = (y0, y0 + 2.5);
                let e = Ellipse::new(conic, limit);
                let span = e.band_span(y);
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for sy in 0..=50 {
                    let dy = y.0 + (y.1 - y.0) * sy as f64 / 50.0;
                    for sx in -4000..=4000 {
                        let dx = sx as f64 * 0.025;
                        if sigma(conic, dx, dy) <= limit as f64 {
                            (lo, hi) = (lo.min(dx), hi.max(dx));
                        }
                    }
                }
                match span {
                    None => assert!(lo > hi, "{conic:?} {limit} {y:?}: a sample is inside"),
                    Some((a, b)) => {
                        if lo <= hi {
                            assert!(
                                a <= lo && hi <= b,
                                "{conic:?} {limit} {y:?}: {a}..{b} misses {lo}..{hi}"
                            );
                        }
                        // Beyond the sampling's extremes by more than a sample step
                        // (and its rows' spacing along the tilt), σ is above the limit.
                        let step = 0.025 + 0.05 * (conic[1] / conic[0]).abs() as f64 + 1e-9;
                        if lo <= hi {
                            assert!(
                                a >= lo - step && b <= hi + step,
                                "{conic:?} {limit} {y:?}: {a}..{b} beyond {lo}..{hi}"
                            );
                        }
                    }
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
                let (lo8, hi8, reached) = chord.spans(Portable::splat(dy));
                let vector =
                    (reached.bitmask() == 0xff).then(|| (lo8.to_array()[3], hi8.to_array()[3]));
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
