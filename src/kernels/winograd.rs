//! Winograd F(m×m, 3×3) for 3×3 stride-1 convolutions, as NNPACK, XNNPACK and ncnn do on CPUs:
//! each m×m block of outputs from an (m + 2)×(m + 2) tile of input, with (m + 2)² multiplies
//! instead of 9m². Two forms: F(2×2, 3×3) (16 multiplies for 4 outputs) and F(4×4, 3×3) (36
//! for 16: 2.25 an output against 4, at the price of larger transforms and more rounding).
//!
//! The weight goes to `U = G g Gᵀ` and each input tile to `V = Bᵀ d B`; the (m + 2)²
//! positions ξ of those matrices are as many independent matrix products
//! `M[ξ] = U[ξ] · V[ξ]` (`[out_channels, channels] · [channels, tiles]`), and each output block
//! is `Aᵀ m A`. The tiles are cut into chunks and the input channels into blocks as im2col's
//! columns and rows are, so one chunk's transformed input stays in cache while it is used.
//!
//! Each product is taken by the matrix library, or along output channels
//! ([`Product::AlongChannels`]): `U[ξ]` packed 16 output channels to a vector, as direct
//! convolutions along output channels read their weight, and each element of `V[ξ]` broadcast
//! to them. The matrix library packs `U[ξ]` afresh for every product, which is as much work as
//! the product where a chunk has few tiles (deep layers of one image: 16 tiles at 7², 49 at
//! 14²); kept packed with the weight, it streams from memory once a call.
//!
//! The input gradient of a 3×3 stride-1 convolution is itself one (the weight transposed and
//! turned by 180°, the padding `2 - p`), so it runs here too. The weight gradient runs on the
//! same tiles ([`weight_grad`]): the forward's transformed input, the output gradient through
//! the adjoint of the output transform, and at each position one matrix product over the
//! tiles, `(m + 2)²` products instead of `9m²` again.

use std::ops::Range;
use std::sync::Arc;

use rayon::prelude::*;

use super::chunking::{Chunk, all_chunks, chunking, even_split};
use super::geometry::Geometry;
use super::isa::{Isa, Kernel, Registers};
use super::lanes::{LANES, Lanes};
use super::machine::Machine;
use super::matmul::{View, matmul, sum_in_order};
use super::output::{Epilogue, Shared, check_epilogue, grow, written_by};
use super::packing::{Packed, Weight};
use super::plan::{Form, Pass, Product, Tiling};

impl Tiling {
    /// Whether the tiling can run `pass` on `g`: products along output channels only in a
    /// forward pass, as [`Tiling::candidates`] offers them (their packed transform is kept
    /// with an inference weight).
    pub fn fits(&self, pass: Pass, g: &Geometry) -> bool {
        let (channels_ok, pass_ok) = match self.product {
            Product::Gemm => (self.channels >= 1, true),
            Product::AlongChannels => (self.channels == g.channels, pass == Pass::Forward),
        };
        eligible(g) && self.tiles >= 1 && channels_ok && pass_ok
    }

    /// The tilings offered the tuner where `g` is eligible, in both forms: chunks whose
    /// transformed input and products (ξ × (channels + out_channels) × tiles floats, ξ the
    /// form's 16 or 36 positions) are about the size of L2, and twice and four times that
    /// (wider products); in a forward pass, also products along output channels, with chunks
    /// whose transformed input, at each position ξ, fills half of L2, and a quarter of that.
    pub fn candidates(pass: Pass, g: &Geometry, machine: &Machine) -> Vec<Self> {
        let mut tilings = Vec::new();
        if !eligible(g) {
            return tilings;
        }
        for form in Form::ALL {
            for channels in [g.channels.min(64), g.channels.min(128)] {
                let bytes = 4 * form.positions() * (channels + g.out_channels);
                let tiles = (machine.l2_bytes / bytes).max(16);
                let sizes: &[usize] = if channels == g.channels.min(64) {
                    &[1, 2, 4]
                } else {
                    &[2]
                };
                for &times in sizes {
                    tilings.push(Self {
                        form,
                        tiles: tiles * times,
                        channels,
                        product: Product::Gemm,
                    });
                }
            }
            if pass == Pass::Forward {
                let tiles = machine.l2_bytes / (8 * g.channels.max(1));
                for tiles in [tiles / 4, tiles] {
                    tilings.push(Self {
                        form,
                        tiles: tiles.max(16),
                        channels: g.channels,
                        product: Product::AlongChannels,
                    });
                }
            }
        }
        tilings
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

/// The largest tile side of the forms, the length of the arrays of rows the transforms take.
const MAX_SIDE: usize = 6;
const _: () = assert!(F2x2::A <= MAX_SIDE && F4x4::A <= MAX_SIDE);

/// One form's three transforms. The input and output transforms are applied to whole rows of
/// values at once, element by element, so that their loops are vectors.
trait Transforms {
    const FORM: Form;
    /// Outputs along a side of a block.
    const M: usize = Self::FORM.block();
    /// A tile's side.
    const A: usize = Self::M + 2;
    /// `G`, `A × 3`.
    const G: &'static [[f32; 3]];

    /// `dst = row j of Bᵀ d`, where `d` holds the `A` rows `d[0..A]`.
    fn input_row(j: usize, d: &[&[f32]; MAX_SIDE], dst: &mut [f32]);

    /// `dst = row r of Aᵀ m`, where `m` holds the `A` rows `m[0..A]`.
    fn output_row(r: usize, m: &[&[f32]; MAX_SIDE], dst: &mut [f32]);

    /// `Aᵀ` (`M × A`) as numbers, the matrix [`Transforms::output_row`] applies. The weight
    /// gradient applies its adjoint (`A e Aᵀ`) from these, one loop for both forms: that
    /// transform is a small part of the pass beside its products, so it is not written out
    /// row by row as the forward's transforms are.
    const AT: &'static [[f32; MAX_SIDE]];
}

// `dst[t] = f(a[t], b[t], …)` for two to five rows, written out as zipped iterators: the
// form the compiler vectorises (indexing an array of rows in one loop left it scalar).

#[inline(always)]
fn zip2(dst: &mut [f32], [a, b]: [&[f32]; 2], f: impl Fn(f32, f32) -> f32) {
    for (d, (&a, &b)) in dst.iter_mut().zip(a.iter().zip(b)) {
        *d = f(a, b);
    }
}

#[inline(always)]
fn zip3(dst: &mut [f32], [a, b, c]: [&[f32]; 3], f: impl Fn(f32, f32, f32) -> f32) {
    for (d, ((&a, &b), &c)) in dst.iter_mut().zip(a.iter().zip(b).zip(c)) {
        *d = f(a, b, c);
    }
}

#[inline(always)]
fn zip4(dst: &mut [f32], [a, b, c, e]: [&[f32]; 4], f: impl Fn(f32, f32, f32, f32) -> f32) {
    for (d, (((&a, &b), &c), &e)) in dst.iter_mut().zip(a.iter().zip(b).zip(c).zip(e)) {
        *d = f(a, b, c, e);
    }
}

#[inline(always)]
fn zip5(dst: &mut [f32], [a, b, c, e, g]: [&[f32]; 5], f: impl Fn(f32, f32, f32, f32, f32) -> f32) {
    let rows = a.iter().zip(b).zip(c).zip(e).zip(g);
    for (d, ((((&a, &b), &c), &e), &g)) in dst.iter_mut().zip(rows) {
        *d = f(a, b, c, e, g);
    }
}

/// F(2×2, 3×3): `Bᵀ = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]]`,
/// `Aᵀ = [[1, 1, 1, 0], [0, 1, -1, -1]]`.
struct F2x2;

impl Transforms for F2x2 {
    const FORM: Form = Form::F2x2;
    const G: &'static [[f32; 3]] = &[
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];

    #[inline(always)]
    fn input_row(j: usize, d: &[&[f32]; MAX_SIDE], dst: &mut [f32]) {
        match j {
            0 => zip2(dst, [d[0], d[2]], |a, c| a - c),
            1 => zip2(dst, [d[1], d[2]], |b, c| b + c),
            2 => zip2(dst, [d[2], d[1]], |c, b| c - b),
            3 => zip2(dst, [d[1], d[3]], |b, e| b - e),
            _ => unreachable!("F(2×2, 3×3) tiles have 4 rows"),
        }
    }

    const AT: &'static [[f32; MAX_SIDE]] = &[
        [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, -1.0, -1.0, 0.0, 0.0],
    ];

