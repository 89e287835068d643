//! The inner loops of the convolutions that run on vector registers, written once over a
//! vector of [`LANES`] floats and its few operations: [`Portable`] arrays that the compiler
//! vectorises for the CPU the binary was built for, and [`Avx2`] and [`Avx512`] registers.
//!
//! Every operation takes its instruction set's token (`self`), which only detection makes: an
//! AVX-512 operation cannot be called on a CPU that lacks AVX-512 ([`super::isa`] holds the
//! token of the widest set the CPU has). The
//! operations are `#[inline(always)]`, so that they are compiled into the
//! `#[target_feature]` function [`Isa::run`](super::isa::Isa::run) wraps a kernel in.

/// Proof that this CPU runs AVX-512F; see [`super::isa`].
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Avx512 {
    _detected: (),
}

#[cfg(target_arch = "x86_64")]
impl Avx512 {
    /// The token, where this CPU has AVX-512F (checked at run time).
    pub fn try_new() -> Option<Self> {
        std::arch::is_x86_feature_detected!("avx512f").then_some(Self { _detected: () })
    }
}

/// Proof that this CPU runs AVX2 and FMA; see [`super::isa`].
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Avx2 {
    _detected: (),
}

#[cfg(target_arch = "x86_64")]
impl Avx2 {
    /// The token, where this CPU has AVX2 and FMA (checked at run time).
    pub fn try_new() -> Option<Self> {
        let detected = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma");
        detected.then_some(Self { _detected: () })
    }
}

/// The instructions the binary was built for (the x86-64 baseline: 16 registers of 4 floats),
/// which every CPU it runs on has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Portable;

/// How many vectors of sums a register tile may keep: what decides the tile sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Registers {
    /// 24 vectors of [`LANES`] floats, as 24 of AVX-512's 32 registers
    /// hold them beside the operands. The baseline's 16 registers hold no such tile either way,
    /// and it keeps these tiles.
    Wide,
    /// 6 such vectors (12 of AVX2's 16 registers), with a vector of inputs and a broadcast
    /// weight beside them.
    Narrow,
}

/// Lanes of a vector: one AVX-512 register, two AVX2 ones.
pub const LANES: usize = 16;

/// A vector of [`LANES`] floats, its operations, and the kernels over them.
pub trait Lanes: Copy {
    type Vector: Copy;
    /// The vectors of sums a register tile may keep on these registers.
    const REGISTERS: Registers;

