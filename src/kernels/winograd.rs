//! Winograd F(2×2, 3×3) for 3×3 stride-1 convolutions: each 2×2 block of outputs from a 4×4
//! tile of input with 16 multiplies instead of 36, as NNPACK, XNNPACK and ncnn do on CPUs.
//!
//! The weight goes to `U = G g Gᵀ` and each input tile to `V = Bᵀ d B` (4×4 each); the 16
//! positions ξ of those 4×4 matrices are 16 independent matrix products
//! `M[ξ] = U[ξ] · V[ξ]` (`[out_channels, channels] · [channels, tiles]`), and each output block
//! is `Aᵀ m A`. The tiles are cut into chunks and the input channels into blocks as im2col's
//! columns and rows are, so one chunk's transformed input stays in cache while it is used.
//!
//! The input gradient of a 3×3 stride-1 convolution is itself one (the weight transposed and
//! turned by 180°, the padding `2 - p`), so it runs here too.

use std::ops::Range;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::conv::{
    Chunk, Epilogue, Geometry, Shared, View, all_chunks, check_epilogue, check_input, check_output,
    check_weight, chunking, even_split, grow, matmul, unwritten,
};
use super::lanes::avx512;

/// How the tiles are cut: about `tiles` 4×4 tiles per chunk, `channels` input channels per
/// block of the transformed input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Tiling {
    pub tiles: usize,
    pub channels: usize,
}

impl Tiling {
    pub fn fits(&self, g: &Geometry) -> bool {
        eligible(g) && self.tiles >= 1 && self.channels >= 1
    }
}

/// 3×3, stride 1, and padding that leaves at least one output (what [`forward`] computes).
pub fn eligible(g: &Geometry) -> bool {
    g.kernel == [3, 3]
        && g.stride == [1, 1]
        && g.padding.iter().all(|&p| p <= 2)
        && g.height + 2 * g.padding[0] >= 3
        && g.width + 2 * g.padding[1] >= 3
}

/// Positions ξ of a transformed tile.
const XI: usize = 16;

/// `U[ξ][o][c] = (G g Gᵀ)[ξ]` for every filter `g = w[o][c]`, with
/// `G = [[1, 0, 0], [½, ½, ½], [½, -½, ½], [0, 0, 1]]`.
fn transform_weight(w: &[f32], out_channels: usize, channels: usize) -> Vec<f32> {
    let mut u = vec![0.0f32; XI * out_channels * channels];
    let g_rows = |a: f32, b: f32, c: f32| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
    for (oc, filter) in w.chunks_exact(9).enumerate() {
        // G g: 4×3, one column of g at a time.
        let mut gg = [[0.0f32; 3]; 4];
        for j in 0..3 {
            let col = g_rows(filter[j], filter[3 + j], filter[6 + j]);
            for i in 0..4 {
                gg[i][j] = col[i];
            }
        }
        // (G g) Gᵀ: 4×4, one row at a time.
        for (i, row) in gg.iter().enumerate() {
            let r = g_rows(row[0], row[1], row[2]);
            for (j, v) in r.into_iter().enumerate() {
                u[(i * 4 + j) * out_channels * channels + oc] = v;
            }
        }
    }
    u
}

/// The tiles of a convolution's output: `rows × cols` per image, each 2×2 outputs.
#[derive(Clone, Copy)]
struct Tiles {
    rows: usize,
    cols: usize,
}

impl Tiles {
    fn of(g: &Geometry) -> Self {
        Self {
            rows: g.out_height().div_ceil(2),
            cols: g.out_width().div_ceil(2),
        }
    }
}

/// `dst[t] = f(a[t], b[t])`, in a form the compiler vectorises.
#[inline(always)]
fn zip2(dst: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) {
    for (d, (&a, &b)) in dst.iter_mut().zip(a.iter().zip(b)) {
        *d = f(a, b);
    }
}

/// `dst[t] = f(a[t], b[t], c[t])`.
#[inline(always)]
fn zip3(dst: &mut [f32], a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32) {
    for (d, ((&a, &b), &c)) in dst.iter_mut().zip(a.iter().zip(b).zip(c)) {
        *d = f(a, b, c);
    }
}

