//! Full camera frames and pixel boxes in them, as a robot's camera driver and detector give
//! them: each box is cut from the colour frame and the registered raw depth frame, and its
//! place in the frame is the crop's location, so that its surface normals are back-projected
//! as `preprocess` does for a Washington crop and its `_loc.txt`.

use std::path::Path;

use anyhow::{Context, Result, bail};
use image::RgbImage;
use serde::Serialize;
use serde_json::Value;

use super::DecodedPair;
use crate::data::depth::DepthMap;
use crate::data::encode::{DepthPixels, read_depth};
use crate::data::image::read_rgb;

/// A box in a frame as asked: top-left corner `x`, `y` (0-based pixels) and size; it may
/// reach past the frame's edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelBox {
    pub x: i64,
    pub y: i64,
    pub width: i64,
    pub height: i64,
}

impl PixelBox {
    /// `[x, y, w, h]` from four integers; `what` names the box in errors.
    pub fn from_values(values: &[i64], what: &str) -> Result<PixelBox> {
        let &[x, y, width, height] = values else {
            bail!(
                "{what}: a box is [x, y, w, h], four integers; got {} values",
                values.len()
            );
        };
        if width <= 0 || height <= 0 {
            bail!("{what}: [{x}, {y}, {width}, {height}] has no area (w and h must be positive)");
        }
        Ok(PixelBox {
            x,
            y,
            width,
            height,
        })
    }

    pub fn as_array(self) -> [i64; 4] {
        [self.x, self.y, self.width, self.height]
    }
}

/// The boxes of a JSON file: a list of `[x, y, w, h]`, or `{"boxes": [...]}`.
pub fn read_boxes(path: &Path) -> Result<Vec<PixelBox>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read boxes {}", path.display()))?;
    let value: Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let list = match &value {
        Value::Array(list) => list,
        Value::Object(o) => o
            .get("boxes")
            .and_then(Value::as_array)
            .with_context(|| format!("{}: an object must hold a \"boxes\" list", path.display()))?,
        _ => bail!(
            "{}: expected a list of [x, y, w, h] boxes or {{\"boxes\": [...]}}",
            path.display()
        ),
    };
    list.iter()
        .enumerate()
        .map(|(i, b)| {
            let what = format!("{} box {}", path.display(), i + 1);
            let values: Vec<i64> = b
                .as_array()
                .and_then(|a| a.iter().map(Value::as_i64).collect())
                .with_context(|| format!("{what}: expected [x, y, w, h] integers, got {b}"))?;
            PixelBox::from_values(&values, &what)
        })
        .collect()
}

/// The part of a box inside its frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Region {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
    /// Whether the box reached past the frame and was cut down to this.
    pub clipped: bool,
}

impl Region {
    pub fn as_array(self) -> [u32; 4] {
        [self.x, self.y, self.width, self.height]
    }
}

/// A colour frame and the raw depth frame registered to it (millimetres, same size).
pub struct Frame {
    rgb: RgbImage,
    depth: DepthMap,
}

impl Frame {
    pub fn new(rgb: RgbImage, depth: DepthMap) -> Result<Frame> {
        if (rgb.width() as usize, rgb.height() as usize) != (depth.width, depth.height) {
            bail!(
                "the colour frame is {}×{} but the depth frame is {}×{}: depth must be registered to colour",
                rgb.width(),
                rgb.height(),
                depth.width,
                depth.height
            );
        }
        Ok(Frame { rgb, depth })
    }

    /// A colour PNG and a 16-bit millimetre depth PNG.
    pub fn read(rgb: &Path, depth: &Path) -> Result<Frame> {
        let frame = Frame::new(read_rgb(rgb)?, read_depth(depth)?);
        frame.with_context(|| format!("{} and {}", rgb.display(), depth.display()))
    }

    /// The whole frame as one box.
    pub fn whole(&self) -> PixelBox {
        PixelBox {
            x: 0,
            y: 0,
            width: self.rgb.width() as i64,
            height: self.rgb.height() as i64,
        }
    }