    fn zero(self) -> Self::Vector;
    fn load(self, v: &[f32; LANES]) -> Self::Vector;
    fn splat(self, x: f32) -> Self::Vector;
    /// `a · b + c`, lane by lane.
    fn mul_add(self, a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector;
    fn sum(self, v: Self::Vector) -> f32;
    fn lanes(self, v: Self::Vector) -> [f32; LANES];

    /// A tile's sums, out of the registers. By loops, not `array::map`: a tile's `map` was
    /// compiled apart, without the CPU's features, and called a store function for each
    /// vector.
    #[inline(always)]
    fn unload<const R: usize, const V: usize>(
        self,
        acc: [[Self::Vector; V]; R],
    ) -> [[[f32; LANES]; V]; R] {
        let mut out = [[[0.0; LANES]; V]; R];
        for r in 0..R {
            for v in 0..V {
                out[r][v] = self.lanes(acc[r][v]);
            }
        }
        out
    }

    /// `[r][q] = Σ_i w[r][i] · p[q][i]`, each lane summing a sixteenth of the products.
    #[inline(always)]
    fn dots<const R: usize, const Q: usize>(
        self,
        w: [&[[f32; LANES]]; R],
        p: [&[[f32; LANES]]; Q],
    ) -> [[f32; Q]; R] {
        dots_in_vectors::<Self, R, Q>(self, w, p)
    }

    /// `[r][v] = Σ_e w[r][e] · p[e · V + v]`: a vector of columns per weight element.
    #[inline(always)]
    fn broadcasts<const R: usize, const V: usize>(
        self,
        w: [&[f32]; R],
        p: &[[f32; LANES]],
    ) -> [[[f32; LANES]; V]; R] {
        let mut acc = [[self.zero(); V]; R];
        for (e, pv) in p.chunks_exact(V).enumerate() {
            let pv: [_; V] = std::array::from_fn(|v| self.load(&pv[v]));
            for r in 0..R {
                let b = self.splat(w[r][e]);
                for v in 0..V {
                    acc[r][v] = self.mul_add(b, pv[v], acc[r][v]);
                }
            }
        }
        self.unload(acc)
    }

    /// `[r][v] = Σ_e w[e][r] · b[rows[e] + 16 v ..][..16]`: as [`Lanes::broadcasts`], with
    /// the weight packed a tile's rows at a time and row `e` of the right-hand matrix found
    /// at `rows[e]` in `b`.
    ///
    /// # Safety
    /// Every `rows[e] + V · LANES` is at most `b.len()`.
    #[inline(always)]
    unsafe fn gathers<const R: usize, const V: usize>(
        self,
        w: [&[f32]; R],
        b: &[f32],
        rows: &[usize],
    ) -> [[[f32; LANES]; V]; R] {
        // Cut to the same length, so that indexing them by `e` needs no checks.
        let w = w.map(|row| &row[..rows.len()]);
        let mut acc = [[self.zero(); V]; R];
        let b = b.as_ptr();
        for (e, &at) in rows.iter().enumerate() {
            let bv: [_; V] = std::array::from_fn(|v| {
                // SAFETY: `at + v · LANES + LANES ≤ b.len()` by the function's contract, so
                // the vector lies inside `b` (`direct_convolutions_match_the_definition` runs
                // every tile to the planes' last read). Unchecked because the bounds checks
                // in this innermost loop were measured to cost the direct kernels speed
                // (docs/performance.md, "Direct convolutions from phase planes").
                self.load(unsafe { &*b.add(at + v * LANES).cast::<[f32; LANES]>() })
            });
            for r in 0..R {
                let s = self.splat(w[r][e]);
                for v in 0..V {
                    acc[r][v] = self.mul_add(s, bv[v], acc[r][v]);
                }
            }
        }
        self.unload(acc)
    }

    /// `[p][v] = earlier[p][v] + Σ_e b[at[p] + rows[e]] · w[e · V + v]`: vectors of output
    /// channels, the weight packed `V` vectors an im2col row, each position's input broadcast
    /// to them; the sums start from `earlier` where it is given, else from zero.
    ///
    /// # Safety
    /// `at[p] + rows[e] < b.len()` for every `p` and `e`.
    #[inline(always)]
    unsafe fn broadcast_inputs<const P: usize, const V: usize>(
        self,
        w: &[[f32; LANES]],
        b: &[f32],
        rows: &[usize],
        at: [usize; P],
        earlier: Option<&[[[f32; LANES]; V]; P]>,
    ) -> [[[f32; LANES]; V]; P] {
        let mut acc = [[self.zero(); V]; P];
        if let Some(earlier) = earlier {
            for p in 0..P {
                for v in 0..V {
                    acc[p][v] = self.load(&earlier[p][v]);
                }
            }
        }
        // Where each position's reads start; read only at the offsets `rows` gives.
        let b = at.map(|at| b.as_ptr().wrapping_add(at));
        for (wv, &row) in w.as_chunks::<V>().0.iter().zip(rows) {
            let wv: [_; V] = std::array::from_fn(|v| self.load(&wv[v]));
            for p in 0..P {
                // SAFETY: `at[p] + row < b.len()` by the function's contract
                // (`direct_convolutions_match_the_definition` runs every tile to the planes'
                // last read). Unchecked for the same reason as `gathers`' loads
                // (docs/performance.md, "Along output channels").
                let s = self.splat(unsafe { *b[p].add(row) });
                for v in 0..V {
                    acc[p][v] = self.mul_add(s, wv[v], acc[p][v]);
                }
            }
        }
        self.unload(acc)
    }
}

/// [`Lanes::dots`] with a vector of sums for each dot product.
#[inline(always)]
fn dots_in_vectors<L: Lanes, const R: usize, const Q: usize>(
    lanes: L,
    w: [&[[f32; LANES]]; R],
    p: [&[[f32; LANES]]; Q],
) -> [[f32; Q]; R] {
    let mut acc = [[lanes.zero(); Q]; R];
    for i in 0..p[0].len() {
        let pv: [_; Q] = std::array::from_fn(|q| lanes.load(&p[q][i]));
        for r in 0..R {
            let wv = lanes.load(&w[r][i]);
            for q in 0..Q {
                acc[r][q] = lanes.mul_add(wv, pv[q], acc[r][q]);
            }
        }
    }
    let mut sums = [[0.0; Q]; R];
    for r in 0..R {
        for q in 0..Q {
            sums[r][q] = lanes.sum(acc[r][q]);
        }
    }
    sums
}

/// Arrays that the compiler vectorises for the CPU the binary was built for (a separate
/// multiply and add: without a fused instruction `mul_add` is a library call).
impl Lanes for Portable {
    type Vector = [f32; LANES];
    const REGISTERS: Registers = Registers::Wide;

