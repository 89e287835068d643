//! 2-D convolution on host memory (NCHW, f32, one group, no dilation) as im2col and matrix
//! products, one per chunk of output positions and block of input channels, with its two
//! gradients built the same way.
//!
//! flex runs one matrix product per image and tile, so the deep stages (7×7 and 14×14 maps)
//! repack their whole weight matrix for every image, and it computes the weight gradient as a
//! convolution whose kernel is the output gradient, which leaves the matrix products a few
//! columns wide. Here a chunk gathers the columns (image, output position) of several images
//! when the maps are small, or a band of output rows of one image when they are large, so
//! every product is wide; the weight gradient is one product over all chunks.

use std::ops::Range;

use rayon::prelude::*;

use super::chunking::{Chunk, Chunking, Unit, all_chunks, chunking, even_split};
use super::geometry::{Geometry, valid_range};
use super::machine::Machine;
use super::matmul::{View, matmul, matmul_raw, sum_in_order};
use super::output::{Epilogue, Shared, check_epilogue, write_mapped, written_by};
use super::plan::{Im2col, Pass};

/// im2col rows per block. A chunk's im2col matrix is built and multiplied a block of input
/// channels at a time, the products accumulating, so the block is still in L2 when the matrix
/// library packs it: written whole (up to 4608 rows) it would go out to L3 and back. The
/// gradients' blocks are larger, as each of them repacks the output gradient
/// (docs/performance.md, "im2col and matrix products").
const FORWARD_BLOCK_ROWS: usize = 256;
const BACKWARD_BLOCK_ROWS: usize = 512;

impl Im2col {
    /// The cut used where nothing was tuned: chunks whose im2col matrix is about four times
    /// this core's L2, at least 512 columns so the weight's packing is spread over many of
    /// them.
    pub fn default_for(pass: Pass, g: &Geometry, machine: &Machine) -> Self {
        let floats = machine.l2_bytes.max(1 << 18);
        Self {
            columns: (floats / g.patch_len().max(1)).clamp(512, 8192),
            block_rows: match pass {
                Pass::Forward => FORWARD_BLOCK_ROWS,
                Pass::InputGrad | Pass::WeightGrad => BACKWARD_BLOCK_ROWS,
            },
            out_blocks: 1,
        }
    }

    /// Whether the cut can run `pass` on `g`.
    pub fn fits(&self, pass: Pass, g: &Geometry) -> bool {
        let out_blocks_ok = match pass {
            Pass::Forward => (1..=g.out_channels.max(1)).contains(&self.out_blocks),
            Pass::InputGrad | Pass::WeightGrad => self.out_blocks == 1,
        };
        self.columns >= 1 && self.block_rows >= 1 && out_blocks_ok
    }

    /// The cuts offered the tuner: the default with its chunk and block halved and doubled,
    /// and, in a forward pass whose batch is too small to split the columns, the output
    /// channels split over the threads.
    pub fn candidates(pass: Pass, g: &Geometry, machine: &Machine, threads: usize) -> Vec<Self> {
        let d = Self::default_for(pass, g, machine);
        let mut cuts = vec![
            d,
            Self {
                columns: d.columns * 2,
                ..d
            },
            Self {
                columns: (d.columns / 2).max(64),
                ..d
            },
            Self {
                block_rows: d.block_rows * 2,
                ..d
            },
            Self {
                block_rows: (d.block_rows / 2).max(32),
                ..d
            },
        ];
        if pass == Pass::Forward && g.batch < 2 * threads && threads > 1 {
            for groups in [threads, 2 * threads] {
                cuts.push(Self {
                    out_blocks: groups.min(g.out_channels),
                    ..d
                });
            }
        }
        cuts
    }
}

/// A block of input `channels` and the im2col rows (and weight columns) `first..first + rows`
/// they make.
struct Block {
    channels: Range<usize>,
    first: usize,
    rows: usize,
}

