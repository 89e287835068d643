//! A `.mat` splits file: any bytes are a matrix or an error, never a panic; a matrix's trials
//! come out or are refused.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = rcfusion::data::matfile::parse(data) {
        assert_eq!(m.values.len(), m.rows * m.cols);
        let categories = vec!["apple".to_string(), "ball".to_string()];
        let _ = rcfusion::data::wrgbd::trials_from_matrix(&m, &categories);
    }
});
