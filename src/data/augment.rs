//! Training-time augmentation (`[data.augment]`): flips, quarter turns and zooms drawn per
//! sample and shared by both images of a pair, with a surface-normal image's normals turned
//! with its pixels.

use image::RgbImage;
use image::imageops::{self, FilterType};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::depth::DepthEncoding;

/// Training-time augmentation (`[data.augment]`), drawn per sample and shared by both images
/// of a pair. A key left out is off; a surface-normal image has its normals turned with its
/// pixels, so that it stays the normal image of the transformed surface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Augment {
    pub flip_horizontal: bool,
    pub flip_vertical: bool,
    pub rotate90: bool,
    /// Zoom range (1 = none): above 1 crops in, below 1 shrinks and pads.
    pub scale: [f64; 2],
}

impl Default for Augment {
    fn default() -> Self {
        Self {
            flip_horizontal: false,
            flip_vertical: false,
            rotate90: false,
            scale: [1.0, 1.0],
        }
    }
}

impl Augment {
    /// What the paper uses on JHUIT-50 and OCID: scaling, both flips and 90° rotations.
    pub fn paper() -> Self {
        Self {
            flip_horizontal: true,
            flip_vertical: true,
            rotate90: true,
            scale: [0.8, 1.25],
        }
    }
}

/// One draw of the augmentation.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Draw {
    flip_h: bool,
    flip_v: bool,
    quarter_turns: u8,
    zoom: f64,
}

impl Augment {
    fn draw(&self, rng: &mut impl Rng) -> Draw {
        let [lo, hi] = self.scale;
        Draw {
            flip_h: self.flip_horizontal && rng.random(),
            flip_v: self.flip_vertical && rng.random(),
            quarter_turns: if self.rotate90 {
                rng.random_range(0..4)
            } else {
                0
            },
            zoom: if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            },
        }
    }
}

impl Augment {
    /// A pair augmented by one draw from `rng`: the same geometry for both images, the depth
    /// image's colours turned as its `encoding` needs and its border padded with its neutral
    /// colour.
    pub fn pair(
        &self,
        rng: &mut impl Rng,
        rgb: &RgbImage,
        depth: &RgbImage,
        encoding: DepthEncoding,
    ) -> (RgbImage, RgbImage) {
        let colours = match encoding {
            DepthEncoding::SurfaceNormals => Colours::Normals,
            DepthEncoding::Jet => Colours::Kept,
        };
        let d = self.draw(rng);
        (
            apply(rgb, &d, [0, 0, 0], Colours::Kept),
            apply(depth, &d, encoding.padding(), colours),
        )
    }
}

/// How an image's colours follow a geometric transform.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Colours {
    /// Unchanged (RGB, jet-coded depth).
    Kept,
    /// Surface normals, `(n + 1) / 2 · 255` with x right and y down: a mirror negates the
    /// component across it and a quarter turn turns (n_x, n_y) with the pixels.
    Normals,
}

/// `255 − c` is the colour of the negated component: (−n + 1) / 2 · 255 = 255 − (n + 1) / 2 · 255.
fn turn_normals(img: &mut RgbImage, d: &Draw) {
    for pixel in img.pixels_mut() {
        let [mut r, mut g, b] = pixel.0;
        if d.flip_h {
            r = 255 - r;
        }
        if d.flip_v {
            g = 255 - g;
        }
        // A clockwise quarter turn (x right, y down) takes (n_x, n_y) to (−n_y, n_x).
        for _ in 0..d.quarter_turns {
            (r, g) = (255 - g, r);
        }
        pixel.0 = [r, g, b];
    }
}