/// The input channels in near-equal blocks of at most about `rows` im2col rows each.
fn channel_blocks(g: &Geometry, rows: usize) -> impl Iterator<Item = Block> + '_ {
    let taps = g.kernel[0] * g.kernel[1];
    let per_block = (rows / taps).max(1);
    let block = g
        .channels
        .div_ceil(g.channels.div_ceil(per_block).max(1))
        .max(1);
    (0..g.channels).step_by(block).map(move |first| {
        let channels = first..(first + block).min(g.channels);
        Block {
            first: first * taps,
            rows: channels.len() * taps,
            channels,
        }
    })
}

/// [`chunking`] of a convolution's output positions.
fn plan(g: &Geometry, target: usize, threads: usize) -> Chunking {
    chunking(g.batch, g.out_height(), g.out_width(), target, threads)
}

/// The part of an output row that kernel column `j` reads inside the input: output columns
/// `valid`, reading input columns `first`, `first + stride`, …
struct Span {
    valid: Range<usize>,
    first: usize,
}

/// For each im2col row of the input `channels` (numbered from the first of them) and each
/// (image, output row) of `chunk`: the matrix row, the start of the input row it reads (`None` in the padding), the span of its kernel
/// column, and where its `out_w` columns start in the chunk's row.
#[inline]
fn for_each_segment(
    g: &Geometry,
    chunk: &Chunk,
    channels: Range<usize>,
    mut visit: impl FnMut(usize, Option<usize>, &Span, usize),
) {
    let (kh, kw) = (g.kernel[0], g.kernel[1]);
    let out_w = g.out_width();
    let (sw, pw) = (g.stride[1], g.padding[1]);
    let spans: Vec<Span> = (0..kw)
        .map(|j| {
            let valid = valid_range(out_w, sw, j, pw, g.width);
            let first = if valid.is_empty() {
                0
            } else {
                valid.start * sw + j - pw
            };
            Span { valid, first }
        })
        .collect();
    for c in channels.clone() {
        for i in 0..kh {
            for (j, span) in spans.iter().enumerate() {
                let row = ((c - channels.start) * kh + i) * kw + j;
                let mut col = 0;
                for image in chunk.image..chunk.image + chunk.images {
                    let plane = (image * g.channels + c) * g.height * g.width;
                    for oh in chunk.rows.clone() {
                        let ih = (oh * g.stride[0] + i).checked_sub(g.padding[0]);
                        let input = ih
                            .filter(|&ih| ih < g.height)
                            .map(|ih| plane + ih * g.width);
                        visit(row, input, span, col);
                        col += out_w;
                    }
                }
            }
        }
    }
}

/// The input as [`im2col`] reads it. With a column stride `s > 1` every input row is stored
/// with its elements grouped by phase (`iw mod s`: first iw = 0, s, 2s, …, then iw = 1, 1 + s,
/// …), so the samples a kernel column takes from a row are contiguous and are copied with
/// one `memcpy` instead of a strided gather (conv1's im2col took as long as its product).
/// Rows keep their length, so offsets into the input are unchanged.
pub struct Source<'a> {
    data: std::borrow::Cow<'a, [f32]>,
    /// Where phase `p` starts within a row.
    phase_start: Vec<usize>,
    stride: usize,
}

impl<'a> Source<'a> {
    pub fn new(x: &'a [f32], g: &Geometry) -> Self {
        let (width, stride) = (g.width, g.stride[1]);
        let phase_len = |p: usize| (width.saturating_sub(p)).div_ceil(stride);
        let phase_start: Vec<usize> = (0..stride)
            .scan(0, |start, p| {
                let here = *start;
                *start += phase_len(p);
                Some(here)
            })
            .collect();
        let data = if stride == 1 || width == 0 {
            std::borrow::Cow::Borrowed(x)
        } else {
            let mut split = vec![0.0f32; x.len()];
            split
                .par_chunks_mut(width)
                .zip(x.par_chunks(width))
                .for_each(|(dst, src)| {
                    for (p, &start) in phase_start.iter().enumerate() {
                        let phase = src.iter().skip(p).step_by(stride);
                        dst[start..]
                            .iter_mut()
                            .zip(phase)
                            .for_each(|(d, s)| *d = *s);
                    }
                });
            std::borrow::Cow::Owned(split)
        };
        Self {
            data,
            phase_start,
            stride,
        }
    }

