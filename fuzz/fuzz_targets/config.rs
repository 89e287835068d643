//! The configuration file: any text is a checked config or an error, never a panic.
#![cfg_attr(fuzzing, no_main)]

rcfusion_fuzz::target!(rcfusion_fuzz::config);