    #[inline(always)]
    fn output_row(r: usize, m: &[&[f32]; MAX_SIDE], dst: &mut [f32]) {
        match r {
            0 => zip3(dst, [m[0], m[1], m[2]], |a, b, c| a + b + c),
            1 => zip3(dst, [m[1], m[2], m[3]], |b, c, e| b - c - e),
            _ => unreachable!("F(2×2, 3×3) blocks have 2 rows"),
        }
    }
}

/// F(4×4, 3×3) with the points 0, ±1, ±2 (Lavin and Gray's matrices):
/// `Bᵀ = [[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0],
/// [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]]`,
/// `Aᵀ = [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]]`.
struct F4x4;

impl Transforms for F4x4 {
    const FORM: Form = Form::F4x4;
    const G: &'static [[f32; 3]] = &[
        [1.0 / 4.0, 0.0, 0.0],
        [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
        [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
        [0.0, 0.0, 1.0],
    ];

    #[inline(always)]
    fn input_row(j: usize, d: &[&[f32]; MAX_SIDE], dst: &mut [f32]) {
        let inner = [d[1], d[2], d[3], d[4]];
        match j {
            0 => zip3(dst, [d[0], d[2], d[4]], |a, c, e| 4.0 * a - 5.0 * c + e),
            1 => zip4(dst, inner, |b, c, e, f| (e + f) - 4.0 * (b + c)),
            2 => zip4(dst, inner, |b, c, e, f| (f - e) + 4.0 * (b - c)),
            3 => zip4(dst, inner, |b, c, e, f| (f - c) + 2.0 * (e - b)),
            4 => zip4(dst, inner, |b, c, e, f| (f - c) - 2.0 * (e - b)),
            5 => zip3(dst, [d[1], d[3], d[5]], |b, e, h| 4.0 * b - 5.0 * e + h),
            _ => unreachable!("F(4×4, 3×3) tiles have 6 rows"),
        }
    }

    const AT: &'static [[f32; MAX_SIDE]] = &[
        [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
        [0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
        [0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
        [0.0, 1.0, -1.0, 8.0, -8.0, 1.0],
    ];

    #[inline(always)]
    fn output_row(r: usize, m: &[&[f32]; MAX_SIDE], dst: &mut [f32]) {
        let inner = [m[1], m[2], m[3], m[4]];
        match r {
            0 => zip5(dst, [m[0], m[1], m[2], m[3], m[4]], |a, b, c, e, f| {
                a + b + c + e + f
            }),
            1 => zip4(dst, inner, |b, c, e, f| (b - c) + 2.0 * (e - f)),
            2 => zip4(dst, inner, |b, c, e, f| (b + c) + 4.0 * (e + f)),
            3 => zip5(dst, [m[1], m[2], m[3], m[4], m[5]], |b, c, e, f, h| {
                (b - c) + 8.0 * (e - f) + h
            }),
            _ => unreachable!("F(4×4, 3×3) blocks have 4 rows"),
        }
    }
}

/// `row(0)` to `row(n - 1)` as the array of rows the transforms take (empty past `n`).
#[inline(always)]
fn first_rows<'a>(n: usize, row: impl Fn(usize) -> &'a [f32]) -> [&'a [f32]; MAX_SIDE] {
    let mut rows = [&[][..]; MAX_SIDE];
    for (k, slot) in rows.iter_mut().enumerate().take(n) {
        *slot = row(k);
    }
    rows
}

/// The rows of `rows` as that array.
#[inline(always)]
fn sides(rows: &[Vec<f32>]) -> [&[f32]; MAX_SIDE] {
    first_rows(rows.len(), |k| &rows[k])
}

/// [`LANES`] filters' values at one place, a vector over the filters: the filters the weight
/// transform takes at a time.
type Across = [f32; LANES];

/// `g · [a, b, c]` for each of the filters.
#[inline(always)]
fn combine(g: &[f32; 3], a: &Across, b: &Across, c: &Across) -> Across {
    std::array::from_fn(|f| g[0] * a[f] + g[1] * b[f] + g[2] * c[f])
}

/// `U[ξ][o][c] = (G g Gᵀ)[ξ]` for every filter `g = w[o][c]`, `LANES` filters at a time so
/// that each step is one vector over them.
fn transform_weight<F: Transforms>(w: &[f32], out_channels: usize, channels: usize) -> Vec<f32> {
    let n = out_channels * channels;
    let side = F::A;
    let mut u = vec![0.0f32; side * side * n];
    for start in (0..n).step_by(LANES) {
        let len = LANES.min(n - start);
        // taps[k][f]: tap k of filter `start + f`.
        let mut taps = [Across::default(); 9];
        for (f, filter) in w[start * 9..(start + len) * 9].chunks_exact(9).enumerate() {
            for (tap, &v) in taps.iter_mut().zip(filter) {
                tap[f] = v;
            }
        }
        for (i, g_row) in F::G.iter().enumerate() {
            // Row i of G g, its three columns.
            let gg: [Across; 3] =
                std::array::from_fn(|l| combine(g_row, &taps[l], &taps[3 + l], &taps[6 + l]));
            for (j, g_col) in F::G.iter().enumerate() {
                let value = combine(g_col, &gg[0], &gg[1], &gg[2]);
                u[(i * side + j) * n + start..][..len].copy_from_slice(&value[..len]);
            }
        }
    }
    u
}

/// The tiles of a convolution's output: `rows × cols` per image, each `m × m` outputs.
#[derive(Clone, Copy)]
struct Tiles {
    rows: usize,
    cols: usize,
}

impl Tiles {
    fn of(g: &Geometry, m: usize) -> Self {
        Self {
            rows: g.out_height().div_ceil(m),
            cols: g.out_width().div_ceil(m),
        }
    }
}

/// Scratch rows for one channel and tile row of the input transform.
struct InputScratch {
    /// The tile row's `m + 2` input rows, zero-padded to `m × (cols + 1)` columns.
    padded: Vec<Vec<f32>>,
    /// `Bᵀ` down those rows, one padded row each.
    down: Vec<Vec<f32>>,
    /// A row of `down` split by column phase: phase `p` holds columns `m k + p`.
    phases: Vec<Vec<f32>>,
    /// What it was made for: the padded rows' borders stay zero only for that.
    made_for: (Form, usize, usize, usize),
}

impl InputScratch {
    fn new(form: Form, g: &Geometry, cols: usize) -> Self {
        let m = form.block();
        let width = m * (cols + 1);
        Self {
            padded: vec![vec![0.0; width]; m + 2],
            down: vec![vec![0.0; width]; m + 2],
            phases: vec![vec![0.0; cols + 1]; m],
            made_for: Self::key(form, g, cols),
        }
    }

    fn key(form: Form, g: &Geometry, cols: usize) -> (Form, usize, usize, usize) {
        (form, cols, g.padding[1], g.width)
    }

    /// The thread's scratch if it was made for this form and shape, else a fresh one: another
    /// form, padding or width would leave input values where this one must read zeros.
    fn for_shape<'a>(
        held: &'a mut Option<Self>,
        form: Form,
        g: &Geometry,
        cols: usize,
    ) -> &'a mut Self {
        if held
            .as_ref()
            .is_none_or(|s| s.made_for != Self::key(form, g, cols))
        {
            *held = Some(Self::new(form, g, cols));
        }
        held.as_mut().expect("made just above")
    }
}