    /// `len` samples of the input row at `row` from column `first` on, every `stride`-th.
    fn samples(&self, row: usize, first: usize, len: usize) -> &[f32] {
        let at = row + self.phase_start[first % self.stride] + first / self.stride;
        &self.data[at..at + len]
    }
}

/// Fills `col` (`[rows, columns]`, row-major) with the im2col rows of the input `channels`
/// for the chunk's columns.
pub fn im2col(x: &Source, g: &Geometry, chunk: &Chunk, channels: Range<usize>, col: &mut [f32]) {
    let out_w = g.out_width();
    let columns = chunk.columns(out_w);
    for_each_segment(g, chunk, channels, |row, input, span, start| {
        let dst = &mut col[row * columns + start..][..out_w];
        let Some(input) = input.filter(|_| !span.valid.is_empty()) else {
            dst.fill(0.0);
            return;
        };
        let valid = span.valid.clone();
        dst[..valid.start].fill(0.0);
        dst[valid.end..].fill(0.0);
        dst[valid.clone()].copy_from_slice(x.samples(input, span.first, valid.len()));
    });
}

/// Adds the chunk's columns of `col` (the im2col rows of `channels`) back onto the input
/// positions they were read from; `dx` holds the images from `first_image` on.
fn col2im_add(
    col: &[f32],
    g: &Geometry,
    chunk: &Chunk,
    channels: Range<usize>,
    first_image: usize,
    dx: &mut [f32],
) {
    let out_w = g.out_width();
    let columns = chunk.columns(out_w);
    let sw = g.stride[1];
    let base = first_image * g.input_len();
    for_each_segment(g, chunk, channels, |row, input, span, start| {
        let Some(input) = input.filter(|_| !span.valid.is_empty()) else {
            return;
        };
        let src = &col[row * columns + start..][..out_w][span.valid.clone()];
        let dst = &mut dx[input - base + span.first..input - base + g.width];
        if sw == 1 {
            for (d, s) in dst[..src.len()].iter_mut().zip(src) {
                *d += *s;
            }
        } else {
            for (d, s) in dst.iter_mut().step_by(sw).zip(src) {
                *d += *s;
            }
        }
    });
}

/// The chunk's columns of a `[batch, out_channels, positions]` tensor as a `[out_channels,
/// columns]` matrix: in place for one image, gathered into `scratch` for several.
fn chunk_columns<'a>(
    t: &'a [f32],
    g: &Geometry,
    chunk: &Chunk,
    scratch: &'a mut Vec<f32>,
) -> View<'a> {
    let positions = g.positions();
    if chunk.images == 1 {
        let start = chunk.image * g.out_channels * positions + chunk.rows.start * g.out_width();
        return View::rows(&t[start..], positions);
    }
    let columns = chunk.columns(g.out_width());
    scratch.clear();
    scratch.resize(g.out_channels * columns, 0.0);
    for (i, image) in (chunk.image..chunk.image + chunk.images).enumerate() {
        for o in 0..g.out_channels {
            let src = &t[(image * g.out_channels + o) * positions..][..positions];
            scratch[o * columns + i * positions..][..positions].copy_from_slice(src);
        }
    }
    View::rows(scratch, columns)
}