fn apply(img: &RgbImage, d: &Draw, pad: [u8; 3], colours: Colours) -> RgbImage {
    let mut img = img.clone();
    if d.flip_h {
        imageops::flip_horizontal_in_place(&mut img);
    }
    if d.flip_v {
        imageops::flip_vertical_in_place(&mut img);
    }
    img = match d.quarter_turns {
        1 => imageops::rotate90(&img),
        2 => imageops::rotate180(&img),
        3 => imageops::rotate270(&img),
        _ => img,
    };
    if colours == Colours::Normals {
        turn_normals(&mut img, d);
    }
    let side = img.width();
    if (d.zoom - 1.0).abs() < 1e-6 {
        return img;
    }
    if d.zoom > 1.0 {
        let crop = ((side as f64 / d.zoom).round() as u32).clamp(1, side);
        let off = (side - crop) / 2;
        let view = imageops::crop_imm(&img, off, off, crop, crop).to_image();
        imageops::resize(&view, side, side, FilterType::Triangle)
    } else {
        let inner = ((side as f64 * d.zoom).round() as u32).clamp(1, side);
        let small = imageops::resize(&img, inner, inner, FilterType::Triangle);
        let mut canvas = RgbImage::from_pixel(side, side, image::Rgb(pad));
        let off = ((side - inner) / 2) as i64;
        imageops::replace(&mut canvas, &small, off, off);
        canvas
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn augmentation_is_the_same_geometry_for_both_images() {
        let mut img = RgbImage::from_pixel(32, 32, image::Rgb([10, 10, 10]));
        img.put_pixel(3, 5, image::Rgb([255, 255, 255]));
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let aug = Augment {
            scale: [1.0, 1.0],
            ..Augment::paper()
        };
        for _ in 0..16 {
            let d = aug.draw(&mut rng);
            let a = apply(&img, &d, [0, 0, 0], Colours::Kept);
            let b = apply(&img, &d, [128, 128, 255], Colours::Kept);
            assert_eq!(a, b, "{d:?}");
        }
    }

    #[test]
    fn zoom_out_pads_with_the_given_colour() {
        let img = RgbImage::from_pixel(32, 32, image::Rgb([10, 20, 30]));
        let d = Draw {
            flip_h: false,
            flip_v: false,
            quarter_turns: 0,
            zoom: 0.5,
        };
        let out = apply(&img, &d, [128, 128, 255], Colours::Kept);
        assert_eq!(out.get_pixel(0, 0).0, [128, 128, 255]);
        assert_eq!(out.get_pixel(16, 16).0, [10, 20, 30]);
    }

    /// Flipping or turning a surface-normal image must give the normal image of the flipped
    /// or turned surface. The crop is centred on the principal point, so that a mirror or a
    /// quarter turn of the crop is one of the scene; the scene, a sphere off the axis, is not
    /// symmetric, so every transform moves it.
    #[test]
    fn transformed_normals_are_the_normals_of_the_transformed_surface() {
        use crate::data::depth::{DepthMap, Intrinsics, encode};
        use image::{ImageBuffer, Luma};

        let n = 48u32;
        let k = Intrinsics::default();
        let half = (n as f64 - 1.0) / 2.0;
        let offset = (k.cx - half, k.cy - half);
        let (centre, radius) = ([25.0f64, -15.0, 600.0], 150.0f64);
        let depth: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(n, n, |x, y| {
            // The nearest intersection of the pixel's ray t·(rx, ry, 1) with the sphere.
            let (rx, ry) = (
                (offset.0 + x as f64 - k.cx) / k.fx,
                (offset.1 + y as f64 - k.cy) / k.fy,
            );
            let a = rx * rx + ry * ry + 1.0;
            let b = rx * centre[0] + ry * centre[1] + centre[2];
            let c = centre.iter().map(|v| v * v).sum::<f64>() - radius * radius;
            let t = (b - (b * b - a * c).sqrt()) / a;
            Luma([t.round() as u16])
        });
        let normals_of = |d: &ImageBuffer<Luma<u16>, Vec<u16>>| {
            let map = DepthMap::new(n as usize, n as usize, d.as_raw().clone());
            encode(&map, offset, &k, DepthEncoding::SurfaceNormals, None).unwrap()
        };
        let original = normals_of(&depth);
        let largest_difference = |a: &RgbImage, b: &RgbImage| {
            a.as_raw()
                .iter()
                .zip(b.as_raw())
                .map(|(&p, &q)| (p as i32 - q as i32).abs())
                .max()
                .unwrap()
        };
        for draw in 0..16u8 {
            let d = Draw {
                flip_h: draw & 1 != 0,
                flip_v: draw & 2 != 0,
                quarter_turns: draw >> 2,
                zoom: 1.0,
            };
            let mut surface = depth.clone();
            if d.flip_h {
                imageops::flip_horizontal_in_place(&mut surface);
            }
            if d.flip_v {
                imageops::flip_vertical_in_place(&mut surface);
            }
            let surface = match d.quarter_turns {
                1 => imageops::rotate90(&surface),
                2 => imageops::rotate180(&surface),
                3 => imageops::rotate270(&surface),
                _ => surface,
            };
            let want = normals_of(&surface);
            let got = apply(&original, &d, NEUTRAL, Colours::Normals);
            // Rounding (n + 1) / 2 · 255 and 255 minus it may part by one level.
            let e = largest_difference(&got, &want);
            assert!(e <= 1, "{d:?}: colours differ by up to {e}");
            // Moving the pixels alone is not enough, and the test can tell (both flips and a
            // half turn move nothing).
            let moved = apply(&original, &d, NEUTRAL, Colours::Kept);
            if moved != original {
                assert!(largest_difference(&moved, &want) > 20, "{d:?}");
            }
        }
    }

    const NEUTRAL: [u8; 3] = [128, 128, 255];
}
