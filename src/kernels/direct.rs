//! Forward convolutions straight from the input, with no im2col matrix: an implicit matrix
//! product whose right-hand rows are read from the input where they lie.
//!
//! The input is copied once into phase planes: for a stride `s`, plane `(a, b)` of a channel
//! holds the zero-padded input's rows `a, a + s, …` and columns `b, b + s, …`, and is
//! `width = out_width + (kernel - 1) / s` columns wide. Output `(y, x)` is then numbered
//! `y · width + x`, over rows as wide as the planes, and kernel tap `(i, j)` reads plane
//! `(i mod s, j mod s)` at that number plus `(i / s) · width + j / s`: for every tap, 16
//! neighbouring outputs read 16 neighbouring floats, one vector load. The `width - out_width`
//! extra columns of each row are computed and dropped (3–12 % of the work at 56² to 14², a
//! fifth at 7²).
//!
//! A register tile is `rows` output channels × `vectors` vectors of 16 positions; each weight
//! element is broadcast to the vectors. Through im2col, a 3×3 layer of one 56² image writes
//! and packs a 7 MB matrix, three times L2; the planes here are the size of the input.

use std::ops::Range;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::conv::{
    Epilogue, Geometry, Shared, check_epilogue, check_input, check_weight, empty_product,
    even_split, grow, unwritten, valid_range, write_mapped,
};
#[cfg(target_arch = "x86_64")]
use super::lanes::{Avx2, Avx512};
use super::lanes::{Isa, LANES, Lanes, Portable};
use super::machine::Machine;

/// How the work is cut: register tiles of `rows` output channels × `vectors` vectors of
/// positions, and `channels` input channels multiplied per pass over an image's outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Direct {
    pub rows: usize,
    pub vectors: usize,
    pub channels: usize,
}

/// The register tiles (rows × vectors) of AVX-512 (and the baseline), each 24 accumulators;
/// the fewer the vectors, the less a small map's last tile computes past its end.
const WIDE_TILES: [(usize, usize); 3] = [(12, 2), (8, 3), (6, 4)];

/// AVX2's: 6 accumulators (12 of its 16 registers), with a vector of inputs and a broadcast
/// weight beside them. 3 × 2 and 2 × 3 need one and three registers more, and their spilled
/// sums made them the slower in every shape the tuner timed on a Zen 3 (docs/performance.md).
const NARROW_TILES: [(usize, usize); 1] = [(6, 1)];

/// The register tiles that suit this CPU's registers, for the tuner to offer.
pub fn tiles() -> &'static [(usize, usize)] {
    if Isa::best().holds_wide_tiles() {
        &WIDE_TILES
    } else {
        &NARROW_TILES
    }
}

impl Direct {
    /// 8 × 3 tiles over all the input channels at once, which won most of the tuner's
    /// timings of ResNet-18's strided layers at batch 1 and 32.
    pub fn default_for(g: &Geometry) -> Self {
        Self {
            rows: 8,
            vectors: 3,
            channels: g.channels.max(1),
        }
    }

    /// Whether it is one of the tiles, of any CPU's: each runs on every CPU, the slower where
    /// its sums do not fit the registers.
    pub fn fits(&self) -> bool {
        let tile = (self.rows, self.vectors);
        (WIDE_TILES.contains(&tile) || NARROW_TILES.contains(&tile)) && self.channels >= 1
    }
}

/// Whether the default plan for `g`'s forward pass is a direct convolution: a strided kernel
/// that is not a patchify (k×k stride k) projection, on a CPU with AVX-512. Measured with
/// `cargo bench --bench conv` and the tuner on an AVX-512 Xeon, the direct plan beat im2col's
/// default 1.2–4× on conv1 and the 1×1 and 3×3 stride-2 layers at batch 1 and 32; elsewhere
/// the tuner decides.
pub fn by_default(g: &Geometry) -> bool {
    g.stride.iter().any(|&s| s > 1) && g.kernel != g.stride && Isa::best() == Isa::Avx512
}

