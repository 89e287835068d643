//! A raw pair as the network sees it: the depth crop decoded as millimetres, encoded as the
//! processed set's settings say (with the crop's place in its frame), and both images squared
//! and resized. `preprocess`, `predict` and `serve` all go through here, so that a deployed
//! model sees its inputs exactly as training did.

use std::path::Path;

use anyhow::{Context, Result, anyhow, bail};
use image::imageops::FilterType;
use image::{DynamicImage, GrayImage, RgbImage};

use super::config::Square;
use super::dataset::{DepthSource, Location, RawSample};
use super::depth::{DepthMap, encode};
use super::processed::Settings;

/// A decoded image, within the pixel limits; `what` names it in errors.
pub fn open_image(path: &Path, what: &str) -> Result<DynamicImage> {
    super::image::decode(path, what)
}

/// A decoded image as millimetre depth: it must be single-channel 16-bit. `what` names the
/// image in errors.
pub fn depth_map(img: DynamicImage, what: &str) -> Result<DepthMap> {
    match img {
        DynamicImage::ImageLuma16(img) => Ok(DepthMap::new(
            img.width() as usize,
            img.height() as usize,
            img.into_raw(),
        )),
        DynamicImage::ImageLuma8(_) => {
            bail!("{what} is 8-bit; expected 16-bit millimetres")
        }
        other => bail!(
            "{what} is {:?}; expected 16-bit grey millimetres",
            other.color()
        ),
    }
}

/// Reads a raw depth crop file.
pub fn read_depth(path: &Path) -> Result<DepthMap> {
    depth_map(
        open_image(path, "depth crop")?,
        &format!("depth crop {}", path.display()),
    )
}

/// A `_loc.txt` file's `x,y`, the crop's 1-based top-left corner in the full frame → 0-based
/// offset; `origin` names the file in errors.
pub fn parse_loc(text: &str, origin: &str) -> Result<(f64, f64)> {
    let parse = || -> Option<(f64, f64)> {
        let (x, y) = text.trim().split_once(',')?;
        Some((x.trim().parse().ok()?, y.trim().parse().ok()?))
    };
    let (x, y) = parse()
        .filter(|(x, y): &(f64, f64)| x.is_finite() && y.is_finite())
        .ok_or_else(|| anyhow!("{origin}: expected `x,y`, found {:?}", text.trim()))?;
    Ok((x - 1.0, y - 1.0))
}

fn read_loc(path: &Path) -> Result<(f64, f64)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_loc(&text, &path.display().to_string())
}

/// The 0-based offset of a crop in its frame (0, 0 where its location is not known).
pub fn crop_offset(loc: Option<&Location>) -> Result<(f64, f64)> {
    match loc {
        Some(Location::File(path)) => read_loc(path),
        Some(Location::Corner(x, y)) => Ok((x - 1.0, y - 1.0)),
        None => Ok((0.0, 0.0)),
    }
}

/// An RGB crop squared (`settings.square`, black padding) and resized, as `preprocess` writes
/// it.
pub fn fit_rgb(img: &RgbImage, settings: &Settings) -> RgbImage {
    fit(img, settings.image_size as u32, settings.square, [0, 0, 0])
}

/// An encoded depth image squared (`settings.square`, padded with the encoding's neutral
/// colour) and resized, as `preprocess` writes it.
pub fn fit_encoded(img: &RgbImage, settings: &Settings) -> RgbImage {
    fit(
        img,
        settings.image_size as u32,
        settings.square,
        settings.depth_encoding.padding(),
    )
}

/// Squares (pad or stretch) and resizes to `size`.
fn fit(img: &RgbImage, size: u32, square: Square, pad: [u8; 3]) -> RgbImage {
    let squared;
    let img = match square {
        Square::Stretch => img,
        Square::Pad if img.width() == img.height() => img,
        Square::Pad => {
            let side = img.width().max(img.height());
            let mut canvas = RgbImage::from_pixel(side, side, image::Rgb(pad));
            let (x, y) = ((side - img.width()) / 2, (side - img.height()) / 2);
            image::imageops::replace(&mut canvas, img, x as i64, y as i64);
            squared = canvas;
            &squared
        }
    };
    image::imageops::resize(img, size, size, FilterType::Triangle)
}

/// The depth side of a pair, decoded: raw millimetres with the crop's offset in its frame and
/// its mask (where used), or an already encoded 3-channel image.
pub enum DepthPixels {
    Raw {
        depth: DepthMap,
        offset: (f64, f64),
        mask: Option<GrayImage>,
    },
    Encoded(RgbImage),
}

/// Encodes a decoded pair into the network's two images: raw depth encoded as `settings` say,
/// then both squared and resized. The two must be the same size.
pub fn encode_images(
    rgb: &RgbImage,
    depth: DepthPixels,
    settings: &Settings,
) -> Result<(RgbImage, RgbImage)> {
    let dims = (rgb.width() as usize, rgb.height() as usize);
    let encoded = match depth {
        DepthPixels::Raw {
            depth,
            offset,
            mask,
        } => {
            if dims != (depth.width, depth.height) {
                bail!(
                    "RGB crop is {}×{} but depth crop is {}×{}",
                    dims.0,
                    dims.1,
                    depth.width,
                    depth.height
                );
            }
            if let Some(m) = &mask
                && (m.width() as usize, m.height() as usize) != dims
            {
                bail!(
                    "mask is {}×{} but the crops are {}×{}",
                    m.width(),
                    m.height(),
                    dims.0,
                    dims.1
                );
            }
            encode(
                &depth,
                offset,
                &settings.intrinsics,
                settings.depth_encoding,
                mask.as_ref(),
            )?
        }
        DepthPixels::Encoded(img) => {
            if (img.width() as usize, img.height() as usize) != dims {
                bail!(
                    "RGB crop is {}×{} but depth image is {}×{}",
                    dims.0,
                    dims.1,
                    img.width(),
                    img.height()
                );
            }
            img
        }
    };
    Ok((fit_rgb(rgb, settings), fit_encoded(&encoded, settings)))
}

/// Encodes one raw sample into its pair of output images.
pub fn encode_pair(raw: &RawSample, settings: &Settings) -> Result<(RgbImage, RgbImage)> {
    let rgb = open_image(&raw.rgb, "RGB crop")?.to_rgb8();
    let (depth, path) = match &raw.depth {
        DepthSource::Raw { depth, mask, loc } => {
            let mask = match (settings.use_mask, mask) {
                (false, _) => None,
                (true, Some(p)) => Some(open_image(p, "mask")?.to_luma8()),
                (true, None) => bail!("use_mask is set but this dataset has no masks"),
            };
            let pixels = DepthPixels::Raw {
                depth: read_depth(depth)?,
                offset: crop_offset(loc.as_ref())?,
                mask,
            };
            (pixels, depth)
        }
        DepthSource::Encoded(path) => (
            DepthPixels::Encoded(open_image(path, "depth image")?.to_rgb8()),
            path,
        ),
    };
    encode_images(&rgb, depth, settings).with_context(|| format!("{}", path.display()))
}
