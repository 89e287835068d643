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
//!
//! Or the vectors run along output channels ([`Along::Channels`], as MLAS's and oneDNN's
//! NCHWc kernels do): a tile is `rows` positions × `vectors` vectors of 16 output channels,
//! each position's input broadcast to the vectors, from the same planes. Only the outputs that
//! exist are computed, which suits the small deep maps. The weight is read packed 16 output
//! channels to a vector ([`Packed`]), which a caller that keeps a weight's
//! [`Packs`] from call to call (inference's, whose weights do not change)
//! packs once, as ONNX Runtime reorders its weights once, when a session is made.

use std::ops::Range;
use std::sync::Arc;

use rayon::prelude::*;

use super::chunking::even_split;
use super::geometry::{Geometry, valid_range};
use super::isa::{Isa, Kernel, Registers};
use super::lanes::{LANES, Lanes};
use super::machine::Machine;
use super::output::{
    Epilogue, Shared, check_epilogue, empty_product, grow, write_mapped, written_by,
};
#[cfg(doc)]
use super::packing::Packs;
use super::packing::{Packed, Weight};
use super::plan::{Along, Direct, Pass};

/// The register tiles (rows × vectors) of AVX-512 (and the baseline), each 24 accumulators;
/// the fewer the vectors, the less a small map's last tile computes past its end.
const WIDE_TILES: [(usize, usize); 3] = [(12, 2), (8, 3), (6, 4)];

/// AVX2's: 6 accumulators (12 of its 16 registers), with a vector of inputs and a broadcast
/// weight beside them. 3 × 2 and 2 × 3 need one and three registers more, and spill their
/// sums (docs/performance.md, "Vector instructions").
const NARROW_TILES: [(usize, usize); 1] = [(6, 1)];

/// Tiles one row shorter than a cut's, for the positions along output channels to be spread
/// evenly over tiles that each keep the adders busy.
const SHORTER_TILES: [(usize, usize); 1] = [(5, 1)];

/// The register tiles that suit `registers`, for the tuner to offer.
pub fn tiles(registers: Registers) -> &'static [(usize, usize)] {
    match registers {
        Registers::Wide => &WIDE_TILES,
        Registers::Narrow => &NARROW_TILES,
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
            along: Along::Positions,
        }
    }

    /// Whether it can run `pass`: a forward pass by one of the tiles, of any CPU's (each runs
    /// on every CPU, the slower where its sums do not fit the registers).
    pub fn fits(&self, pass: Pass) -> bool {
        let tile = (self.rows, self.vectors);
        let tile_ok = WIDE_TILES.contains(&tile) || NARROW_TILES.contains(&tile);
        pass == Pass::Forward && tile_ok && self.channels >= 1
    }

    /// Whether the default plan for `g`'s pass is a direct convolution: the forward pass of a
    /// strided kernel that is not a patchify (k×k stride k) projection, on a CPU with AVX-512,
    /// where im2col would gather its matrix sample by sample; elsewhere the tuner decides.
    pub fn is_default(pass: Pass, g: &Geometry, isa: Isa) -> bool {
        let strided = g.stride.iter().any(|&s| s > 1) && !g.is_patchify();
        pass == Pass::Forward && strided && isa.is_avx512()
    }

    /// The cuts offered the tuner for a forward pass: each of the CPU's register tiles, with
    /// blocks of input channels whose reads for a tile fill half of L1, and with them all in
    /// one block; along output channels, with blocks whose packed weight fills a quarter of L2,
    /// and all in one, except for a k×k stride-k projection: its packed weight (up to 51 MB)
    /// comes from memory at each call in the network but stays in L3 while the tuner times it,
    /// which would make it look faster than the dot products that run it faster in the
    /// network.
    pub fn candidates(
        pass: Pass,
        g: &Geometry,
        machine: &Machine,
        registers: Registers,
    ) -> Vec<Self> {
        if pass != Pass::Forward {
            return Vec::new();
        }
        let along_channels = !g.is_patchify();
        let mut cuts = Vec::new();
        for &(rows, vectors) in tiles(registers) {
            let l1 = block_channels(g, vectors, machine.l1d_bytes / 2);
            let l2 = packed_block_channels(g, vectors, machine.l2_bytes / 4);
            let blocks = [(Along::Positions, l1), (Along::Channels, l2)];
            let blocks = blocks
                .into_iter()
                .filter(|b| along_channels || b.0 != Along::Channels);
            for (along, block) in blocks {
                for channels in [block, g.channels] {
                    cuts.push(Self {
                        rows,
                        vectors,
                        channels,
                        along,
                    });
                }
            }
        }
        cuts
    }
}