/// Scratch rows for one channel and tile row of the input transform.
struct InputScratch {
    /// The tile row's four input rows, zero-padded to `2 × cols + 2` columns.
    padded: [Vec<f32>; 4],
    /// `Bᵀ` down the four rows, one padded row each.
    down: [Vec<f32>; 4],
    /// A row of `down` split by column phase: columns `2k` and `2k + 1`.
    even: Vec<f32>,
    odd: Vec<f32>,
    /// What it was made for: the padded rows' borders stay zero only for that.
    made_for: (usize, usize, usize),
}

impl InputScratch {
    fn new(g: &Geometry, cols: usize) -> Self {
        let width = 2 * cols + 2;
        Self {
            padded: std::array::from_fn(|_| vec![0.0; width]),
            down: std::array::from_fn(|_| vec![0.0; width]),
            even: vec![0.0; cols + 1],
            odd: vec![0.0; cols + 1],
            made_for: Self::key(g, cols),
        }
    }

    fn key(g: &Geometry, cols: usize) -> (usize, usize, usize) {
        (cols, g.padding[1], g.width)
    }

    /// The thread's scratch if it was made for this shape, else a fresh one: another padding
    /// or width would leave input values where this shape's padding must read zeros.
    fn for_shape<'a>(held: &'a mut Option<Self>, g: &Geometry, cols: usize) -> &'a mut Self {
        if held
            .as_ref()
            .is_none_or(|s| s.made_for != Self::key(g, cols))
        {
            *held = Some(Self::new(g, cols));
        }
        held.as_mut().expect("made just above")
    }
}

/// Writes `V = Bᵀ d B` of the chunk's tiles for the input channels `block` into `v`
/// (`[ξ][channel in block][tile in chunk]`), with `Bᵀ = [[1, 0, -1, 0], [0, 1, 1, 0],
/// [0, -1, 1, 0], [0, 1, 0, -1]]`. `B` is applied down the rows first, on whole rows, then
/// across, on each row split by column phase, so that every step reads contiguous memory.
#[inline(always)]
fn transform_input_portable(
    x: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    block: Range<usize>,
    v: &mut [f32],
    scratch: &mut InputScratch,
) {
    let cols = tiles.cols;
    let chunk_tiles = chunk.images * chunk.rows.len() * cols;
    let (ph, pw) = (g.padding[0], g.padding[1]);
    // The input columns a padded row holds (the last tile may reach past the input).
    let copied = g.width.min(2 * cols + 2 - pw);
    for (cl, c) in block.clone().enumerate() {
        for (il, image) in (chunk.image..chunk.image + chunk.images).enumerate() {
            let plane = &x[(image * g.channels + c) * g.height * g.width..][..g.height * g.width];
            for ty in chunk.rows.clone() {
                let t0 = (il * chunk.rows.len() + ty - chunk.rows.start) * cols;
                for (i, padded) in scratch.padded.iter_mut().enumerate() {
                    match (2 * ty + i).checked_sub(ph).filter(|&ih| ih < g.height) {
                        Some(ih) => {
                            padded[pw..pw + copied]
                                .copy_from_slice(&plane[ih * g.width..][..copied]);
                        }
                        None => padded.fill(0.0),
                    }
                }
                let [d0, d1, d2, d3] = &scratch.padded;
                let [u0, u1, u2, u3] = &mut scratch.down;
                zip2(u0, d0, d2, |a, b| a - b);
                zip2(u1, d1, d2, |a, b| a + b);
                zip2(u2, d2, d1, |a, b| a - b);
                zip2(u3, d1, d3, |a, b| a - b);
                for (i, down) in scratch.down.iter().enumerate() {
                    let (even, odd) = (&mut scratch.even, &mut scratch.odd);
                    for (k, pair) in down.chunks_exact(2).enumerate() {
                        even[k] = pair[0];
                        odd[k] = pair[1];
                    }
                    // A tile's four columns are even[t], odd[t], even[t + 1], odd[t + 1].
                    let (e0, e1, o0, o1) = (&even[..cols], &even[1..], &odd[..cols], &odd[1..]);
                    let at = |j: usize| ((i * 4 + j) * block.len() + cl) * chunk_tiles + t0;
                    zip2(&mut v[at(0)..at(0) + cols], e0, e1, |a, b| a - b);
                    zip2(&mut v[at(1)..at(1) + cols], o0, e1, |a, b| a + b);
                    zip2(&mut v[at(2)..at(2) + cols], e1, o0, |a, b| a - b);
                    zip2(&mut v[at(3)..at(3) + cols], o0, o1, |a, b| a - b);
                }
            }
        }
    }
}

