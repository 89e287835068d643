//! Data in: image reading and the network's input convention.

pub mod dataset;
pub mod depth;
pub mod image;
pub mod lists;
pub mod loader;
pub mod matfile;
pub mod preprocess;
pub mod synth;
pub mod wrgbd;
