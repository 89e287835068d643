//! 2-D max pooling on host memory (NCHW, f32, no dilation, floor mode), PyTorch's rules: the
//! first maximum of a window in row-major order wins (and takes the gradient), NaN propagates,
//! padding never wins.

use rayon::prelude::*;

/// Input `[batch, channels, height, width]`, a `kernel` window every `stride`, `padding`
/// on both sides.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoolGeometry {
    pub batch: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub padding: [usize; 2],
}

impl PoolGeometry {
    pub fn out_height(&self) -> usize {
        (self.height + 2 * self.padding[0] - self.kernel[0]) / self.stride[0] + 1
    }

    pub fn out_width(&self) -> usize {
        (self.width + 2 * self.padding[1] - self.kernel[1]) / self.stride[1] + 1
    }

    pub fn output_shape(&self) -> [usize; 4] {
        [
            self.batch,
            self.channels,
            self.out_height(),
            self.out_width(),
        ]
    }

    fn plane(&self) -> usize {
        self.height * self.width
    }

    fn out_plane(&self) -> usize {
        self.out_height() * self.out_width()
    }

    /// The input rows (or columns, `axis` 1) of output row `o`'s window, clipped to the input.
    fn window(&self, axis: usize, o: usize) -> std::ops::Range<usize> {
        let size = [self.height, self.width][axis];
        let start = o * self.stride[axis];
        let lo = start.saturating_sub(self.padding[axis]);
        let hi = (start + self.kernel[axis])
            .saturating_sub(self.padding[axis])
            .min(size);
        lo..hi
    }
}

/// For each output of one plane, the index in the plane of its window's winner.
fn for_each_winner(x: &[f32], g: &PoolGeometry, mut visit: impl FnMut(usize, usize)) {
    let ow_n = g.out_width();
    for oh in 0..g.out_height() {
        let rows = g.window(0, oh);
        for ow in 0..ow_n {
            let cols = g.window(1, ow);
            let mut best = rows.start * g.width + cols.start;
            let mut max = f32::NEG_INFINITY;
            for r in rows.clone() {
                for (i, &v) in x[r * g.width + cols.start..r * g.width + cols.end]
                    .iter()
                    .enumerate()
                {
                    if v > max || v.is_nan() {
                        max = v;
                        best = r * g.width + cols.start + i;
                        if v.is_nan() {
                            break;
                        }
                    }
                }
                if max.is_nan() {
                    break;
                }
            }
            visit(oh * ow_n + ow, best);
        }
    }
}

/// The larger of `acc` and `v`, NaN if either is: the window's maximum folded in reading
/// order (between equal values the first is kept), branch-free so that it vectorises.
#[inline]
fn fold_max(acc: f32, v: f32) -> f32 {
    if v > acc || v.is_nan() { v } else { acc }
}

/// The window maxima, without finding their positions: per output row, one pass takes the
/// maximum down the window's input rows at every column (contiguous, vectorised), a second the
/// maximum across each window's columns of that. The value is the same as the winner's: the
/// maximum, or NaN where the window holds one.
pub fn forward(x: &[f32], g: &PoolGeometry) -> Vec<f32> {
    assert_eq!(
        x.len(),
        g.batch * g.channels * g.plane(),
        "max-pool input size"
    );
    let ow_n = g.out_width();
    let mut y = vec![0.0f32; g.batch * g.channels * g.out_plane()];
    y.par_chunks_mut(g.out_plane())
        .zip(x.par_chunks(g.plane()))
        .for_each_init(
            || vec![0.0f32; g.width],
            |column_max, (y, x)| {
                for (oh, y) in y.chunks_mut(ow_n).enumerate() {
                    column_max.fill(f32::NEG_INFINITY);
                    for r in g.window(0, oh) {
                        let row = &x[r * g.width..][..g.width];
                        for (m, &v) in column_max.iter_mut().zip(row) {
                            *m = fold_max(*m, v);
                        }
                    }
                    for (ow, y) in y.iter_mut().enumerate() {
                        *y = column_max[g.window(1, ow)]
                            .iter()
                            .fold(f32::NEG_INFINITY, |m, &v| fold_max(m, v));
                    }
                }
            },
        );
    y
}