    #[inline(always)]
    fn zero(self) -> Self::Vector {
        [0.0; LANES]
    }

    #[inline(always)]
    fn load(self, v: &[f32; LANES]) -> Self::Vector {
        *v
    }

    #[inline(always)]
    fn splat(self, x: f32) -> Self::Vector {
        [x; LANES]
    }

    #[inline(always)]
    fn mul_add(self, a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector {
        std::array::from_fn(|l| a[l] * b[l] + c[l])
    }

    #[inline(always)]
    fn sum(self, v: Self::Vector) -> f32 {
        v.iter().sum()
    }

    #[inline(always)]
    fn lanes(self, v: Self::Vector) -> [f32; LANES] {
        v
    }
}

/// AVX-512 registers and fused multiply-adds: the compiler's own vectorisation of the
/// portable tiles spread their accumulators over 128-bit registers and spilled them.
#[cfg(target_arch = "x86_64")]
impl Lanes for Avx512 {
    type Vector = std::arch::x86_64::__m512;
    const REGISTERS: Registers = Registers::Wide;

    #[inline(always)]
    fn zero(self) -> Self::Vector {
        // SAFETY: the token proves AVX-512F; no memory is touched.
        unsafe { std::arch::x86_64::_mm512_setzero_ps() }
    }

    #[inline(always)]
    fn load(self, v: &[f32; LANES]) -> Self::Vector {
        // SAFETY: the token proves AVX-512F; the pointer is to sixteen valid floats, and the
        // load needs no alignment.
        unsafe { std::arch::x86_64::_mm512_loadu_ps(v.as_ptr()) }
    }

    #[inline(always)]
    fn splat(self, x: f32) -> Self::Vector {
        // SAFETY: the token proves AVX-512F; no memory is touched.
        unsafe { std::arch::x86_64::_mm512_set1_ps(x) }
    }

    #[inline(always)]
    fn mul_add(self, a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector {
        // SAFETY: the token proves AVX-512F; no memory is touched.
        unsafe { std::arch::x86_64::_mm512_fmadd_ps(a, b, c) }
    }

    #[inline(always)]
    fn sum(self, v: Self::Vector) -> f32 {
        // SAFETY: the token proves AVX-512F; no memory is touched.
        unsafe { std::arch::x86_64::_mm512_reduce_add_ps(v) }
    }

    #[inline(always)]
    fn lanes(self, v: Self::Vector) -> [f32; LANES] {
        let mut lanes = [0.0f32; LANES];
        // SAFETY: the token proves AVX-512F; the pointer is to sixteen writable floats, and
        // the store needs no alignment.
        unsafe { std::arch::x86_64::_mm512_storeu_ps(lanes.as_mut_ptr(), v) };
        lanes
    }
}

/// AVX2 registers and fused multiply-adds, two registers a vector: the portable tiles compiled
/// for the baseline run 128-bit vectors with a separate multiply and add.
#[cfg(target_arch = "x86_64")]
impl Lanes for Avx2 {
    type Vector = [std::arch::x86_64::__m256; 2];
    const REGISTERS: Registers = Registers::Narrow;

