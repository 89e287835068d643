//! A `.mat` splits file: any bytes are a matrix or an error, never a panic; a matrix's trials
//! come out or are refused.
#![cfg_attr(fuzzing, no_main)]

rcfusion_fuzz::target!(rcfusion_fuzz::mat_file);