/// `y = conv(x, w)`, then `epilogue`, cut as `cuts` says: `[batch, out_channels, out_h, out_w]`.
pub fn forward(
    x: &[f32],
    w: &[f32],
    g: &Geometry,
    epilogue: Option<Epilogue>,
    cuts: Im2col,
) -> Vec<f32> {
    g.check_input(x);
    g.check_weight(w);
    check_epilogue(g, &epilogue);
    let positions = g.positions();
    let k = g.patch_len();
    let source = Source::new(x, g);
    // Output-channel groups are tasks of their own, so the columns need cutting only for
    // the threads the groups leave without one: each thread then packs its share of the
    // weight once.
    let out_blocks = cuts.out_blocks.clamp(1, g.out_channels.max(1));
    let threads = rayon::current_num_threads().div_ceil(out_blocks);
    let plan = plan(g, cuts.columns, threads);
    let groups: Vec<Range<usize>> = even_split(g.out_channels, out_blocks).collect();
    let tasks: Vec<(&Chunk, &Range<usize>)> = all_chunks(&plan)
        .into_iter()
        .flat_map(|chunk| groups.iter().map(move |group| (chunk, group)))
        .collect();
    let run = |out: Shared,
               (chunk, group): (&Chunk, &Range<usize>),
               col: &mut Vec<f32>,
               scratch: &mut Vec<f32>| {
        let columns = chunk.columns(g.out_width());
        let multi = chunk.images > 1;
        let start = chunk.image * g.out_channels * positions + chunk.rows.start * g.out_width();
        let group_start = start + group.start * positions;
        if multi {
            scratch.resize(group.len() * columns, 0.0);
        }
        for Block {
            channels,
            first,
            rows,
        } in channel_blocks(g, cuts.block_rows)
        {
            col.resize(rows * columns, 0.0);
            im2col(&source, g, chunk, channels, col);
            let dims = (group.len(), columns, rows);
            let lhs = View::rows(&w[group.start * k + first..], k);
            let rhs = View::rows(col, columns);
            if multi {
                matmul(dims, scratch, columns, first > 0, lhs, rhs);
            } else {
                let dst = out.strided(group_start, group.len(), columns, positions);
                // SAFETY: `dst` is checked to hold the chunk's columns of `y` for the group's
                // output channels, and those belong to this task alone (the plan covers each
                // output once, the groups split the channels), so no other thread touches
                // them; the first block writes them, and only the later ones add to them.
                unsafe { matmul_raw(dims, dst, positions, first > 0, lhs, rhs) };
            }
        }
        if !multi {
            if let Some(e) = &epilogue {
                for o in group.clone() {
                    let at = start + o * positions;
                    // SAFETY: the task's own columns of `y`, as for the product above, which
                    // wrote every one of them.
                    let row = unsafe { out.slice_mut(at, columns).assume_init_mut() };
                    e.apply(o, row, at);
                }
            }
        } else {
            for (i, image) in (chunk.image..chunk.image + chunk.images).enumerate() {
                for (r, o) in group.clone().enumerate() {
                    let src = &scratch[r * columns + i * positions..][..positions];
                    let start = (image * g.out_channels + o) * positions;
                    // SAFETY: image `image`'s plane `o` of `y` belongs to this task alone (the
                    // plan covers each output once, the groups split the channels).
                    let dst = unsafe { out.slice_mut(start, positions) };
                    write_mapped(epilogue.as_ref(), o, src, dst, start);
                }
            }
        }
    };
    // SAFETY: the tasks write every output: the plan's chunks cover each column once, the
    // groups each output channel, and a chunk's first block of products overwrites what later
    // blocks add to; `forward_and_gradients_match_the_definitions` sees a NaN wherever one is
    // missed.
    unsafe {
        written_by(g.output_len(), |out| {
            tasks.into_par_iter().for_each_init(
                || (Vec::new(), Vec::new()),
                |(col, scratch), task| run(out, task, col, scratch),
            )
        })
    }
}