/// Input channels a block, in near-equal blocks, such that what a tile of `vectors` vectors
/// reads of a block fits in `bytes`: for each channel, `kernel[0] · min(stride, kernel[1])`
/// plane rows of `16 · vectors + (kernel[1] - 1) / stride` floats.
pub fn block_channels(g: &Geometry, vectors: usize, bytes: usize) -> usize {
    let [kh, kw] = g.kernel;
    let sw = g.stride[1];
    let per_channel = 4 * kh * sw.min(kw) * (LANES * vectors + (kw - 1) / sw);
    let most = (bytes / per_channel.max(1)).clamp(1, g.channels.max(1));
    g.channels.div_ceil(g.channels.div_ceil(most)).max(1)
}

/// Where the phase planes put each output and each kernel tap.
struct Layout {
    /// Each used phase `(a, b)`, in the order its planes are stored.
    phases: Vec<(usize, usize)>,
    /// Plane rows and columns.
    height: usize,
    width: usize,
    /// For each im2col row (input channel, kernel row, kernel column): where its tap reads
    /// within an image's planes, for output 0.
    rows: Vec<usize>,
    /// Outputs computed per image: `out_height` rows of `width`.
    wide: usize,
    /// The farthest a tap reads past its output's number.
    reach: usize,
    /// The largest of `rows`.
    farthest: usize,
}

impl Layout {
    fn new(g: &Geometry) -> Self {
        let [kh, kw] = g.kernel;
        let [sh, sw] = g.stride;
        let (height, width) = (
            g.out_height() + (kh - 1) / sh,
            g.out_width() + (kw - 1) / sw,
        );
        let plane = height * width;
        let mut phases = Vec::new();
        for (i, j) in (0..kh).flat_map(|i| (0..kw).map(move |j| (i, j))) {
            if !phases.contains(&(i % sh, j % sw)) {
                phases.push((i % sh, j % sw));
            }
        }
        let phase = |i: usize, j: usize| phases.iter().position(|&p| p == (i % sh, j % sw));
        let mut rows = Vec::with_capacity(g.patch_len());
        for c in 0..g.channels {
            for (i, j) in (0..kh).flat_map(|i| (0..kw).map(move |j| (i, j))) {
                let p = phase(i, j).expect("every tap's phase is listed");
                rows.push((c * phases.len() + p) * plane + (i / sh) * width + j / sw);
            }
        }
        Self {
            height,
            width,
            farthest: rows.iter().copied().max().unwrap_or(0),
            rows,
            wide: g.out_height() * width,
            reach: (kh - 1) / sh * width + (kw - 1) / sw,
            phases,
        }
    }

    fn plane_len(&self) -> usize {
        self.height * self.width
    }

    fn image_len(&self, g: &Geometry) -> usize {
        g.channels * self.phases.len() * self.plane_len()
    }

    /// Fills `planes` with the phase planes of `images`, one image after another; what follows
    /// them (the reads of the last tiles past the end) is left as it is.
    fn fill(&self, x: &[f32], g: &Geometry, images: Range<usize>, planes: &mut [f32]) {
        let [sh, sw] = g.stride;
        let [ph, pw] = g.padding;
        let plane_len = self.plane_len();
        let per_channel = self.phases.len();
        let first = images.start * g.channels;
        planes[..images.len() * self.image_len(g)]
            .par_chunks_mut(plane_len)
            .enumerate()
            .for_each(|(n, plane)| {
                let (a, b) = self.phases[n % per_channel];
                let channel = first + n / per_channel;
                let input = &x[channel * g.height * g.width..][..g.height * g.width];
                let rows = valid_range(self.height, sh, a, ph, g.height);
                let columns = valid_range(self.width, sw, b, pw, g.width);
                // Zeros where the plane lies in the padding, the input's samples elsewhere.
                plane[..rows.start * self.width].fill(0.0);
                plane[rows.end * self.width..].fill(0.0);
                for r in rows {
                    let line = &mut plane[r * self.width..][..self.width];
                    line[..columns.start].fill(0.0);
                    line[columns.end..].fill(0.0);
                    if columns.is_empty() {
                        continue;
                    }
                    let source = &input[(r * sh + a - ph) * g.width..][..g.width];
                    let source = &source[columns.start * sw + b - pw..];
                    let line = &mut line[columns.clone()];
                    if sw == 1 {
                        line.copy_from_slice(&source[..line.len()]);
                    } else {
                        let samples = source.iter().step_by(sw);
                        line.iter_mut().zip(samples).for_each(|(d, s)| *d = *s);
                    }
                }
            });
    }
}