/// The input's gradient: each output's gradient goes to its window's winner.
pub fn backward(x: &[f32], dy: &[f32], g: &PoolGeometry) -> Vec<f32> {
    assert_eq!(
        x.len(),
        g.batch * g.channels * g.plane(),
        "max-pool input size"
    );
    assert_eq!(
        dy.len(),
        g.batch * g.channels * g.out_plane(),
        "max-pool output-gradient size"
    );
    let mut dx = vec![0.0f32; x.len()];
    dx.par_chunks_mut(g.plane())
        .zip(x.par_chunks(g.plane()).zip(dy.par_chunks(g.out_plane())))
        .for_each(|(dx, (x, dy))| for_each_winner(x, g, |o, i| dx[i] += dy[o]));
    dx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_winners_and_gradients() {
        // One 4×5 plane, 3×3 windows every 2 with padding 1 (ResNet's stem pool): outputs 2×3.
        let g = PoolGeometry {
            batch: 1,
            channels: 1,
            height: 4,
            width: 5,
            kernel: [3, 3],
            stride: [2, 2],
            padding: [1, 1],
        };
        #[rustfmt::skip]
        let x = [
            -5.0, -1.0, -7.0, -2.0, -9.0,
            -3.0, -1.0, -8.0, -6.0, -4.0,
            -2.0,  0.0,  3.0,  3.0, -1.0,
            -6.0,  2.0,  1.0, -3.0,  4.0,
        ];
        assert_eq!(g.output_shape(), [1, 1, 2, 3]);
        // Windows: rows 0..2 / 1..4, columns 0..2 / 1..4 / 3..5. Ties: the first -1.0 (index
        // 1) and the first 3.0 (index 12) win.
        assert_eq!(forward(&x, &g), [-1.0, -1.0, -2.0, 2.0, 3.0, 4.0]);
        let dy = [1.0, 10.0, 100.0, 1000.0, 10_000.0, 100_000.0];
        let mut dx = vec![0.0; 20];
        dx[1] = 11.0;
        dx[3] = 100.0;
        dx[16] = 1000.0;
        dx[12] = 10_000.0;
        dx[19] = 100_000.0;
        assert_eq!(backward(&x, &dy, &g), dx);

        let mut with_nan = x;
        with_nan[7] = f32::NAN;
        let y = forward(&with_nan, &g);
        assert!(y[1].is_nan() && y[4].is_nan() && !y[0].is_nan() && !y[3].is_nan());
    }

    /// The window maxima taken without positions are the winners' values, on strided, padded,
    /// overlapping and non-overlapping windows, with NaN and infinities among the inputs.
    #[test]
    fn forward_takes_the_winners_values() {
        let shapes = [
            ([3, 3], [2, 2], [1, 1], [9, 8]),
            ([2, 2], [2, 2], [0, 0], [6, 7]),
            ([3, 2], [1, 2], [1, 0], [5, 6]),
            ([1, 1], [1, 1], [0, 0], [3, 4]),
        ];
        for (kernel, stride, padding, [height, width]) in shapes {
            let g = PoolGeometry {
                batch: 2,
                channels: 3,
                height,
                width,
                kernel,
                stride,
                padding,
            };
            let x: Vec<f32> = (0..g.batch * g.channels * g.plane())
                .map(|i| match i % 23 {
                    5 => f32::NAN,
                    9 => f32::NEG_INFINITY,
                    14 => f32::INFINITY,
                    _ => ((i * 37) % 101) as f32 - 50.0,
                })
                .collect();
            let mut winners = Vec::new();
            for plane in x.chunks(g.plane()) {
                let mut y = vec![0.0; g.out_plane()];
                for_each_winner(plane, &g, |o, i| y[o] = plane[i]);
                winners.extend(y);
            }
            let y = forward(&x, &g);
            assert_eq!(y.len(), winners.len());
            for (i, (a, b)) in y.iter().zip(&winners).enumerate() {
                assert!(
                    a == b || a.is_nan() && b.is_nan(),
                    "{g:?} [{i}]: {a} vs {b}"
                );
            }
        }
    }
}
