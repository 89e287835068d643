//! Data in: the dataset readers (Washington RGB-D, OCID, list files) and the reader the config
//! picks, depth encoding, preprocessing into a processed set, and the loader that batches it.
//! Owns `[data]`.
//!
//! From the bottom up (none imports one above it): the settings ([`config`], with
//! [`augment`]'s and [`depth`]'s types), the images ([`image`]), the raw dataset's vocabulary
//! ([`dataset`]) and its trials ([`trials`], [`matfile`]); the readers ([`wrgbd`], [`lists`])
//! and the choice among them ([`reader`]); the processed set's layout ([`processed`]); how a
//! raw pair becomes the network's images ([`encode`]); then [`preprocess`], which writes a
//! processed set, and [`loader`], which batches one. [`synth`] makes a dataset of its own.

pub mod augment;
pub mod config;
pub mod dataset;
pub mod depth;
pub mod encode;
pub mod image;
pub mod lists;
pub mod loader;
pub mod matfile;
pub mod preprocess;
pub mod processed;
pub mod reader;
pub mod synth;
pub mod trials;
pub mod wrgbd;

pub use config::{DataConfig, DataFormat, Square};
