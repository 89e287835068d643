//! `testinstance_ids.txt`: any text is trials or an error, never a panic.
#![cfg_attr(fuzzing, no_main)]

rcfusion_fuzz::target!(rcfusion_fuzz::split_file);
