//! RCFusion — Recurrent Convolutional Fusion for RGB-D object recognition (Loghmani et al.,
//! IEEE RA-L 2019) — on burn.
//!
//! The modules follow the pipeline: [`data`] (images in), [`model`] (network, weight import,
//! checkpoints), [`predict`], with [`config`] and [`backend`] beside them.

pub mod atomic;
pub mod backend;
pub mod bench;
pub mod config;
pub mod data;
pub mod eval;
pub mod model;
pub mod predict;
pub mod progress;
pub mod train;