/// Writes `V = Bᵀ d B` of the chunk's tiles for the input channels `block` into `v`
/// (`[ξ][channel in block][tile in chunk]`). `B` is applied down the rows first, on whole
/// rows, then across, on each row split by column phase, so that every step reads contiguous
/// memory.
#[inline(always)]
fn transform_input_portable<F: Transforms>(
    x: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    block: Range<usize>,
    v: &mut [f32],
    scratch: &mut InputScratch,
) {
    let (m, side) = (F::M, F::A);
    let cols = tiles.cols;
    let chunk_tiles = chunk.images * chunk.rows.len() * cols;
    let (ph, pw) = (g.padding[0], g.padding[1]);
    // The input columns a padded row holds (the last tile may reach past the input).
    let copied = g.width.min(m * (cols + 1) - pw);
    for (cl, c) in block.clone().enumerate() {
        for (il, image) in (chunk.image..chunk.image + chunk.images).enumerate() {
            let plane = &x[(image * g.channels + c) * g.height * g.width..][..g.height * g.width];
            for ty in chunk.rows.clone() {
                let t0 = (il * chunk.rows.len() + ty - chunk.rows.start) * cols;
                for (i, padded) in scratch.padded.iter_mut().enumerate() {
                    match (m * ty + i).checked_sub(ph).filter(|&ih| ih < g.height) {
                        Some(ih) => {
                            padded[pw..pw + copied]
                                .copy_from_slice(&plane[ih * g.width..][..copied]);
                        }
                        None => padded.fill(0.0),
                    }
                }
                let rows = sides(&scratch.padded);
                for (j, down) in scratch.down.iter_mut().enumerate() {
                    F::input_row(j, &rows, down);
                }
                for (i, down) in scratch.down.iter().enumerate() {
                    for (p, phase) in scratch.phases.iter_mut().enumerate() {
                        for (dst, group) in phase.iter_mut().zip(down.chunks_exact(m)) {
                            *dst = group[p];
                        }
                    }
                    // Column k of tile t is padded column `m t + k`: phase `k mod m`, element
                    // `t + k div m`.
                    let phases = &scratch.phases;
                    let columns = first_rows(side, |k| &phases[k % m][k / m..][..cols]);
                    for j in 0..side {
                        let at = ((i * side + j) * block.len() + cl) * chunk_tiles + t0;
                        F::input_row(j, &columns, &mut v[at..at + cols]);
                    }
                }
            }
        }
    }
}

