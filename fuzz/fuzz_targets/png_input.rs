//! The path a served or predicted image takes: bytes → decoded image (within the pixel
//! limits) → raw depth encoded as `preprocess` does, or an encoded image → network input.
#![cfg_attr(fuzzing, no_main)]

rcfusion_fuzz::target!(rcfusion_fuzz::png_input);
