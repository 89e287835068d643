//! The inner loops of the convolutions that run on vector registers, written once over a
//! vector of [`LANES`] floats and its few operations: [`Portable`] arrays that the compiler
//! vectorises for the CPU the binary was built for, and [`Avx2`] and [`Avx512`] registers
//! behind a run-time check ([`Isa::best`]).

/// Lanes of a vector: one AVX-512 register, two AVX2 ones.
pub(super) const LANES: usize = 16;

/// The instructions a kernel's inner loops run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Isa {
    /// 32 registers of 16 floats and fused multiply-adds.
    Avx512,
    /// 16 registers of 8 floats and fused multiply-adds (AVX2 with FMA).
    Avx2,
    /// Whatever the binary was built for (the x86-64 baseline: 16 registers of 4 floats).
    Portable,
}

impl Isa {
    /// The widest this CPU runs.
    pub(super) fn best() -> Self {
        [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .find(|isa| isa.runs())
            .unwrap_or(Isa::Portable)
    }

    /// Every one this CPU runs, for the tests that check each against [`Isa::Portable`].
    #[cfg(test)]
    pub(super) fn available() -> Vec<Self> {
        [Isa::Portable, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|isa| isa.runs())
            .collect()
    }

    /// Whether this CPU has the instructions, checked at run time.
    fn runs(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        return match self {
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            Isa::Portable => true,
        };
        #[cfg(not(target_arch = "x86_64"))]
        return self == Isa::Portable;
    }

    /// Whether a register tile's sums may take 24 vectors of [`LANES`] floats, as 24 of
    /// AVX-512's 32 registers do, leaving the rest for the operands; AVX2's 16 hold 6 (12
    /// registers). The baseline's 16 registers hold four such vectors, no tile either way,
    /// and it keeps AVX-512's tiles.
    pub(super) fn holds_wide_tiles(self) -> bool {
        self != Isa::Avx2
    }
}

/// A vector of [`LANES`] floats, its operations, and the kernels over them.
pub(super) trait Lanes {
    type Vector: Copy;
    /// Which [`Isa`] this is, for the tile sizes it can hold.
    const ISA: Isa;

