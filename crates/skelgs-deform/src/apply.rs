//! The field applied to Gaussians: queried at each (rigidly deformed) position and the
//! frame's time, it offsets the position, adds a quaternion residual (the rasterizer
//! normalises rotations) and offsets the log-scales.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::field::{Dense, Field, FieldCache, FieldGrad, OUTPUTS};

/// The backward's chunks of Gaussians: each sums into its own MLP gradient (the small
/// part), and the chunks are added in order, so the result does not depend on the
/// thread count. Their size follows the Gaussian count only (never the threads): at most
/// `MAX_PARTIALS` of them, and at least `MIN_CHUNK` Gaussians each; a few thousand
/// Gaussians still spread over several threads. The planes' gradients (the large part)
/// are summed afterwards plane by plane, one task each, in Gaussian order.
const MAX_PARTIALS: usize = 8;
const MIN_CHUNK: usize = 256;

/// At most about this many floats of per-Gaussian feature gradients at a time (16 MiB;
/// at least one chunk's).
const DEFERRED_FLOATS: usize = 1 << 22;

fn backward_chunk(n: usize) -> usize {
    n.div_ceil(MAX_PARTIALS).max(MIN_CHUNK)
}

/// Gaussians per forward task (the forward has no sums to keep in order).
const FORWARD_CHUNK: usize = 256;

/// The box the field's spatial coordinates span: `x_n = 2 (x − lo) / (hi − lo) − 1`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    pub lo: [f32; 3],
    pub hi: [f32; 3],
}

