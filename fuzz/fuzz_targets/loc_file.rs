//! `_loc.txt`: any text is a finite offset or an error, never a panic.
#![cfg_attr(fuzzing, no_main)]

rcfusion_fuzz::target!(rcfusion_fuzz::loc_file);
