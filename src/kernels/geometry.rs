//! The shape of one convolution, and the checks every kernel makes of its buffers against it.

use std::ops::Range;

use serde::{Deserialize, Serialize};

/// The shape of one convolution: input `[batch, channels, height, width]`, weight
/// `[out_channels, channels, kernel[0], kernel[1]]`, symmetric zero padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Geometry {
    pub batch: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub out_channels: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub padding: [usize; 2],
}

impl Geometry {
    /// A square input and kernel, the same stride and padding on both axes.
    pub fn square(
        batch: usize,
        channels: usize,
        size: usize,
        out_channels: usize,
        [kernel, stride, padding]: [usize; 3],
    ) -> Self {
        Self {
            batch,
            channels,
            height: size,
            width: size,
            out_channels,
            kernel: [kernel; 2],
            stride: [stride; 2],
            padding: [padding; 2],
        }
    }

    pub fn out_height(&self) -> usize {
        (self.height + 2 * self.padding[0] - self.kernel[0]) / self.stride[0] + 1
    }

    pub fn out_width(&self) -> usize {
        (self.width + 2 * self.padding[1] - self.kernel[1]) / self.stride[1] + 1
    }

    pub fn positions(&self) -> usize {
        self.out_height() * self.out_width()
    }

    /// Rows of the im2col matrix: one per (input channel, kernel row, kernel column).
    pub fn patch_len(&self) -> usize {
        self.channels * self.kernel[0] * self.kernel[1]
    }

    pub fn input_len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// Elements of the output, `[batch, out_channels, out_height, out_width]`.
    pub fn output_len(&self) -> usize {
        self.batch * self.out_channels * self.positions()
    }

    /// Whether it is a k×k stride-k projection (k > 1), whose kernel windows tile the input
    /// without overlapping.
    pub fn is_patchify(&self) -> bool {
        self.kernel == self.stride && self.kernel != [1, 1]
    }

    pub fn output_shape(&self) -> [usize; 4] {
        [
            self.batch,
            self.out_channels,
            self.out_height(),
            self.out_width(),
        ]
    }

    /// Whether a multiply-add is left to do: an empty batch or map, or no input or output
    /// channels, leave every sum empty.
    pub fn multiplies(&self) -> bool {
        self.batch * self.positions() * self.patch_len() * self.out_channels != 0
    }

    pub fn check_weight(&self, w: &[f32]) {
        assert_eq!(
            w.len(),
            self.out_channels * self.patch_len(),
            "conv weight size"
        );
    }

    pub fn check_input(&self, x: &[f32]) {
        assert_eq!(x.len(), self.batch * self.input_len(), "conv input size");
    }

    pub fn check_output(&self, y: &[f32]) {
        assert_eq!(y.len(), self.output_len(), "conv output-gradient size");
    }
}

/// `channels×height×width → out_channels, k×k/stride pad p, batch n`.
impl std::fmt::Display for Geometry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}×{}×{} → {}, {}×{}/{} pad {}, batch {}",
            self.channels,
            self.height,
            self.width,
            self.out_channels,
            self.kernel[0],
            self.kernel[1],
            self.stride[0],
            self.padding[0],
            self.batch
        )
    }
}

/// The output columns `[lo, hi)` of a row whose input column is `ow * stride + offset - pad`
/// that land inside the input (`0 ≤ iw < width`).
pub fn valid_range(
    out: usize,
    stride: usize,
    offset: usize,
    pad: usize,
    width: usize,
) -> Range<usize> {
    // iw = ow * stride + offset - pad ≥ 0  ⇔  ow ≥ ceil((pad - offset) / stride)
    let lo = if pad > offset {
        (pad - offset).div_ceil(stride)
    } else {
        0
    };
    // iw < width  ⇔  ow * stride < width + pad - offset
    let hi = if width + pad > offset {
        (width + pad - offset).div_ceil(stride)
    } else {
        0
    };
    lo.min(out)..hi.min(out).max(lo.min(out))
}
