//! The inner loops of the convolutions that run on vector registers, written once over a
//! vector of [`LANES`] floats and its few operations: [`Portable`] arrays that the compiler
//! vectorises for the CPU the binary was built for, and [`Avx512`] registers behind a
//! run-time check.

/// Lanes of a vector: one AVX-512 register.
pub(super) const LANES: usize = 16;

/// Whether this CPU runs the [`Avx512`] kernels.
pub(super) fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// A vector of [`LANES`] floats, its operations, and the kernels over them.
pub(super) trait Lanes {
    type Vector: Copy;

    fn zero() -> Self::Vector;
    fn load(v: &[f32; LANES]) -> Self::Vector;
    fn splat(x: f32) -> Self::Vector;
    /// `a · b + c`, lane by lane.
    fn mul_add(a: Self::Vector, b: Self::Vector, c: Self::Vector) -> Self::Vector;
    fn sum(v: Self::Vector) -> f32;
    fn lanes(v: Self::Vector) -> [f32; LANES];

    /// `[r][q] = Σ_i w[r][i] · p[q][i]`, each lane summing a sixteenth of the products.
    #[inline(always)]
    fn dots<const R: usize, const Q: usize>(
        w: [&[[f32; LANES]]; R],
        p: [&[[f32; LANES]]; Q],
    ) -> [[f32; Q]; R] {
        let mut acc = [[Self::zero(); Q]; R];
        for i in 0..p[0].len() {
            let pv: [_; Q] = std::array::from_fn(|q| Self::load(&p[q][i]));
            for r in 0..R {
                let wv = Self::load(&w[r][i]);
                for q in 0..Q {
                    acc[r][q] = Self::mul_add(wv, pv[q], acc[r][q]);
                }
            }
        }
        acc.map(|row| row.map(Self::sum))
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
        acc.map(|row| row.map(Self::lanes))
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
        acc.map(|row| row.map(Self::lanes))
    }
}

/// Arrays that the compiler vectorises for the CPU the binary was built for (a separate
/// multiply and add: without a fused instruction `mul_add` is a library call).
pub(super) struct Portable;

impl Lanes for Portable {
    type Vector = [f32; LANES];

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
/// `direct::Task::run_avx512`) and called only where the CPU has AVX-512F, checked at run
/// time; `dot_products_match_the_definition` and `direct_convolutions_match_the_definition`
/// run their kernels on it.
#[cfg(target_arch = "x86_64")]
pub(super) struct Avx512;

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx512 {
    type Vector = std::arch::x86_64::__m512;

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