    #[inline(always)]
    fn zero(self) -> Self::Vector {
        // SAFETY: the token proves AVX2; no memory is touched.
        [unsafe { std::arch::x86_64::_mm256_setzero_ps() }; 2]
    }

    #[inline(always)]
    fn load(self, v: &[f32; LANES]) -> Self::Vector {
        let (low, high) = v.split_at(LANES / 2);
        // SAFETY: the token proves AVX2; each pointer is to eight valid floats, and the loads
        // need no alignment.
        unsafe {
            [
                std::arch::x86_64::_mm256_loadu_ps(low.as_ptr()),
                std::arch::x86_64::_mm256_loadu_ps(high.as_ptr()),
            ]
        }
    }

    #[inline(always)]
    fn splat(self, x: f32) -> Self::Vector {
        // SAFETY: the token proves AVX2; no memory is touched.
        [unsafe { std::arch::x86_64::_mm256_set1_ps(x) }; 2]
    }

    #[inline(always)]
    fn mul_add(self, a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector {
        // SAFETY: the token proves AVX2 and FMA; no memory is touched.
        std::array::from_fn(|h| unsafe { std::arch::x86_64::_mm256_fmadd_ps(a[h], b[h], c[h]) })
    }

    #[inline(always)]
    fn sum(self, v: Self::Vector) -> f32 {
        use std::arch::x86_64::*;
        // SAFETY: the token proves AVX2; no memory is touched.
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
    fn lanes(self, v: Self::Vector) -> [f32; LANES] {
        let mut lanes = [0.0f32; LANES];
        let (low, high) = lanes.split_at_mut(LANES / 2);
        // SAFETY: the token proves AVX2; each pointer is to eight writable floats, and the
        // stores need no alignment.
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
        self,
        w: [&[[f32; LANES]]; R],
        p: [&[[f32; LANES]]; Q],
    ) -> [[f32; Q]; R] {
        use std::arch::x86_64::*;
        if 2 * R * Q <= 12 {
            return dots_in_vectors::<Self, R, Q>(self, w, p);
        }
        // SAFETY: the token proves AVX2 and FMA; no memory is touched.
        let mut acc = [[unsafe { _mm256_setzero_ps() }; Q]; R];
        for i in 0..p[0].len() {
            for half in [0, LANES / 2] {
                // SAFETY: the token proves AVX2; each pointer is to the eight floats from
                // `half` of a vector of sixteen, and the loads need no alignment.
                let pv: [_; Q] =
                    std::array::from_fn(|q| unsafe { _mm256_loadu_ps(p[q][i][half..].as_ptr()) });
                for r in 0..R {
                    // SAFETY: as for the patches.
                    let wv = unsafe { _mm256_loadu_ps(w[r][i][half..].as_ptr()) };
                    for q in 0..Q {
                        // SAFETY: the token proves AVX2 and FMA; no memory is touched.
                        acc[r][q] = unsafe { _mm256_fmadd_ps(wv, pv[q], acc[r][q]) };
                    }
                }
            }
        }
        let mut sums = [[0.0; Q]; R];
        for r in 0..R {
            for q in 0..Q {
                // SAFETY: the token proves AVX2; no memory is touched.
                sums[r][q] = self.sum([acc[r][q], unsafe { _mm256_setzero_ps() }]);
            }
        }
        sums
    }
}
