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
use std::sync::{Arc, Mutex, PoisonError};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::machine::Machine;
use super::tune::{self, Pass, Plan};
use super::{direct, dots, winograd};

/// The shape of one convolution: input `[batch, channels, height, width]`, weight
/// `[out_channels, channels, kernel[0], kernel[1]]`, symmetric zero padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Geometry {
    pub batch: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub out_channels: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub padding: [usize; 2],
}

impl Geometry {
    /// A square input and kernel, the same stride and padding on both axes.
    pub fn square(
        batch: usize,
        channels: usize,
        size: usize,
        out_channels: usize,
        [kernel, stride, padding]: [usize; 3],
    ) -> Self {
        Self {
            batch,
            channels,
            height: size,
            width: size,
            out_channels,
            kernel: [kernel; 2],
            stride: [stride; 2],
            padding: [padding; 2],
        }
    }

    pub fn out_height(&self) -> usize {
        (self.height + 2 * self.padding[0] - self.kernel[0]) / self.stride[0] + 1
    }

    pub fn out_width(&self) -> usize {
        (self.width + 2 * self.padding[1] - self.kernel[1]) / self.stride[1] + 1
    }

    pub(super) fn positions(&self) -> usize {
        self.out_height() * self.out_width()
    }

    /// Rows of the im2col matrix: one per (input channel, kernel row, kernel column).
    pub(super) fn patch_len(&self) -> usize {
        self.channels * self.kernel[0] * self.kernel[1]
    }

    pub(super) fn input_len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// Whether it is a k×k stride-k projection (k > 1), whose kernel windows tile the input
    /// without overlapping.
    pub fn is_patchify(&self) -> bool {
        self.kernel == self.stride && self.kernel != [1, 1]
    }

    pub fn output_shape(&self) -> [usize; 4] {
        [
            self.batch,
            self.out_channels,
            self.out_height(),
            self.out_width(),
        ]
    }
}

/// im2col rows per block. A chunk's im2col matrix is built and multiplied a block of input
/// channels at a time, the products accumulating, so the block is still in L2 when the matrix
/// library packs it: written whole (up to 4608 rows) it went out to L3 and back. Measured with
/// `cargo bench --bench conv` on a 1 MiB-L2 core: the forward +4–11% on the 3×3 layers, the
/// gradients +0–9% (each of their blocks repacks the output gradient, so they are larger).
const FORWARD_BLOCK_ROWS: usize = 256;
const BACKWARD_BLOCK_ROWS: usize = 512;

/// How an im2col convolution's work is cut: about `columns` output columns per chunk,
/// `block_rows` im2col rows per block, and (forward only) the output channels in `out_blocks`
/// groups, each its own task, so that a batch of one image still gives every thread a share
/// of a deep layer's few columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Im2col {
    pub columns: usize,
    pub block_rows: usize,
    pub out_blocks: usize,
}

impl Im2col {
    /// The cut used where nothing was tuned: chunks whose im2col matrix is about four times
    /// this core's L2 (4 MB on the 1 MiB-L2 core the block sizes were measured on), at least
    /// 512 columns so the weight's packing is spread over many of them.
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

/// Output columns handled by one matrix product: `images` whole images from `image`, or the
/// output rows `rows` of the single image `image`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct Chunk {
    pub(super) image: usize,
    pub(super) images: usize,
    pub(super) rows: Range<usize>,
}

impl Chunk {
    pub(super) fn columns(&self, out_width: usize) -> usize {
        self.images * self.rows.len() * out_width
    }
}

/// How the output columns are cut: units of whole images (what the input gradient may write
/// without overlapping another unit), each a list of chunks.
pub(super) type Chunking = Vec<Unit>;

#[derive(Debug, Clone)]
pub(super) struct Unit {
    pub(super) images: Range<usize>,
    pub(super) chunks: Vec<Chunk>,
}

/// `0..n` in `parts` consecutive ranges whose lengths differ by at most one.
pub(super) fn even_split(n: usize, parts: usize) -> impl Iterator<Item = Range<usize>> {
    (0..parts).map(move |i| i * n / parts..(i + 1) * n / parts)
}

