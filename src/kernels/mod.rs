//! CPU kernels on plain `f32` slices, with no burn types: what flex runs for the ResNet streams'
//! convolutions, batch norms and max pool, forward and backward. `backend::extension` hands
//! them burn's tensors; each kernel's tests hold it against the f64 definition. Which plan
//! runs a convolution is read off the machine (`machine`) and timed on it (`tune`).

pub mod conv;
pub mod dots;
pub mod machine;
pub mod norm;
pub mod pool;
pub mod tune;
pub mod winograd;
