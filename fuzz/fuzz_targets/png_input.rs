//! The path a served or predicted image takes: bytes → decoded image (within the pixel
//! limits) → raw depth encoded as `preprocess` does, or an encoded image → network input.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rcfusion::data::image::{decode_bytes, normalised_chw};
use rcfusion::data::preprocess::{DepthPixels, Settings, depth_map, encode_images};
use rcfusion::data::DataConfig;

/// Small enough that one input runs in milliseconds.
const MAX_SIDE: u32 = 256;
const SIZE: usize = 32;

fuzz_target!(|data: &[u8]| {
    let Ok(img) = decode_bytes(data, "fuzz.png", MAX_SIDE) else {
        return;
    };
    assert!(img.width() <= MAX_SIDE && img.height() <= MAX_SIDE);
    let settings = Settings::new(&DataConfig::default(), SIZE);
    let rgb = image::RgbImage::new(img.width(), img.height());
    let depth = match depth_map(img.clone(), "fuzz.png") {
        Ok(depth) => DepthPixels::Raw {
            depth,
            offset: (3.0, 5.0),
            mask: None,
        },
        Err(_) => DepthPixels::Encoded(img.to_rgb8()),
    };
    if let Ok((rgb, normals)) = encode_images(&rgb, depth, &settings) {
        for v in normalised_chw(&rgb, SIZE).into_iter().chain(normalised_chw(&normals, SIZE)) {
            assert!(v.is_finite());
        }
    }
});
