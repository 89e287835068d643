//! Images to network input: pixels → [0, 1] → per-channel ImageNet normalisation, channel order
//! R, G, B, for both streams (a surface-normal image is treated as an RGB image).

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use image::imageops::FilterType;
use image::{DynamicImage, Limits, RgbImage};

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The largest side an input image may declare. Crops and camera frames are far smaller; the
/// limit refuses a file whose header claims a huge image (a PNG bomb) before any pixel is
/// allocated, and the decoder's own allocation cap backs it up.
pub const MAX_SIDE: u32 = 16_384;

/// Decodes an image file within [`MAX_SIDE`] and the decoder's allocation cap; `what` names
/// the file's role in errors.
pub fn decode(path: &Path, what: &str) -> Result<DynamicImage> {
    let reader = image::ImageReader::open(path)
        .with_context(|| match broken_link(path) {
            Some(target) => format!(
                "{what} {} is a broken link (to {})",
                path.display(),
                target.display()
            ),
            None => format!("cannot open {what} {}", path.display()),
        })?
        .with_guessed_format()
        .with_context(|| format!("cannot read {what} {}", path.display()))?;
    within_limits(reader, MAX_SIDE)
        .map_err(|e| anyhow::anyhow!("{what} {} is not a readable image: {e}", path.display()))
}

/// Where `path` points, when it is a link to nothing.
pub fn broken_link(path: &Path) -> Option<std::path::PathBuf> {
    let target = std::fs::read_link(path).ok()?;
    (!path.exists()).then_some(target)
}

/// Decodes an encoded image held in memory (a request body's PNG), no side over `max_side`;
/// `what` names it in errors.
pub fn decode_bytes(bytes: &[u8], what: &str, max_side: u32) -> Result<DynamicImage> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .with_context(|| format!("cannot read {what}"))?;
    if reader.format().is_none() {
        bail!("{what} is not an image (expected PNG)");
    }
    within_limits(reader, max_side)
        .map_err(|e| anyhow::anyhow!("{what} is not a readable image: {e}"))
}

fn within_limits<R: std::io::BufRead + std::io::Seek>(
    mut reader: image::ImageReader<R>,
    max_side: u32,
) -> image::ImageResult<DynamicImage> {
    let mut limits = Limits::default();
    limits.max_image_width = Some(max_side);
    limits.max_image_height = Some(max_side);
    reader.limits(limits);
    reader.decode()
}

/// Reads an image file as 8-bit RGB; the error names the file and what is wrong with it.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    if !path.is_file() {
        bail!("image {} does not exist", path.display());
    }
    Ok(decode(path, "image")?.to_rgb8())
}

/// Resizes to `size`×`size` when needed (bilinear), then normalises into a CHW `Vec`.
pub fn normalised_chw(img: &RgbImage, size: usize) -> Vec<f32> {
    let s = size as u32;
    let resized;
    let img = if img.width() == s && img.height() == s {
        img
    } else {
        resized = image::imageops::resize(img, s, s, FilterType::Triangle);
        &resized
    };
    let plane = size * size;
    let mut out = vec![0.0f32; 3 * plane];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            let v = px.0[c] as f32 / 255.0;
            out[c * plane + i] = (v - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    out
}

/// Stacks normalised CHW images into a `[B, 3, S, S]` tensor.
pub fn batch<I: AsRef<[f32]>>(images: &[I], size: usize, device: &Device) -> Tensor<4> {
    let data: Vec<f32> = images
        .iter()
        .flat_map(|i| i.as_ref().iter().copied())
        .collect();
    Tensor::from_data(TensorData::new(data, [images.len(), 3, size, size]), device)
}

/// Reads one image file straight into a `[1, 3, S, S]` input tensor.
pub fn input_from_file(path: &Path, size: usize, device: &Device) -> Result<Tensor<4>> {
    let img = read_rgb(path)?;
    Ok(batch(&[normalised_chw(&img, size)], size, device))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_is_imagenet_per_channel_in_rgb_order() {
        let img = RgbImage::from_pixel(32, 32, image::Rgb([255, 0, 128]));
        let v = normalised_chw(&img, 32);
        let plane = 32 * 32;
        assert!((v[0] - (1.0 - 0.485) / 0.229).abs() < 1e-6);
        assert!((v[plane] - (0.0 - 0.456) / 0.224).abs() < 1e-6);
        assert!((v[2 * plane] - (128.0 / 255.0 - 0.406) / 0.225).abs() < 1e-6);
    }

    #[test]
    fn other_sizes_are_resized() {
        let img = RgbImage::from_pixel(50, 20, image::Rgb([10, 20, 30]));
        assert_eq!(normalised_chw(&img, 32).len(), 3 * 32 * 32);
    }

    #[test]
    fn unreadable_image_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("broken.png");
        std::fs::write(&bad, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let msg = format!("{:#}", read_rgb(&bad).unwrap_err());
        assert!(msg.contains("broken.png"), "{msg}");
        let msg = format!(
            "{:#}",
            read_rgb(&dir.path().join("absent.png")).unwrap_err()
        );
        assert!(
            msg.contains("absent.png") && msg.contains("does not exist"),
            "{msg}"
        );
    }
}