/// A thread's working memory, kept from call to call: a chunk's transformed input and
/// products are megabytes, and zeroing them afresh for every chunk took a sixth of layer 1's
/// time.
#[derive(Default)]
struct Buffers {
    v: Vec<f32>,
    m: Vec<f32>,
    rows: Option<InputScratch>,
}

thread_local! {
    static BUFFERS: std::cell::RefCell<Buffers> = std::cell::RefCell::default();
}

// The transforms' loops are element-wise; compiled for the baseline's 128-bit vectors they
// took a third of layer 1's time, so where the CPU has AVX-512 they run compiled for it.

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn transform_input_avx512(
    x: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    block: Range<usize>,
    v: &mut [f32],
    scratch: &mut InputScratch,
) {
    transform_input_portable(x, g, tiles, chunk, block, v, scratch)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn transform_output_avx512(
    m: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    out: Shared,
    epilogue: Option<&Epilogue>,
) {
    transform_output_portable(m, g, tiles, chunk, out, epilogue)
}

fn transform_input(
    x: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    block: Range<usize>,
    v: &mut [f32],
    scratch: &mut InputScratch,
) {
    #[cfg(target_arch = "x86_64")]
    if avx512() {
        // SAFETY: the CPU has AVX-512F, checked just above; the function is the portable one
        // compiled for it (`winograd_matches_the_definitions` runs it on such CPUs).
        return unsafe { transform_input_avx512(x, g, tiles, chunk, block, v, scratch) };
    }
    transform_input_portable(x, g, tiles, chunk, block, v, scratch)
}

fn transform_output(
    m: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    out: Shared,
    epilogue: Option<&Epilogue>,
) {
    #[cfg(target_arch = "x86_64")]
    if avx512() {
        // SAFETY: as for `transform_input`.
        return unsafe { transform_output_avx512(m, g, tiles, chunk, out, epilogue) };
    }
    transform_output_portable(m, g, tiles, chunk, out, epilogue)
}

/// `y = conv(x, w)` for a 3×3 stride-1 geometry, then `epilogue`.
pub fn forward(
    x: &[f32],
    w: &[f32],
    g: &Geometry,
    epilogue: Option<Epilogue>,
    tiling: Tiling,
) -> Vec<f32> {
    assert!(
        eligible(g),
        "Winograd F(2×2, 3×3) needs a 3×3 stride-1 convolution"
    );
    check_input(g, x);
    check_weight(g, w);
    check_epilogue(g, &epilogue);
    let (out_h, out_w) = (g.out_height(), g.out_width());
    let positions = out_h * out_w;
    let tiles = Tiles::of(g);
    let u = transform_weight(w, g.out_channels, g.channels);
    // SAFETY: every output is written before the function returns: the chunks cover each
    // tile row once, and tile row `ty` writes output rows `2ty` and `2ty + 1` whole;
    // `winograd_matches_the_definitions` sees a NaN wherever one is missed.
    let mut y = unsafe { unwritten(g.batch * g.out_channels * positions) };
    let out = Shared::new(&mut y);
    let chunking = chunking(
        g.batch,
        tiles.rows,
        tiles.cols,
        tiling.tiles,
        rayon::current_num_threads(),
    );
    let blocks: Vec<Range<usize>> =
        even_split(g.channels, g.channels.div_ceil(tiling.channels.max(1))).collect();
    let o_count = g.out_channels;
    all_chunks(&chunking).into_par_iter().for_each(|chunk| {
        BUFFERS.with_borrow_mut(|Buffers { v, m, rows }| {
            let chunk_tiles = chunk.images * chunk.rows.len() * tiles.cols;
            let rows = InputScratch::for_shape(rows, g, tiles.cols);
            // Grown, never shrunk: each element read below is written first.
            grow(m, XI * o_count * chunk_tiles);
            for block in &blocks {
                let v = grow(v, XI * block.len() * chunk_tiles);
                transform_input(x, g, tiles, chunk, block.clone(), v, rows);
                for xi in 0..XI {
                    let lhs = View::rows(&u[xi * o_count * g.channels + block.start..], g.channels);
                    let rhs = View::rows(&v[xi * block.len() * chunk_tiles..], chunk_tiles);
                    let dst = &mut m[xi * o_count * chunk_tiles..][..o_count * chunk_tiles];
                    let dims = (o_count, chunk_tiles, block.len());
                    matmul(dims, dst, chunk_tiles, block.start > 0, lhs, rhs);
                }
            }
            transform_output(m, g, tiles, chunk, out, epilogue.as_ref());
        })
    });
    y
}

/// Writes `Aᵀ m A` of the chunk's tiles into `y` (through `out`), with
/// `Aᵀ = [[1, 1, 1, 0], [0, 1, -1, -1]]` applied down then across, then maps the chunk's
/// outputs by `epilogue`.
#[inline(always)]
fn transform_output_portable(
    m: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    out: Shared,
    epilogue: Option<&Epilogue>,
) {
    let (out_h, out_w) = (g.out_height(), g.out_width());
    let positions = out_h * out_w;
    let cols = tiles.cols;
    let chunk_tiles = chunk.images * chunk.rows.len() * cols;
    let o_count = g.out_channels;
    // Over all of an image's tiles in the chunk at once, so that the vectors are long:
    // `down[a][j]`: row `a` of Aᵀ m, column `j`; `y[a][b]`: output (a, b) of each tile.
    let image_tiles = chunk.rows.len() * cols;
    let mut down: [[Vec<f32>; 4]; 2] =
        std::array::from_fn(|_| std::array::from_fn(|_| vec![0.0; image_tiles]));
    let mut y: [[Vec<f32>; 2]; 2] =
        std::array::from_fn(|_| std::array::from_fn(|_| vec![0.0; image_tiles]));
    let first_row = 2 * chunk.rows.start;
    let end_row = (2 * chunk.rows.end).min(out_h);
    for (il, image) in (chunk.image..chunk.image + chunk.images).enumerate() {
        for o in 0..o_count {
            let t0 = il * image_tiles;
            let m = |i: usize, j: usize| {
                &m[((i * 4 + j) * o_count + o) * chunk_tiles + t0..][..image_tiles]
            };
            let [top, bottom] = &mut down;
            for (j, (top, bottom)) in top.iter_mut().zip(bottom).enumerate() {
                zip3(top, m(0, j), m(1, j), m(2, j), |a, b, c| a + b + c);
                zip3(bottom, m(1, j), m(2, j), m(3, j), |a, b, c| a - b - c);
            }
            for (row, [left, right]) in down.iter().zip(&mut y) {
                zip3(left, &row[0], &row[1], &row[2], |a, b, c| a + b + c);
                zip3(right, &row[1], &row[2], &row[3], |a, b, c| a - b - c);
            }
            let plane = (image * o_count + o) * positions;
            // SAFETY: the chunk's output rows of plane `o` of image `image` belong to this chunk
            // alone: the chunking covers each tile row once, and tile row `ty` owns output rows
            // `2ty` and `2ty + 1` (`winograd_matches_the_definitions` checks every output).
            let region =
                unsafe { out.slice_mut(plane + first_row * out_w, (end_row - first_row) * out_w) };
            for (r, ty) in chunk.rows.clone().enumerate() {
                for (a, [even, odd]) in y.iter().enumerate() {
                    let oh = 2 * ty + a;
                    if oh >= out_h {
                        continue;
                    }
                    let (even, odd) = (&even[r * cols..][..cols], &odd[r * cols..][..cols]);
                    let row = &mut region[(oh - first_row) * out_w..][..out_w];
                    let (pairs, last) = row.split_at_mut(out_w / 2 * 2);
                    for (pair, (&e, &d)) in pairs.chunks_exact_mut(2).zip(even.iter().zip(odd)) {
                        pair[0] = e;
                        pair[1] = d;
                    }
                    if let [last] = last {
                        *last = even[cols - 1];
                    }
                }
            }
            if let Some(e) = epilogue {
                e.apply(o, region, plane + first_row * out_w);
            }
        }
    }
}

/// The gradient of the loss with respect to `x` of a 3×3 stride-1 convolution: the
/// convolution of `dy` with the weight transposed and turned by 180°, padded by `2 - p`.
pub fn input_grad(dy: &[f32], w: &[f32], g: &Geometry, tiling: Tiling) -> Vec<f32> {
    assert!(
        eligible(g),
        "Winograd F(2×2, 3×3) needs a 3×3 stride-1 convolution"
    );
    check_output(g, dy);
    check_weight(g, w);
    let (o_count, c_count) = (g.out_channels, g.channels);
    let mut turned = vec![0.0f32; w.len()];
    for o in 0..o_count {
        for c in 0..c_count {
            for tap in 0..9 {
                turned[(c * o_count + o) * 9 + 8 - tap] = w[(o * c_count + c) * 9 + tap];
            }
        }
    }
    let transposed = Geometry {
        batch: g.batch,
        channels: o_count,
        height: g.out_height(),
        width: g.out_width(),
        out_channels: c_count,
        kernel: [3, 3],
        stride: [1, 1],
        padding: [2 - g.padding[0], 2 - g.padding[1]],
    };
    forward(dy, &turned, &transposed, None, tiling)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv::tests::{Maps, close, reference, values};

    /// Every eligible shape the kernel has paths for: padding 0, 1 and 2; even and odd output
    /// sizes (a last tile half outside); one channel; more channels than a block.
    fn geometries() -> Vec<Geometry> {
        let g = |batch, channels, hw: [usize; 2], out, p: usize| Geometry {
            batch,
            channels,
            height: hw[0],
            width: hw[1],
            out_channels: out,
            kernel: [3, 3],
            stride: [1, 1],
            padding: [p, p],
        };
        vec![
            g(3, 6, [9, 9], 7, 1),
            g(2, 5, [10, 7], 4, 1),
            g(1, 4, [12, 12], 6, 1),
            g(2, 3, [4, 5], 2, 0),
            g(2, 1, [3, 3], 3, 0),
            g(1, 7, [7, 7], 5, 1),
            g(4, 2, [5, 6], 3, 2),
            g(1, 9, [1, 1], 2, 1),
        ]
    }

    /// One tile per chunk, a few, a band, and the whole batch at once.
    const TILES: [usize; 4] = [1, 3, 17, 10_000];
    /// One channel a block, two, and all of them.
    const CHANNELS: [usize; 3] = [1, 2, usize::MAX];

    #[test]
    fn winograd_matches_the_definitions() {
        for g in geometries() {
            assert!(eligible(&g), "{g:?}");
            let x = values(g.batch * g.input_len(), 11);
            let w = values(g.out_channels * g.patch_len(), 12);
            let dy = values(g.batch * g.out_channels * g.positions(), 13);
            let [y, dx, _] = reference(&x, &w, &dy, &g);
            let maps = Maps::new(&g);
            for tiles in TILES {
                for channels in CHANNELS {
                    let tiling = Tiling { tiles, channels };
                    for (e, expected) in maps.cases(&g, &y) {
                        let got = forward(&x, &w, &g, e, tiling);
                        close(&got, &expected, &format!("y with {e:?}, {g:?}, {tiling:?}"));
                    }
                    let got = input_grad(&dy, &w, &g, tiling);
                    close(&got, &dx, &format!("dx {g:?}, {tiling:?}"));
                }
            }
        }
    }

    #[test]
    fn a_scratch_made_for_another_shape_is_made_anew() {
        let [a, b] = [(7, 1), (6, 2)].map(|(width, p)| Geometry {
            width,
            padding: [p, p],
            ..geometries()[0]
        });
        let cols = Tiles::of(&a).cols;
        assert_eq!(
            cols,
            Tiles::of(&b).cols,
            "the two shapes share the tile count"
        );
        let mut held = None;
        let dirty = InputScratch::for_shape(&mut held, &a, cols);
        dirty.padded.iter_mut().for_each(|row| row.fill(1.0));
        let again = InputScratch::for_shape(&mut held, &a, cols);
        assert!(again.padded.iter().all(|row| row.iter().all(|&v| v == 1.0)));
        let fresh = InputScratch::for_shape(&mut held, &b, cols);
        assert!(fresh.padded.iter().all(|row| row.iter().all(|&v| v == 0.0)));
    }

    #[test]
    fn only_3x3_stride_1_is_eligible() {
        let base = geometries()[0];
        assert!(eligible(&base));
        for g in [
            Geometry {
                kernel: [1, 1],
                padding: [0, 0],
                ..base
            },
            Geometry {
                stride: [2, 2],
                ..base
            },
            Geometry {
                kernel: [3, 5],
                ..base
            },
            Geometry {
                padding: [3, 3],
                ..base
            },
            Geometry {
                height: 1,
                padding: [0, 0],
                ..base
            },
        ] {
            assert!(!eligible(&g), "{g:?}");
        }
    }
}
