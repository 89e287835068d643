//! Forward convolutions with few output columns (batch × output positions): the projection
//! blocks' k×k stride-k and 1×1 convolutions on the deep levels, and any layer of a small
//! batch at a small map. Each output is the dot product of a weight row with one patch, so
//! the weight is read once, in its own layout, straight from memory.
//!
//! Through im2col a product with a handful of columns is as much packing as arithmetic: the
//! matrix library copies every weight row it multiplies (up to 51 MB a call at batch 1), and
//! its thin kernels keep few accumulators busy. Here the patches (at most a few MB) stay in
//! cache while the weight streams past them once; a task is a band of output channels. Below
//! 16 columns a vector's lanes split each dot product along the patch; from 16 on they hold
//! 16 columns, each weight element broadcast to them.

use rayon::prelude::*;

use super::chunking::Chunk;
use super::geometry::Geometry;
use super::im2col::{Source, im2col};
use super::isa::{Isa, Kernel, Registers};
use super::lanes::{LANES, Lanes};
use super::machine::Machine;
use super::output::{Epilogue, check_epilogue, empty_product, write_mapped};
use super::plan::{Dots, Pass};

/// The most output columns (batch × positions) the plan is offered for. Beyond, a band of
/// weight rows is reused by so many columns that packing it pays, and im2col's products win.
pub const MAX_COLUMNS: usize = 64;

/// From this many columns on, the lanes run along the columns (each weight element
/// broadcast); below, along the patch (each lane a part of the dot product), so a single
/// column still fills them.
const BROADCAST_COLUMNS: usize = LANES;

impl Dots {
    /// Bands that give each thread four tasks.
    pub fn default_for(g: &Geometry, threads: usize) -> Self {
        Self {
            rows: g.out_channels.div_ceil(4 * threads.max(1)).max(1),
        }
    }

    /// Whether it can run `pass` on `g`: dot products compute the forward pass only.
    pub fn fits(&self, pass: Pass) -> bool {
        pass == Pass::Forward && self.rows >= 1
    }

    /// Whether the default plan for `g`'s forward pass is dot products: few columns and a
    /// weight larger than L2, which the network reads from memory once per call, and which
    /// im2col would pack for a few columns; the tuner settles the backbone's such shapes.
    pub fn is_default(pass: Pass, g: &Geometry, machine: &Machine) -> bool {
        pass == Pass::Forward
            && eligible(g)
            && 4 * g.out_channels * g.patch_len() > machine.l2_bytes
    }

    /// The bands offered the tuner, for a forward pass with few columns: the default's, half
    /// and twice as many output channels.
    pub fn candidates(pass: Pass, g: &Geometry, threads: usize) -> Vec<Self> {
        if pass != Pass::Forward || !eligible(g) {
            return Vec::new();
        }
        let d = Self::default_for(g, threads);
        [d.rows, d.rows / 2, d.rows * 2]
            .map(|rows| Self { rows: rows.max(1) })
            .to_vec()
    }
}

/// Whether `g`'s output has few enough columns for the plan to be offered.
pub fn eligible(g: &Geometry) -> bool {
    g.batch * g.positions() <= MAX_COLUMNS
}

/// `y = conv(x, w)`, then `epilogue`, by dot products: `[batch, out_channels, out_h, out_w]`.
pub fn forward(
    x: &[f32],
    w: &[f32],
    g: &Geometry,
    epilogue: Option<Epilogue>,
    cuts: Dots,
) -> Vec<f32> {
    g.check_input(x);
    g.check_weight(w);
    check_epilogue(g, &epilogue);
    let (k, positions) = (g.patch_len(), g.positions());
    let columns = g.batch * positions;
    if let Some(y) = empty_product(g, &epilogue) {
        return y;
    }
    let patches = Patches::new(x, g);
    let isa = Isa::best();
    // `[out_channels, columns]`, which is `y` itself for one image.
    let mut products = vec![0.0f32; g.out_channels * columns];
    let rows = cuts.rows.max(1);
    products
        .par_chunks_mut(rows * columns)
        .zip(w.par_chunks(rows * k))
        .enumerate()
        .for_each(|(band, (out, w))| {
            patches.multiply(isa, w, k, out);
            if g.batch == 1
                && let Some(e) = &epilogue
            {
                for (r, row) in out.chunks_exact_mut(positions).enumerate() {
                    let o = band * rows + r;
                    e.apply(o, row, o * positions);
                }
            }
        });
    if g.batch == 1 {
        return products;
    }
    let mut y = vec![0.0f32; g.output_len()];
    y.par_chunks_mut(g.out_channels * positions)
        .enumerate()
        .for_each(|(image, planes)| {
            for (o, plane) in planes.chunks_exact_mut(positions).enumerate() {
                let values = &products[o * columns + image * positions..][..positions];
                let start = (image * g.out_channels + o) * positions;
                write_mapped(epilogue.as_ref(), o, values, plane, start);
            }
        });
    y
}

