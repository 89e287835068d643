//! RCFusion — Recurrent Convolutional Fusion for RGB-D object recognition (Loghmani et al.,
//! IEEE RA-L 2019) — on burn.
//!
//! The modules follow the pipeline, and none reaches back up it:
//!
//! - [`data`] — datasets in, depth encoding, the processed set and its loader (`[data]`);
//! - [`model`] — the network, checkpoints and PyTorch import (`[model]`);
//! - [`inference`] — a network run over a processed set (validation and eval);
//! - [`runs`] — the run folder's layout, which train writes and eval and predict read;
//! - [`train`] — the stages, the epoch loop, the optimizer (`[train]`);
//! - [`eval`], [`predict`], [`serve`], [`export`] — test accuracy with the paper's figures;
//!   classifying new pairs; the same kept loaded behind HTTP or JSON lines; the network out to
//!   ONNX and PyTorch; [`ros2`](mod@ros2) the same as a ROS 2 node, frames and regions in,
//!   labelled detections out (feature `ros2`);
//! - [`recorded`], [`sweep`] — a configuration trained as a recorded run; the paper's grid
//!   search, one recorded run per grid point;
//! - [`check`], [`bench`](mod@bench), [`demo`] — the preflight before a run; timing the real
//!   code paths; the whole pipeline on synthetic data.
//!
//! Beside them: [`config`] composes the sections into the configuration file, [`backend`]
//! turns the configured backend into a device (and holds the burn extension flex runs
//! [`kernels`] through), [`atomic`], [`diff`] and [`progress`] serve every stage.

#![warn(clippy::undocumented_unsafe_blocks)]

pub mod atomic;
pub mod backend;
pub mod bench;
pub mod check;
pub mod config;
pub mod data;
pub mod demo;
pub mod diff;
pub mod eval;
pub mod export;
pub mod inference;
pub mod kernels;
pub mod model;
pub mod predict;
pub mod progress;
pub mod recorded;
#[cfg(feature = "ros2")]
pub mod ros2;
pub mod runs;
pub mod serve;
pub mod sweep;
pub mod train;

/// The tool's version.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
/// The git commit the tool was built from ("unknown" outside a checkout; `build.rs`).
pub const COMMIT: &str = env!("RCFUSION_COMMIT");