/// `y = conv(x, w)`, then `epilogue`, from phase planes: `[batch, out_channels, out_h, out_w]`.
pub fn forward(
    x: &[f32],
    w: &[f32],
    g: &Geometry,
    epilogue: Option<Epilogue>,
    cut: Direct,
) -> Vec<f32> {
    check_input(g, x);
    check_weight(g, w);
    check_epilogue(g, &epilogue);
    assert!(cut.fits(), "{cut:?} is not a direct-convolution tile");
    if let Some(y) = empty_product(g, &epilogue) {
        return y;
    }
    let layout = Layout::new(g);
    let image_len = layout.image_len(g);
    let step = LANES * cut.vectors;
    let tiles = layout.wide.div_ceil(step);
    let slack = tiles * step - layout.wide + layout.reach;
    let threads = rayon::current_num_threads();
    let l2_floats = Machine::current().l2_bytes / 8;
    // Images whose planes are built together, then shared by the tasks that multiply them:
    // a few per thread, within 64 MB.
    let per_fill = (4 * threads)
        .min((64 << 20) / (4 * image_len).max(1))
        .clamp(1, g.batch);
    // Tasks an image: ranges of its tiles of positions where it has enough of them (each
    // range then multiplies every weight row), else bands of output channels too.
    let parts = (4 * threads).div_ceil(per_fill);
    let spans = parts.min(tiles);
    let bands = parts.div_ceil(spans).min(g.out_channels);
    let band_rows = g.out_channels.div_ceil(bands);
    // Taken, not borrowed: a thread waiting on the tasks below may run another call's.
    let mut planes = PLANES.take();
    grow(&mut planes, per_fill * image_len + slack);
    // SAFETY: every output is written before the function returns: the tasks cover each
    // image's output channels and tiles once, and a tile's last block writes each of its
    // positions that exist (the earlier blocks' sums are kept in the task's scratch);
    // `direct_convolutions_match_the_definition` sees a NaN wherever one is missed.
    let mut y = unsafe { unwritten(g.batch * g.out_channels * g.positions()) };
    let out = Shared::new(&mut y);
    for first in (0..g.batch).step_by(per_fill) {
        let images = first..(first + per_fill).min(g.batch);
        layout.fill(x, g, images.clone(), &mut planes);
        let planes = &planes[..];
        let tasks: Vec<Task> = images
            .flat_map(|image| {
                let layout = &layout;
                let epilogue = epilogue.as_ref();
                (0..g.out_channels).step_by(band_rows).flat_map(move |o| {
                    even_split(tiles, spans).map(move |tiles| Task {
                        planes: &planes[(image - first) * image_len..],
                        w,
                        g,
                        layout,
                        cut,
                        image,
                        outputs: o..(o + band_rows).min(g.out_channels),
                        tiles,
                        epilogue,
                        l2_floats,
                    })
                })
            })
            .collect();
        tasks
            .par_iter()
            .for_each_init(Scratch::default, |scratch, task| task.run(out, scratch));
    }
    PLANES.set(planes);
    y
}

thread_local! {
    /// The calling thread's phase planes, kept from call to call: the fill writes every
    /// element that a kept output reads, so the buffer needs no zeroing (zeroing, of the
    /// planes and the output, took 4–6 % of conv1's and layer 1's time at batch 1).
    static PLANES: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// One image's outputs for a band of output channels and a range of its tiles of positions.
struct Task<'a> {
    /// The image's planes, and the rest of the buffer after them.
    planes: &'a [f32],
    w: &'a [f32],
    g: &'a Geometry,
    layout: &'a Layout,
    cut: Direct,
    image: usize,
    outputs: Range<usize>,
    /// Tile `t` holds the positions `t · 16 · vectors` on, numbered over the planes' width.
    tiles: Range<usize>,
    epilogue: Option<&'a Epilogue<'a>>,
    /// Half of L2, in floats.
    l2_floats: usize,
}

