//! The configuration file: any text is a checked config or an error, never a panic.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = rcfusion::config::Config::parse(text, "fuzz.toml", Path::new("/nonexistent"));
    }
});
