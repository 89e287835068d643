//! A dataset list file: any text gives samples and skips or an error, never a panic; every
//! sample it names stays inside the list's folder.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use rcfusion::data::DataConfig;
use rcfusion::data::lists::list_candidates;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let list = Path::new("/nonexistent/root/list.csv");
    let config = DataConfig::default();
    if let Ok((samples, _)) = list_candidates(text, list, &config) {
        for s in samples {
            assert!(s.rgb.starts_with("/nonexistent/root"), "{:?} escaped", s.rgb);
        }
    }
});