/// The im2col matrix of the whole batch, laid out for the kernel that reads it.
enum Patches {
    /// `[columns, patch_len]`: a patch per row, for dot products along it.
    Rows { data: Vec<f32>, columns: usize },
    /// `[patch_len, width]`, the columns zero-padded to `width`, a whole number of vectors:
    /// a vector of columns per weight element.
    Columns {
        data: Vec<f32>,
        columns: usize,
        width: usize,
    },
}

impl Patches {
    fn new(x: &[f32], g: &Geometry) -> Self {
        let k = g.patch_len();
        let columns = g.batch * g.positions();
        let source = Source::new(x, g);
        let mut col = vec![0.0f32; k * columns];
        let batch = Chunk {
            image: 0,
            images: g.batch,
            rows: 0..g.out_height(),
        };
        // Bands of input channels, each its own rows of the matrix, on every thread.
        let taps = g.kernel[0] * g.kernel[1];
        let per_task = g.channels.div_ceil(4 * rayon::current_num_threads()).max(1);
        col.par_chunks_mut(per_task * taps * columns)
            .enumerate()
            .for_each(|(task, rows)| {
                let first = task * per_task;
                let channels = first..(first + per_task).min(g.channels);
                im2col(&source, g, &batch, channels, rows);
            });
        if columns >= BROADCAST_COLUMNS {
            let width = columns.next_multiple_of(LANES);
            let data = if width == columns {
                col
            } else {
                let mut padded = vec![0.0f32; k * width];
                for (dst, src) in padded
                    .chunks_exact_mut(width)
                    .zip(col.chunks_exact(columns))
                {
                    dst[..columns].copy_from_slice(src);
                }
                padded
            };
            return Patches::Columns {
                data,
                columns,
                width,
            };
        }
        // One column needs no transposing.
        let data = if columns == 1 {
            col
        } else {
            let mut rows = vec![0.0f32; k * columns];
            for (e, line) in col.chunks_exact(columns).enumerate() {
                for (n, &v) in line.iter().enumerate() {
                    rows[n * k + e] = v;
                }
            }
            rows
        };
        Patches::Rows { data, columns }
    }

    /// `out[r][n] = Σ_e w[r][e] · patch_n[e]` for a band of weight rows (`[rows, k]`), on
    /// `isa`'s kernels.
    fn multiply(&self, isa: Isa, w: &[f32], k: usize, out: &mut [f32]) {
        isa.run(Multiply {
            patches: self,
            w,
            k,
            out,
        })
    }
}

/// [`Patches::multiply`]'s loops, for [`Isa::run`].
struct Multiply<'a> {
    patches: &'a Patches,
    w: &'a [f32],
    k: usize,
    out: &'a mut [f32],
}

impl Kernel for Multiply<'_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, lanes: L) {
        let Multiply { patches, w, k, out } = self;
        match patches {
            Patches::Rows { data, columns } => along_patches(lanes, w, data, k, *columns, out),
            Patches::Columns {
                data,
                columns,
                width,
            } => along_columns(lanes, w, data, k, *columns, *width, out),
        }
    }
}

