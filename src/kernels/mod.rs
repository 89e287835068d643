//! CPU kernels on plain `f32` slices, with no burn types: what flex runs for the ResNet streams'
//! convolutions, batch norms and max pool, forward and backward. `backend::extension` hands
//! them burn's tensors; each kernel's tests hold it against the f64 definition. A convolution
//! runs as im2col and matrix products (`conv`), Winograd F(2×2, 3×3) or F(4×4, 3×3)
//! (`winograd`), dot products (`dots`) or straight from phase planes of its input (`direct`),
//! the last two on the vector kernels of `lanes`; which plan runs is read off the machine
//! (`machine`) and timed on it (`tune`).

pub mod conv;
pub mod direct;
pub mod dots;
mod lanes;
pub mod machine;
pub mod norm;
pub mod pool;
pub mod tune;
pub mod winograd;