/// Writes `Aᵀ m A` of the chunk's tiles into `y` (through `out`), applied down then across,
/// then maps the chunk's outputs by `epilogue`.
#[inline(always)]
fn transform_output_portable<F: Transforms>(
    products: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    outputs: Range<usize>,
    out: Shared,
    epilogue: Option<&Epilogue>,
) {
    let (m, side) = (F::M, F::A);
    let (out_h, out_w) = (g.out_height(), g.out_width());
    let positions = out_h * out_w;
    let cols = tiles.cols;
    let chunk_tiles = chunk.images * chunk.rows.len() * cols;
    let (o_count, band) = (g.out_channels, outputs.len());
    // Over all of an image's tiles in the chunk at once, so that the vectors are long:
    // `down[r * side + j]`: row `r` of Aᵀ m, column `j`; `y[r * m + b]`: output (r, b) of
    // each tile.
    let image_tiles = chunk.rows.len() * cols;
    let mut down = vec![vec![0.0f32; image_tiles]; m * side];
    let mut y = vec![vec![0.0f32; image_tiles]; m * m];
    let first_row = m * chunk.rows.start;
    let end_row = (m * chunk.rows.end).min(out_h);
    for (il, image) in (chunk.image..chunk.image + chunk.images).enumerate() {
        for o in outputs.clone() {
            let t0 = il * image_tiles;
            let at = o - outputs.start;
            for j in 0..side {
                let column = first_rows(side, |i| {
                    &products[((i * side + j) * band + at) * chunk_tiles + t0..][..image_tiles]
                });
                for r in 0..m {
                    F::output_row(r, &column, &mut down[r * side + j]);
                }
            }
            for r in 0..m {
                let row = sides(&down[r * side..(r + 1) * side]);
                for b in 0..m {
                    F::output_row(b, &row, &mut y[r * m + b]);
                }
            }
            let plane = (image * o_count + o) * positions;
            // SAFETY: the chunk's output rows of plane `o` of image `image` belong to this task
            // alone: the tasks cover each tile row and output channel once, and tile row `ty`
            // owns output rows `m ty` to `m ty + m - 1` (`winograd_matches_the_definitions`
            // checks every output).
            let region =
                unsafe { out.slice_mut(plane + first_row * out_w, (end_row - first_row) * out_w) };
            for (rl, ty) in chunk.rows.clone().enumerate() {
                for r in 0..m {
                    let oh = m * ty + r;
                    if oh >= out_h {
                        break;
                    }
                    let row = &mut region[(oh - first_row) * out_w..][..out_w];
                    // Output column `m t + b` is output (r, b) of tile t.
                    let block_row = &y[r * m..(r + 1) * m];
                    for (t, group) in row.chunks_mut(m).enumerate() {
                        for (dst, values) in group.iter_mut().zip(block_row) {
                            dst.write(values[rl * cols + t]);
                        }
                    }
                }
            }
            if let Some(e) = epilogue {
                // SAFETY: the loops above wrote every element of the region: each of its rows
                // whole, `m` columns a tile.
                let region = unsafe { region.assume_init_mut() };
                e.apply(o, region, plane + first_row * out_w);
            }
        }
    }
}

/// `dst = Σ_r at[r][i] · rows[r]` over the `M` rows of a block: row or column `i` of `A e`.
#[inline(always)]
fn adjoint_row(at: &[[f32; MAX_SIDE]], i: usize, rows: &[Vec<f32>], dst: &mut [f32]) {
    dst.fill(0.0);
    for (coefficients, row) in at.iter().zip(rows) {
        let c = coefficients[i];
        if c != 0.0 {
            for (d, &r) in dst.iter_mut().zip(row) {
                *d += c * r;
            }
        }
    }
}

/// Scratch rows for one output channel and tile row of the output gradient's transform.
struct GradScratch {
    /// The tile row's `m` rows of the output gradient, zero past the output's last column.
    block: Vec<Vec<f32>>,
    /// `A` down those rows.
    down: Vec<Vec<f32>>,
    /// A row of `down` split by column phase, as in [`InputScratch`].
    phases: Vec<Vec<f32>>,
}

impl GradScratch {
    fn new(form: Form, cols: usize) -> Self {
        let m = form.block();
        Self {
            block: vec![vec![0.0; m * cols]; m],
            down: vec![vec![0.0; m * cols]; m + 2],
            phases: vec![vec![0.0; cols]; m],
        }
    }
}

