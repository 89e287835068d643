//! A pair as a request carries it (encoded image bytes) → the network's input.

use anyhow::{Context, Result, bail};
use base64::Engine;
use base64::engine::{DecodePaddingMode, GeneralPurpose, GeneralPurposeConfig};

use crate::data::depth::Intrinsics;
use crate::data::encode::{DepthPixels, depth_map};
use crate::data::image::decode_bytes;
use crate::model::Modality;
use crate::predict::{DecodedPair, InputSpec, PreparedPair};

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
    let image = |e: &Encoded| decode_bytes(&e.bytes, &e.what, MAX_SIDE);
    let rgb = pair
        .rgb
        .as_ref()
        .map(|e| image(e).map(|i| i.to_rgb8()))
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
            Some(DepthPixels::Encoded(image(e)?.to_rgb8()))
        }
        Some((DepthKind::Raw, e)) => {
            let (x, y) = pair.loc.unwrap_or((1.0, 1.0));
            Some(DepthPixels::Raw {
                depth: depth_map(image(e)?, &e.what)?,
                offset: (x - 1.0, y - 1.0),
                mask: None,
            })
        }
    };
    spec.with_intrinsics(pair.intrinsics)
        .prepare(DecodedPair { rgb, depth })
}
