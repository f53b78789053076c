//! The Fréchet distance between two sets of feature vectors, in f64: each set as a
//! Gaussian (mean, unbiased covariance, as `np.cov` and the Consistent4D evaluation),
//! `d² = |μ₁ − μ₂|² + tr Σ₁ + tr Σ₂ − 2 tr (Σ₁ Σ₂)^½`. The trace of the square root
//! is taken as `Σ √λᵢ` of the symmetric `Σ₁^½ Σ₂ Σ₁^½` (same eigenvalues as `Σ₁ Σ₂`),
//! from Jacobi eigen-decompositions, so no complex square root is ever formed.

use skelgs_core::linalg::symmetric_eigen;

use crate::MetricsError;

/// A set's mean and covariance.
#[derive(Clone, Debug, PartialEq)]
pub struct Moments {
    pub count: usize,
    pub mean: Vec<f64>,
    /// Row-major `dim × dim`.
    pub cov: Vec<f64>,
}

impl Moments {
    /// The mean and the unbiased covariance of `features` (at least two, one length).
    pub fn of(features: &[Vec<f32>]) -> Result<Self, MetricsError> {
        let n = features.len();
        if n < 2 {
            return Err(MetricsError::Input(format!(
                "a covariance needs at least two feature vectors; got {n}"
            )));
        }
        let d = features[0].len();
        if features.iter().any(|f| f.len() != d) {
            return Err(MetricsError::Input(
                "feature vectors of different lengths".into(),
            ));
        }
        let mut mean = vec![0f64; d];
        for f in features {
            for (m, x) in mean.iter_mut().zip(f) {
                *m += *x as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut cov = vec![0f64; d * d];
        for f in features {
            let c: Vec<f64> = f.iter().zip(&mean).map(|(x, m)| *x as f64 - m).collect();
            for i in 0..d {
                for j in i..d {
                    cov[i * d + j] += c[i] * c[j];
                }
            }
        }
        for i in 0..d {
            for j in i..d {
                let v = cov[i * d + j] / (n - 1) as f64;
                cov[i * d + j] = v;
                cov[j * d + i] = v;
            }
        }
        Ok(Self {
            count: n,
            mean,
            cov,
        })
    }
}

/// The Fréchet distance of two sets' moments.
pub fn distance(x: &Moments, y: &Moments) -> Result<f64, MetricsError> {
    let d = x.mean.len();
    if y.mean.len() != d {
        return Err(MetricsError::Input(format!(
            "features of {d} and {} dimensions",
            y.mean.len()
        )));
    }
    let mean: f64 = x
        .mean
        .iter()
        .zip(&y.mean)
        .map(|(a, b)| (a - b).powi(2))
        .sum();
    let trace = |c: &[f64]| (0..d).map(|i| c[i * d + i]).sum::<f64>();
    // Σx^½ = V diag(√λ) Vᵀ, then M = Σx^½ Σy Σx^½.
    let (lx, vx) = symmetric_eigen(&x.cov, d);
    let mut root = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..d {
            root[i * d + j] = (0..d)
                .map(|k| vx[i * d + k] * lx[k].max(0.0).sqrt() * vx[j * d + k])
                .sum();
        }
    }
    let mul = |a: &[f64], b: &[f64]| {
        let mut out = vec![0f64; d * d];
        for i in 0..d {
            for k in 0..d {
                let aik = a[i * d + k];
                if aik != 0.0 {
                    for j in 0..d {
                        out[i * d + j] += aik * b[k * d + j];
                    }
                }
            }
        }
        out
    };
    let mut m = mul(&mul(&root, &y.cov), &root);
    // Symmetrise against rounding before the second decomposition.
    for i in 0..d {
        for j in i + 1..d {
            let s = 0.5 * (m[i * d + j] + m[j * d + i]);
            m[i * d + j] = s;
            m[j * d + i] = s;
        }
    }
    let (lm, _) = symmetric_eigen(&m, d);
    let tr_sqrt: f64 = lm.iter().map(|l| l.max(0.0).sqrt()).sum();
    Ok(mean + trace(&x.cov) + trace(&y.cov) - 2.0 * tr_sqrt)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Equal sets are at distance 0; shifting a set by δ adds |δ|²; for diagonal
    /// covariances the distance is Σ (√a − √b)².
    #[test]
    fn known_distances() {
        let set: Vec<Vec<f32>> = (0..9)
            .map(|i| vec![(i % 3) as f32, (i / 3) as f32 * 2.0, ((i * 5) % 7) as f32])
            .collect();
        let m = Moments::of(&set).unwrap();
        assert!(distance(&m, &m).unwrap().abs() < 1e-10);
        let shifted: Vec<Vec<f32>> = set
            .iter()
            .map(|v| vec![v[0] + 1.0, v[1], v[2] - 2.0])
            .collect();
        let d = distance(&m, &Moments::of(&shifted).unwrap()).unwrap();
        assert!((d - 5.0).abs() < 1e-9, "{d}");
        let a = Moments {
            count: 2,
            mean: vec![0.0, 0.0],
            cov: vec![4.0, 0.0, 0.0, 1.0],
        };
        let b = Moments {
            count: 2,
            mean: vec![0.0, 0.0],
            cov: vec![1.0, 0.0, 0.0, 9.0],
        };
        let d = distance(&a, &b).unwrap();
        assert!((d - (1.0 + 4.0)).abs() < 1e-12, "{d}");
        assert!(Moments::of(&set[..1]).is_err());
    }
}