/// Writes `E = A e Aᵀ` of the chunk's tiles into `e` (`[ξ][output channel][tile in chunk]`),
/// `e` each tile's `m × m` block of the output gradient `dy`, zero past the output: the
/// adjoint of the output transform, applied down the rows and then across, as the input
/// transform is.
#[inline(always)]
fn transform_grad_portable<F: Transforms>(
    dy: &[f32],
    g: &Geometry,
    tiles: Tiles,
    chunk: &Chunk,
    e: &mut [f32],
    scratch: &mut GradScratch,
) {
    let (m, side) = (F::M, F::A);
    let cols = tiles.cols;
    let chunk_tiles = chunk.images * chunk.rows.len() * cols;
    let (out_h, out_w) = (g.out_height(), g.out_width());
    let o_count = g.out_channels;
    for o in 0..o_count {
        for (il, image) in (chunk.image..chunk.image + chunk.images).enumerate() {
            let plane = &dy[(image * o_count + o) * out_h * out_w..][..out_h * out_w];
            for ty in chunk.rows.clone() {
                let t0 = (il * chunk.rows.len() + ty - chunk.rows.start) * cols;
                for (r, row) in scratch.block.iter_mut().enumerate() {
                    match Some(m * ty + r).filter(|&oh| oh < out_h) {
                        // The columns past `out_w` are never written, so stay zero.
                        Some(oh) => row[..out_w].copy_from_slice(&plane[oh * out_w..][..out_w]),
                        None => row.fill(0.0),
                    }
                }
                for (i, down) in scratch.down.iter_mut().enumerate() {
                    adjoint_row(F::AT, i, &scratch.block, down);
                }
                for (i, down) in scratch.down.iter().enumerate() {
                    for (p, phase) in scratch.phases.iter_mut().enumerate() {
                        for (dst, group) in phase.iter_mut().zip(down.chunks_exact(m)) {
                            *dst = group[p];
                        }
                    }
                    for j in 0..side {
                        let at = ((i * side + j) * o_count + o) * chunk_tiles + t0;
                        adjoint_row(F::AT, j, &scratch.phases, &mut e[at..at + cols]);
                    }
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
// would leave most of a wider vector unit idle, so each runs through `Isa::run`, compiled for
// the CPU's widest instructions.

/// `$name(isa, args…)`: `$body(args…)` compiled for `isa`, through a [`Kernel`] `$kernel` whose
/// `run` is inlined into the function `Isa::run` compiles for the instruction set (a closure
/// would not be: it would run compiled for the baseline). The argument types name `'a`.
macro_rules! compiled_for {
    ($(#[$doc:meta])* $name:ident = $body:ident ($($arg:ident: $ty:ty),* $(,)?) as $kernel:ident) => {
        struct $kernel<'a, F> {
            $($arg: $ty,)*
            form: std::marker::PhantomData<F>,
        }

        impl<F: Transforms> Kernel for $kernel<'_, F> {
            type Output = ();

            #[inline(always)]
            fn run<L: Lanes>(self, _: L) {
                $body::<F>($(self.$arg),*)
            }
        }

        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        fn $name<'a, F: Transforms>(isa: Isa, $($arg: $ty),*) {
            isa.run($kernel::<F> {
                $($arg,)*
                form: std::marker::PhantomData,
            })
        }
    };
}

compiled_for!(
    /// [`transform_input_portable`] compiled for `isa`.
    transform_input = transform_input_portable(
        x: &'a [f32],
        g: &'a Geometry,
        tiles: Tiles,
        chunk: &'a Chunk,
        block: Range<usize>,
        v: &'a mut [f32],
        scratch: &'a mut InputScratch,
    ) as InputTransform
);

compiled_for!(
    /// [`transform_output_portable`] compiled for `isa`, for the output channels `outputs`,
    /// whose products `products` holds (`[ξ][o - outputs.start][tile in chunk]`).
    transform_output = transform_output_portable(
        products: &'a [f32],
        g: &'a Geometry,
        tiles: Tiles,
        chunk: &'a Chunk,
        outputs: Range<usize>,
        out: Shared<'a>,
        epilogue: Option<&'a Epilogue<'a>>,
    ) as OutputTransform
);

compiled_for!(
    /// [`transform_grad_portable`] compiled for `isa`.
    transform_grad = transform_grad_portable(
        dy: &'a [f32],
        g: &'a Geometry,
        tiles: Tiles,
        chunk: &'a Chunk,
        e: &'a mut [f32],
        scratch: &'a mut GradScratch,
    ) as GradTransform
);

/// `y = conv(x, w)` for a 3×3 stride-1 geometry, then `epilogue`. The weight's transform is
/// kept with its packs where the caller keeps them (inference's weights do not change), and
/// made for the call otherwise.
pub fn forward(
    x: &[f32],
    w: Weight,
    g: &Geometry,
    epilogue: Option<Epilogue>,
    tiling: Tiling,
) -> Vec<f32> {
    let isa = Isa::best();
    match tiling.form {
        Form::F2x2 => forward_in::<F2x2>(isa, x, w, g, epilogue, tiling),
        Form::F4x4 => forward_in::<F4x4>(isa, x, w, g, epilogue, tiling),
    }
}

/// [`forward`] in the form `F`, with the transforms compiled for `isa`, which the CPU has.
fn forward_in<F: Transforms>(
    isa: Isa,
    x: &[f32],
    w: Weight,
    g: &Geometry,
    epilogue: Option<Epilogue>,
    tiling: Tiling,
) -> Vec<f32> {
    assert!(eligible(g), "Winograd needs a 3×3 stride-1 convolution");
    g.check_input(x);
    g.check_weight(w.values);
    check_epilogue(g, &epilogue);
    let xi_count = F::A * F::A;
    let tiles = Tiles::of(g, F::M);
    let transform = || transform_weight::<F>(w.values, g.out_channels, g.channels);
    if tiling.product == Product::AlongChannels {
        let pack = || pack_along_channels(&transform(), g);
        let u = match w.kept {
            Some(packs) => packs().transformed_along_channels(F::FORM, pack),
            None => Arc::new(pack()),
        };
        return forward_along_channels::<F>(isa, x, &u, g, epilogue, tiling);
    }
    let u = match w.kept {
        Some(packs) => packs().transformed(F::FORM, transform),
        None => Arc::new(transform()),
    };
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
    let run = |out: Shared, chunk: &Chunk| {
        BUFFERS.with_borrow_mut(|Buffers { v, m, rows }| {
            let chunk_tiles = chunk.images * chunk.rows.len() * tiles.cols;
            let rows = InputScratch::for_shape(rows, tiling.form, g, tiles.cols);
            // Grown, never shrunk: each element read below is written first.
            grow(m, xi_count * o_count * chunk_tiles);
            for block in &blocks {
                let v = grow(v, xi_count * block.len() * chunk_tiles);
                transform_input::<F>(isa, x, g, tiles, chunk, block.clone(), v, rows);
                for xi in 0..xi_count {
                    let lhs = View::rows(&u[xi * o_count * g.channels + block.start..], g.channels);
                    let rhs = View::rows(&v[xi * block.len() * chunk_tiles..], chunk_tiles);
                    let dst = &mut m[xi * o_count * chunk_tiles..][..o_count * chunk_tiles];
                    let dims = (o_count, chunk_tiles, block.len());
                    matmul(dims, dst, chunk_tiles, block.start > 0, lhs, rhs);
                }
            }
            let outputs = 0..o_count;
            transform_output::<F>(isa, m, g, tiles, chunk, outputs, out, epilogue.as_ref());
        })
    };
    // SAFETY: every output is written: the chunks cover each tile row once, and tile row `ty`
    // writes output rows `m ty` to `m ty + m - 1` whole (those inside the output);
    // `winograd_matches_the_definitions` sees a NaN wherever one is missed.
    unsafe {
        written_by(g.output_len(), |out| {
            all_chunks(&chunking)
                .into_par_iter()
                .for_each(|chunk| run(out, chunk))
        })
    }
}

/// `U[ξ]` (`u`, `[ξ][out_channels][channels]`) packed along output channels, one vector of
/// them a tile: each position's matrix as the weight of a 1×1 convolution.
fn pack_along_channels(u: &[f32], g: &Geometry) -> Vec<Packed> {
    let point = point_geometry(g);
    u.chunks_exact(g.out_channels * g.channels)
        .map(|u_xi| Packed::new(u_xi, &point, 1))
        .collect()
}

/// The 1×1 convolution from `g`'s input channels to its output channels whose weight is one
/// position's `U[ξ]`.
fn point_geometry(g: &Geometry) -> Geometry {
    Geometry::square(1, g.channels, 1, g.out_channels, [1, 1, 0])
}

/// [`forward_in`] with the products along output channels (`u`, one packed matrix a position).
fn forward_along_channels<F: Transforms>(
    isa: Isa,
    x: &[f32],
    u: &[Packed],
    g: &Geometry,
    epilogue: Option<Epilogue>,
    tiling: Tiling,
) -> Vec<f32> {
    let xi_count = F::A * F::A;
    let tiles = Tiles::of(g, F::M);
    let threads = rayon::current_num_threads();
    // An image of fewer tiles than a chunk per thread is cut along its output channels: each
    // band then reads its part of `U` once, where chunks of tile rows each read all of it.
    let chunk_threads = if g.batch < threads { 1 } else { threads };
    let chunking = chunking(g.batch, tiles.rows, tiles.cols, tiling.tiles, chunk_threads);
    let chunks = all_chunks(&chunking);
    let blocks = g.out_channels.div_ceil(LANES);
    let bands = threads.div_ceil(chunks.len()).clamp(1, blocks);
    let band_rows = blocks.div_ceil(bands) * LANES;
    let tasks: Vec<(&Chunk, Range<usize>)> = chunks
        .iter()
        .flat_map(|&chunk| {
            (0..g.out_channels)
                .step_by(band_rows)
                .map(move |o| (chunk, o..(o + band_rows).min(g.out_channels)))
        })
        .collect();
    let run = |out: Shared, (chunk, outputs): (&Chunk, Range<usize>)| {
        BUFFERS.with_borrow_mut(|Buffers { v, m, rows }| {
            let chunk_tiles = chunk.images * chunk.rows.len() * tiles.cols;
            let rows = InputScratch::for_shape(rows, tiling.form, g, tiles.cols);
            let v = grow(v, xi_count * g.channels * chunk_tiles);
            transform_input::<F>(isa, x, g, tiles, chunk, 0..g.channels, v, rows);
            let m = grow(m, xi_count * outputs.len() * chunk_tiles);
            products_along_channels(isa, u, v, m, outputs.clone(), chunk_tiles);
            transform_output::<F>(isa, m, g, tiles, chunk, outputs, out, epilogue.as_ref());
        })
    };
    // SAFETY: every output is written: the tasks cover each tile row and output channel once,
    // and tile row `ty` writes output rows `m ty` to `m ty + m - 1` whole (those inside the
    // output) of its band's channels; `winograd_matches_the_definitions` sees a NaN wherever
    // one is missed.
    unsafe {
        written_by(g.output_len(), |out| {
            tasks.into_par_iter().for_each(|task| run(out, task))
        })
    }
}

/// `m[ξ][o - outputs.start][t] = Σ_c U[ξ][o][c] · v[ξ][c][t]` for the output channels
/// `outputs` (a whole number of vectors from its start) and `tiles` tiles, on `isa`'s kernels.
fn products_along_channels(
    isa: Isa,
    u: &[Packed],
    v: &[f32],
    m: &mut [f32],
    outputs: Range<usize>,
    tiles: usize,
) {
    isa.run(ProductsAlongChannels {
        u,
        v,
        m,
        outputs,
        tiles,
    })
}

/// [`products_along_channels`]' loops, for [`Isa::run`].
struct ProductsAlongChannels<'a> {
    u: &'a [Packed],
    v: &'a [f32],
    m: &'a mut [f32],
    outputs: Range<usize>,
    tiles: usize,
}

impl Kernel for ProductsAlongChannels<'_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, lanes: L) {
        products_by(lanes, self.u, self.v, self.m, self.outputs, self.tiles)
    }
}