/// A register tile along the patches, weight rows × patches: 16 accumulators where 24 fit;
/// where 6 do, four rows of one patch, or of two patches with each sum in one register
/// ([`Lanes::dots`] on AVX2): each patch is then read from cache once every four weight
/// rows, not two. One row of four patches would spill its operands.
fn patch_tile(registers: Registers, columns: usize) -> (usize, usize) {
    match (registers, columns) {
        (Registers::Wide, _) => (4, 4),
        (Registers::Narrow, 1) => (4, 1),
        (Registers::Narrow, _) => (4, 2),
    }
}

/// [`Patches::multiply`] over patch rows, in register tiles of up to [`patch_tile`] (each weight
/// row read once from memory and from cache for the other patches).
#[inline(always)]
fn along_patches<L: Lanes>(
    lanes: L,
    w: &[f32],
    patches: &[f32],
    k: usize,
    columns: usize,
    out: &mut [f32],
) {
    let rows = out.len() / columns;
    let (tile_rows, tile_columns) = patch_tile(L::REGISTERS, columns);
    for r in (0..rows).step_by(tile_rows) {
        for n in (0..columns).step_by(tile_columns) {
            let tile = Tile {
                lanes,
                w,
                patches,
                k,
                row: r,
                column: n,
            };
            match (tile_rows.min(rows - r), tile_columns.min(columns - n)) {
                (4, 4) => tile.write::<4, 4>(out, columns),
                (4, 3) => tile.write::<4, 3>(out, columns),
                (4, 2) => tile.write::<4, 2>(out, columns),
                (4, 1) => tile.write::<4, 1>(out, columns),
                (2, 2) => tile.write::<2, 2>(out, columns),
                (2, 1) => tile.write::<2, 1>(out, columns),
                (tile_rows, 4) => tile.rows_one_by_one::<4>(tile_rows, out, columns),
                (tile_rows, 3) => tile.rows_one_by_one::<3>(tile_rows, out, columns),
                (tile_rows, 2) => tile.rows_one_by_one::<2>(tile_rows, out, columns),
                (tile_rows, _) => tile.rows_one_by_one::<1>(tile_rows, out, columns),
            }
        }
    }
}

/// A register tile of [`along_patches`]: weight rows from `row`, patches from `column`.
#[derive(Clone, Copy)]
struct Tile<'a, L> {
    lanes: L,
    w: &'a [f32],
    patches: &'a [f32],
    k: usize,
    row: usize,
    column: usize,
}

impl<L: Lanes> Tile<'_, L> {
    #[inline(always)]
    fn write<const R: usize, const Q: usize>(&self, out: &mut [f32], columns: usize) {
        let w: [&[f32]; R] = std::array::from_fn(|r| &self.w[(self.row + r) * self.k..][..self.k]);
        let p: [&[f32]; Q] =
            std::array::from_fn(|q| &self.patches[(self.column + q) * self.k..][..self.k]);
        let sums = self.lanes.dots(
            w.map(|row| row.as_chunks::<LANES>().0),
            p.map(|row| row.as_chunks::<LANES>().0),
        );
        let tail = self.k / LANES * LANES;
        for r in 0..R {
            for q in 0..Q {
                let rest: f32 = (tail..self.k).map(|e| w[r][e] * p[q][e]).sum();
                out[(self.row + r) * columns + self.column + q] = sums[r][q] + rest;
            }
        }
    }

    /// The last rows of a band that is not a whole number of tiles.
    #[inline(always)]
    fn rows_one_by_one<const Q: usize>(&self, rows: usize, out: &mut [f32], columns: usize) {
        for r in 0..rows {
            let tile = Tile {
                row: self.row + r,
                ..*self
            };
            tile.write::<1, Q>(out, columns);
        }
    }
}

/// Weight rows of a tile along `vectors` vectors of columns with `left` rows to go: as many as
/// keep the ISA's accumulators busy, else the most of 8, 4, 2 and 1 that the rows left fill.
/// AVX2's tiles of two and three vectors keep 4 and 3 vectors of sums: 3 × 2 and 2 × 3 would
/// take 17 and 19 registers with their operands, more than AVX2 has (docs/performance.md,
/// "Vector instructions").
fn column_tile_rows(registers: Registers, vectors: usize, left: usize) -> usize {
    let most = match (registers, vectors) {
        (Registers::Wide, 1) => 16,
        (Registers::Wide, 2) => 12,
        (Registers::Wide, 3) => 8,
        (Registers::Wide, _) => 6,
        (Registers::Narrow, 1) => 6,
        (Registers::Narrow, 2) => 2,
        (Registers::Narrow, _) => 1,
    };
    [most, 8, 4, 2]
        .into_iter()
        .find(|&rows| rows <= most && rows <= left)
        .unwrap_or(1)
}

