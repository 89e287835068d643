//! The integration tests, one binary (as ripgrep's and cargo's are): each module holds the
//! tests of one part of the tool, through the library or the binary; `common` is their support.
//! CONTRIBUTING.md says what each holds and how its inputs are made or fetched.

mod bench;
mod checkpoints;
mod cli_predict;
mod common;
mod configs;
mod deploy;
mod durable;
mod end_to_end;
mod export;
mod faults;
mod import_errors;
mod layout;
mod loader;
mod middlebury;
mod observe;
mod onnx_gru;
mod parity;
mod preprocess;
mod protocol;
mod readers;
mod real_weights;
mod resume;
mod ros2;
mod serve;
mod slurm;
mod sweep;
mod tune;
mod wgpu;
