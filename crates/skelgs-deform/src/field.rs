//! The deformation field: HexPlane features of the rigidly deformed position and the
//! time, decoded by a small MLP (one hidden ReLU layer) into three heads, Δposition,
//! Δrotation (a quaternion residual) and Δlog-scale. The heads' last layer starts at
//! zero, so a new field is exactly the identity.

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::hexplane::{HexPlane, HexPlaneConfig};

/// Outputs per query: Δp (3), Δq (4), Δlog s (3).
pub const OUTPUTS: usize = 10;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldConfig {
    pub hexplane: HexPlaneConfig,
    pub hidden: usize,
}

/// A dense layer `y = W x + b`, `W` row-major `[out, in]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

// The MLP's loops run inside `skelgs_core::simd!` (in `apply`), so they are inlined
// into its AVX2 copy.
impl Dense {
    #[inline(always)]
    fn forward(&self, x: &[f32], y: &mut [f32]) {
        for o in 0..self.outputs {
            let row = &self.weight[o * self.inputs..(o + 1) * self.inputs];
            y[o] = self.bias[o] + dot(row, x);
        }
    }

    /// Adds dW, db into `grad` and writes dx.
    #[inline(always)]
    fn backward(&self, x: &[f32], dy: &[f32], grad: &mut Dense, dx: &mut [f32]) {
        dx.fill(0.0);
        let rows = self.weight.chunks_exact(self.inputs);
        let grad_rows = grad.weight.chunks_exact_mut(self.inputs);
        for (((row, grow), &d), db) in rows.zip(grad_rows).zip(dy).zip(&mut grad.bias) {
            // Zipped slices of one length: no bounds checks, so the loop vectorises.
            for (((g, dxi), &xi), &w) in grow.iter_mut().zip(dx.iter_mut()).zip(x).zip(row) {
                *g += d * xi;
                *dxi += d * w;
            }
            *db += d;
        }
    }

    /// Adds `other` (same shape) into `self`.
    pub fn add(&mut self, other: &Dense) {
        let pairs = self.weight.iter_mut().chain(&mut self.bias);
        for (x, y) in pairs.zip(other.weight.iter().chain(&other.bias)) {
            *x += y;
        }
    }

    pub fn zeros_like(&self) -> Dense {
        Dense {
            inputs: self.inputs,
            outputs: self.outputs,
            weight: vec![0.0; self.weight.len()],
            bias: vec![0.0; self.bias.len()],
        }
    }
}

/// The field's parameters; also used, zeroed, as its gradient.
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    pub planes: HexPlane,
    pub hidden: Dense,
    pub heads: Dense,
}

/// What the backward of a batch of queries needs from their forward: per query, the
/// HexPlane features (the MLP's input) and the hidden activations, in two flat arrays.
pub struct FieldCache {
    features: Vec<f32>,
    hidden: Vec<f32>,
    dim: usize,
    width: usize,
}

impl FieldCache {
    /// Room for `n` queries of `field`.
    pub fn new(field: &Field, n: usize) -> FieldCache {
        let (dim, width) = (field.hidden.inputs, field.hidden.outputs);
        FieldCache {
            features: vec![0.0; n * dim],
            hidden: vec![0.0; n * width],
            dim,
            width,
        }
    }

    /// Query `i`'s features and hidden activations.
    pub fn get(&self, i: usize) -> (&[f32], &[f32]) {
        (
            &self.features[i * self.dim..(i + 1) * self.dim],
            &self.hidden[i * self.width..(i + 1) * self.width],
        )
    }

    /// The features and hidden activations of `chunk` queries at a time, in order.
    pub fn chunks_mut(
        &mut self,
        chunk: usize,
    ) -> (
        std::slice::ChunksMut<'_, f32>,
        std::slice::ChunksMut<'_, f32>,
    ) {
        (
            self.features.chunks_mut(chunk * self.dim),
            self.hidden.chunks_mut(chunk * self.width),
        )
    }
}

/// Buffers one thread's backward queries reuse, so that a query allocates nothing.
pub struct Scratch {
    planes: Vec<f32>,
    d_hidden: Vec<f32>,
    d_features: Vec<f32>,
}