/// [`Patches::multiply`] over columns, `width / 16` vectors of them, in tiles of
/// [`column_tile_rows`] weight rows; each weight row is read once.
#[inline(always)]
fn along_columns<L: Lanes>(
    lanes: L,
    w: &[f32],
    patches: &[f32],
    k: usize,
    columns: usize,
    width: usize,
    out: &mut [f32],
) {
    let rows = out.len() / columns;
    let vectors: &[[f32; LANES]] = patches.as_chunks::<LANES>().0;
    let v = width / LANES;
    let mut r = 0;
    while r < rows {
        let tile = (column_tile_rows(L::REGISTERS, v, rows - r), v);
        r += match tile {
            (16, 1) => broadcast::<L, 16, 1>(lanes, w, vectors, k, r, columns, out),
            (8, 1) => broadcast::<L, 8, 1>(lanes, w, vectors, k, r, columns, out),
            (6, 1) => broadcast::<L, 6, 1>(lanes, w, vectors, k, r, columns, out),
            (4, 1) => broadcast::<L, 4, 1>(lanes, w, vectors, k, r, columns, out),
            (2, 1) => broadcast::<L, 2, 1>(lanes, w, vectors, k, r, columns, out),
            (_, 1) => broadcast::<L, 1, 1>(lanes, w, vectors, k, r, columns, out),
            (12, 2) => broadcast::<L, 12, 2>(lanes, w, vectors, k, r, columns, out),
            (8, 2) => broadcast::<L, 8, 2>(lanes, w, vectors, k, r, columns, out),
            (4, 2) => broadcast::<L, 4, 2>(lanes, w, vectors, k, r, columns, out),
            (2, 2) => broadcast::<L, 2, 2>(lanes, w, vectors, k, r, columns, out),
            (_, 2) => broadcast::<L, 1, 2>(lanes, w, vectors, k, r, columns, out),
            (8, 3) => broadcast::<L, 8, 3>(lanes, w, vectors, k, r, columns, out),
            (4, 3) => broadcast::<L, 4, 3>(lanes, w, vectors, k, r, columns, out),
            (2, 3) => broadcast::<L, 2, 3>(lanes, w, vectors, k, r, columns, out),
            (_, 3) => broadcast::<L, 1, 3>(lanes, w, vectors, k, r, columns, out),
            (6, _) => broadcast::<L, 6, 4>(lanes, w, vectors, k, r, columns, out),
            (4, _) => broadcast::<L, 4, 4>(lanes, w, vectors, k, r, columns, out),
            (2, _) => broadcast::<L, 2, 4>(lanes, w, vectors, k, r, columns, out),
            (_, _) => broadcast::<L, 1, 4>(lanes, w, vectors, k, r, columns, out),
        };
    }
}

