//! Data in: the dataset readers (Washington RGB-D, OCID, list files), depth encoding,
//! preprocessing into a processed set, and the loader that batches it. Owns `[data]`.

pub mod config;
pub mod dataset;
pub mod depth;
pub mod image;
pub mod lists;
pub mod loader;
pub mod matfile;
pub mod preprocess;
pub mod synth;
pub mod wrgbd;

pub use config::{DataConfig, DataFormat, Square};