/// The most tiles a register tile of [`products_by`] holds: 12 vectors of sums where 24 fit,
/// 6 (12 of AVX2's 16 registers) where they do not.
fn tile_tiles(registers: Registers) -> usize {
    match registers {
        Registers::Wide => 12,
        Registers::Narrow => 6,
    }
}

#[inline(always)]
fn products_by<L: Lanes>(
    lanes: L,
    u: &[Packed],
    v: &[f32],
    m: &mut [f32],
    outputs: Range<usize>,
    tiles: usize,
) {
    let channels = u.first().map_or(0, |u| u.patch_len());
    // Where input channel `c`'s value of a tile lies in `v[ξ]`, from that tile's.
    let rows: Vec<usize> = (0..channels).map(|c| c * tiles).collect();
    // The tiles in near-equal groups, so that no group is left with one or two.
    let groups = tiles.div_ceil(tile_tiles(L::REGISTERS));
    let band = outputs.len();
    for (xi, u) in u.iter().enumerate() {
        let v = &v[xi * channels * tiles..][..channels * tiles];
        let m = &mut m[xi * band * tiles..][..band * tiles];
        for o in outputs.clone().step_by(LANES) {
            let w = u.rows(o, 0..channels);
            for group in even_split(tiles, groups) {
                let at = Products {
                    lanes,
                    w,
                    v,
                    rows: &rows,
                    first: group.start,
                };
                let sums = &mut m[(o - outputs.start) * tiles..];
                let lanes = LANES.min(outputs.end - o);
                macro_rules! tile {
                    ($($p:literal)*) => {
                        match group.len() {
                            $($p => at.write::<$p>(sums, tiles, lanes),)*
                            _ => unreachable!("a group holds at most 12 tiles"),
                        }
                    };
                }
                tile!(1 2 3 4 5 6 7 8 9 10 11 12);
            }
        }
    }
}

/// A register tile of [`products_by`]: a vector of output channels (packed weight `w`, one
/// vector an input channel) by the tiles from `first`.
struct Products<'a, L> {
    lanes: L,
    w: &'a [[f32; LANES]],
    v: &'a [f32],
    rows: &'a [usize],
    first: usize,
}

impl<L: Lanes> Products<'_, L> {
    /// Writes the tile's sums of its first `lanes` output channels into `sums` (rows of
    /// `tiles`, one an output channel).
    #[inline(always)]
    fn write<const P: usize>(&self, sums: &mut [f32], tiles: usize, lanes: usize) {
        assert!(self.first + P <= tiles && self.v.len() == self.rows.len() * tiles);
        let at: [usize; P] = std::array::from_fn(|p| self.first + p);
        // SAFETY: `at[p] + rows[c] = first + p + c · tiles < channels · tiles = v.len()`
        // (checked above) for every `p < P` and channel `c`.
        let values = unsafe {
            self.lanes
                .broadcast_inputs::<P, 1>(self.w, self.v, self.rows, at, None)
        };
        for lane in 0..lanes {
            let row = &mut sums[lane * tiles + self.first..][..P];
            for (dst, value) in row.iter_mut().zip(&values) {
                *dst = value[0][lane];
            }
        }
    }
}

/// The gradient of the loss with respect to `x` of a 3×3 stride-1 convolution: the
/// convolution of `dy` with the weight transposed and turned by 180°, padded by `2 - p`.
pub fn input_grad(dy: &[f32], w: &[f32], g: &Geometry, tiling: Tiling) -> Vec<f32> {
    assert!(eligible(g), "Winograd needs a 3×3 stride-1 convolution");
    g.check_output(dy);
    g.check_weight(w);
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
    forward(dy, Weight::of(&turned), &transposed, None, tiling)
}

/// The gradient of the loss with respect to the weight of a 3×3 stride-1 convolution,
/// `[out_channels, channels, 3, 3]`. Each tile's block of outputs is `Aᵀ (U ⊙ V) A`, linear
/// in `U = G g Gᵀ`, so the gradient is `Gᵀ (Σ_t E_t ⊙ V_t) G` over the tiles `t`, with `V_t`
/// the forward's transformed input and `E_t = A e_t Aᵀ` the block `e_t` of the output's
/// gradient; at each position ξ, the sum over a chunk's tiles is one matrix product
/// `E[ξ] · V[ξ]ᵀ` (`[out_channels, tiles] · [tiles, channels]`), taken by the matrix library
/// whatever `tiling.product` says.
pub fn weight_grad(x: &[f32], dy: &[f32], g: &Geometry, tiling: Tiling) -> Vec<f32> {
    let isa = Isa::best();
    match tiling.form {
        Form::F2x2 => weight_grad_in::<F2x2>(isa, x, dy, g, tiling),
        Form::F4x4 => weight_grad_in::<F4x4>(isa, x, dy, g, tiling),
    }
}