/// The gradient of the loss with respect to `x`, from `dy` (the output's gradient), cut as
/// `cuts` says.
pub fn input_grad(dy: &[f32], w: &[f32], g: &Geometry, cuts: Im2col) -> Vec<f32> {
    g.check_output(dy);
    g.check_weight(w);
    let k = g.patch_len();
    let mut dx = vec![0.0f32; g.batch * g.input_len()];
    let plan = plan(g, cuts.columns, rayon::current_num_threads());
    // Each unit's images of `dx`, to write without locks.
    let mut rest = &mut dx[..];
    let parts: Vec<(&mut [f32], &Unit)> = plan
        .iter()
        .map(|unit| {
            let (part, tail) =
                std::mem::take(&mut rest).split_at_mut(unit.images.len() * g.input_len());
            rest = tail;
            (part, unit)
        })
        .collect();
    parts.into_par_iter().for_each_init(
        || (Vec::new(), Vec::new()),
        |(col, scratch): &mut (Vec<f32>, Vec<f32>), (dx, unit)| {
            for chunk in &unit.chunks {
                let columns = chunk.columns(g.out_width());
                let dy = chunk_columns(dy, g, chunk, scratch);
                for Block {
                    channels,
                    first,
                    rows,
                } in channel_blocks(g, cuts.block_rows)
                {
                    col.resize(rows * columns, 0.0);
                    // col[rows, columns] = wᵀ[rows, out_channels] · dy[out_channels, columns]
                    let dims = (rows, columns, g.out_channels);
                    let weight = View::columns(&w[first..], k);
                    matmul(dims, col, columns, false, weight, dy);
                    col2im_add(col, g, chunk, channels, unit.images.start, dx);
                }
            }
        },
    );
    dx
}

