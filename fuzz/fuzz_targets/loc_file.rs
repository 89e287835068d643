//! `_loc.txt`: any text is a finite offset or an error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data)
        && let Ok((x, y)) = rcfusion::data::preprocess::parse_loc(text, "fuzz_loc.txt")
    {
        assert!(x.is_finite() && y.is_finite());
    }
});