/// Input channels a block, in near-equal blocks, such that what a tile of `vectors` vectors
/// reads of a block fits in `bytes`: for each channel, `kernel[0] · min(stride, kernel[1])`
/// plane rows of `16 · vectors + (kernel[1] - 1) / stride` floats.
pub fn block_channels(g: &Geometry, vectors: usize, bytes: usize) -> usize {
    let [kh, kw] = g.kernel;
    let sw = g.stride[1];
    near_equal_blocks(
        g.channels,
        bytes / (4 * kh * sw.min(kw) * (LANES * vectors + (kw - 1) / sw)).max(1),
    )
}

/// Input channels a block, in near-equal blocks, such that the packed weight of a tile along
/// `vectors` vectors of output channels fits in `bytes`: `16 · vectors` floats a tap.
pub fn packed_block_channels(g: &Geometry, vectors: usize, bytes: usize) -> usize {
    let taps = g.kernel[0] * g.kernel[1];
    near_equal_blocks(g.channels, bytes / (4 * taps * LANES * vectors).max(1))
}

/// `channels` in near-equal blocks of at most `most` (at least one).
fn near_equal_blocks(channels: usize, most: usize) -> usize {
    let most = most.clamp(1, channels.max(1));
    channels.div_ceil(channels.div_ceil(most)).max(1)
}

/// Where the phase planes put each output and each kernel tap.
struct Layout {
    /// Each used phase `(a, b)`, in the order its planes are stored.
    phases: Vec<(usize, usize)>,
    /// Plane rows and columns.
    height: usize,
    width: usize,
    /// The output's columns and positions, worked out once: each is a division by the stride,
    /// too dear to repeat per tile and channel.
    out_width: usize,
    positions: usize,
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
            out_width: g.out_width(),
            positions: g.positions(),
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
    weight: Weight,
    g: &Geometry,
    epilogue: Option<Epilogue>,
    cut: Direct,
) -> Vec<f32> {
    let w = weight.values;
    g.check_input(x);
    g.check_weight(w);
    check_epilogue(g, &epilogue);
    assert!(
        cut.fits(Pass::Forward),
        "{cut:?} is not a direct-convolution tile"
    );
    if let Some(y) = empty_product(g, &epilogue) {
        return y;
    }
    let layout = Layout::new(g);
    let image_len = layout.image_len(g);
    let threads = rayon::current_num_threads();
    let l2_floats = Machine::current().l2_bytes / 8;
    // Images whose planes are built together, then shared by the tasks that multiply them:
    // a few per thread, within 64 MB.
    let per_fill = (4 * threads)
        .min((64 << 20) / (4 * image_len).max(1))
        .clamp(1, g.batch);
    let parts = (4 * threads).div_ceil(per_fill);
    let (tiles, spans, band_rows, slack) = match cut.along {
        // Tasks an image: ranges of its tiles of positions where it has enough of them (each
        // range then multiplies every weight row), else bands of output channels too. The
        // last tiles read past the planes' end.
        Along::Positions => {
            let step = LANES * cut.vectors;
            let tiles = layout.wide.div_ceil(step);
            let spans = parts.min(tiles);
            let bands = parts.div_ceil(spans).min(g.out_channels);
            let slack = tiles * step - layout.wide + layout.reach;
            (tiles, spans, g.out_channels.div_ceil(bands), slack)
        }
        // Bands of output channels, whole blocks of them, each over all of an image's
        // positions: each task then reads its band's packed weight once an image.
        Along::Channels => {
            let block = LANES * cut.vectors;
            let bands = parts.min(g.out_channels.div_ceil(block));
            let band_rows = g.out_channels.div_ceil(bands).next_multiple_of(block);
            (g.positions().div_ceil(cut.rows), 1, band_rows, 0)
        }
    };
    // The weight packed, where the tiles run along output channels: kept with the weight
    // where the caller keeps it, else packed for this call.
    let packed = (cut.along == Along::Channels).then(|| match weight.kept {
        Some(packs) => packs().along_channels(w, g, cut.vectors),
        None => Arc::new(Packed::new(w, g, cut.vectors)),
    });
    let packed = packed.as_deref();
    // Taken, not borrowed: a thread waiting on the tasks below may run another call's.
    let mut planes = PLANES.take();
    grow(&mut planes, per_fill * image_len + slack);
    let isa = Isa::best();
    let fill = |out: Shared| {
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
                            packed,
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
                .for_each_init(Scratch::default, |scratch, task| {
                    task.run(isa, out, scratch)
                });
        }
    };
    // SAFETY: every output is written: the tasks cover each image's output channels and
    // tiles once, and a tile's last block writes each of its positions that exist (the earlier
    // blocks' sums are kept in the task's scratch); `direct_convolutions_match_the_definition`
    // sees a NaN wherever one is missed.
    let y = unsafe { written_by(g.output_len(), fill) };
    PLANES.set(planes);
    y
}