impl Bounds {
    /// The bounds of `means` (`[N, 3]`), padded by `pad` of their size on every side.
    /// Positions with a non-finite coordinate are left out: one infinite position would
    /// make the box infinite and every Gaussian's normalised coordinate NaN.
    pub fn of(means: &[f32], pad: f32) -> Bounds {
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in means
            .chunks_exact(3)
            .filter(|p| p.iter().all(|v| v.is_finite()))
        {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        for a in 0..3 {
            let size = (hi[a] - lo[a]).max(1e-3);
            lo[a] -= pad * size;
            hi[a] += pad * size;
        }
        Bounds { lo, hi }
    }

    fn normalise(&self, p: &[f32]) -> [f32; 3] {
        std::array::from_fn(|a| 2.0 * (p[a] - self.lo[a]) / (self.hi[a] - self.lo[a]) - 1.0)
    }

    fn scale(&self, a: usize) -> f32 {
        2.0 / (self.hi[a] - self.lo[a])
    }
}

/// Frame `frame` of `frames` as the time coordinate in [−1, 1].
pub fn time_coordinate(frame: usize, frames: usize) -> f32 {
    if frames <= 1 {
        0.0
    } else {
        2.0 * frame as f32 / (frames - 1) as f32 - 1.0
    }
}

/// Offsets `means`, `quats` and `log_scales` (`[N,3]`, `[N,4]`, `[N,3]`) in place by the
/// field at time `t`; returns what the backward needs.
pub fn apply(
    field: &Field,
    bounds: &Bounds,
    t: f32,
    means: &mut [f32],
    quats: &mut [f32],
    log_scales: &mut [f32],
) -> FieldCache {
    let mut cache = FieldCache::new(field, means.len() / 3);
    let (features, hidden) = cache.chunks_mut(FORWARD_CHUNK);
    let (dim, width) = (field.hidden.inputs, field.hidden.outputs);
    means
        .par_chunks_mut(3 * FORWARD_CHUNK)
        .zip(quats.par_chunks_mut(4 * FORWARD_CHUNK))
        .zip(log_scales.par_chunks_mut(3 * FORWARD_CHUNK))
        .zip(features.collect::<Vec<_>>())
        .zip(hidden.collect::<Vec<_>>())
        .for_each(|((((m, q), s), features), hidden)| {
            skelgs_core::simd!({
                let gaussians = m
                    .chunks_exact_mut(3)
                    .zip(q.chunks_exact_mut(4))
                    .zip(s.chunks_exact_mut(3));
                let kept = features
                    .chunks_exact_mut(dim)
                    .zip(hidden.chunks_exact_mut(width));
                for (((m, q), s), (features, hidden)) in gaussians.zip(kept) {
                    let x = bounds.normalise(m);
                    let out = field.query_into([x[0], x[1], x[2], t], features, hidden);
                    for a in 0..3 {
                        m[a] += out[a];
                        s[a] += out[7 + a];
                    }
                    for a in 0..4 {
                        q[a] += out[3 + a];
                    }
                }
            })
        });
    cache
}

/// Back-propagates gradients of the offset Gaussians: adds into the field gradient, and
/// turns `d_means` into the gradient with respect to the positions before the offset
/// (the rotation and scale gradients pass through unchanged).
#[allow(clippy::too_many_arguments)]
pub fn apply_backward(
    field: &Field,
    bounds: &Bounds,
    t: f32,
    means_before: &[f32],
    cache: &FieldCache,
    d_means: &mut [f32],
    d_quats: &[f32],
    d_log_scales: &[f32],
    grad: &mut FieldGrad,
) {
    let d = (d_means, d_quats, d_log_scales);
    backward_in_blocks(
        field,
        bounds,
        t,
        means_before,
        cache,
        d,
        grad,
        DEFERRED_FLOATS,
    );
}

/// [`apply_backward`] holding at most about `budget` floats of per-Gaussian feature
/// gradients at a time (at least one chunk's); the result does not depend on it.
#[allow(clippy::too_many_arguments)]
fn backward_in_blocks(
    field: &Field,
    bounds: &Bounds,
    t: f32,
    means_before: &[f32],
    cache: &FieldCache,
    (d_means, d_quats, d_log_scales): (&mut [f32], &[f32], &[f32]),
    grad: &mut FieldGrad,
    budget: usize,
) {
    let n = d_means.len() / 3;
    let chunk = backward_chunk(n);
    // Per Gaussian: its query point and its sampled features' gradients, which the
    // planes' pass spreads onto the planes; in blocks of whole chunks, so a large model
    // holds at most about `budget` of them at a time. Every sum runs in the same order
    // whatever the block size: the MLP's per chunk, the planes' in Gaussian order.
    let per = field.planes.deferred_len();
    let block = chunk * (budget / (per * chunk)).max(1);
    let mut queries = vec![[0.0f32; 4]; block.min(n)];
    let mut deferred = vec![0.0f32; block.min(n) * per];
    let mut partials: Vec<(Dense, Dense)> = Vec::with_capacity(n.div_ceil(chunk));
    let c = field.planes.features;
    for (b, d_means) in d_means.chunks_mut(3 * block).enumerate() {
        let m = d_means.len() / 3;
        let (queries, deferred) = (&mut queries[..m], &mut deferred[..m * per]);
        let first = b * block;
        let block_partials: Vec<(Dense, Dense)> = d_means
            .par_chunks_mut(3 * chunk)
            .zip(queries.par_chunks_mut(chunk))
            .zip(deferred.par_chunks_mut(per * chunk))
            .enumerate()
            .map(|(k, ((d_means, queries), deferred))| {
                skelgs_core::simd!({
                    let mut mlp = (field.hidden.zeros_like(), field.heads.zeros_like());
                    let mut scratch = field.scratch();
                    for (j, (q, deferred)) in queries
                        .iter_mut()
                        .zip(deferred.chunks_exact_mut(per))
                        .enumerate()
                    {
                        let i = first + k * chunk + j;
                        let x = bounds.normalise(&means_before[3 * i..3 * i + 3]);
                        let mut d_out = [0.0f32; OUTPUTS];
                        d_out[..3].copy_from_slice(&d_means[3 * j..3 * j + 3]);
                        d_out[3..7].copy_from_slice(&d_quats[4 * i..4 * i + 4]);
                        d_out[7..].copy_from_slice(&d_log_scales[3 * i..3 * i + 3]);
                        *q = [x[0], x[1], x[2], t];
                        let dq = field.query_backward_deferred(
                            *q,
                            cache.get(i),
                            &d_out,
                            (&mut mlp.0, &mut mlp.1),
                            &mut scratch,
                            deferred,
                        );
                        for a in 0..3 {
                            d_means[3 * j + a] += dq[a] * bounds.scale(a);
                        }
                    }
                    mlp
                })
            })
            .collect();
        partials.extend(block_partials);
        let planes: Vec<(usize, &mut Vec<f32>)> = grad
            .planes
            .iter_mut()
            .flat_map(|six| six.iter_mut())
            .enumerate()
            .collect();
        planes.into_par_iter().for_each(|(k, plane)| {
            let (s, p) = (k / 6, k % 6);
            skelgs_core::simd!(
                for (q, g) in queries.iter().zip(deferred.chunks_exact(per)) {
                    field
                        .planes
                        .scatter(s, p, *q, &g[k * c..(k + 1) * c], plane);
                }
            )
        });
    }
    for (hidden, heads) in &partials {
        grad.hidden.add(hidden);
        grad.heads.add(heads);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::FieldConfig;
    use crate::hexplane::HexPlaneConfig;
    use rand::{Rng, SeedableRng};

    #[test]
    fn offsets_and_their_gradients() {
        let cfg = FieldConfig {
            hexplane: HexPlaneConfig {
                features: 2,
                resolution: 3,
                time_resolution: 4,
                multires: vec![1],
            },
            hidden: 5,
        };
        let mut field = Field::new(&cfg, 1);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(2);
        let n = 6;
        let means: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-0.4..0.4)).collect();
        let quats: Vec<f32> = (0..4 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let scales: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-4.0..-2.0)).collect();
        let bounds = Bounds::of(&means, 0.1);
        let t = time_coordinate(1, 4);
        // Zero heads: the field changes nothing.
        let (mut m, mut q, mut s) = (means.clone(), quats.clone(), scales.clone());
        apply(&field, &bounds, t, &mut m, &mut q, &mut s);
        assert_eq!((&m, &q, &s), (&means, &quats, &scales));