/// `R` weight rows from `row` times the `V` vectors of columns; returns `R`.
#[inline(always)]
fn broadcast<L: Lanes, const R: usize, const V: usize>(
    lanes: L,
    w: &[f32],
    vectors: &[[f32; LANES]],
    k: usize,
    row: usize,
    columns: usize,
    out: &mut [f32],
) -> usize {
    let w: [&[f32]; R] = std::array::from_fn(|r| &w[(row + r) * k..][..k]);
    let sums = lanes.broadcasts::<R, V>(w, &vectors[..k * V]);
    for (r, sums) in sums.iter().enumerate() {
        let flat = sums.as_flattened();
        out[(row + r) * columns..][..columns].copy_from_slice(&flat[..columns]);
    }
    R
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::reference::{close, forward_matches_the_definition, values};

    fn g(
        batch: usize,
        channels: usize,
        size: usize,
        out: usize,
        k: usize,
        s: usize,
        p: usize,
    ) -> Geometry {
        Geometry::square(batch, channels, size, out, [k, s, p])
    }

    /// Along the patches: the projection blocks' shapes in small (k×k stride k with the last
    /// rows and columns unread, 1×1), a depth with a tail that is not a whole vector. Along
    /// the columns: one to four vectors of them, each with whole tiles of weight rows and
    /// rows left over, and a padded strided kernel. And nothing to multiply: an empty batch, no
    /// input channels.
    fn geometries() -> Vec<Geometry> {
        vec![
            g(1, 5, 14, 9, 7, 7, 0),
            g(3, 4, 16, 6, 7, 7, 0),
            g(2, 37, 2, 11, 1, 1, 0),
            g(1, 43, 5, 7, 5, 5, 0),
            g(1, 3, 4, 37, 1, 1, 0),
            g(1, 2, 5, 25, 1, 1, 0),
            g(1, 5, 6, 19, 1, 1, 0),
            g(2, 4, 5, 29, 1, 1, 0),
            g(1, 3, 9, 5, 3, 2, 1),
            g(5, 2, 3, 13, 3, 1, 1),
            g(0, 4, 7, 5, 7, 7, 0),
            g(2, 0, 7, 5, 7, 7, 0),
        ]
    }

    #[test]
    fn dot_products_match_the_definition() {
        for g in geometries() {
            assert!(eligible(&g), "{g:?}");
            let bands = [1, 3, 4, 5, 17, g.out_channels].map(|rows| Dots { rows });
            forward_matches_the_definition(&g, 21, bands, |x, w, e, cut| forward(x, w, &g, e, cut));
        }
    }

    #[test]
    fn column_tiles_fill_the_accumulators_then_shrink() {
        let tiles = |isa, vectors, mut left| {
            let mut rows = Vec::new();
            while left > 0 {
                rows.push(column_tile_rows(isa, vectors, left));
                left -= rows[rows.len() - 1];
            }
            rows
        };
        // 24 vectors of sums: 16 × 1, 12 × 2, 8 × 3, 6 × 4, then 8 (up to two vectors), 4, 2, 1.
        assert_eq!(tiles(Registers::Wide, 1, 47), [16, 16, 8, 4, 2, 1]);
        assert_eq!(tiles(Registers::Wide, 2, 23), [12, 8, 2, 1]);
        assert_eq!(tiles(Registers::Wide, 3, 15), [8, 4, 2, 1]);
        assert_eq!(tiles(Registers::Wide, 4, 11), [6, 4, 1]);
        // At most 6 vectors of sums: 6 × 1, 2 × 2, 1 × 3, 1 × 4, then 4, 2, 1.
        assert_eq!(tiles(Registers::Narrow, 1, 17), [6, 6, 4, 1]);
        assert_eq!(tiles(Registers::Narrow, 2, 5), [2, 2, 1]);
        assert_eq!(tiles(Registers::Narrow, 3, 3), [1, 1, 1]);
        assert_eq!(tiles(Registers::Narrow, 4, 3), [1, 1, 1]);
    }

    #[test]
    fn the_portable_kernels_match_the_cpus_own() {
        // One column and four (along the patch), and two, three and four vectors of columns.
        let shapes = [
            g(1, 43, 5, 7, 5, 5, 0),
            g(1, 5, 14, 9, 7, 7, 0),
            g(1, 2, 5, 25, 1, 1, 0),
            g(1, 5, 6, 19, 1, 1, 0),
            g(2, 4, 5, 29, 1, 1, 0),
        ];
        for g in shapes {
            let x = values(g.batch * g.input_len(), 23);
            let w = values(g.out_channels * g.patch_len(), 24);
            let patches = Patches::new(&x, &g);
            let outputs = g.out_channels * g.batch * g.positions();
            let mut portable = vec![0.0; outputs];
            patches.multiply(Isa::Portable, &w, g.patch_len(), &mut portable);
            for isa in Isa::available() {
                let mut fast = vec![0.0; outputs];
                patches.multiply(isa, &w, g.patch_len(), &mut fast);
                close(&portable, &fast, &format!("{isa:?} {g:?}"));
            }
        }
    }
}