/// [`weight_grad`] in the form `F`, with the transforms compiled for `isa`, which the CPU has.
fn weight_grad_in<F: Transforms>(
    isa: Isa,
    x: &[f32],
    dy: &[f32],
    g: &Geometry,
    tiling: Tiling,
) -> Vec<f32> {
    assert!(eligible(g), "Winograd needs a 3×3 stride-1 convolution");
    g.check_input(x);
    g.check_output(dy);
    let xi_count = F::A * F::A;
    let (o_count, c_count) = (g.out_channels, g.channels);
    let tiles = Tiles::of(g, F::M);
    let threads = rayon::current_num_threads();
    let chunking = chunking(g.batch, tiles.rows, tiles.cols, tiling.tiles, threads);
    let chunks = all_chunks(&chunking);
    let blocks: Vec<Range<usize>> =
        even_split(c_count, c_count.div_ceil(tiling.channels.max(1))).collect();
    // One sum per thread over consecutive chunks, added in a fixed order: the result does not
    // depend on scheduling.
    let per_group = chunks.len().div_ceil(threads).max(1);
    let partials: Vec<Vec<f32>> = chunks
        .par_chunks(per_group)
        .map(|group| {
            let mut sums = vec![0.0f32; xi_count * o_count * c_count];
            let mut grad_rows = GradScratch::new(F::FORM, tiles.cols);
            let (mut v, mut e, mut input_rows) = (Vec::new(), Vec::new(), None);
            for chunk in group {
                let chunk_tiles = chunk.images * chunk.rows.len() * tiles.cols;
                let e = grow(&mut e, xi_count * o_count * chunk_tiles);
                transform_grad::<F>(isa, dy, g, tiles, chunk, e, &mut grad_rows);
                let rows = InputScratch::for_shape(&mut input_rows, tiling.form, g, tiles.cols);
                for block in &blocks {
                    let v = grow(&mut v, xi_count * block.len() * chunk_tiles);
                    transform_input::<F>(isa, x, g, tiles, chunk, block.clone(), v, rows);
                    for xi in 0..xi_count {
                        let lhs = View::rows(&e[xi * o_count * chunk_tiles..], chunk_tiles);
                        let rhs = View::columns(&v[xi * block.len() * chunk_tiles..], chunk_tiles);
                        let dst = &mut sums[xi * o_count * c_count + block.start..];
                        let dims = (o_count, block.len(), chunk_tiles);
                        matmul(dims, dst, c_count, true, lhs, rhs);
                    }
                }
            }
            sums
        })
        .collect();
    let sums = sum_in_order(partials, xi_count * o_count * c_count);
    transform_weight_grad::<F>(&sums, o_count * c_count)
}