    fn zero() -> Self::Vector;
    fn load(v: &[f32; LANES]) -> Self::Vector;
    fn splat(x: f32) -> Self::Vector;
    /// `a · b + c`, lane by lane.
    fn mul_add(a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector;
    fn sum(v: Self::Vector) -> f32;
    fn lanes(v: Self::Vector) -> [f32; LANES];

    /// A tile's sums, out of the registers. By loops, not `array::map`: a tile's `map` was
    /// compiled apart, without the CPU's features, and called a store function for each
    /// vector, which took a quarter of conv1's time along output channels.
    #[inline(always)]
    fn unload<const R: usize, const V: usize>(
        acc: [[Self::Vector; V]; R],
    ) -> [[[f32; LANES]; V]; R] {
        let mut out = [[[0.0; LANES]; V]; R];
        for r in 0..R {
            for v in 0..V {
                out[r][v] = Self::lanes(acc[r][v]);
            }
        }
        out
    }

    /// `[r][q] = Σ_i w[r][i] · p[q][i]`, each lane summing a sixteenth of the products.
    #[inline(always)]
    fn dots<const R: usize, const Q: usize>(
        w: [&[[f32; LANES]]; R],
        p: [&[[f32; LANES]]; Q],
    ) -> [[f32; Q]; R] {
        dots_in_vectors::<Self, R, Q>(w, p)
    }

    /// `[r][v] = Σ_e w[r][e] · p[e · V + v]`: a vector of columns per weight element.
    #[inline(always)]
    fn broadcasts<const R: usize, const V: usize>(
        w: [&[f32]; R],
        p: &[[f32; LANES]],
    ) -> [[[f32; LANES]; V]; R] {
        let mut acc = [[Self::zero(); V]; R];
        for (e, pv) in p.chunks_exact(V).enumerate() {
            let pv: [_; V] = std::array::from_fn(|v| Self::load(&pv[v]));
            for r in 0..R {
                let b = Self::splat(w[r][e]);
                for v in 0..V {
                    acc[r][v] = Self::mul_add(b, pv[v], acc[r][v]);
                }
            }
        }
        Self::unload(acc)
    }

    /// `[r][v] = Σ_e w[e][r] · b[rows[e] + 16 v ..][..16]`: as [`Lanes::broadcasts`], with
    /// the weight packed a tile's rows at a time and row `e` of the right-hand matrix found
    /// at `rows[e]` in `b`.
    ///
    /// # Safety
    /// Every `rows[e] + V · LANES` is at most `b.len()`.
    #[inline(always)]
    unsafe fn gathers<const R: usize, const V: usize>(
        w: [&[f32]; R],
        b: &[f32],
        rows: &[usize],
    ) -> [[[f32; LANES]; V]; R] {
        // Cut to the same length, so that indexing them by `e` needs no checks.
        let w = w.map(|row| &row[..rows.len()]);
        let mut acc = [[Self::zero(); V]; R];
        let b = b.as_ptr();
        for (e, &at) in rows.iter().enumerate() {
            let bv: [_; V] = std::array::from_fn(|v| {
                // SAFETY: `at + v · LANES + LANES ≤ b.len()` by the function's contract, so
                // the vector lies inside `b` (`direct_convolutions_match_the_definition` runs
                // every tile to the planes' last read). Unchecked, layers 1, 3 and 4 at batch 1
                // ran faster in eight of nine alternating runs (docs/performance.md).
                Self::load(unsafe { &*b.add(at + v * LANES).cast::<[f32; LANES]>() })
            });
            for r in 0..R {
                let s = Self::splat(w[r][e]);
                for v in 0..V {
                    acc[r][v] = Self::mul_add(s, bv[v], acc[r][v]);
                }
            }
        }
        Self::unload(acc)
    }

    /// `[p][v] = earlier[p][v] + Σ_e b[at[p] + rows[e]] · w[e · V + v]`: vectors of output
    /// channels, the weight packed `V` vectors an im2col row, each position's input broadcast
    /// to them; the sums start from `earlier` where it is given, else from zero.
    ///
    /// # Safety
    /// `at[p] + rows[e] < b.len()` for every `p` and `e`.
    #[inline(always)]
    unsafe fn broadcast_inputs<const P: usize, const V: usize>(
        w: &[[f32; LANES]],
        b: &[f32],
        rows: &[usize],
        at: [usize; P],
        earlier: Option<&[[[f32; LANES]; V]; P]>,
    ) -> [[[f32; LANES]; V]; P] {
        let mut acc = [[Self::zero(); V]; P];
        if let Some(earlier) = earlier {
            for p in 0..P {
                for v in 0..V {
                    acc[p][v] = Self::load(&earlier[p][v]);
                }
            }
        }
        // Where each position's reads start; read only at the offsets `rows` gives.
        let b = at.map(|at| b.as_ptr().wrapping_add(at));
        for (wv, &row) in w.as_chunks::<V>().0.iter().zip(rows) {
            let wv: [_; V] = std::array::from_fn(|v| Self::load(&wv[v]));
            for p in 0..P {
                // SAFETY: `at[p] + row < b.len()` by the function's contract
                // (`direct_convolutions_match_the_definition` runs every tile to the planes'
                // last read). Checked, layers 3, 4.0 and 4 at batch 1 ran 8–17 % slower in
                // three alternating runs (docs/performance.md).
                let s = Self::splat(unsafe { *b[p].add(row) });
                for v in 0..V {
                    acc[p][v] = Self::mul_add(s, wv[v], acc[p][v]);
                }
            }
        }
        Self::unload(acc)
    }
}

/// [`Lanes::dots`] with a vector of sums for each dot product.
#[inline(always)]
fn dots_in_vectors<L: Lanes + ?Sized, const R: usize, const Q: usize>(
    w: [&[[f32; LANES]]; R],
    p: [&[[f32; LANES]]; Q],
) -> [[f32; Q]; R] {
    let mut acc = [[L::zero(); Q]; R];
    for i in 0..p[0].len() {
        let pv: [_; Q] = std::array::from_fn(|q| L::load(&p[q][i]));
        for r in 0..R {
            let wv = L::load(&w[r][i]);
            for q in 0..Q {
                acc[r][q] = L::mul_add(wv, pv[q], acc[r][q]);
            }
        }
    }
    let mut sums = [[0.0; Q]; R];
    for r in 0..R {
        for q in 0..Q {
            sums[r][q] = L::sum(acc[r][q]);
        }
    }
    sums
}

/// Arrays that the compiler vectorises for the CPU the binary was built for (a separate
/// multiply and add: without a fused instruction `mul_add` is a library call).
pub(super) struct Portable;

impl Lanes for Portable {
    type Vector = [f32; LANES];
    const ISA: Isa = Isa::Portable;

