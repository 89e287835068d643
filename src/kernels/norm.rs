//! Batch normalisation on host memory (NCHW, f32): the batch statistics, the per-channel affine
//! map, and the training gradient, each one pass over the activations (two for the statistics
//! and the gradient), where burn's composite form makes about ten.

use rayon::prelude::*;

/// `[batch, channels, spatial]`: an NCHW tensor with its spatial dimensions flattened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub batch: usize,
    pub channels: usize,
    pub spatial: usize,
}

impl Layout {
    fn len(&self) -> usize {
        self.batch * self.channels * self.spatial
    }

    /// The planes of channel `c`, one per image.
    fn planes<'a>(&self, t: &'a [f32], c: usize) -> impl Iterator<Item = &'a [f32]> + 'a {
        let (channels, spatial) = (self.channels, self.spatial);
        (0..self.batch).map(move |b| &t[(b * channels + c) * spatial..][..spatial])
    }

    /// Elements per channel.
    fn count(&self) -> f64 {
        (self.batch * self.spatial) as f64
    }
}

const LANES: usize = 16;

/// `Σ f(a[i], b[i])` in 16 independent f32 lanes (so it vectorises), summed in f64.
fn lane_sum(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f64 {
    let mut acc = [0.0f32; LANES];
    let (a_main, a_rest) = a.split_at(a.len() / LANES * LANES);
    let (b_main, b_rest) = b.split_at(a_main.len());
    for (x, y) in a_main.chunks_exact(LANES).zip(b_main.chunks_exact(LANES)) {
        for l in 0..LANES {
            acc[l] += f(x[l], y[l]);
        }
    }
    let rest: f64 = a_rest
        .iter()
        .zip(b_rest)
        .map(|(&x, &y)| f(x, y) as f64)
        .sum();
    acc.iter().map(|&v| v as f64).sum::<f64>() + rest
}

/// `Σ f(a, b, m[c])` over the batch and space of each channel `c`, in f64, in an order that does
/// not depend on scheduling. Large planes are summed per channel; small ones (a projection
/// block's `[positions, D]` rows have one element per channel) a batch row at a time. The
/// per-channel value comes in as an argument, not an index, so the loops vectorise.
fn per_channel_sum(
    l: &Layout,
    a: &[f32],
    b: &[f32],
    m: &[f32],
    f: impl Fn(f32, f32, f32) -> f32 + Sync,
) -> Vec<f64> {
    if l.spatial >= LANES {
        return (0..l.channels)
            .into_par_iter()
            .map(|c| {
                l.planes(a, c)
                    .zip(l.planes(b, c))
                    .map(|(pa, pb)| lane_sum(pa, pb, |x, y| f(x, y, m[c])))
                    .sum()
            })
            .collect();
    }
    let row = l.channels * l.spatial;
    let rows_per_task = (1 << 16) / row.max(1) + 1;
    let partials: Vec<Vec<f64>> = a
        .par_chunks(row * rows_per_task)
        .zip(b.par_chunks(row * rows_per_task))
        .map(|(a, b)| {
            let mut acc = vec![0.0f32; l.channels];
            for (ra, rb) in a.chunks_exact(row).zip(b.chunks_exact(row)) {
                if l.spatial == 1 {
                    for (acc, ((&x, &y), &m)) in acc.iter_mut().zip(ra.iter().zip(rb).zip(m)) {
                        *acc += f(x, y, m);
                    }
                } else {
                    let planes = ra.chunks_exact(l.spatial).zip(rb.chunks_exact(l.spatial));
                    for (acc, ((pa, pb), &m)) in acc.iter_mut().zip(planes.zip(m)) {
                        *acc += pa.iter().zip(pb).map(|(&x, &y)| f(x, y, m)).sum::<f32>();
                    }
                }
            }
            acc.into_iter().map(f64::from).collect()
        })
        .collect();
    let mut total = vec![0.0f64; l.channels];
    for p in partials {
        total.iter_mut().zip(p).for_each(|(t, v)| *t += v);
    }
    total
}

/// Per-channel coefficients of an element-wise map.
type Coefficients = [f32; 4];

/// `out[i] = f(x[i], y[i], k[c])` with `c` the channel of element `i`.
fn per_element(
    l: &Layout,
    x: &[f32],
    y: &[f32],
    k: &[Coefficients],
    f: impl Fn(f32, f32, &Coefficients) -> f32 + Sync,
) -> Vec<f32> {
    let mut out = vec![0.0f32; x.len()];
    if l.spatial >= LANES {
        out.par_chunks_mut(l.spatial)
            .zip(x.par_chunks(l.spatial).zip(y.par_chunks(l.spatial)))
            .enumerate()
            .for_each(|(plane, (out, (x, y)))| {
                let k = &k[plane % l.channels];
                for (o, (&x, &y)) in out.iter_mut().zip(x.iter().zip(y)) {
                    *o = f(x, y, k);
                }
            });
        return out;
    }
    let row = l.channels * l.spatial;
    let rows_per_task = (1 << 16) / row.max(1) + 1;
    out.par_chunks_mut(row * rows_per_task)
        .zip(
            x.par_chunks(row * rows_per_task)
                .zip(y.par_chunks(row * rows_per_task)),
        )
        .for_each(|(out, (x, y))| {
            let rows = out
                .chunks_exact_mut(row)
                .zip(x.chunks_exact(row).zip(y.chunks_exact(row)));
            for (out, (x, y)) in rows {
                if l.spatial == 1 {
                    for ((o, &x), (&y, k)) in out.iter_mut().zip(x).zip(y.iter().zip(k)) {
                        *o = f(x, y, k);
                    }
                    continue;
                }
                let planes = out
                    .chunks_exact_mut(l.spatial)
                    .zip(x.chunks_exact(l.spatial));
                for ((out, x), (y, k)) in planes.zip(y.chunks_exact(l.spatial).zip(k)) {
                    for (o, (&x, &y)) in out.iter_mut().zip(x.iter().zip(y)) {
                        *o = f(x, y, k);
                    }
                }
            }
        });
    out
}

/// The batch mean and biased variance of each channel (two passes, so no cancellation).
pub fn statistics(x: &[f32], l: &Layout) -> (Vec<f32>, Vec<f32>) {
    assert_eq!(x.len(), l.len(), "batch-norm input size");
    let zeros = vec![0.0f32; l.channels];
    let mean: Vec<f32> = per_channel_sum(l, x, x, &zeros, |v, _, _| v)
        .into_iter()
        .map(|s| (s / l.count()) as f32)
        .collect();
    let var = per_channel_sum(l, x, x, &mean, |v, _, m| (v - m) * (v - m))
        .into_iter()
        .map(|s| (s / l.count()) as f32)
        .collect();
    (mean, var)
}

/// The per-channel `scale` and `shift` with which `y = x · scale + shift` normalises.
pub fn affine(
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    epsilon: f64,
) -> (Vec<f32>, Vec<f32>) {
    gamma
        .iter()
        .zip(beta)
        .zip(mean.iter().zip(var))
        .map(|((&g, &b), (&m, &v))| {
            let scale = g as f64 / (v as f64 + epsilon).sqrt();
            (scale as f32, (b as f64 - m as f64 * scale) as f32)
        })
        .unzip()
}

/// `y = x · scale[c] + shift[c]`.
pub fn apply(x: &[f32], l: &Layout, scale: &[f32], shift: &[f32]) -> Vec<f32> {
    assert_eq!(x.len(), l.len(), "batch-norm input size");
    let k: Vec<Coefficients> = scale
        .iter()
        .zip(shift)
        .map(|(&s, &t)| [s, t, 0.0, 0.0])
        .collect();
    per_element(l, x, x, &k, |x, _, k| x * k[0] + k[1])
}

/// Gradients of training-mode batch norm: `(dx, dgamma, dbeta)`, given the statistics the
/// forward used.
pub fn train_backward(
    x: &[f32],
    dy: &[f32],
    l: &Layout,
    gamma: &[f32],
    mean: &[f32],
    var: &[f32],
    epsilon: f64,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    assert_eq!(x.len(), l.len(), "batch-norm input size");
    assert_eq!(dy.len(), l.len(), "batch-norm output-gradient size");
    let inv_std: Vec<f64> = var
        .iter()
        .map(|&v| 1.0 / (v as f64 + epsilon).sqrt())
        .collect();
    // dbeta = Σ dy, dgamma = Σ dy · x̂ with x̂ = (x − mean) / std.
    let dbeta: Vec<f32> = per_channel_sum(l, dy, dy, mean, |g, _, _| g)
        .into_iter()
        .map(|s| s as f32)
        .collect();
    let dgamma: Vec<f32> = per_channel_sum(l, x, dy, mean, |x, g, m| (x - m) * g)
        .into_iter()
        .zip(&inv_std)
        .map(|(s, &i)| (s * i) as f32)
        .collect();
    // dx = γ/std · (dy − dbeta/N − x̂ · dgamma/N) = k0 · dy + k1 · (x − mean) + k2
    let n = l.count();
    let k: Vec<Coefficients> = (0..l.channels)
        .map(|c| {
            let g = gamma[c] as f64 * inv_std[c];
            let xhat_coefficient = -g * inv_std[c] * dgamma[c] as f64 / n;
            [
                g as f32,
                xhat_coefficient as f32,
                (-g * dbeta[c] as f64 / n) as f32,
                mean[c],
            ]
        })
        .collect();
    let dx = per_element(l, x, dy, &k, |x, g, k| k[0] * g + k[1] * (x - k[3]) + k[2]);
    (dx, dgamma, dbeta)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u64, offset: f32) -> Vec<f32> {
        (0..n as u64)
            .map(|i| {
                let v = (i
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(seed * 1442695040888963407))
                    >> 40;
                (v % 2001) as f32 / 500.0 - 2.0 + offset
            })
            .collect()
    }

    fn close(a: &[f32], b: &[f64], what: &str) {
        let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (*x as f64 - y).abs() <= 2e-5 * scale,
                "{what}[{i}]: {x} vs {y}"
            );
        }
    }

    /// Statistics, forward and gradients against their definitions in f64, with the gradient
    /// of `Σ y · w` for a fixed `w` taken by central differences of the f64 forward.
    #[test]
    fn kernels_match_the_definitions() {
        // 17 elements per plane: the 16-lane loop and its remainder both run; planes of 3 and
        // 1 elements take the per-row sums.
        for spatial in [17, 3, 1] {
            check(Layout {
                batch: 3,
                channels: 4,
                spatial,
            });
        }
    }

    fn check(l: Layout) {
        let n = l.count();
        // An offset of 40 makes a naive E[x²] − E[x]² lose digits.
        let x = values(l.len(), 1, 40.0);
        let gamma = values(l.channels, 2, 1.0);
        let beta = values(l.channels, 3, 0.0);
        let w = values(l.len(), 4, 0.0);
        let eps = 1e-5;
        let index = |b: usize, c: usize, s: usize| (b * l.channels + c) * l.spatial + s;

        let forward64 =
            |x: &[f64], gamma: &[f64], beta: &[f64]| -> (Vec<f64>, Vec<f64>, Vec<f64>) {
                let mut mean = vec![0.0; l.channels];
                let mut var = vec![0.0; l.channels];
                let mut y = vec![0.0; x.len()];
                for c in 0..l.channels {
                    let items: Vec<usize> = (0..l.batch)
                        .flat_map(|b| (0..l.spatial).map(move |s| index(b, c, s)))
                        .collect();
                    mean[c] = items.iter().map(|&i| x[i]).sum::<f64>() / n;
                    var[c] = items.iter().map(|&i| (x[i] - mean[c]).powi(2)).sum::<f64>() / n;
                    for &i in &items {
                        y[i] = (x[i] - mean[c]) / (var[c] + eps).sqrt() * gamma[c] + beta[c];
                    }
                }
                (y, mean, var)
            };
        let f64s = |v: &[f32]| v.iter().map(|&e| e as f64).collect::<Vec<_>>();
        let (x64, g64, b64) = (f64s(&x), f64s(&gamma), f64s(&beta));
        let (y_ref, mean_ref, var_ref) = forward64(&x64, &g64, &b64);

        let (mean, var) = statistics(&x, &l);
        close(&mean, &mean_ref, &format!("mean, {l:?}"));
        close(&var, &var_ref, &format!("variance, {l:?}"));
        let (scale, shift) = affine(&gamma, &beta, &mean, &var, eps);
        close(&apply(&x, &l, &scale, &shift), &y_ref, &format!("y, {l:?}"));

        let loss = |x: &[f64], gamma: &[f64], beta: &[f64]| -> f64 {
            let (y, _, _) = forward64(x, gamma, beta);
            y.iter().zip(&w).map(|(y, &w)| y * w as f64).sum()
        };
        let numeric = |v: &[f64], at: &dyn Fn(&[f64]) -> f64| -> Vec<f64> {
            (0..v.len())
                .map(|i| {
                    let h = 1e-4 * v[i].abs().max(1.0);
                    let (mut up, mut down) = (v.to_vec(), v.to_vec());
                    up[i] += h;
                    down[i] -= h;
                    (at(&up) - at(&down)) / (2.0 * h)
                })
                .collect()
        };
        let dx_ref = numeric(&x64, &|x| loss(x, &g64, &b64));
        let dg_ref = numeric(&g64, &|g| loss(&x64, g, &b64));
        let db_ref = numeric(&b64, &|b| loss(&x64, &g64, b));
        let (dx, dg, db) = train_backward(&x, &w, &l, &gamma, &mean, &var, eps);
        close(&dx, &dx_ref, &format!("dx, {l:?}"));
        close(&dg, &dg_ref, &format!("dgamma, {l:?}"));
        close(&db, &db_ref, &format!("dbeta, {l:?}"));
    }
}