impl Task<'_> {
    /// Writes the task's outputs into `y`, which no other task writes those elements of.
    fn run(&self, y: Shared, scratch: &mut Scratch) {
        self.run_on(Isa::best(), y, scratch)
    }

    /// [`Task::run`] on `isa`'s kernels, which the CPU has.
    fn run_on(&self, isa: Isa, y: Shared, scratch: &mut Scratch) {
        match isa {
            // SAFETY: `Isa::best` and `Isa::available` name only what the CPU has; the
            // function is the portable driver over that ISA's kernels
            // (`the_portable_kernels_match_the_cpus_own` runs each).
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { self.run_avx512(y, scratch) },
            // SAFETY: as for AVX-512.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.run_avx2(y, scratch) },
            _ => self.run_by::<Portable>(y, scratch),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn run_avx512(&self, y: Shared, scratch: &mut Scratch) {
        self.run_by::<Avx512>(y, scratch)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn run_avx2(&self, y: Shared, scratch: &mut Scratch) {
        self.run_by::<Avx2>(y, scratch)
    }

    /// Block by block of input channels and group by group of weight rows (sized to stay in
    /// L2), tile by tile of positions: each tile's inputs (in L1) multiplied by every row tile
    /// of the group in turn.
    #[inline(always)]
    fn run_by<L: Lanes>(&self, y: Shared, scratch: &mut Scratch) {
        let taps = self.g.kernel[0] * self.g.kernel[1];
        let step = LANES * self.cut.vectors;
        let blocks = self.g.channels.div_ceil(self.cut.channels);
        let span = self.tiles.len() * step;
        if blocks > 1 {
            scratch.clear();
            scratch.resize(self.outputs.len() * span, 0.0);
        }
        for block in 0..blocks {
            let channels =
                block * self.cut.channels..((block + 1) * self.cut.channels).min(self.g.channels);
            let pass = Block {
                k: channels.start * taps..channels.end * taps,
                last: block + 1 == blocks,
                blocks,
                span,
            };
            // Weight rows whose block stays in L2 while the tiles go past them.
            let per_group = (self.l2_floats / pass.k.len().max(1))
                .max(self.cut.rows)
                .next_multiple_of(self.cut.rows);
            for group in self.outputs.clone().step_by(per_group) {
                let group = group..(group + per_group).min(self.outputs.end);
                self.group::<L>(group, &pass, y, scratch);
            }
        }
    }

    /// The tiles of output channels `group` along the task's positions, over the block's input
    /// channels.
    #[inline(always)]
    fn group<L: Lanes>(&self, group: Range<usize>, pass: &Block, y: Shared, scratch: &mut Scratch) {
        let step = LANES * self.cut.vectors;
        for tile in self.tiles.clone() {
            let q = tile * step;
            let planes = &self.planes[q..];
            assert!(
                self.layout.farthest + step <= planes.len(),
                "the planes end before a tile's reads"
            );
            let mut o = group.start;
            while o < group.end {
                let left = group.end - o;
                let rows = match left {
                    _ if left >= self.cut.rows => self.cut.rows,
                    4.. => 4,
                    2.. => 2,
                    _ => 1,
                };
                let at = Tile { o, q, planes };
                match (rows, self.cut.vectors) {
                    (12, 2) => self.tile::<L, 12, 2>(at, pass, y, scratch),
                    (8, 3) => self.tile::<L, 8, 3>(at, pass, y, scratch),
                    (6, 4) => self.tile::<L, 6, 4>(at, pass, y, scratch),
                    (6, 1) => self.tile::<L, 6, 1>(at, pass, y, scratch),
                    (4, 1) => self.tile::<L, 4, 1>(at, pass, y, scratch),
                    (4, 2) => self.tile::<L, 4, 2>(at, pass, y, scratch),
                    (4, 3) => self.tile::<L, 4, 3>(at, pass, y, scratch),
                    (4, _) => self.tile::<L, 4, 4>(at, pass, y, scratch),
                    (2, 1) => self.tile::<L, 2, 1>(at, pass, y, scratch),
                    (2, 2) => self.tile::<L, 2, 2>(at, pass, y, scratch),
                    (2, 3) => self.tile::<L, 2, 3>(at, pass, y, scratch),
                    (2, _) => self.tile::<L, 2, 4>(at, pass, y, scratch),
                    (_, 1) => self.tile::<L, 1, 1>(at, pass, y, scratch),
                    (_, 2) => self.tile::<L, 1, 2>(at, pass, y, scratch),
                    (_, 3) => self.tile::<L, 1, 3>(at, pass, y, scratch),
                    (_, _) => self.tile::<L, 1, 4>(at, pass, y, scratch),
                }
                o += rows;
            }
        }
    }

    /// The `R × V` tile of output channels from `at.o` and positions from `at.q`, over the
    /// block's input channels.
    #[inline(always)]
    fn tile<L: Lanes, const R: usize, const V: usize>(
        &self,
        at: Tile,
        pass: &Block,
        y: Shared,
        sums: &mut [f32],
    ) {
        let patch = self.g.patch_len();
        let w: [&[f32]; R] = std::array::from_fn(|r| &self.w[(at.o + r) * patch..][pass.k.clone()]);
        let rows = &self.layout.rows[pass.k.clone()];
        // SAFETY: every row offset is at most `farthest`, and `run_by` checked that the
        // planes hold `farthest + 16 · V` floats from `at.q` on.
        let mut values = unsafe { L::gathers::<R, V>(w, at.planes, rows) };
        for (r, values) in values.iter_mut().enumerate() {
            self.emit(at.o + r, at.q, values.as_flattened_mut(), pass, y, sums);
        }
    }

    /// Adds one row of a tile's sums to those of the earlier blocks, or, in the last block,
    /// writes the outputs of it that exist (mapped by the epilogue). Inlined into the drivers,
    /// so that its loops are compiled for the CPU's vectors too.
    #[inline(always)]
    fn emit(
        &self,
        o: usize,
        q: usize,
        values: &mut [f32],
        pass: &Block,
        y: Shared,
        sums: &mut [f32],
    ) {
        let step = values.len();
        if pass.blocks > 1 {
            let at = (o - self.outputs.start) * pass.span + q - self.tiles.start * step;
            let earlier = &mut sums[at..][..step];
            if !pass.last {
                earlier.iter_mut().zip(&*values).for_each(|(s, v)| *s += v);
                return;
            }
            values.iter_mut().zip(&*earlier).for_each(|(v, s)| *v += s);
        }
        let (width, out_width) = (self.layout.width, self.g.out_width());
        let plane = (self.image * self.g.out_channels + o) * self.g.positions();
        let end = (q + step).min(self.layout.wide);
        for row in q / width..end.div_ceil(width) {
            let from = q.max(row * width);
            let to = end.min(row * width + out_width);
            if from >= to {
                continue;
            }
            let at = plane + row * out_width + from - row * width;
            // SAFETY: output channel `o`'s positions of tile `q / step` of this image belong
            // to this task alone: the tasks split the images, the output channels and the
            // tiles (`direct_convolutions_match_the_definition` runs several of each).
            let dst = unsafe { y.slice_mut(at, to - from) };
            write_mapped(self.epilogue, o, &values[from - q..to - q], dst, at);
        }
    }
}

/// A tile's first output channel and first position, and the planes from its inputs on.
#[derive(Clone, Copy)]
struct Tile<'a> {
    o: usize,
    q: usize,
    planes: &'a [f32],
}

/// A task's partial sums of all but the last block of input channels.
type Scratch = Vec<f32>;

/// One block of input channels: its im2col rows `k`, whether it is the last, and how many
/// positions of partial sums a task keeps for each output channel.
struct Block {
    k: Range<usize>,
    last: bool,
    blocks: usize,
    span: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv::tests::{close, forward_matches_the_definition, values};

    fn g(
        batch: usize,
        channels: usize,
        size: [usize; 2],
        out: usize,
        [k, s, p]: [usize; 3],
    ) -> Geometry {
        Geometry {
            height: size[0],
            width: size[1],
            ..Geometry::square(batch, channels, 1, out, [k, s, p])
        }
    }

    /// 3×3 stride 1 and 2 with padding, a 7×7 stride-2 stem, a 1×1 stride-2 shortcut, a k×k
    /// stride-k projection, non-square maps, a kernel wider than the padded map, output
    /// channels that leave tiles of every smaller size, and nothing to multiply.
    fn geometries() -> Vec<Geometry> {
        vec![
            g(2, 5, [9, 9], 29, [3, 1, 1]),
            g(1, 4, [11, 8], 13, [3, 2, 1]),
            g(3, 3, [13, 11], 7, [7, 2, 3]),
            g(2, 6, [10, 10], 11, [1, 2, 0]),
            g(1, 3, [14, 14], 9, [7, 7, 0]),
            g(1, 7, [3, 5], 15, [3, 1, 1]),
            g(2, 2, [4, 4], 3, [5, 1, 1]),
            g(5, 9, [6, 6], 27, [3, 1, 1]),
            g(0, 4, [7, 7], 5, [3, 1, 1]),
            g(2, 0, [7, 7], 5, [3, 1, 1]),
        ]
    }

    /// Every CPU's tiles: each must give the right sums on this one.
    fn every_tile() -> impl Iterator<Item = (usize, usize)> {
        WIDE_TILES.into_iter().chain(NARROW_TILES)
    }

    #[test]
    fn direct_convolutions_match_the_definition() {
        // The images, output channels and tiles are cut into tasks by the thread count: one
        // thread's cut (several images a fill, one task an image) and three's (tasks of a few
        // tiles and a band of output channels).
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(match_the_definition);
        }
    }

    fn match_the_definition() {
        for g in geometries() {
            // One block of input channels, two or more, and one channel a block.
            let blocks = [g.channels.max(1), g.channels.div_ceil(2).max(1), 1];
            let cuts = every_tile().flat_map(|(rows, vectors)| {
                blocks.map(|channels| Direct {
                    rows,
                    vectors,
                    channels,
                })
            });
            forward_matches_the_definition(&g, 31, cuts, |x, w, e, cut| forward(x, w, &g, e, cut));
        }
    }

    #[test]
    fn planes_left_by_earlier_calls_reach_no_kept_output() {
        // The planes buffer is reused without zeroing: what an earlier call left in it (NaNs
        // here) may reach only the outputs that are computed and dropped.
        for g in geometries() {
            let cuts = every_tile().map(|(rows, vectors)| Direct {
                rows,
                vectors,
                channels: g.channels.div_ceil(2).max(1),
            });
            forward_matches_the_definition(&g, 37, cuts, |x, w, e, cut| {
                PLANES.set(vec![f32::NAN; 1 << 20]);
                forward(x, w, &g, e, cut)
            });
        }
    }

    #[test]
    fn the_portable_kernels_match_the_cpus_own() {
        let g = g(1, 5, [9, 9], 29, [3, 1, 1]);
        let x = values(g.input_len(), 33);
        let w = values(g.out_channels * g.patch_len(), 34);
        let layout = Layout::new(&g);
        for (rows, vectors) in every_tile() {
            let cut = Direct {
                rows,
                vectors,
                channels: 2,
            };
            let slack = layout.wide.next_multiple_of(LANES * vectors) + layout.reach;
            let mut planes = vec![0.0; layout.image_len(&g) + slack];
            layout.fill(&x, &g, 0..1, &mut planes);
            let task = Task {
                planes: &planes,
                w: &w,
                g: &g,
                layout: &layout,
                cut,
                image: 0,
                outputs: 0..g.out_channels,
                tiles: 0..layout.wide.div_ceil(LANES * vectors),
                epilogue: None,
                l2_floats: 64,
            };
            let mut portable = vec![0.0; g.out_channels * g.positions()];
            task.run_by::<Portable>(Shared::new(&mut portable), &mut Scratch::default());
            for isa in Isa::available() {
                let mut fast = vec![0.0; portable.len()];
                task.run_on(isa, Shared::new(&mut fast), &mut Scratch::default());
                close(&portable, &fast, &format!("{isa:?} {cut:?}"));
            }
        }
    }
}