    #[inline(always)]
    fn zero() -> Self::Vector {
        [0.0; LANES]
    }

    #[inline(always)]
    fn load(v: &[f32; LANES]) -> Self::Vector {
        *v
    }

    #[inline(always)]
    fn splat(x: f32) -> Self::Vector {
        [x; LANES]
    }

    #[inline(always)]
    fn mul_add(a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector {
        std::array::from_fn(|l| a[l] * b[l] + c[l])
    }

    #[inline(always)]
    fn sum(v: Self::Vector) -> f32 {
        v.iter().sum()
    }

    #[inline(always)]
    fn lanes(v: Self::Vector) -> [f32; LANES] {
        v
    }
}

/// AVX-512 registers and fused multiply-adds: the compiler's own vectorisation of the
/// portable tiles spread their accumulators over 128-bit registers and spilled them.
///
/// The module is private to the kernels, whose only uses of it are drivers compiled with
/// `#[target_feature(enable = "avx512f")]` (`dots::Patches::multiply_avx512`,
/// `direct::Task::run_avx512`) and called only where `Isa::best` (or, in tests,
/// `Isa::available`) names it, checked at run time; each kernel's
/// `the_portable_kernels_match_the_cpus_own` runs it against [`Portable`].
#[cfg(target_arch = "x86_64")]
pub(super) struct Avx512;

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx512 {
    type Vector = std::arch::x86_64::__m512;
    const ISA: Isa = Isa::Avx512;

    #[inline(always)]
    fn zero() -> Self::Vector {
        // SAFETY: AVX-512F is there (see `Avx512`); no memory is touched.
        unsafe { std::arch::x86_64::_mm512_setzero_ps() }
    }

    #[inline(always)]
    fn load(v: &[f32; LANES]) -> Self::Vector {
        // SAFETY: AVX-512F is there; the pointer is to sixteen valid floats, and the load
        // needs no alignment.
        unsafe { std::arch::x86_64::_mm512_loadu_ps(v.as_ptr()) }
    }

    #[inline(always)]
    fn splat(x: f32) -> Self::Vector {
        // SAFETY: AVX-512F is there; no memory is touched.
        unsafe { std::arch::x86_64::_mm512_set1_ps(x) }
    }

    #[inline(always)]
    fn mul_add(a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector {
        // SAFETY: AVX-512F is there; no memory is touched.
        unsafe { std::arch::x86_64::_mm512_fmadd_ps(a, b, c) }
    }

    #[inline(always)]
    fn sum(v: Self::Vector) -> f32 {
        // SAFETY: AVX-512F is there; no memory is touched.
        unsafe { std::arch::x86_64::_mm512_reduce_add_ps(v) }
    }

    #[inline(always)]
    fn lanes(v: Self::Vector) -> [f32; LANES] {
        let mut lanes = [0.0f32; LANES];
        // SAFETY: AVX-512F is there; the pointer is to sixteen writable floats, and the
        // store needs no alignment.
        unsafe { std::arch::x86_64::_mm512_storeu_ps(lanes.as_mut_ptr(), v) };
        lanes
    }
}

/// AVX2 registers and fused multiply-adds, two registers a vector: the portable tiles compiled
/// for the baseline run 128-bit vectors with a separate multiply and add.
///
/// As for [`Avx512`]: used only by drivers compiled with
/// `#[target_feature(enable = "avx2,fma")]` (`dots::Patches::multiply_avx2`,
/// `direct::Task::run_avx2`), called only where the CPU has both, checked at run time.
#[cfg(target_arch = "x86_64")]
pub(super) struct Avx2;

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx2 {
    type Vector = [std::arch::x86_64::__m256; 2];
    const ISA: Isa = Isa::Avx2;

    #[inline(always)]
    fn zero() -> Self::Vector {
        // SAFETY: AVX2 is there (see `Avx2`); no memory is touched.
        [unsafe { std::arch::x86_64::_mm256_setzero_ps() }; 2]
    }

    #[inline(always)]
    fn load(v: &[f32; LANES]) -> Self::Vector {
        let (low, high) = v.split_at(LANES / 2);
        // SAFETY: AVX2 is there; each pointer is to eight valid floats, and the loads need no
        // alignment.
        unsafe {
            [
                std::arch::x86_64::_mm256_loadu_ps(low.as_ptr()),
                std::arch::x86_64::_mm256_loadu_ps(high.as_ptr()),
            ]
        }
    }

    #[inline(always)]
    fn splat(x: f32) -> Self::Vector {
        // SAFETY: AVX2 is there; no memory is touched.
        [unsafe { std::arch::x86_64::_mm256_set1_ps(x) }; 2]
    }

    #[inline(always)]
    fn mul_add(a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector {
        // SAFETY: AVX2 and FMA are there; no memory is touched.
        std::array::from_fn(|h| unsafe { std::arch::x86_64::_mm256_fmadd_ps(a[h], b[h], c[h]) })
    }

    #[inline(always)]
    fn sum(v: Self::Vector) -> f32 {
        use std::arch::x86_64::*;
        // SAFETY: AVX2 is there; no memory is touched.
        unsafe {
            let eight = _mm256_add_ps(v[0], v[1]);
            let four = _mm_add_ps(
                _mm256_castps256_ps128(eight),
                _mm256_extractf128_ps(eight, 1),
            );
            let two = _mm_add_ps(four, _mm_movehl_ps(four, four));
            _mm_cvtss_f32(_mm_add_ss(two, _mm_shuffle_ps(two, two, 1)))
        }
    }

    #[inline(always)]
    fn lanes(v: Self::Vector) -> [f32; LANES] {
        let mut lanes = [0.0f32; LANES];
        let (low, high) = lanes.split_at_mut(LANES / 2);
        // SAFETY: AVX2 is there; each pointer is to eight writable floats, and the stores need
        // no alignment.
        unsafe {
            std::arch::x86_64::_mm256_storeu_ps(low.as_mut_ptr(), v[0]);
            std::arch::x86_64::_mm256_storeu_ps(high.as_mut_ptr(), v[1]);
        }
        lanes
    }

    /// As [`Lanes::dots`]; where a tile's sums as vectors (two registers each) would take
    /// more than 12 registers, each dot product's two halves are summed into one register,
    /// so that four weight rows by two patches (8 sums) fit beside their operands.
    #[inline(always)]
    fn dots<const R: usize, const Q: usize>(
        w: [&[[f32; LANES]]; R],
        p: [&[[f32; LANES]]; Q],
    ) -> [[f32; Q]; R] {
        use std::arch::x86_64::*;
        if 2 * R * Q <= 12 {
            return dots_in_vectors::<Self, R, Q>(w, p);
        }
        // SAFETY: AVX2 and FMA are there (see `Avx2`); no memory is touched.
        let mut acc = [[unsafe { _mm256_setzero_ps() }; Q]; R];
        for i in 0..p[0].len() {
            for half in [0, LANES / 2] {
                // SAFETY: AVX2 is there; each pointer is to the eight floats from `half` of a
                // vector of sixteen, and the loads need no alignment.
                let pv: [_; Q] =
                    std::array::from_fn(|q| unsafe { _mm256_loadu_ps(p[q][i][half..].as_ptr()) });
                for r in 0..R {
                    // SAFETY: as for the patches.
                    let wv = unsafe { _mm256_loadu_ps(w[r][i][half..].as_ptr()) };
                    for q in 0..Q {
                        // SAFETY: AVX2 and FMA are there; no memory is touched.
                        acc[r][q] = unsafe { _mm256_fmadd_ps(wv, pv[q], acc[r][q]) };
                    }
                }
            }
        }
        let mut sums = [[0.0; Q]; R];
        for r in 0..R {
            for q in 0..Q {
                // SAFETY: AVX2 is there; no memory is touched.
                sums[r][q] = Self::sum([acc[r][q], unsafe { _mm256_setzero_ps() }]);
            }
        }
        sums
    }
}