/// `batch` images of `rows` rows of `row_len` columns each, cut into chunks of about `target`
/// columns for `threads` threads: several whole images per chunk where an image is smaller
/// than the target, else bands of rows of one image.
pub(super) fn chunking(
    batch: usize,
    rows: usize,
    row_len: usize,
    target: usize,
    threads: usize,
) -> Chunking {
    let positions = rows * row_len;
    if positions <= target && batch >= threads.max(2) {
        // Several whole images per chunk, in a multiple of the thread count of chunks of
        // near-equal size (equal counts of equal chunks keep both threads busy to the end).
        let wanted = (batch * positions).div_ceil(target).max(threads);
        let per = batch.div_ceil(wanted.min(batch));
        let chunks = (batch.div_ceil(per).div_ceil(threads) * threads).min(batch);
        return even_split(batch, chunks)
            .map(|images| Unit {
                chunks: vec![Chunk {
                    image: images.start,
                    images: images.len(),
                    rows: 0..rows,
                }],
                images,
            })
            .collect();
    }
    // Near-equal bands of rows of one image; small batches cut finer so every thread has work.
    let mut bands = rows.div_ceil((target / row_len.max(1)).clamp(1, rows.max(1)));
    if batch < threads {
        bands = bands.max(threads.div_ceil(batch)).min(rows);
    }
    (0..batch)
        .map(|image| Unit {
            images: image..image + 1,
            chunks: even_split(rows, bands)
                .map(|rows| Chunk {
                    image,
                    images: 1,
                    rows,
                })
                .collect(),
        })
        .collect()
}

/// [`chunking`] of a convolution's output positions.
fn plan(g: &Geometry, target: usize, threads: usize) -> Chunking {
    chunking(g.batch, g.out_height(), g.out_width(), target, threads)
}

/// The output columns `[lo, hi)` of a row whose input column is `ow * stride + offset - pad`
/// that land inside the input (`0 ≤ iw < width`).
pub(super) fn valid_range(
    out: usize,
    stride: usize,
    offset: usize,
    pad: usize,
    width: usize,
) -> Range<usize> {
    // iw = ow * stride + offset - pad ≥ 0  ⇔  ow ≥ ceil((pad - offset) / stride)
    let lo = if pad > offset {
        (pad - offset).div_ceil(stride)
    } else {
        0
    };
    // iw < width  ⇔  ow * stride < width + pad - offset
    let hi = if width + pad > offset {
        (width + pad - offset).div_ceil(stride)
    } else {
        0
    };
    lo.min(out)..hi.min(out).max(lo.min(out))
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
pub(super) struct Source<'a> {
    data: std::borrow::Cow<'a, [f32]>,
    /// Where phase `p` starts within a row.
    phase_start: Vec<usize>,
    stride: usize,
}

