//! A dataset list file: any text gives samples and skips or an error, never a panic; every
//! sample it names stays inside the list's folder.
#![cfg_attr(fuzzing, no_main)]

rcfusion_fuzz::target!(rcfusion_fuzz::list_file);