/// `dw[f] = Gᵀ S[f] G` (3 × 3) for each of the `n` filters `f`, from `sums` (`[ξ][f]`),
/// [`LANES`] filters at a time so that each step is one vector over them.
fn transform_weight_grad<F: Transforms>(sums: &[f32], n: usize) -> Vec<f32> {
    let side = F::A;
    let mut dw = vec![0.0f32; n * 9];
    dw.par_chunks_mut(9 * LANES)
        .enumerate()
        .for_each(|(lane_block, dw)| {
            let start = lane_block * LANES;
            let len = dw.len() / 9;
            let at = |xi: usize| -> Across {
                let mut a = Across::default();
                a[..len].copy_from_slice(&sums[xi * n + start..][..len]);
                a
            };
            // right[i][l] = Σ_j S[i][j] G[j][l]
            let mut right = [[Across::default(); 3]; MAX_SIDE];
            for (i, row) in right.iter_mut().enumerate().take(side) {
                let s: [Across; MAX_SIDE] = std::array::from_fn(|j| {
                    if j < side {
                        at(i * side + j)
                    } else {
                        Across::default()
                    }
                });
                for (l, dst) in row.iter_mut().enumerate() {
                    *dst = std::array::from_fn(|f| (0..side).map(|j| F::G[j][l] * s[j][f]).sum());
                }
            }
            for k in 0..3 {
                for l in 0..3 {
                    let value: Across = std::array::from_fn(|f| {
                        (0..side).map(|i| F::G[i][k] * right[i][l][f]).sum()
                    });
                    for (filter, &v) in value[..len].iter().enumerate() {
                        dw[filter * 9 + k * 3 + l] = v;
                    }
                }
            }
        });
    dw
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::packing::Packs;
    use crate::kernels::reference::{Maps, close, reference, values};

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

    /// Each form with one tile per chunk, a few, a band, and the whole batch at once: by the
    /// matrix library with one channel a block, two, and all of them, and along output
    /// channels.
    fn tilings(g: &Geometry) -> impl Iterator<Item = Tiling> {
        let channels = g.channels;
        Form::ALL.into_iter().flat_map(move |form| {
            [1, 3, 17, 10_000].into_iter().flat_map(move |tiles| {
                let gemm = [1, 2, usize::MAX].map(|channels| (channels, Product::Gemm));
                let along = [(channels, Product::AlongChannels)];
                gemm.into_iter()
                    .chain(along)
                    .map(move |(channels, product)| Tiling {
                        form,
                        tiles,
                        channels,
                        product,
                    })
            })
        })
    }

    #[test]
    fn winograd_matches_the_definitions() {
        for g in geometries() {
            assert!(eligible(&g), "{g:?}");
            let x = values(g.batch * g.input_len(), 11);
            let w = values(g.out_channels * g.patch_len(), 12);
            let dy = values(g.batch * g.out_channels * g.positions(), 13);
            let [y, dx, dw] = reference(&x, &w, &dy, &g);
            let maps = Maps::new(&g);
            for tiling in tilings(&g) {
                for (e, expected) in maps.cases(&g, &y) {
                    let got = forward(&x, Weight::of(&w), &g, e, tiling);
                    close(&got, &expected, &format!("y with {e:?}, {g:?}, {tiling:?}"));
                }
                let got = input_grad(&dy, &w, &g, tiling);
                close(&got, &dx, &format!("dx {g:?}, {tiling:?}"));
                let got = weight_grad(&x, &dy, &g, tiling);
                close(&got, &dw, &format!("dw {g:?}, {tiling:?}"));
            }
        }
    }

    /// Along output channels, an image with fewer chunks than threads is cut into bands of
    /// output channels: with four threads, one image and several (its last band a part of a
    /// vector), two images, and chunks of one tile row each, in both forms.
    #[test]
    fn products_in_bands_of_output_channels_match_the_definition() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap();
        for (batch, channels, size, out) in [(1, 5, 6, 40), (2, 3, 5, 33), (1, 4, 9, 16)] {
            let g = Geometry::square(batch, channels, size, out, [3, 1, 1]);
            let x = values(g.batch * g.input_len(), 21);
            let w = values(g.out_channels * g.patch_len(), 22);
            let dy = values(g.batch * g.out_channels * g.positions(), 23);
            let [y, ..] = reference(&x, &w, &dy, &g);
            for form in Form::ALL {
                for tiles in [1, 10_000] {
                    let tiling = Tiling {
                        form,
                        tiles,
                        channels,
                        product: Product::AlongChannels,
                    };
                    let got = pool.install(|| forward(&x, Weight::of(&w), &g, None, tiling));
                    close(&got, &y, &format!("y, {g:?}, {tiling:?}"));
                }
            }
        }
    }

    #[test]
    fn kept_transforms_are_made_once_and_read_again() {
        let g = geometries()[0];
        let x = values(g.batch * g.input_len(), 16);
        let w = values(g.out_channels * g.patch_len(), 17);
        let dy = values(g.batch * g.out_channels * g.positions(), 18);
        let [y, ..] = reference(&x, &w, &dy, &g);
        let packs = Arc::new(Packs::default());
        let kept = || packs.clone();
        // Each form and product twice, one after the other: the second of each reads what the
        // first kept, and neither the other form's transform nor the other product's is taken
        // for its own.
        let twice = |product| {
            [Form::F2x2, Form::F2x2, Form::F4x4, Form::F4x4, Form::F2x2].map(|f| (f, product))
        };
        for (form, product) in twice(Product::Gemm)
            .into_iter()
            .chain(twice(Product::AlongChannels))
        {
            let tiling = Tiling {
                form,
                tiles: 3,
                channels: if product == Product::Gemm {
                    2
                } else {
                    g.channels
                },
                product,
            };
            let weight = Weight {
                values: &w,
                kept: Some(&kept),
            };
            let got = forward(&x, weight, &g, None, tiling);
            close(&got, &y, &format!("y, {tiling:?} kept"));
        }
        assert_eq!(packs.counts(), (0, Form::ALL.len(), Form::ALL.len()));
    }

    /// The weight gradient sums over a pool's threads in a fixed order, so any number of
    /// threads gives it, and on each ISA its transforms give what the portable ones give.
    #[test]
    fn weight_gradients_match_on_every_isa_and_thread_count() {
        for g in geometries().into_iter().take(3) {
            let x = values(g.batch * g.input_len(), 24);
            let dy = values(g.batch * g.out_channels * g.positions(), 25);
            for form in Form::ALL {
                let tiling = Tiling {
                    form,
                    tiles: 3,
                    channels: 2,
                    product: Product::Gemm,
                };
                let on = |isa| match form {
                    Form::F2x2 => weight_grad_in::<F2x2>(isa, &x, &dy, &g, tiling),
                    Form::F4x4 => weight_grad_in::<F4x4>(isa, &x, &dy, &g, tiling),
                };
                let portable = on(Isa::Portable);
                for isa in Isa::available() {
                    close(&on(isa), &portable, &format!("{isa:?} {g:?}, {tiling:?}"));
                }
                for threads in [1, 3] {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    let got = pool.install(|| on(Isa::Portable));
                    close(
                        &got,
                        &portable,
                        &format!("{threads} threads {g:?}, {tiling:?}"),
                    );
                }
            }
        }
    }

    /// `Aᵀ` as numbers is the matrix the output transform applies.
    #[test]
    fn each_forms_output_matrix_is_its_output_transform() {
        fn check<F: Transforms>() {
            for i in 0..F::A {
                // Row i of an `A × 1` matrix of rows: the unit vector e_i.
                let rows: Vec<Vec<f32>> = (0..F::A).map(|k| vec![f32::from(k == i)]).collect();
                for r in 0..F::M {
                    let mut dst = [0.0f32];
                    F::output_row(r, &sides(&rows), &mut dst);
                    assert_eq!(dst[0], F::AT[r][i], "{}: Aᵀ[{r}][{i}]", F::FORM);
                }
            }
            assert_eq!(F::AT.len(), F::M);
            assert!(
                F::AT
                    .iter()
                    .all(|row| row[F::A..].iter().all(|&c| c == 0.0))
            );
        }
        check::<F2x2>();
        check::<F4x4>();
    }

    #[test]
    fn the_transforms_match_on_every_isa() {
        for g in geometries().into_iter().take(3) {
            let x = values(g.batch * g.input_len(), 14);
            let w = values(g.out_channels * g.patch_len(), 15);
            for tiling in tilings(&g) {
                let on = |isa| match tiling.form {
                    Form::F2x2 => forward_in::<F2x2>(isa, &x, Weight::of(&w), &g, None, tiling),
                    Form::F4x4 => forward_in::<F4x4>(isa, &x, Weight::of(&w), &g, None, tiling),
                };
                let portable = on(Isa::Portable);
                for isa in Isa::available() {
                    let got = on(isa);
                    close(&got, &portable, &format!("{isa:?} {g:?}, {tiling:?}"));
                }
            }
        }
    }

    #[test]
    fn a_scratch_made_for_another_form_or_shape_is_made_anew() {
        let [a, b] = [(7, 1), (6, 2)].map(|(width, p)| Geometry {
            width,
            padding: [p, p],
            ..geometries()[0]
        });
        let cols = Tiles::of(&a, 2).cols;
        assert_eq!(
            cols,
            Tiles::of(&b, 2).cols,
            "the two shapes share the tile count"
        );
        let dirty = |held: &mut Option<InputScratch>| {
            let scratch = InputScratch::for_shape(held, Form::F2x2, &a, cols);
            scratch.padded.iter_mut().for_each(|row| row.fill(1.0));
        };
        let zeros = |s: &InputScratch| s.padded.iter().all(|row| row.iter().all(|&v| v == 0.0));
        let mut held = None;
        dirty(&mut held);
        let again = InputScratch::for_shape(&mut held, Form::F2x2, &a, cols);
        assert!(again.padded.iter().all(|row| row.iter().all(|&v| v == 1.0)));
        assert!(zeros(InputScratch::for_shape(
            &mut held,
            Form::F2x2,
            &b,
            cols
        )));
        dirty(&mut held);
        assert!(zeros(InputScratch::for_shape(
            &mut held,
            Form::F4x4,
            &a,
            cols
        )));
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