impl<'a> Source<'a> {
    pub(super) fn new(x: &'a [f32], g: &Geometry) -> Self {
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
pub(super) fn im2col(
    x: &Source,
    g: &Geometry,
    chunk: &Chunk,
    channels: Range<usize>,
    col: &mut [f32],
) {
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

/// A matrix in a slice: element `(r, c)` at `r * row_stride + c * col_stride`.
#[derive(Clone, Copy)]
pub(super) struct View<'a> {
    data: &'a [f32],
    row_stride: usize,
    col_stride: usize,
}

impl<'a> View<'a> {
    /// A matrix whose rows are `row_stride` apart and whose columns are contiguous.
    pub(super) fn rows(data: &'a [f32], row_stride: usize) -> Self {
        Self {
            data,
            row_stride,
            col_stride: 1,
        }
    }

    /// The transpose of [`View::rows`]: columns `col_stride` apart, rows contiguous.
    pub(super) fn columns(data: &'a [f32], col_stride: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride,
        }
    }

    /// Checks that the slice holds every element of a `rows × columns` matrix.
    fn check(&self, rows: usize, columns: usize) {
        let last = (rows.max(1) - 1) * self.row_stride + (columns.max(1) - 1) * self.col_stride;
        assert!(
            rows == 0 || columns == 0 || last < self.data.len(),
            "a {rows}×{columns} operand does not fit its buffer"
        );
    }
}

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]` on one thread, into a buffer of its own; `dst`'s rows
/// are `dst_rs` apart.
pub(super) fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: View,
    rhs: View,
) {
    View::rows(dst, dst_rs).check(m, n);
    // SAFETY: `dst` holds every element written (checked just above) and is borrowed
    // exclusively, so no other thread touches it.
    unsafe { matmul_raw((m, n, k), dst.as_mut_ptr(), dst_rs, accumulate, lhs, rhs) }
}

/// [`matmul`] into memory that other threads write other parts of.
///
/// # Safety
/// `dst` must be valid for reads and writes at `i * dst_rs + j` for every `i < m` and
/// `j < n`, and no other thread may access those elements during the call.
pub(super) unsafe fn matmul_raw(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    lhs: View,
    rhs: View,
) {
    lhs.check(m, k);
    rhs.check(k, n);
    // SAFETY: `lhs` and `rhs` hold every element gemm reads (checked above); `dst` is valid and
    // unshared for every element gemm writes, by this function's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// A buffer of `len` outputs left as the allocator hands it over, for a plan that writes
/// every element before anything reads it (its first block of products overwrites, later
/// blocks add to what the first wrote). Zeroing it first was a pass over the whole output on
/// the calling thread while the others waited: conv1's 102 MB at batch 32.
///
/// In the crate's own tests the buffer is filled with NaN instead, so a plan that leaves an
/// element unwritten fails the definition tests (`forward_matches_the_definition` runs every
/// plan on every shape it lists).
///
/// # Safety
/// The caller writes every element before it reads any or hands the buffer on.
pub(super) unsafe fn unwritten(len: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(len);
    if cfg!(test) {
        y.resize(len, f32::NAN);
    }
    // SAFETY: the capacity is `len`; the elements are plain floats, each written before it
    // is read, as the caller promises.
    unsafe { y.set_len(len) };
    y
}

/// An output buffer that the threads of a parallel loop write disjoint elements of: each
/// output position belongs to exactly one chunk of the plan
/// (`plans_cover_every_output_once_in_even_parts`).
#[derive(Clone, Copy)]
pub(super) struct Shared {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: a `Shared` is made from a `&mut [f32]` that outlives the parallel loop it is used in,
// and it writes only through `matmul_raw` and `Shared::slice_mut`, whose callers keep the
// threads to disjoint elements; moving the pointer to another thread races with nothing.
unsafe impl Send for Shared {}
// SAFETY: as for `Send`: a shared `Shared` gives out only pointers and checked slices.
unsafe impl Sync for Shared {}

impl Shared {
    pub(super) fn new(buffer: &mut [f32]) -> Self {
        Self {
            ptr: buffer.as_mut_ptr(),
            len: buffer.len(),
        }
    }

    /// The address of element `offset` for `rows` rows of `columns` elements, `stride` apart,
    /// checked to lie inside the buffer.
    pub(super) fn strided(
        self,
        offset: usize,
        rows: usize,
        columns: usize,
        stride: usize,
    ) -> *mut f32 {
        let end = offset + (rows.max(1) - 1) * stride + columns;
        assert!(
            end <= self.len,
            "rows {offset}..{end} outside a buffer of {}",
            self.len
        );
        // SAFETY: `offset ≤ end ≤ len`, so the pointer stays inside the buffer.
        unsafe { self.ptr.add(offset) }
    }

    /// Elements `offset..offset + len` as a slice.
    ///
    /// # Safety
    /// No other thread may access those elements while the slice lives.
    pub(super) unsafe fn slice_mut<'a>(self, offset: usize, len: usize) -> &'a mut [f32] {
        let start = self.strided(offset, 1, len, 0);
        // SAFETY: inside the buffer (checked by `strided`), and unshared by the caller's
        // contract.
        unsafe { std::slice::from_raw_parts_mut(start, len) }
    }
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

pub(super) fn all_chunks(plan: &Chunking) -> Vec<&Chunk> {
    plan.iter().flat_map(|u| &u.chunks).collect()
}

pub(super) fn check_weight(g: &Geometry, w: &[f32]) {
    assert_eq!(w.len(), g.out_channels * g.patch_len(), "conv weight size");
}

pub(super) fn check_input(g: &Geometry, x: &[f32]) {
    assert_eq!(x.len(), g.batch * g.input_len(), "conv input size");
}

pub(super) fn check_output(g: &Geometry, y: &[f32]) {
    assert_eq!(
        y.len(),
        g.batch * g.out_channels * g.positions(),
        "conv output-gradient size"
    );
}

/// A per-output-channel map applied to the convolution's result while it is still in cache:
/// `y · scale[o] + shift[o]` (an evaluation-mode batch norm), plus `residual` (a tensor of the
/// output's shape) where given, then `max(·, 0)` where `relu`.
#[derive(Debug, Clone, Copy)]
pub struct Epilogue<'a> {
    pub scale: &'a [f32],
    pub shift: &'a [f32],
    pub residual: Option<&'a [f32]>,
    pub relu: bool,
}

impl Epilogue<'_> {
    /// Maps `row`, the output channel `o` of `y` from element `start` on.
    #[inline(always)]
    pub(super) fn apply(&self, o: usize, row: &mut [f32], start: usize) {
        let len = row.len();
        self.map_each(o, start, len, row.iter_mut().map(|v| (*v, v)));
    }

    /// Writes each `(value, output)` pair's value, mapped, to its output: `len` elements of
    /// output channel `o` of `y` from element `start` on.
    #[inline(always)]
    fn map_each<'y>(
        &self,
        o: usize,
        start: usize,
        len: usize,
        pairs: impl Iterator<Item = (f32, &'y mut f32)>,
    ) {
        let (s, t) = (self.scale[o], self.shift[o]);
        match (self.residual, self.relu) {
            (None, false) => pairs.for_each(|(v, out)| *out = v * s + t),
            (None, true) => pairs.for_each(|(v, out)| *out = (v * s + t).max(0.0)),
            (Some(r), relu) => {
                for ((v, out), &r) in pairs.zip(&r[start..start + len]) {
                    let mapped = v * s + t + r;
                    *out = if relu { mapped.max(0.0) } else { mapped };
                }
            }
        }
    }
}

/// `buffer`'s first `len` elements, grown with zeros where it is shorter.
pub(super) fn grow(buffer: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
    &mut buffer[..len]
}

/// Writes `values`, the sums of output channel `o`, to `dst`, the elements of `y` from `start`
/// on, mapped by `epilogue` where there is one: the copy and the map in one pass.
#[inline(always)]
pub(super) fn write_mapped(
    epilogue: Option<&Epilogue>,
    o: usize,
    values: &[f32],
    dst: &mut [f32],
    start: usize,
) {
    match epilogue {
        Some(e) => e.map_each(
            o,
            start,
            dst.len(),
            values.iter().copied().zip(dst.iter_mut()),
        ),
        None => dst.copy_from_slice(values),
    }
}

/// `y = conv(x, w)`, then `epilogue`: `[batch, out_channels, out_h, out_w]`, by the plan the
/// tuner holds for this shape on this machine ([`tune::choose`]).
pub fn forward(x: &[f32], w: Weight, g: &Geometry, epilogue: Option<Epilogue>) -> Vec<f32> {
    tune::choose(Pass::Forward, g, |plan| forward_by(plan, x, w, g, epilogue))
}

/// A convolution's weight, `[out_channels, channels, kernel[0], kernel[1]]`, and where the
/// caller keeps the forms a plan packs it into from call to call.
#[derive(Clone, Copy)]
pub struct Weight<'a> {
    pub values: &'a [f32],
    /// The weight's packs, kept by the caller for as long as `values` stay as they are (an
    /// inference weight's, read unchanged call after call); asked for only by a plan that
    /// reads the weight packed. Without them such a plan packs it for the call.
    pub kept: Option<&'a (dyn Fn() -> Arc<Packs> + Sync)>,
}

impl<'a> Weight<'a> {
    /// A weight whose packs are not kept: each call packs what its plan reads packed.
    pub fn of(values: &'a [f32]) -> Self {
        Self { values, kept: None }
    }
}

/// The packed forms of one weight made so far, for a caller that keeps them from call to call
/// while the weight does not change: packed along output channels, and transformed for
/// Winograd's forms.
#[derive(Default)]
pub struct Packs {
    along_channels: Mutex<Vec<Arc<direct::Packed>>>,
    transformed: Mutex<Vec<(winograd::Form, Arc<Vec<f32>>)>>,
    transformed_along_channels: Mutex<Vec<(winograd::Form, Arc<Vec<direct::Packed>>)>>,
}

impl Packs {
    /// `w` (`g`'s weight, the one these packs are kept for) packed for tiles of `vectors`
    /// vectors along output channels: packed at the first call, kept for the later ones.
    pub fn along_channels(&self, w: &[f32], g: &Geometry, vectors: usize) -> Arc<direct::Packed> {
        find_or_make(
            &self.along_channels,
            |p| p.fits(g, vectors),
            || Arc::new(direct::Packed::new(w, g, vectors)),
        )
    }

    /// The weight in `form`'s transform, made by `transform` at the first call, kept for the
    /// later ones.
    pub fn transformed(
        &self,
        form: winograd::Form,
        transform: impl FnOnce() -> Vec<f32>,
    ) -> Arc<Vec<f32>> {
        find_or_make_for(&self.transformed, form, transform)
    }

    /// The weight in `form`'s transform packed along output channels, one packed matrix a
    /// position ξ, made by `pack` at the first call, kept for the later ones.
    pub fn transformed_along_channels(
        &self,
        form: winograd::Form,
        pack: impl FnOnce() -> Vec<direct::Packed>,
    ) -> Arc<Vec<direct::Packed>> {
        find_or_make_for(&self.transformed_along_channels, form, pack)
    }

    /// How many forms are kept: packed along output channels, transformed, and transformed
    /// and packed along output channels.
    #[cfg(test)]
    pub(super) fn len(&self) -> (usize, usize, usize) {
        (
            lock(&self.along_channels).len(),
            lock(&self.transformed).len(),
            lock(&self.transformed_along_channels).len(),
        )
    }
}

/// [`find_or_make`] over entries kept one a Winograd form: `form`'s, else `make`'s.
fn find_or_make_for<T>(
    held: &Mutex<Vec<(winograd::Form, Arc<T>)>>,
    form: winograd::Form,
    make: impl FnOnce() -> T,
) -> Arc<T> {
    let (_, kept) = find_or_make(held, |(f, _)| *f == form, || (form, Arc::new(make())));
    kept
}

/// The entry of `held` that `is` picks, else `make`'s, kept. Made with the lock released: a
/// packing's parallel loop may take up another convolution that asks for the same weight's
/// packs (two streams' copies of one weight, as the tuner runs them). Two made at once keep
/// the first.
fn find_or_make<E: Clone>(
    held: &Mutex<Vec<E>>,
    is: impl Fn(&E) -> bool,
    make: impl FnOnce() -> E,
) -> E {
    if let Some(e) = lock(held).iter().find(|e| is(e)) {
        return e.clone();
    }
    let made = make();
    let mut held = lock(held);
    if let Some(e) = held.iter().find(|e| is(e)) {
        return e.clone();
    }
    held.push(made.clone());
    made
}

/// The kept forms, also after a panic elsewhere (each push is whole).
fn lock<T>(held: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    held.lock().unwrap_or_else(PoisonError::into_inner)
}

/// [`forward`] by a given plan (one that [`Plan::fits`] the pass and shape).
pub fn forward_by(
    plan: Plan,
    x: &[f32],
    w: Weight,
    g: &Geometry,
    epilogue: Option<Epilogue>,
) -> Vec<f32> {
    match plan {
        Plan::Im2col(cuts) => forward_with(x, w.values, g, epilogue, cuts),
        Plan::Winograd(tiling) => winograd::forward(x, w, g, epilogue, tiling),
        Plan::Dots(cuts) => dots::forward(x, w.values, g, epilogue, cuts),
        Plan::Direct(cut) => direct::forward(x, w, g, epilogue, cut),
    }
}

/// The output of a convolution with nothing to multiply (an empty batch or map, no input or
/// output channels, so that every sum is empty): zeros, mapped by the epilogue; `None` where
/// there is something to multiply.
pub(super) fn empty_product(g: &Geometry, epilogue: &Option<Epilogue>) -> Option<Vec<f32>> {
    if g.batch * g.positions() * g.patch_len() * g.out_channels != 0 {
        return None;
    }
    let positions = g.positions();
    let mut y = vec![0.0f32; g.batch * g.out_channels * positions];
    if let Some(e) = epilogue {
        for (i, plane) in y.chunks_exact_mut(positions.max(1)).enumerate() {
            e.apply(i % g.out_channels.max(1), plane, i * positions);
        }
    }
    Some(y)
}

pub(super) fn check_epilogue(g: &Geometry, epilogue: &Option<Epilogue>) {
    if let Some(e) = epilogue {
        assert!(e.scale.len() == g.out_channels && e.shift.len() == g.out_channels);
        let outputs = g.batch * g.out_channels * g.positions();
        assert!(
            e.residual.is_none_or(|r| r.len() == outputs),
            "conv residual size"
        );
    }
}

fn forward_with(
    x: &[f32],
    w: &[f32],
    g: &Geometry,
    epilogue: Option<Epilogue>,
    cuts: Im2col,
) -> Vec<f32> {
    check_input(g, x);
    check_weight(g, w);
    check_epilogue(g, &epilogue);
    let positions = g.positions();
    let k = g.patch_len();
    let source = Source::new(x, g);
    // SAFETY: the tasks write every output before the function returns: the plan's chunks
    // cover each column once, the groups each output channel, and a chunk's first block of
    // products overwrites what later blocks add to; `forward_and_gradients_match_the_definitions`
    // sees a NaN wherever one is missed.
    let mut y = unsafe { unwritten(g.batch * g.out_channels * positions) };
    let out = Shared::new(&mut y);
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
    tasks.into_par_iter().for_each_init(
        || (Vec::new(), Vec::new()),
        |(col, scratch): &mut (Vec<f32>, Vec<f32>), (chunk, group)| {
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
                    // SAFETY: `dst` is checked to hold the chunk's columns of `y` for the
                    // group's output channels, and those belong to this task alone (the plan
                    // covers each output once, the groups split the channels), so no other
                    // thread touches them.
                    unsafe { matmul_raw(dims, dst, positions, first > 0, lhs, rhs) };
                }
            }
            if !multi {
                if let Some(e) = &epilogue {
                    for o in group.clone() {
                        let at = start + o * positions;
                        // SAFETY: the task's own columns of `y`, as for the product above.
                        let row = unsafe { out.slice_mut(at, columns) };
                        e.apply(o, row, at);
                    }
                }
            } else {
                for (i, image) in (chunk.image..chunk.image + chunk.images).enumerate() {
                    for (r, o) in group.clone().enumerate() {
                        let src = &scratch[r * columns + i * positions..][..positions];
                        let start = (image * g.out_channels + o) * positions;
                        // SAFETY: image `image`'s plane `o` of `y` belongs to this task alone
                        // (the plan covers each output once, the groups split the channels).
                        let dst = unsafe { out.slice_mut(start, positions) };
                        write_mapped(epilogue.as_ref(), o, src, dst, start);
                    }
                }
            }
        },
    );
    y
}

/// The gradient of the loss with respect to `x`, from `dy` (the output's gradient).
pub fn input_grad(dy: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    tune::choose(Pass::InputGrad, g, |plan| input_grad_by(plan, dy, w, g))
}

/// [`input_grad`] by a given plan (one that [`Plan::fits`] the pass and shape).
pub fn input_grad_by(plan: Plan, dy: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    match plan {
        Plan::Im2col(cuts) => input_grad_with(dy, w, g, cuts),
        Plan::Winograd(tiling) => winograd::input_grad(dy, w, g, tiling),
        // Dot products and direct convolutions compute the forward pass only (`Plan::fits`
        // says so).
        Plan::Dots(_) | Plan::Direct(_) => input_grad_with(
            dy,
            w,
            g,
            Im2col::default_for(Pass::InputGrad, g, Machine::current()),
        ),
    }
}

fn input_grad_with(dy: &[f32], w: &[f32], g: &Geometry, cuts: Im2col) -> Vec<f32> {
    check_output(g, dy);
    check_weight(g, w);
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

/// The gradient of the loss with respect to `w`: `[out_channels, channels, kh, kw]`.
pub fn weight_grad(x: &[f32], dy: &[f32], g: &Geometry) -> Vec<f32> {
    tune::choose(Pass::WeightGrad, g, |plan| weight_grad_by(plan, x, dy, g))
}

/// [`weight_grad`] by a given plan. Dot products and direct convolutions compute no weight
/// gradient ([`Plan::fits`] says so, and the tuner offers neither), so those plans run
/// im2col's default cut.
pub fn weight_grad_by(plan: Plan, x: &[f32], dy: &[f32], g: &Geometry) -> Vec<f32> {
    let cuts = match plan {
        Plan::Im2col(cuts) => cuts,
        Plan::Winograd(tiling) => return winograd::weight_grad(x, dy, g, tiling),
        Plan::Dots(_) | Plan::Direct(_) => {
            Im2col::default_for(Pass::WeightGrad, g, Machine::current())
        }
    };
    weight_grad_with(x, dy, g, cuts)
}

fn weight_grad_with(x: &[f32], dy: &[f32], g: &Geometry, cuts: Im2col) -> Vec<f32> {
    check_input(g, x);
    check_output(g, dy);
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

/// The element-wise sum of `partials` (each `len` long), added first to last so that the
/// result does not depend on which thread made which.
pub(super) fn sum_in_order(partials: Vec<Vec<f32>>, len: usize) -> Vec<f32> {
    let mut partials = partials.into_iter();
    let mut sum = partials.next().unwrap_or_else(|| vec![0.0; len]);
    for p in partials {
        sum.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
    }
    sum
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// The definitions, one term at a time: `y`, and the gradients of `⟨y, dy⟩`.
    pub(in crate::kernels) fn reference(
        x: &[f32],
        w: &[f32],
        dy: &[f32],
        g: &Geometry,
    ) -> [Vec<f32>; 3] {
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

    pub(in crate::kernels) fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let v = (i as u32)
                    .wrapping_mul(2654435761)
                    .wrapping_add(seed.wrapping_mul(40503));
                ((v >> 8) % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    pub(in crate::kernels) fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: length");
        let scale = b.iter().map(|v| v.abs()).fold(0.0f32, f32::max).max(1.0);
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-4 * scale, "{what}[{i}]: {x} vs {y}");
        }
    }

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

    /// Batch-norm parameters and a residual for a geometry, to hold the epilogues against.
    pub(in crate::kernels) struct Maps {
        scale: Vec<f32>,
        shift: Vec<f32>,
        residual: Vec<f32>,
    }

    impl Maps {
        pub(in crate::kernels) fn new(g: &Geometry) -> Self {
            Self {
                scale: values(g.out_channels, 4),
                shift: values(g.out_channels, 5),
                residual: values(g.batch * g.out_channels * g.positions(), 6),
            }
        }

        /// No epilogue, a batch norm, one with a ReLU, and one with a residual and a ReLU,
        /// each with `y` mapped through it by the definition.
        pub(in crate::kernels) fn cases(
            &self,
            g: &Geometry,
            y: &[f32],
        ) -> Vec<(Option<Epilogue<'_>>, Vec<f32>)> {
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
    pub(in crate::kernels) fn forward_matches_the_definition<C: Copy + std::fmt::Debug>(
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
                        let got = forward_with(&x, &w, &g, e, cuts);
                        close(&got, &expected, &format!("y with {e:?}, {g:?}, {cuts:?}"));
                    }
                }
                let what = format!("{g:?}, {cuts:?}");
                close(
                    &input_grad_with(&dy, &w, &g, cuts),
                    &dx,
                    &format!("dx {what}"),
                );
                close(
                    &weight_grad_with(&x, &dy, &g, cuts),
                    &dw,
                    &format!("dw {what}"),
                );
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