thread_local! {
    /// The calling thread's phase planes, kept from call to call: the fill writes every
    /// element that a kept output reads, so the buffer needs no zeroing, which would be a pass
    /// over megabytes on every call.
    static PLANES: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// One image's outputs for a band of output channels and a range of its tiles of positions
/// (along output channels, all of them).
struct Task<'a> {
    /// The image's planes, and the rest of the buffer after them.
    planes: &'a [f32],
    w: &'a [f32],
    /// The weight packed for tiles along output channels (and only for them).
    packed: Option<&'a Packed>,
    g: &'a Geometry,
    layout: &'a Layout,
    cut: Direct,
    image: usize,
    outputs: Range<usize>,
    /// Tile `t` holds the positions `t · 16 · vectors` on, numbered over the planes' width
    /// (along output channels, all of the image's).
    tiles: Range<usize>,
    epilogue: Option<&'a Epilogue<'a>>,
    /// Half of L2, in floats.
    l2_floats: usize,
}

impl Task<'_> {
    /// Writes the task's outputs into `y`, which no other task writes those elements of, on
    /// `isa`'s kernels.
    fn run(&self, isa: Isa, y: Shared, scratch: &mut Scratch) {
        isa.run(RunTask {
            task: self,
            y,
            scratch,
        })
    }

    /// Block by block of input channels and group by group of weight rows (sized to stay in
    /// L2), tile by tile of positions: each tile's inputs (in L1) multiplied by every row tile
    /// of the group in turn; along output channels, each block of the group's packed weight
    /// multiplied by every tile of positions in turn.
    #[inline(always)]
    fn run_by<L: Lanes>(&self, lanes: L, y: Shared, scratch: &mut Scratch) {
        let taps = self.g.kernel[0] * self.g.kernel[1];
        let blocks = self.g.channels.div_ceil(self.cut.channels);
        // Along output channels the sums are kept for whole blocks of output channels.
        let (span, group_rows, kept_rows) = match self.cut.along {
            Along::Positions => (
                self.tiles.len() * LANES * self.cut.vectors,
                self.cut.rows,
                self.outputs.len(),
            ),
            Along::Channels => {
                let block = LANES * self.cut.vectors;
                let kept_rows = self.outputs.len().next_multiple_of(block);
                (self.layout.positions, block, kept_rows)
            }
        };
        if blocks > 1 {
            scratch.clear();
            scratch.resize(kept_rows * span, 0.0);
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
                .max(group_rows)
                .next_multiple_of(group_rows);
            for group in self.outputs.clone().step_by(per_group) {
                let group = group..(group + per_group).min(self.outputs.end);
                match self.cut.along {
                    Along::Positions => self.group(lanes, group, &pass, y, scratch),
                    Along::Channels => self.group_along_channels(lanes, group, &pass, y, scratch),
                }
            }
        }
    }

    /// The tiles of output channels `group` along the task's positions, over the block's input
    /// channels.
    #[inline(always)]
    fn group<L: Lanes>(
        &self,
        lanes: L,
        group: Range<usize>,
        pass: &Block,
        y: Shared,
        scratch: &mut Scratch,
    ) {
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
                let rows = tile_rows(self.cut.rows, group.end - o);
                let at = Tile {
                    o,
                    q,
                    planes,
                    packed: &[],
                };
                self.dispatch(lanes, rows, at, pass, y, scratch);
                o += rows;
            }
        }
    }

    /// Along output channels: block by block of `16 · vectors` output channels of `group`,
    /// its packed weight multiplied by each tile of the image's positions.
    #[inline(always)]
    fn group_along_channels<L: Lanes>(
        &self,
        lanes: L,
        group: Range<usize>,
        pass: &Block,
        y: Shared,
        scratch: &mut Scratch,
    ) {
        let (positions, out_width) = (self.layout.positions, self.layout.out_width);
        let last = (positions - 1) / out_width * self.layout.width + (positions - 1) % out_width;
        assert!(
            self.layout.farthest + last < self.planes.len(),
            "the planes end before a tile's reads"
        );
        let packed = self
            .packed
            .expect("tiles along output channels read a packed weight");
        // The positions spread evenly over tiles of the cut's rows and one fewer, where that
        // tile exists: 49 positions as 4 tiles of 6 and 5 of 5, not 8 of 6 and one of 1,
        // whose sums, two vectors, each wait on the last multiply-add.
        let (cut_rows, vectors) = (self.cut.rows, self.cut.vectors);
        let tiles = positions.div_ceil(cut_rows);
        let short = tiles * cut_rows - positions;
        let even = SHORTER_TILES.contains(&(cut_rows - 1, vectors)) && short < tiles;
        for o in group.clone().step_by(LANES * vectors) {
            let w = packed.rows(o, pass.k.clone());
            let (mut p, mut tile) = (0, 0);
            while p < positions {
                let rows = match even {
                    true if tile >= tiles - short => cut_rows - 1,
                    true => cut_rows,
                    false => tile_rows(cut_rows, positions - p),
                };
                let at = Tile {
                    o,
                    q: p,
                    planes: self.planes,
                    packed: w,
                };
                self.dispatch(lanes, rows, at, pass, y, scratch);
                (p, tile) = (p + rows, tile + 1);
            }
        }
    }

    /// The tile of `rows` (at most the cut's) and the cut's vectors at `at`.
    #[inline(always)]
    fn dispatch<L: Lanes>(
        &self,
        l: L,
        rows: usize,
        at: Tile,
        pass: &Block,
        y: Shared,
        s: &mut [f32],
    ) {
        match (rows, self.cut.vectors) {
            (12, 2) => self.tile::<L, 12, 2>(l, at, pass, y, s),
            (8, 3) => self.tile::<L, 8, 3>(l, at, pass, y, s),
            (6, 4) => self.tile::<L, 6, 4>(l, at, pass, y, s),
            (6, 1) => self.tile::<L, 6, 1>(l, at, pass, y, s),
            (5, 1) => self.tile::<L, 5, 1>(l, at, pass, y, s),
            (4, 1) => self.tile::<L, 4, 1>(l, at, pass, y, s),
            (4, 2) => self.tile::<L, 4, 2>(l, at, pass, y, s),
            (4, 3) => self.tile::<L, 4, 3>(l, at, pass, y, s),
            (4, _) => self.tile::<L, 4, 4>(l, at, pass, y, s),
            (2, 1) => self.tile::<L, 2, 1>(l, at, pass, y, s),
            (2, 2) => self.tile::<L, 2, 2>(l, at, pass, y, s),
            (2, 3) => self.tile::<L, 2, 3>(l, at, pass, y, s),
            (2, _) => self.tile::<L, 2, 4>(l, at, pass, y, s),
            (_, 1) => self.tile::<L, 1, 1>(l, at, pass, y, s),
            (_, 2) => self.tile::<L, 1, 2>(l, at, pass, y, s),
            (_, 3) => self.tile::<L, 1, 3>(l, at, pass, y, s),
            (_, _) => self.tile::<L, 1, 4>(l, at, pass, y, s),
        }
    }

    /// The `R × V` tile at `at`, over the block's input channels: `R` output channels from
    /// `at.o` × `V` vectors of positions from `at.q` (numbered over the planes' width), or
    /// along output channels `R` positions from `at.q` × `V` vectors of output channels from
    /// `at.o` (their packed weight `at.packed`).
    #[inline(always)]
    fn tile<L: Lanes, const R: usize, const V: usize>(
        &self,
        lanes: L,
        at: Tile,
        pass: &Block,
        y: Shared,
        sums: &mut [f32],
    ) {
        let rows = &self.layout.rows[pass.k.clone()];
        match self.cut.along {
            Along::Positions => {
                let patch = self.g.patch_len();
                let w: [&[f32]; R] =
                    std::array::from_fn(|r| &self.w[(at.o + r) * patch..][pass.k.clone()]);
                // SAFETY: every row offset is at most `farthest`, and `group` checked that the
                // planes hold `farthest + 16 · V` floats from `at.q` on.
                let mut values = unsafe { lanes.gathers::<R, V>(w, at.planes, rows) };
                for (r, values) in values.iter_mut().enumerate() {
                    self.emit(at.o + r, at.q, values.as_flattened_mut(), pass, y, sums);
                }
            }
            Along::Channels => {
                let (out_width, width) = (self.layout.out_width, self.layout.width);
                // Each position's number over the planes' width (one division a tile).
                let mut q = [0; R];
                let (mut row, mut column) = (at.q / out_width, at.q % out_width);
                for q in &mut q {
                    *q = row * width + column;
                    column += 1;
                    if column == out_width {
                        (row, column) = (row + 1, 0);
                    }
                }
                // The earlier blocks' sums of the tile, kept as the registers hold them: the
                // tile's positions, each `V` vectors of its output channels.
                let kept = (pass.blocks > 1).then(|| {
                    let block = (at.o - self.outputs.start) / (LANES * V);
                    let tiles = sums.as_chunks_mut::<LANES>().0.as_chunks_mut::<V>().0;
                    <&mut [_; R]>::try_from(&mut tiles[block * self.layout.positions + at.q..][..R])
                        .expect("R positions are R sums")
                });
                let earlier = kept.as_deref().filter(|_| pass.k.start > 0);
                // SAFETY: every row offset is at most `farthest`, every position's number at
                // most the last output's, and `group_along_channels` checked that the planes
                // hold their sum.
                let values = unsafe {
                    lanes.broadcast_inputs::<R, V>(at.packed, at.planes, rows, q, earlier)
                };
                if let Some(kept) = kept
                    && !pass.last
                {
                    *kept = values;
                    return;
                }
                let outputs = (LANES * V).min(self.outputs.end - at.o);
                for c in 0..outputs {
                    let run: [f32; R] = std::array::from_fn(|r| values[r][c / LANES][c % LANES]);
                    self.emit_run(at.o + c, at.q, &run, y);
                }
            }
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
        let at = (o - self.outputs.start) * pass.span + q - self.tiles.start * step;
        if !pass.accumulate(values, sums, at) {
            return;
        }
        let (width, out_width) = (self.layout.width, self.layout.out_width);
        let plane = (self.image * self.g.out_channels + o) * self.layout.positions;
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

    /// As [`Task::emit`] in the last block, along output channels: output channel `o`'s sums
    /// at the positions `p..` (numbered over the output's width), a run of them.
    #[inline(always)]
    fn emit_run(&self, o: usize, p: usize, values: &[f32], y: Shared) {
        let positions = self.layout.positions;
        let at = (self.image * self.g.out_channels + o) * positions + p;
        // SAFETY: output channel `o` of this image belongs to this task alone: the tasks
        // split the images and the output channels (`direct_convolutions_match_the_definition`
        // runs several of each).
        let dst = unsafe { y.slice_mut(at, values.len()) };
        write_mapped(self.epilogue, o, values, dst, at);
    }
}

/// [`Task::run_by`], for [`Isa::run`].
struct RunTask<'a, 't> {
    task: &'a Task<'t>,
    y: Shared<'a>,
    scratch: &'a mut Scratch,
}

impl Kernel for RunTask<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, lanes: L) {
        self.task.run_by(lanes, self.y, self.scratch)
    }
}

