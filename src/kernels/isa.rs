//! Which vector instructions a kernel's inner loops run on, as values that only run-time
//! detection can make.
//!
//! A token such as [`Avx512`] proves that this CPU runs AVX-512F: [`Avx512::try_new`] is the
//! only way to get one, so a function that takes it cannot be reached on a CPU without those
//! instructions. [`Isa`] holds the token of the widest set this CPU has, and [`Isa::run`] is the
//! one place where a [`Kernel`] is compiled for it, generic over the [`Lanes`] the token gives.
//!
//! A token cannot be made by hand:
//!
//! ```compile_fail,E0451
//! let avx512 = rcfusion::kernels::isa::Avx512 { _detected: () };
//! ```
//!
//! so a wider vector operation has nothing to be called with:
//!
//! ```compile_fail,E0061
//! use rcfusion::kernels::lanes::Lanes;
//! let ones = <rcfusion::kernels::isa::Avx512 as Lanes>::splat(1.0);
//! ```
//!
//! and neither has the dispatch to it:
//!
//! ```compile_fail,E0423
//! let isa = rcfusion::kernels::isa::Isa::Avx512(rcfusion::kernels::isa::Avx512);
//! ```
//!
//! What runs is asked of detection:
//!
//! ```
//! use rcfusion::kernels::isa::Avx512;
//! use rcfusion::kernels::lanes::{LANES, Lanes};
//! if let Some(avx512) = Avx512::try_new() {
//!     let sum = avx512.sum(avx512.splat(1.0));
//!     assert_eq!(sum, LANES as f32);
//! }
//! ```

use super::lanes::Lanes;
#[cfg(target_arch = "x86_64")]
pub use super::lanes::{Avx2, Avx512};
pub use super::lanes::{Portable, Registers};

/// The instruction set a kernel runs on, with the token that proves this CPU has it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// 32 registers of 16 floats and fused multiply-adds.
    #[cfg(target_arch = "x86_64")]
    Avx512(Avx512),
    /// 16 registers of 8 floats and fused multiply-adds.
    #[cfg(target_arch = "x86_64")]
    Avx2(Avx2),
    Portable,
}

impl Isa {
    /// The widest this CPU runs.
    pub fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        if let Some(token) = Avx512::try_new() {
            return Isa::Avx512(token);
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(token) = Avx2::try_new() {
            return Isa::Avx2(token);
        }
        Isa::Portable
    }

    /// Every one this CPU runs, the portable one first: for the tests that hold each against
    /// it.
    pub fn available() -> Vec<Self> {
        let mut all = vec![Isa::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            all.extend(Avx2::try_new().map(Isa::Avx2));
            all.extend(Avx512::try_new().map(Isa::Avx512));
        }
        all
    }

    /// Whether it is AVX-512, on which some plans are the default.
    pub fn is_avx512(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        return matches!(self, Isa::Avx512(_));
        #[cfg(not(target_arch = "x86_64"))]
        return false;
    }

    pub fn registers(self) -> Registers {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2(_) => Registers::Narrow,
            _ => Registers::Wide,
        }
    }

    /// `kernel`, compiled for this instruction set and run on its [`Lanes`].
    #[inline]
    pub fn run<K: Kernel>(self, kernel: K) -> K::Output {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512(token) => {
                #[target_feature(enable = "avx512f")]
                fn on<K: Kernel>(token: Avx512, kernel: K) -> K::Output {
                    kernel.run(token)
                }
                // SAFETY: `on` needs only AVX-512F, and the token exists only where detection
                // found it (`Avx512::try_new`).
                unsafe { on(token, kernel) }
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2(token) => {
                #[target_feature(enable = "avx2,fma")]
                fn on<K: Kernel>(token: Avx2, kernel: K) -> K::Output {
                    kernel.run(token)
                }
                // SAFETY: `on` needs only AVX2 and FMA, and the token exists only where
                // detection found both (`Avx2::try_new`).
                unsafe { on(token, kernel) }
            }
            Isa::Portable => kernel.run(Portable),
        }
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512(_) => "AVX-512",
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2(_) => "AVX2",
            Isa::Portable => "portable",
        })
    }
}

/// A kernel's inner loops over some [`Lanes`], handed to [`Isa::run`], which compiles them for
/// the instruction set it holds. `run` must be `#[inline(always)]`, and so must everything it
/// calls that should use the wider instructions: they are compiled into the caller that
/// enables them.
pub trait Kernel {
    type Output;
    fn run<L: Lanes>(self, lanes: L) -> Self::Output;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_is_among_the_available_and_the_portable_is_first() {
        let available = Isa::available();
        assert_eq!(available[0], Isa::Portable);
        assert!(available.contains(&Isa::best()));
        assert_eq!(*available.last().unwrap(), Isa::best());
    }
}