/// Gradients of the field's parameters.
pub struct FieldGrad {
    pub planes: Vec<[Vec<f32>; 6]>,
    pub hidden: Dense,
    pub heads: Dense,
}

impl Field {
    /// A field that starts as the identity: hidden layer He-initialised, heads zero.
    pub fn new(cfg: &FieldConfig, seed: u64) -> Field {
        let planes = HexPlane::new(&cfg.hexplane, seed);
        let inputs = planes.output_dim();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ 0xA5A5);
        let bound = (6.0 / inputs as f32).sqrt();
        Field {
            hidden: Dense {
                inputs,
                outputs: cfg.hidden,
                weight: (0..inputs * cfg.hidden)
                    .map(|_| rng.random_range(-bound..bound))
                    .collect(),
                bias: vec![0.0; cfg.hidden],
            },
            heads: Dense {
                inputs: cfg.hidden,
                outputs: OUTPUTS,
                weight: vec![0.0; cfg.hidden * OUTPUTS],
                bias: vec![0.0; OUTPUTS],
            },
            planes,
        }
    }

    pub fn parameter_count(&self) -> usize {
        self.planes.parameter_count()
            + self.hidden.weight.len()
            + self.hidden.bias.len()
            + self.heads.weight.len()
            + self.heads.bias.len()
    }

    /// Memory of the parameters in MiB (f32).
    pub fn memory_mib(&self) -> f64 {
        4.0 * self.parameter_count() as f64 / (1024.0 * 1024.0)
    }

    /// Plane features as one flat vector (scales, then planes, in order) and the MLP
    /// (hidden weight, hidden bias, head weight, head bias): the two parameter groups an
    /// optimiser sees.
    pub fn flat_planes(&self) -> Vec<f32> {
        self.planes
            .planes
            .iter()
            .flatten()
            .flat_map(|p| p.data.iter().copied())
            .collect()
    }

    pub fn flat_mlp(&self) -> Vec<f32> {
        mlp_slices(&self.hidden, &self.heads)
            .into_iter()
            .flatten()
            .copied()
            .collect()
    }

    /// Sets the planes from [`Field::flat_planes`]' layout.
    pub fn set_flat_planes(&mut self, values: &[f32]) {
        scatter(
            self.planes
                .planes
                .iter_mut()
                .flatten()
                .map(|p| p.data.as_mut_slice()),
            values,
        );
    }

    /// Sets the MLP from [`Field::flat_mlp`]' layout.
    pub fn set_flat_mlp(&mut self, values: &[f32]) {
        scatter(mlp_slices_mut(&mut self.hidden, &mut self.heads), values);
    }

    /// The field at the normalised point `q ∈ [−1, 1]⁴`: `[Δp, Δq, Δlog s]`.
    pub fn query(&self, q: [f32; 4]) -> [f32; OUTPUTS] {
        let mut features = vec![0.0f32; self.hidden.inputs];
        let mut hidden = vec![0.0f32; self.hidden.outputs];
        self.query_into(q, &mut features, &mut hidden)
    }

    /// [`Field::query`], keeping in `features` and `hidden` what the backward needs.
    #[inline(always)]
    pub fn query_into(
        &self,
        q: [f32; 4],
        features: &mut [f32],
        hidden: &mut [f32],
    ) -> [f32; OUTPUTS] {
        self.planes.sample(q, features);
        self.hidden.forward(features, hidden);
        hidden.iter_mut().for_each(|h| *h = h.max(0.0));
        let mut out = [0.0f32; OUTPUTS];
        self.heads.forward(hidden, &mut out);
        out
    }

    pub fn zero_grad(&self) -> FieldGrad {
        FieldGrad {
            planes: self.planes.zero_grad(),
            hidden: self.hidden.zeros_like(),
            heads: self.heads.zeros_like(),
        }
    }

    /// Scratch space for [`Field::query_backward`].
    pub fn scratch(&self) -> Scratch {
        Scratch {
            planes: vec![0.0; self.planes.scratch_len()],
            d_hidden: vec![0.0; self.hidden.outputs],
            d_features: vec![0.0; self.hidden.inputs],
        }
    }

    /// Back-propagates `d_out` of the query at `q`, whose forward kept `features` and
    /// `hidden`; adds into `grad`, returns d/dq.
    pub fn query_backward(
        &self,
        q: [f32; 4],
        kept: (&[f32], &[f32]),
        d_out: &[f32; OUTPUTS],
        grad: &mut FieldGrad,
        scratch: &mut Scratch,
    ) -> [f32; 4] {
        let mut deferred = vec![0.0; self.planes.deferred_len()];
        let mlp = (&mut grad.hidden, &mut grad.heads);
        let dq = self.query_backward_deferred(q, kept, d_out, mlp, scratch, &mut deferred);
        let c = self.planes.features;
        for (s, planes) in grad.planes.iter_mut().enumerate() {
            for (p, plane) in planes.iter_mut().enumerate() {
                let g = &deferred[(6 * s + p) * c..(6 * s + p + 1) * c];
                self.planes.scatter(s, p, q, g, plane);
            }
        }
        dq
    }

    /// [`Field::query_backward`] with the planes' part deferred: adds the MLP's
    /// gradients into `mlp` (hidden, heads), returns d/dq, and writes the sampled
    /// features' gradients into `deferred` for [`HexPlane::scatter`].
    #[inline(always)]
    pub fn query_backward_deferred(
        &self,
        q: [f32; 4],
        (features, hidden): (&[f32], &[f32]),
        d_out: &[f32; OUTPUTS],
        (hidden_grad, heads_grad): (&mut Dense, &mut Dense),
        scratch: &mut Scratch,
        deferred: &mut [f32],
    ) -> [f32; 4] {
        let dh = &mut scratch.d_hidden;
        self.heads.backward(hidden, d_out, heads_grad, dh);
        for (d, h) in dh.iter_mut().zip(hidden) {
            if *h <= 0.0 {
                *d = 0.0;
            }
        }
        let df = &mut scratch.d_features;
        self.hidden.backward(features, dh, hidden_grad, df);
        self.planes
            .sample_backward_deferred(q, df, &mut scratch.planes, deferred)
    }
}