/// The gradient of the loss with respect to `w`, `[out_channels, channels, kh, kw]`, cut as
/// `cuts` says.
pub fn weight_grad(x: &[f32], dy: &[f32], g: &Geometry, cuts: Im2col) -> Vec<f32> {
    g.check_input(x);
    g.check_output(dy);
    let k = g.patch_len();
    let threads = rayon::current_num_threads();
    let plan = plan(g, cuts.columns, threads);
    let chunks = all_chunks(&plan);
    let source = Source::new(x, g);
    // One partial sum per thread over consecutive chunks, added in a fixed order: the result
    // does not depend on scheduling.
    let per_group = chunks.len().div_ceil(threads).max(1);
    let partials: Vec<Vec<f32>> = chunks
        .par_chunks(per_group)
        .map(|group| {
            let mut dw = vec![0.0f32; g.out_channels * k];
            let (mut col, mut scratch) = (Vec::new(), Vec::new());
            for chunk in group {
                let columns = chunk.columns(g.out_width());
                let dy = chunk_columns(dy, g, chunk, &mut scratch);
                for Block {
                    channels,
                    first,
                    rows,
                } in channel_blocks(g, cuts.block_rows)
                {
                    col.resize(rows * columns, 0.0);
                    im2col(&source, g, chunk, channels, &mut col);
                    // dw[out_channels, rows] += dy[out_channels, columns] · colᵀ[columns, rows]
                    let dims = (g.out_channels, rows, columns);
                    let patches = View::columns(&col, columns);
                    matmul(dims, &mut dw[first..], k, true, dy, patches);
                }
            }
            dw
        })
        .collect();
    sum_in_order(partials, g.out_channels * k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::reference::{Maps, close, reference, values};

    fn geometries() -> Vec<Geometry> {
        let g = |batch, channels, hw: [usize; 2], out, k: usize, s: usize, p: usize| Geometry {
            batch,
            channels,
            height: hw[0],
            width: hw[1],
            out_channels: out,
            kernel: [k, k],
            stride: [s, s],
            padding: [p, p],
        };
        vec![
            g(3, 3, [13, 11], 5, 7, 2, 3),
            g(4, 6, [9, 9], 7, 3, 1, 1),
            g(2, 5, [10, 7], 4, 3, 2, 1),
            g(5, 8, [6, 6], 3, 1, 2, 0),
            g(1, 4, [12, 12], 6, 3, 1, 1),
            g(2, 3, [4, 5], 2, 3, 1, 0),
        ]
    }

    /// Each target size takes a different path: whole images per chunk, bands of rows,
    /// one row per chunk.
    const TARGETS: [usize; 4] = [1, 7, 40, 10_000];

    /// Blocks of one input channel, of two or three (for a 3×3 kernel), and the whole
    /// im2col matrix at once.
    const BLOCK_ROWS: [usize; 3] = [1, 20, usize::MAX];

    #[test]
    fn forward_and_gradients_match_the_definitions() {
        for g in geometries() {
            let x = values(g.batch * g.input_len(), 1);
            let w = values(g.out_channels * g.patch_len(), 2);
            let dy = values(g.batch * g.out_channels * g.positions(), 3);
            let [y, dx, dw] = reference(&x, &w, &dy, &g);
            let maps = Maps::new(&g);
            let cuts = TARGETS.into_iter().flat_map(|columns| {
                BLOCK_ROWS.map(|block_rows| Im2col {
                    columns,
                    block_rows,
                    out_blocks: 1,
                })
            });
            for cuts in cuts {
                // Output channels in one group, in three, and one group a channel.
                for out_blocks in [1, 3, g.out_channels] {
                    let cuts = Im2col { out_blocks, ..cuts };
                    for (e, expected) in maps.cases(&g, &y) {
                        let got = forward(&x, &w, &g, e, cuts);
                        close(&got, &expected, &format!("y with {e:?}, {g:?}, {cuts:?}"));
                    }
                }
                let what = format!("{g:?}, {cuts:?}");
                close(&input_grad(&dy, &w, &g, cuts), &dx, &format!("dx {what}"));
                close(&weight_grad(&x, &dy, &g, cuts), &dw, &format!("dw {what}"));
            }
        }
    }

    #[test]
    fn plans_cover_every_output_once_in_even_parts() {
        for g in geometries() {
            for threads in [1, 2, 3, 8] {
                for target in TARGETS {
                    let plan = plan(&g, target, threads);
                    let what = format!("{g:?} {threads} {target}");
                    let mut seen = vec![0u8; g.batch * g.out_height()];
                    let mut next_image = 0;
                    for unit in &plan {
                        assert_eq!(unit.images.start, next_image, "{what}");
                        next_image = unit.images.end;
                        for chunk in &unit.chunks {
                            let images = chunk.image..chunk.image + chunk.images;
                            assert!(unit.images.start <= images.start, "{what}");
                            assert!(images.end <= unit.images.end, "{what}");
                            for image in images {
                                for r in chunk.rows.clone() {
                                    seen[image * g.out_height() + r] += 1;
                                }
                            }
                        }
                    }
                    assert_eq!(next_image, g.batch, "{what}");
                    assert!(seen.iter().all(|&s| s == 1), "{what}");
                    // Chunks of several images come in a multiple of the thread count (or one
                    // image each), so no thread is left with one chunk more than another.
                    let chunks = all_chunks(&plan);
                    if chunks.iter().any(|c| c.images > 1) {
                        assert!(
                            chunks.len().is_multiple_of(threads) || chunks.len() == g.batch,
                            "{what}"
                        );
                    }
                    // Near-equal: the image counts, and the band heights, differ by one at most.
                    for size in [|c: &&Chunk| c.images, |c: &&Chunk| c.rows.len()] {
                        let sizes: Vec<usize> = all_chunks(&plan).iter().map(size).collect();
                        let (lo, hi) = (sizes.iter().min(), sizes.iter().max());
                        assert!(hi.unwrap() - lo.unwrap() <= 1, "{what}: uneven {sizes:?}");
                    }
                }
            }
        }
    }
}
