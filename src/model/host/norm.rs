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

/// The batch mean and biased variance of each channel (two passes, so no cancellation).
pub fn statistics(x: &[f32], l: &Layout) -> (Vec<f32>, Vec<f32>) {
    assert_eq!(x.len(), l.len(), "batch-norm input size");
    (0..l.channels)
        .into_par_iter()
        .map(|c| {
            let mean = l
                .planes(x, c)
                .map(|p| lane_sum(p, p, |v, _| v))
                .sum::<f64>()
                / l.count();
            let m = mean as f32;
            let var = l
                .planes(x, c)
                .map(|p| lane_sum(p, p, |v, _| (v - m) * (v - m)))
                .sum::<f64>()
                / l.count();
            (m, var as f32)
        })
        .unzip()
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
    let mut y = vec![0.0f32; x.len()];
    y.par_chunks_mut(l.spatial)
        .zip(x.par_chunks(l.spatial))
        .enumerate()
        .for_each(|(plane, (y, x))| {
            let c = plane % l.channels;
            let (s, t) = (scale[c], shift[c]);
            y.iter_mut().zip(x).for_each(|(y, &x)| *y = x * s + t);
        });
    y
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
    let inv_std: Vec<f32> = var
        .iter()
        .map(|&v| (1.0 / (v as f64 + epsilon).sqrt()) as f32)
        .collect();
    // dbeta = Σ dy, dgamma = Σ dy · x̂ with x̂ = (x − mean) / std.
    let (dgamma, dbeta): (Vec<f32>, Vec<f32>) = (0..l.channels)
        .into_par_iter()
        .map(|c| {
            let (m, s) = (mean[c], inv_std[c]);
            let (mut dg, mut db) = (0.0f64, 0.0f64);
            for (x, dy) in l.planes(x, c).zip(l.planes(dy, c)) {
                db += lane_sum(dy, dy, |g, _| g);
                dg += lane_sum(x, dy, |x, g| (x - m) * g);
            }
            ((dg * s as f64) as f32, db as f32)
        })
        .unzip();
    // dx = γ/std · (dy − dbeta/N − x̂ · dgamma/N)
    let n = l.count();
    let mut dx = vec![0.0f32; x.len()];
    dx.par_chunks_mut(l.spatial)
        .zip(x.par_chunks(l.spatial).zip(dy.par_chunks(l.spatial)))
        .enumerate()
        .for_each(|(plane, (dx, (x, dy)))| {
            let c = plane % l.channels;
            let (m, s) = (mean[c], inv_std[c]);
            let k = gamma[c] * s;
            let mean_dy = (dbeta[c] as f64 / n) as f32;
            let mean_dy_xhat = (dgamma[c] as f64 / n) as f32;
            for ((dx, &x), &g) in dx.iter_mut().zip(x).zip(dy) {
                *dx = k * (g - mean_dy - (x - m) * s * mean_dy_xhat);
            }
        });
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
        // 17 elements per plane: the 16-lane loop and its remainder both run.
        let l = Layout {
            batch: 3,
            channels: 4,
            spatial: 17,
        };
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
        close(&mean, &mean_ref, "mean");
        close(&var, &var_ref, "variance");
        let (scale, shift) = affine(&gamma, &beta, &mean, &var, eps);
        close(&apply(&x, &l, &scale, &shift), &y_ref, "y");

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
        close(&dx, &dx_ref, "dx");
        close(&dg, &dg_ref, "dgamma");
        close(&db, &db_ref, "dbeta");
    }
}