        for v in field
            .heads
            .weight
            .iter_mut()
            .chain(field.heads.bias.iter_mut())
        {
            *v = rng.random_range(-0.3..0.3);
        }
        let probe: Vec<f32> = (0..10 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let loss = |means: &[f32]| {
            let (mut m, mut q, mut s) = (means.to_vec(), quats.clone(), scales.clone());
            apply(&field, &bounds, t, &mut m, &mut q, &mut s);
            let out: Vec<f32> = m.iter().chain(&q).chain(&s).copied().collect();
            out.iter()
                .zip(&probe)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum::<f64>()
        };
        let (mut m, mut q, mut s) = (means.clone(), quats.clone(), scales.clone());
        let cache = apply(&field, &bounds, t, &mut m, &mut q, &mut s);
        let mut d_means = probe[..3 * n].to_vec();
        let mut grad = field.zero_grad();
        apply_backward(
            &field,
            &bounds,
            t,
            &means,
            &cache,
            &mut d_means,
            &probe[3 * n..7 * n],
            &probe[7 * n..],
            &mut grad,
        );
        for i in 0..3 * n {
            let h = 1e-3f32;
            let (mut up, mut down) = (means.clone(), means.clone());
            up[i] += h;
            down[i] -= h;
            let numeric = (loss(&up) - loss(&down)) / (up[i] - down[i]) as f64;
            assert!(
                (d_means[i] as f64 - numeric).abs() < 1e-3 * (1.0 + numeric.abs()),
                "means[{i}]: {} vs {numeric}",
                d_means[i]
            );
        }
        // The head biases see the probe summed over the Gaussians.
        for o in 0..10 {
            let expected: f32 = (0..n)
                .map(|i| match o {
                    0..=2 => probe[3 * i + o],
                    3..=6 => probe[3 * n + 4 * i + o - 3],
                    _ => probe[7 * n + 3 * i + o - 7],
                })
                .sum();
            assert!((grad.heads.bias[o] - expected).abs() < 1e-5);
        }
    }