/// `Σ a_i b_i` in eight interleaved partial sums, which vectorise (a single running sum
/// is a chain of dependent adds).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a8
        .remainder()
        .iter()
        .zip(b8.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let mut acc = [0.0f32; 8];
    for (x, y) in a8.zip(b8) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

impl FieldGrad {
    /// The plane gradients in [`Field::flat_planes`]' layout, written into `out`.
    pub fn write_flat_planes(&self, out: &mut [f32]) {
        gather(self.planes.iter().flatten().map(|v| v.as_slice()), out);
    }

    /// The MLP gradients in [`Field::flat_mlp`]' layout, written into `out`.
    pub fn write_flat_mlp(&self, out: &mut [f32]) {
        gather(mlp_slices(&self.hidden, &self.heads), out);
    }

    /// Sets every gradient back to zero, keeping the buffers.
    pub fn clear(&mut self) {
        let mlp = mlp_slices_mut(&mut self.hidden, &mut self.heads);
        for v in self
            .planes
            .iter_mut()
            .flatten()
            .map(|v| v.as_mut_slice())
            .chain(mlp)
        {
            v.fill(0.0);
        }
    }

    /// Adds `other` into `self` (same shapes).
    pub fn add(&mut self, other: &FieldGrad) {
        let pairs = self
            .planes
            .iter_mut()
            .flatten()
            .zip(other.planes.iter().flatten());
        for (a, b) in pairs {
            a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
        }
        self.hidden.add(&other.hidden);
        self.heads.add(&other.heads);
    }
}

fn mlp_slices<'a>(hidden: &'a Dense, heads: &'a Dense) -> [&'a [f32]; 4] {
    [&hidden.weight, &hidden.bias, &heads.weight, &heads.bias]
}

fn mlp_slices_mut<'a>(hidden: &'a mut Dense, heads: &'a mut Dense) -> [&'a mut [f32]; 4] {
    [
        &mut hidden.weight,
        &mut hidden.bias,
        &mut heads.weight,
        &mut heads.bias,
    ]
}

/// Copies consecutive pieces of `values` into `parts`; the lengths must add up.
fn scatter<'a>(parts: impl IntoIterator<Item = &'a mut [f32]>, values: &[f32]) {
    let mut at = 0;
    for part in parts {
        part.copy_from_slice(&values[at..at + part.len()]);
        at += part.len();
    }
    assert_eq!(at, values.len(), "flat parameter length");
}