    /// The part of `b` inside the frame; an error where it has none.
    pub fn clip(&self, b: PixelBox) -> Result<Region> {
        let (w, h) = (self.rgb.width() as i64, self.rgb.height() as i64);
        let (right, bottom) = (b.x.saturating_add(b.width), b.y.saturating_add(b.height));
        let (x0, y0) = (b.x.max(0), b.y.max(0));
        let (x1, y1) = (right.min(w), bottom.min(h));
        if x1 <= x0 || y1 <= y0 {
            bail!(
                "box [{}, {}, {}, {}] lies outside the {w}×{h} frame",
                b.x,
                b.y,
                b.width,
                b.height
            );
        }
        Ok(Region {
            x: x0 as u32,
            y: y0 as u32,
            width: (x1 - x0) as u32,
            height: (y1 - y0) as u32,
            clipped: (x0, y0, x1, y1) != (b.x, b.y, right, bottom),
        })
    }

    /// The region's colour and raw depth crops, the depth located at the region's corner.
    pub fn cut(&self, r: Region) -> DecodedPair {
        let rgb = image::imageops::crop_imm(&self.rgb, r.x, r.y, r.width, r.height).to_image();
        let (x, y, w) = (r.x as usize, r.y as usize, r.width as usize);
        let mm = (y..y + r.height as usize)
            .flat_map(|row| {
                let start = row * self.depth.width + x;
                self.depth.mm[start..start + w].iter().copied()
            })
            .collect();
        DecodedPair {
            rgb: Some(rgb),
            depth: Some(DepthPixels::Raw {
                depth: DepthMap::new(w, r.height as usize, mm),
                offset: (r.x as f64, r.y as f64),
                mask: None,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> Frame {
        let rgb = RgbImage::from_fn(6, 4, |x, y| image::Rgb([x as u8, y as u8, 0]));
        let mm = (0..24).map(|i| 1000 + i as u16).collect();
        Frame::new(rgb, DepthMap::new(6, 4, mm)).unwrap()
    }

    #[test]
    fn a_box_is_clipped_to_the_frame_and_cut_from_both_images_at_its_place() {
        let f = frame();
        let r = f
            .clip(PixelBox {
                x: 4,
                y: -1,
                width: 5,
                height: 3,
            })
            .unwrap();
        assert_eq!(r.as_array(), [4, 0, 2, 2]);
        assert!(r.clipped);
        let inside = f
            .clip(PixelBox {
                x: 1,
                y: 1,
                width: 2,
                height: 2,
            })
            .unwrap();
        assert!(!inside.clipped);
        let pair = f.cut(r);
        assert_eq!(pair.rgb.as_ref().unwrap().get_pixel(1, 1).0, [5, 1, 0]);
        let Some(DepthPixels::Raw { depth, offset, .. }) = pair.depth else {
            panic!("raw depth");
        };
        assert_eq!(offset, (4.0, 0.0));
        assert_eq!(depth.mm, vec![1004, 1005, 1010, 1011]);
        let outside = f.clip(PixelBox {
            x: 6,
            y: 0,
            width: 2,
            height: 2,
        });
        assert!(format!("{:#}", outside.unwrap_err()).contains("outside the 6×4 frame"));
        // A box whose size overflows i64 is clipped, not a panic.
        let huge = f
            .clip(PixelBox {
                x: 2,
                y: 1,
                width: i64::MAX,
                height: i64::MAX,
            })
            .unwrap();
        assert_eq!(huge.as_array(), [2, 1, 4, 3]);
        assert!(huge.clipped);
    }

    #[test]
    fn boxes_are_read_as_a_list_or_an_object_and_bad_ones_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.json");
        std::fs::write(&path, "{\"boxes\": [[1, 2, 3, 4], [0, 0, 5, 5]]}").unwrap();
        let boxes = read_boxes(&path).unwrap();
        assert_eq!(boxes[1].as_array(), [0, 0, 5, 5]);
        std::fs::write(&path, "[[1, 2, 3]]").unwrap();
        let err = format!("{:#}", read_boxes(&path).unwrap_err());
        assert!(
            err.contains("box 1") && err.contains("four integers"),
            "{err}"
        );
        std::fs::write(&path, "[[1, 2, 0, 4]]").unwrap();
        let err = format!("{:#}", read_boxes(&path).unwrap_err());
        assert!(err.contains("no area"), "{err}");
    }
}
