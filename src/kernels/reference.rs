//! The definitions every kernel's tests hold it against: each convolution summed one term at a
//! time in f64, with the epilogues mapped the same way.

use super::geometry::Geometry;
use super::machine::Machine;
use super::output::Epilogue;

/// The definitions, one term at a time: `y`, and the gradients of `⟨y, dy⟩`.
pub fn reference(x: &[f32], w: &[f32], dy: &[f32], g: &Geometry) -> [Vec<f32>; 3] {
    let (oh, ow) = (g.out_height(), g.out_width());
    let mut y = vec![0.0f64; dy.len()];
    let mut dx = vec![0.0f64; x.len()];
    let mut dw = vec![0.0f64; w.len()];
    for b in 0..g.batch {
        for o in 0..g.out_channels {
            for (r, s) in (0..oh).flat_map(|r| (0..ow).map(move |s| (r, s))) {
                let out = ((b * g.out_channels + o) * oh + r) * ow + s;
                for c in 0..g.channels {
                    for (i, j) in
                        (0..g.kernel[0]).flat_map(|i| (0..g.kernel[1]).map(move |j| (i, j)))
                    {
                        let ih = (r * g.stride[0] + i).checked_sub(g.padding[0]);
                        let iw = (s * g.stride[1] + j).checked_sub(g.padding[1]);
                        let (Some(ih), Some(iw)) = (ih, iw) else {
                            continue;
                        };
                        if ih >= g.height || iw >= g.width {
                            continue;
                        }
                        let xi = ((b * g.channels + c) * g.height + ih) * g.width + iw;
                        let wi = ((o * g.channels + c) * g.kernel[0] + i) * g.kernel[1] + j;
                        y[out] += (x[xi] * w[wi]) as f64;
                        dx[xi] += (dy[out] * w[wi]) as f64;
                        dw[wi] += (dy[out] * x[xi]) as f64;
                    }
                }
            }
        }
    }
    [y, dx, dw].map(|v| v.into_iter().map(|e| e as f32).collect())
}

pub fn values(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            let v = (i as u32)
                .wrapping_mul(2654435761)
                .wrapping_add(seed.wrapping_mul(40503));
            ((v >> 8) % 2001) as f32 / 1000.0 - 1.0
        })
        .collect()
}

pub fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    let scale = b.iter().map(|v| v.abs()).fold(0.0f32, f32::max).max(1.0);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= 1e-4 * scale, "{what}[{i}]: {x} vs {y}");
    }
}

/// Batch-norm parameters and a residual for a geometry, to hold the epilogues against.
pub struct Maps {
    scale: Vec<f32>,
    shift: Vec<f32>,
    residual: Vec<f32>,
}

impl Maps {
    pub fn new(g: &Geometry) -> Self {
        Self {
            scale: values(g.out_channels, 4),
            shift: values(g.out_channels, 5),
            residual: values(g.batch * g.out_channels * g.positions(), 6),
        }
    }

    /// No epilogue, a batch norm, one with a ReLU, and one with a residual and a ReLU,
    /// each with `y` mapped through it by the definition.
    pub fn cases(&self, g: &Geometry, y: &[f32]) -> Vec<(Option<Epilogue<'_>>, Vec<f32>)> {
        let mut cases = vec![(None, y.to_vec())];
        for (relu, with_residual) in [(false, false), (true, false), (true, true)] {
            let e = Epilogue {
                scale: &self.scale,
                shift: &self.shift,
                residual: with_residual.then_some(&self.residual[..]),
                relu,
            };
            let mapped = y
                .iter()
                .enumerate()
                .map(|(i, v)| {
                    let o = i / g.positions() % g.out_channels;
                    let r = if with_residual { self.residual[i] } else { 0.0 };
                    let v = v * self.scale[o] + self.shift[o] + r;
                    if relu { v.max(0.0) } else { v }
                })
                .collect();
            cases.push((Some(e), mapped));
        }
        cases
    }
}

/// Holds a forward-only plan against the definition on `g`: each of `cuts`, with each
/// epilogue of [`Maps::cases`], inputs drawn from `seed`.
pub fn forward_matches_the_definition<C: Copy + std::fmt::Debug>(
    g: &Geometry,
    seed: u32,
    cuts: impl IntoIterator<Item = C>,
    forward: impl Fn(&[f32], &[f32], Option<Epilogue>, C) -> Vec<f32>,
) {
    let x = values(g.batch * g.input_len(), seed);
    let w = values(g.out_channels * g.patch_len(), seed + 1);
    let dy = vec![0.0; g.batch * g.out_channels * g.positions()];
    let [y, ..] = reference(&x, &w, &dy, g);
    let maps = Maps::new(g);
    for cut in cuts {
        for (e, expected) in maps.cases(g, &y) {
            let got = forward(&x, &w, e, cut);
            close(&got, &expected, &format!("y with {e:?}, {g:?}, {cut:?}"));
        }
    }
}

/// A 2 MiB-L2 core, whatever this one is.
pub fn test_machine() -> Machine {
    Machine {
        cpu: "test".into(),
        l1d_bytes: 48 << 10,
        l2_bytes: 2 << 20,
        l3_bytes: 32 << 20,
    }
}

/// A 3×3 convolution of 8 channels into 6 at 10², `batch` images.
pub fn shape(batch: usize) -> Geometry {
    Geometry {
        batch,
        channels: 8,
        height: 10,
        width: 10,
        out_channels: 6,
        kernel: [3, 3],
        stride: [1, 1],
        padding: [1, 1],
    }
}