    /// The batched backward (the MLP per chunk, the planes per plane) is the per-query
    /// backward summed over the Gaussians, and its bits do not depend on the threads.
    #[test]
    fn the_batched_backward_is_the_sum_of_the_queries_on_any_thread_count() {
        let cfg = FieldConfig {
            hexplane: HexPlaneConfig {
                features: 11,
                resolution: 4,
                time_resolution: 3,
                multires: vec![1, 2],
            },
            hidden: 9,
        };
        let mut field = Field::new(&cfg, 3);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(4);
        for v in field.heads.weight.iter_mut().chain(&mut field.heads.bias) {
            *v = rng.random_range(-0.3..0.3);
        }
        // Three backward chunks of Gaussians.
        let n = 700;
        let means: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-0.5..0.5)).collect();
        let quats: Vec<f32> = (0..4 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let scales: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-4.0..-2.0)).collect();
        let probe: Vec<f32> = (0..10 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let bounds = Bounds::of(&means, 0.1);
        let t = time_coordinate(2, 5);
        let (mut m, mut q, mut s) = (means.clone(), quats.clone(), scales.clone());
        let cache = apply(&field, &bounds, t, &mut m, &mut q, &mut s);
        // The plane and MLP gradients, flat.
        let flat = |g: &FieldGrad| {
            let mut planes = vec![0.0; field.flat_planes().len()];
            g.write_flat_planes(&mut planes);
            let mut mlp = vec![0.0; field.flat_mlp().len()];
            g.write_flat_mlp(&mut mlp);
            (planes, mlp)
        };
        let run = |threads: usize, budget: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut d_means = probe[..3 * n].to_vec();
                let mut grad = field.zero_grad();
                let d = (&mut d_means[..], &probe[3 * n..7 * n], &probe[7 * n..]);
                backward_in_blocks(&field, &bounds, t, &means, &cache, d, &mut grad, budget);
                (d_means, flat(&grad))
            })
        };
        let one = run(1, DEFERRED_FLOATS);
        assert!(
            one == run(3, DEFERRED_FLOATS),
            "bit-identical on 1 and 3 threads"
        );
        // Blocks of one chunk each (three blocks) give the same bits.
        assert!(one == run(2, 1), "the block size changes nothing");
        let (d_means, (planes_got, mlp_got)) = &one;

        // The reference: every query's own backward, summed in f64.
        let mut planes = vec![0.0f64; planes_got.len()];
        let mut mlp = vec![0.0f64; mlp_got.len()];
        let mut scratch = field.scratch();
        for i in 0..n {
            let x = bounds.normalise(&means[3 * i..3 * i + 3]);
            let mut d_out = [0.0f32; OUTPUTS];
            d_out[..3].copy_from_slice(&probe[3 * i..3 * i + 3]);
            d_out[3..7].copy_from_slice(&probe[3 * n + 4 * i..3 * n + 4 * i + 4]);
            d_out[7..].copy_from_slice(&probe[7 * n + 3 * i..7 * n + 3 * i + 3]);
            let mut g = field.zero_grad();
            let q = [x[0], x[1], x[2], t];
            let dq = field.query_backward(q, cache.get(i), &d_out, &mut g, &mut scratch);
            for a in 0..3 {
                let want = probe[3 * i + a] + dq[a] * bounds.scale(a);
                assert!((d_means[3 * i + a] - want).abs() <= 1e-6 * (1.0 + want.abs()));
            }
            let (p, m) = flat(&g);
            planes.iter_mut().zip(&p).for_each(|(a, &b)| *a += b as f64);
            mlp.iter_mut().zip(&m).for_each(|(a, &b)| *a += b as f64);
        }
        // f32 sums of up to 700 terms in another order: 1e-5 of the largest magnitude.
        for (name, got, want) in [("planes", planes_got, &planes), ("mlp", mlp_got, &mlp)] {
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (k, (&g, &w)) in got.iter().zip(want.iter()).enumerate() {
                assert!(
                    (g as f64 - w).abs() <= 1e-5 * scale,
                    "{name}[{k}]: {g} vs {w}"
                );
            }
        }
    }
}