/// The rows of the next tile: the cut's where `left` has them, else the most of 4, 2 and 1.
fn tile_rows(rows: usize, left: usize) -> usize {
    match left {
        _ if left >= rows => rows,
        4.. => 4,
        2.. => 2,
        _ => 1,
    }
}

/// A tile's first output channel and first position, and the planes from its inputs on
/// (along output channels, from the image's start, and the packed weight of its block of
/// output channels and input channels).
#[derive(Clone, Copy)]
struct Tile<'a> {
    o: usize,
    q: usize,
    planes: &'a [f32],
    packed: &'a [[f32; LANES]],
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

impl Block {
    /// Adds `values` (the block's sums of one output channel) to the earlier blocks' kept at
    /// `at` in `sums`, and says whether they are now whole: in the last block `values` takes
    /// the earlier sums, before that `sums` takes `values`.
    #[inline(always)]
    fn accumulate(&self, values: &mut [f32], sums: &mut [f32], at: usize) -> bool {
        if self.blocks > 1 {
            let earlier = &mut sums[at..][..values.len()];
            if !self.last {
                earlier.iter_mut().zip(&*values).for_each(|(s, v)| *s += v);
                return false;
            }
            values.iter_mut().zip(&*earlier).for_each(|(v, s)| *v += s);
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::packing::Packs;
    use crate::kernels::reference::{close, forward_matches_the_definition, values};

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

    /// Every CPU's tiles, along positions and along output channels: each must give the
    /// right sums on this one.
    fn every_tile() -> impl Iterator<Item = (usize, usize, Along)> {
        let tiles = WIDE_TILES.into_iter().chain(NARROW_TILES);
        tiles.flat_map(|(rows, vectors)| {
            [Along::Positions, Along::Channels].map(|along| (rows, vectors, along))
        })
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
            let cuts = every_tile().flat_map(|(rows, vectors, along)| {
                blocks.map(|channels| Direct {
                    rows,
                    vectors,
                    channels,
                    along,
                })
            });
            forward_matches_the_definition(&g, 31, cuts, |x, w, e, cut| {
                forward(x, Weight::of(w), &g, e, cut)
            });
        }
    }

    #[test]
    fn kept_packs_are_packed_once_and_read_again() {
        for g in geometries() {
            let packs = Arc::new(Packs::default());
            let kept = || packs.clone();
            // Each tile twice: the second call of each reads what the first packed.
            let cuts = every_tile().flat_map(|(rows, vectors, along)| {
                let cut = Direct {
                    rows,
                    vectors,
                    channels: g.channels.div_ceil(2).max(1),
                    along,
                };
                [cut, cut]
            });
            forward_matches_the_definition(&g, 41, cuts, |x, w, e, cut| {
                let weight = Weight {
                    values: w,
                    kept: Some(&kept),
                };
                forward(x, weight, &g, e, cut)
            });
            // One pack for each count of vectors a tile along output channels has, and none
            // for the tiles along positions.
            let mut vectors: Vec<usize> = every_tile()
                .filter(|t| t.2 == Along::Channels)
                .map(|t| t.1)
                .collect();
            vectors.sort();
            vectors.dedup();
            let expected = if empty_product(&g, &None).is_some() {
                0
            } else {
                vectors.len()
            };
            assert_eq!(packs.counts(), (expected, 0, 0), "{g:?}");
        }
    }

    #[test]
    fn planes_left_by_earlier_calls_reach_no_kept_output() {
        // The planes buffer is reused without zeroing: what an earlier call left in it (NaNs
        // here) may reach only the outputs that are computed and dropped.
        for g in geometries() {
            let cuts = every_tile().map(|(rows, vectors, along)| Direct {
                rows,
                vectors,
                channels: g.channels.div_ceil(2).max(1),
                along,
            });
            forward_matches_the_definition(&g, 37, cuts, |x, w, e, cut| {
                PLANES.set(vec![f32::NAN; 1 << 20]);
                forward(x, Weight::of(w), &g, e, cut)
            });
        }
    }

    #[test]
    fn the_portable_kernels_match_the_cpus_own() {
        let g = g(1, 5, [9, 9], 29, [3, 1, 1]);
        let x = values(g.input_len(), 33);
        let w = values(g.out_channels * g.patch_len(), 34);
        let layout = Layout::new(&g);
        for (rows, vectors, along) in every_tile() {
            let cut = Direct {
                rows,
                vectors,
                channels: 2,
                along,
            };
            let slack = layout.wide.next_multiple_of(LANES * vectors) + layout.reach;
            let mut planes = vec![0.0; layout.image_len(&g) + slack];
            layout.fill(&x, &g, 0..1, &mut planes);
            let packed = Packed::new(&w, &g, vectors);
            let task = Task {
                planes: &planes,
                w: &w,
                packed: Some(&packed),
                g: &g,
                layout: &layout,
                cut,
                image: 0,
                outputs: 0..g.out_channels,
                tiles: 0..layout.wide.div_ceil(LANES * vectors),
                epilogue: None,
                l2_floats: 64,
            };
            let len = g.out_channels * g.positions();
            // SAFETY: the task covers all of the image's outputs (all its output channels and
            // tiles), so it writes every element.
            let on =
                |isa| unsafe { written_by(len, |y| task.run(isa, y, &mut Scratch::default())) };
            let portable = on(Isa::Portable);
            for isa in Isa::available() {
                close(&portable, &on(isa), &format!("{isa:?} {cut:?}"));
            }
        }
    }
}
