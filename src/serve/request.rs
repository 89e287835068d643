//! A pair as a request carries it (encoded image bytes), or a full frame with boxes in it
//! (encoded or raw pixels) → the network's input.

use anyhow::{Context, Result, bail};
use base64::Engine;
use base64::engine::{DecodePaddingMode, GeneralPurpose, GeneralPurposeConfig};

use image::RgbImage;

use crate::data::depth::{DepthMap, Intrinsics};
use crate::data::encode::{DepthPixels, depth_map};
use crate::data::image::decode_bytes;
use crate::model::Modality;
use crate::predict::{DecodedPair, Frame, InputSpec, PixelBox, PreparedPair, Region};

/// The largest side a served image may have. Camera frames and crops are far smaller; the
/// limit refuses a PNG whose header claims a huge image before anything is allocated.
pub const MAX_SIDE: u32 = 4096;

/// Standard base64, with or without its `=` padding.
const BASE64: GeneralPurpose = GeneralPurpose::new(
    &base64::alphabet::STANDARD,
    GeneralPurposeConfig::new().with_decode_padding_mode(DecodePaddingMode::Indifferent),
);

/// An encoded image and how errors name it (`input "rgb" [2]`, or its file).
pub struct Encoded {
    pub what: String,
    pub bytes: Vec<u8>,
}

impl Encoded {
    fn decode(&self) -> Result<image::DynamicImage> {
        decode_bytes(&self.bytes, &self.what, MAX_SIDE)
    }

    /// A base64 string's bytes.
    pub fn base64(what: String, text: &str) -> Result<Self> {
        let bytes = BASE64
            .decode(text.trim())
            .with_context(|| format!("{what} is not base64"))?;
        Ok(Self { what, bytes })
    }
}

/// What a depth image holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthKind {
    /// A raw 16-bit millimetre crop, encoded as `preprocess` does.
    Raw,
    /// An already encoded 3-channel image.
    Normals,
}

impl DepthKind {
    pub fn name(self) -> &'static str {
        match self {
            DepthKind::Raw => "depth",
            DepthKind::Normals => "normals",
        }
    }
}

/// One pair of a request: encoded images and, for raw depth, the crop's 1-based corner and
/// the camera's intrinsics (default: the checkpoint's).
pub struct EncodedPair {
    pub rgb: Option<Encoded>,
    pub depth: Option<(DepthKind, Encoded)>,
    pub loc: Option<(f64, f64)>,
    pub intrinsics: Option<Intrinsics>,
}

/// Whether a request with these inputs can be answered by a `modality` model; the message
/// says what is missing.
pub fn check_inputs(modality: Modality, rgb: bool, depth: Option<DepthKind>) -> Result<()> {
    if rgb || modality == Modality::Depth {
        if depth.is_none() && modality != Modality::Rgb {
            bail!(
                "a {} model needs `depth` (raw 16-bit) or `normals`",
                modality.name()
            );
        }
        if depth == Some(DepthKind::Raw) && !rgb {
            bail!("raw `depth` needs its `rgb` crop (both crops are squared together)");
        }
        return Ok(());
    }
    bail!("a {} model needs `rgb`", modality.name())
}

/// Decodes and prepares one pair, within [`MAX_SIDE`].
pub fn prepare(spec: &InputSpec, pair: EncodedPair) -> Result<PreparedPair> {
    let rgb = pair
        .rgb
        .as_ref()
        .map(|e| e.decode().map(|i| i.to_rgb8()))
        .transpose()?;
    let depth = match &pair.depth {
        None => None,
        Some((DepthKind::Normals, e)) => {
            if pair.loc.is_some() {
                bail!("`loc` applies only to raw `depth`, not to `normals`");
            }
            if pair.intrinsics.is_some() {
                bail!("`intrinsics` apply only to raw `depth`, not to `normals`");
            }
            Some(DepthPixels::Encoded(e.decode()?.to_rgb8()))
        }
        Some((DepthKind::Raw, e)) => {
            let (x, y) = pair.loc.unwrap_or((1.0, 1.0));
            Some(DepthPixels::Raw {
                depth: depth_map(e.decode()?, &e.what)?,
                offset: (x - 1.0, y - 1.0),
                mask: None,
            })
        }
    };
    spec.with_intrinsics(pair.intrinsics)
        .prepare(DecodedPair { rgb, depth })
}

/// A full frame's colour image as a request carries it.
pub enum FrameRgb {
    Png(Encoded),
    /// `UINT8 [H, W, 3]`.
    Raw(RgbImage),
}

/// A full frame's raw depth image (millimetres) as a request carries it.
pub enum FrameDepth {
    Png(Encoded),
    /// `UINT16 [H, W]`.
    Raw(DepthMap),
}

/// A full frame, the depth registered to the colour, and the boxes to classify in it (none:
/// the whole frame).
pub struct EncodedFrame {
    pub rgb: FrameRgb,
    pub depth: FrameDepth,
    pub boxes: Option<Vec<PixelBox>>,
    pub intrinsics: Option<Intrinsics>,
}

impl EncodedFrame {
    /// The regions it asks for.
    pub fn len(&self) -> usize {
        self.boxes.as_ref().map_or(1, Vec::len)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Decodes a frame and prepares each of its boxes as `predict --frame-rgb --frame-depth
/// --boxes` does; a box outside the frame refuses the request, naming it.
pub fn prepare_frame(
    spec: &InputSpec,
    frame: EncodedFrame,
) -> Result<(Vec<PreparedPair>, Vec<Region>)> {
    let rgb = match frame.rgb {
        FrameRgb::Png(e) => e.decode()?.to_rgb8(),
        FrameRgb::Raw(image) => image,
    };
    let depth = match frame.depth {
        FrameDepth::Png(e) => depth_map(e.decode()?, &e.what)?,
        FrameDepth::Raw(depth) => depth,
    };
    let image = Frame::new(rgb, depth)?;
    let boxes = frame.boxes.unwrap_or_else(|| vec![image.whole()]);
    let spec = spec.with_intrinsics(frame.intrinsics);
    let mut pairs = Vec::with_capacity(boxes.len());
    let mut regions = Vec::with_capacity(boxes.len());
    for (i, prepared) in spec.prepare_regions(&image, &boxes).into_iter().enumerate() {
        let (region, pair) = prepared.with_context(|| format!("input \"boxes\" [{i}]"))?;
        pairs.push(pair);
        regions.push(region);
    }
    Ok((pairs, regions))
}