/// Concatenates `parts` into `out`; the lengths must add up.
fn gather<'a>(parts: impl IntoIterator<Item = &'a [f32]>, out: &mut [f32]) {
    let mut at = 0;
    for part in parts {
        out[at..at + part.len()].copy_from_slice(part);
        at += part.len();
    }
    assert_eq!(at, out.len(), "flat gradient length");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> FieldConfig {
        FieldConfig {
            hexplane: HexPlaneConfig {
                // One whole group of eight and a remainder (the plane backward's two loops).
                features: 11,
                resolution: 4,
                time_resolution: 5,
                multires: vec![1, 2],
            },
            hidden: 6,
        }
    }

    /// A field with every parameter random (heads too), for gradient checks.
    fn random_field() -> Field {
        let mut f = Field::new(&cfg(), 3);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(9);
        for p in f.planes.planes.iter_mut().flatten() {
            p.data
                .iter_mut()
                .for_each(|v| *v = rng.random_range(0.3..1.2));
        }
        for v in f
            .heads
            .weight
            .iter_mut()
            .chain(f.heads.bias.iter_mut())
            .chain(f.hidden.bias.iter_mut())
        {
            *v = rng.random_range(-0.5..0.5);
        }
        f
    }

    /// A plain float64 version of the whole query, written independently.
    fn naive(f: &Field, q: [f64; 4]) -> [f64; OUTPUTS] {
        let c = f.planes.features;
        let mut feats = Vec::new();
        for planes in &f.planes.planes {
            let mut prod = vec![1.0f64; c];
            for (p, plane) in planes.iter().enumerate() {
                let (a, b) = crate::hexplane::PLANES[p];
                let gu = (q[a].clamp(-1.0, 1.0) + 1.0) * 0.5 * (plane.width - 1) as f64;
                let gv = (q[b].clamp(-1.0, 1.0) + 1.0) * 0.5 * (plane.height - 1) as f64;
                let i = (gu.floor() as usize).min(plane.width - 2);
                let j = (gv.floor() as usize).min(plane.height - 2);
                let (fu, fv) = (gu - i as f64, gv - j as f64);
                for k in 0..c {
                    let at =
                        |jj: usize, ii: usize| plane.data[(jj * plane.width + ii) * c + k] as f64;
                    let v = at(j, i) * (1.0 - fu) * (1.0 - fv)
                        + at(j, i + 1) * fu * (1.0 - fv)
                        + at(j + 1, i) * (1.0 - fu) * fv
                        + at(j + 1, i + 1) * fu * fv;
                    prod[k] *= v;
                }
            }
            feats.extend(prod);
        }
        let dense = |d: &Dense, x: &[f64]| -> Vec<f64> {
            (0..d.outputs)
                .map(|o| {
                    d.bias[o] as f64
                        + (0..d.inputs)
                            .map(|i| d.weight[o * d.inputs + i] as f64 * x[i])
                            .sum::<f64>()
                })
                .collect()
        };
        let h: Vec<f64> = dense(&f.hidden, &feats)
            .into_iter()
            .map(|v| v.max(0.0))
            .collect();
        let out = dense(&f.heads, &h);
        std::array::from_fn(|i| out[i])
    }

    #[test]
    fn a_new_field_is_the_identity() {
        let f = Field::new(&cfg(), 1);
        let out = f.query([0.3, -0.2, 0.9, 0.1]);
        assert_eq!(out, [0.0; OUTPUTS]);
    }

    #[test]
    fn forward_matches_the_naive_version() {
        let f = random_field();
        for q in [
            [0.3f32, -0.2, 0.9, 0.1],
            [-1.0, 1.0, 0.0, -1.0],
            [0.77, 0.01, -0.5, 0.99],
        ] {
            let out = f.query(q);
            let reference = naive(&f, q.map(|v| v as f64));
            for (a, b) in out.iter().zip(&reference) {
                assert!((*a as f64 - b).abs() < 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let f = random_field();
        let q = [0.31f32, -0.27, 0.62, 0.13];
        let probe: [f32; OUTPUTS] = std::array::from_fn(|i| 0.3 * i as f32 - 1.1);
        let loss = |f: &Field, q: [f64; 4]| {
            naive(f, q)
                .iter()
                .zip(&probe)
                .map(|(a, b)| a * *b as f64)
                .sum::<f64>()
        };
        let mut cache = FieldCache::new(&f, 1);
        let (mut features, mut hidden) = cache.chunks_mut(1);
        f.query_into(q, features.next().unwrap(), hidden.next().unwrap());
        let mut grad = f.zero_grad();
        let dq = f.query_backward(q, cache.get(0), &probe, &mut grad, &mut f.scratch());
        let q64 = q.map(|v| v as f64);
        let h = 1e-4;
        let tol = |n: f64| 2e-4 * (1.0 + n.abs());
        // Input position and time.
        for a in 0..4 {
            let (mut up, mut down) = (q64, q64);
            up[a] += h;
            down[a] -= h;
            let numeric = (loss(&f, up) - loss(&f, down)) / (2.0 * h);
            assert!(
                (dq[a] as f64 - numeric).abs() < tol(numeric),
                "dq[{a}] {} vs {numeric}",
                dq[a]
            );
        }
        // Every parameter kind: plane features, hidden and head weights and biases.
        let perturb = |f: &Field, edit: &dyn Fn(&mut Field, f32)| {
            let mut up = f.clone();
            edit(&mut up, h as f32);
            let mut down = f.clone();
            edit(&mut down, -h as f32);
            // The edit is applied in f32; divide by the step actually taken.
            (loss(&up, q64) - loss(&down, q64)) / (2.0 * h)
        };
        for s in 0..2 {
            for p in 0..6 {
                for i in (0..f.planes.planes[s][p].data.len()).step_by(7) {
                    let numeric = perturb(&f, &|g, d| g.planes.planes[s][p].data[i] += d);
                    let analytic = grad.planes[s][p][i] as f64;
                    assert!(
                        (analytic - numeric).abs() < tol(numeric),
                        "plane {s}/{p}[{i}]: {analytic} vs {numeric}"
                    );
                }
            }
        }
        for i in 0..f.hidden.weight.len() {
            let numeric = perturb(&f, &|g, d| g.hidden.weight[i] += d);
            assert!(
                (grad.hidden.weight[i] as f64 - numeric).abs() < tol(numeric),
                "hidden.weight[{i}]"
            );
        }
        for i in 0..f.heads.weight.len() {
            let numeric = perturb(&f, &|g, d| g.heads.weight[i] += d);
            assert!(
                (grad.heads.weight[i] as f64 - numeric).abs() < tol(numeric),
                "heads.weight[{i}]"
            );
        }
        for i in 0..OUTPUTS {
            let numeric = perturb(&f, &|g, d| g.heads.bias[i] += d);
            assert!(
                (grad.heads.bias[i] as f64 - numeric).abs() < tol(numeric),
                "heads.bias[{i}]"
            );
        }
    }

    #[test]
    fn flat_parameters_round_trip() {
        let f = random_field();
        let mut g = Field::new(&cfg(), 5);
        g.set_flat_planes(&f.flat_planes());
        g.set_flat_mlp(&f.flat_mlp());
        assert_eq!(g, f);
        assert_eq!(
            f.flat_planes().len() + f.flat_mlp().len(),
            f.parameter_count()
        );
        let q = [0.1, 0.2, 0.3, 0.4];
        let mut cache = FieldCache::new(&f, 1);
        let (mut features, mut hidden) = cache.chunks_mut(1);
        f.query_into(q, features.next().unwrap(), hidden.next().unwrap());
        let mut grad = f.zero_grad();
        let one = [1.0; OUTPUTS];
        f.query_backward(q, cache.get(0), &one, &mut grad, &mut f.scratch());
        let mut twice = f.zero_grad();
        twice.add(&grad);
        twice.add(&grad);
        let mut flat = vec![0.0; f.flat_mlp().len()];
        twice.write_flat_mlp(&mut flat);
        assert_eq!(flat[flat.len() - OUTPUTS..], [2.0; OUTPUTS]);
        twice.clear();
        twice.write_flat_mlp(&mut flat);
        assert!(flat.iter().all(|&v| v == 0.0));
    }
}
