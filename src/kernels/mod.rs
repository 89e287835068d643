//! CPU kernels on plain `f32` slices, with no burn types: what flex runs for the ResNet streams'
//! convolutions, batch norms and max pool, forward and backward. `backend::extension` hands
//! them burn's tensors; each kernel's tests hold it against the f64 definition.
//!
//! The rooms, from the bottom up (none imports one above it; `tests/layout.rs` holds them to
//! that):
//!
//! - the vocabulary: [`geometry`] (a convolution's shape), [`plan`] (how one runs, as data),
//!   [`output`] (the buffer its threads write and the map fused into it), [`chunking`] (how
//!   its columns are cut), [`matmul`] (the matrix library), [`packing`] (a weight and the
//!   packed forms a caller keeps), [`machine`] (the CPU and its caches), [`isa`] and [`lanes`]
//!   (the vector instructions, behind tokens that only detection makes);
//! - the algorithms, each owning when its plans fit, its default and its candidates:
//!   [`im2col`] (im2col and matrix products, all three passes), [`winograd`] (F(2×2, 3×3)
//!   and F(4×4, 3×3), all three passes), [`dots`] (dot products for few output columns),
//!   [`direct`] (straight from phase planes of the input);
//! - [`select`], the one place that asks them all;
//! - [`tune`], which times the candidates on this machine and keeps the winners;
//! - [`conv`], the three products as the layers call them; and [`norm`] and [`pool`], batch
//!   norm and max pooling.

pub mod chunking;
pub mod conv;
pub mod direct;
pub mod dots;
pub mod geometry;
pub mod im2col;
pub mod isa;
pub mod lanes;
pub mod machine;
pub mod matmul;
pub mod norm;
pub mod output;
pub mod packing;
pub mod plan;
pub mod pool;
#[cfg(test)]
mod reference;
pub mod select;
pub mod tune;
pub mod winograd;
