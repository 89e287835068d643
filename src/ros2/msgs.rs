//! The ROS 2 messages the node reads and writes, field for field in their `.msg` order (CDR
//! has no field names: the order is the wire format), and what they become.

use anyhow::{Result, bail};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::data::depth::{DepthMap, Intrinsics};
use crate::predict::{Frame, PixelBox, Prediction};

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the epoch, for comparing stamps.
    pub fn nanos(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/Image`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    /// Bytes per row, at least `width` times the pixel's size.
    pub step: u32,
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    /// The row-major 3×3 camera matrix: fx 0 cx / 0 fy cy / 0 0 1.
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

impl CameraInfo {
    pub fn intrinsics(&self) -> Result<Intrinsics> {
        let k = &self.k;
        Intrinsics::from_values([k[0], k[4], k[2], k[5]])
    }
}

/// `vision_msgs/msg/Point2D`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point2D {
    pub x: f64,
    pub y: f64,
}

/// `vision_msgs/msg/Pose2D` (vision_msgs 4, ROS 2 Humble on; the same bytes as the
/// `geometry_msgs/Pose2D` of earlier versions).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2D {
    pub position: Point2D,
    pub theta: f64,
}

/// `vision_msgs/msg/BoundingBox2D`: a box by its centre and size, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BoundingBox2D {
    pub center: Pose2D,
    pub size_x: f64,
    pub size_y: f64,
}

impl BoundingBox2D {
    /// The box around pixels `[x, x + w) × [y, y + h)`.
    pub fn of(b: PixelBox) -> Self {
        let (w, h) = (b.width as f64, b.height as f64);
        BoundingBox2D {
            center: Pose2D {
                position: Point2D {
                    x: b.x as f64 + w / 2.0,
                    y: b.y as f64 + h / 2.0,
                },
                theta: 0.0,
            },
            size_x: w,
            size_y: h,
        }
    }

    /// The pixels the box covers (its edges rounded to the nearest pixel boundary); an error
    /// for a box that is not finite, has no area or is rotated.
    pub fn pixels(&self) -> Result<PixelBox> {
        let Point2D { x, y } = self.center.position;
        let values = [x, y, self.size_x, self.size_y, self.center.theta];
        if !values.iter().all(|v| v.is_finite()) || self.center.theta != 0.0 {
            bail!(
                "a region must be an upright box with finite centre and size; got centre ({x}, {y}), size {} × {}, theta {}",
                self.size_x,
                self.size_y,
                self.center.theta
            );
        }
        let (left, top) = (
            (x - self.size_x / 2.0).round(),
            (y - self.size_y / 2.0).round(),
        );
        let (right, bottom) = (
            (x + self.size_x / 2.0).round(),
            (y + self.size_y / 2.0).round(),
        );
        // Casts saturate, so a box of absurd size clips rather than wraps.
        PixelBox::from_values(
            &[
                left as i64,
                top as i64,
                (right - left) as i64,
                (bottom - top) as i64,
            ],
            "region",
        )
    }
}

/// `vision_msgs/msg/ObjectHypothesis`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ObjectHypothesis {
    pub class_id: String,
    pub score: f64,
}

/// `geometry_msgs/msg/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    // serde derives arrays up to 32 long; CDR writes a fixed array as its elements alone,
    // which two 18-element halves are too.
    pub covariance: ([f64; 18], [f64; 18]),
}

impl Default for PoseWithCovariance {
    fn default() -> Self {
        PoseWithCovariance {
            pose: Pose::default(),
            covariance: ([0.0; 18], [0.0; 18]),
        }
    }
}

/// `vision_msgs/msg/ObjectHypothesisWithPose`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ObjectHypothesisWithPose {
    pub hypothesis: ObjectHypothesis,
    pub pose: PoseWithCovariance,
}

/// `vision_msgs/msg/Detection2D`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Detection2D {
    pub header: Header,
    pub results: Vec<ObjectHypothesisWithPose>,
    pub bbox: BoundingBox2D,
    pub id: String,
}

impl Detection2D {
    /// A region's detection: its box and id as given, the classes most probable first.
    pub fn answered(header: &Header, bbox: BoundingBox2D, id: String, p: &Prediction) -> Self {
        let results = p
            .top
            .iter()
            .map(|r| ObjectHypothesisWithPose {
                hypothesis: ObjectHypothesis {
                    class_id: r.label.clone(),
                    score: f64::from(r.probability),
                },
                pose: PoseWithCovariance::default(),
            })
            .collect();
        Detection2D {
            header: header.clone(),
            results,
            bbox,
            id,
        }
    }
}

/// `vision_msgs/msg/Detection2DArray`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Detection2DArray {
    pub header: Header,
    pub detections: Vec<Detection2D>,
}

impl Image {
    /// The image's rows of `width * bytes` bytes each, after checking that `data` holds them.
    fn rows(&self, bytes: usize) -> Result<impl Iterator<Item = &[u8]>> {
        let (w, h, step) = (
            self.width as usize,
            self.height as usize,
            self.step as usize,
        );
        if w == 0 || h == 0 {
            bail!("a {}×{} {} image has no pixels", w, h, self.encoding);
        }
        if step < w * bytes {
            bail!(
                "step {step} is less than a row of {w} {} pixels ({} bytes)",
                self.encoding,
                w * bytes
            );
        }
        // The last row needs only its pixels, not the padding after them.
        let needed = step * (h - 1) + w * bytes;
        if self.data.len() < needed {
            bail!(
                "{} bytes of data for a {w}×{h} {} image with step {step} (needs {needed})",
                self.data.len(),
                self.encoding
            );
        }
        Ok((0..h).map(move |row| &self.data[row * step..row * step + w * bytes]))
    }

    /// A colour image: `rgb8` or `bgr8`, or with alpha (`rgba8`, `bgra8`, as the Azure
    /// Kinect driver publishes), which is dropped.
    pub fn to_rgb(&self) -> Result<RgbImage> {
        let (bytes, [r, g, b]) = match self.encoding.as_str() {
            "rgb8" => (3, [0, 1, 2]),
            "bgr8" => (3, [2, 1, 0]),
            "rgba8" => (4, [0, 1, 2]),
            "bgra8" => (4, [2, 1, 0]),
            other => bail!("colour encoding {other:?} is not rgb8, bgr8, rgba8 or bgra8"),
        };
        let mut pixels = Vec::with_capacity(self.width as usize * self.height as usize * 3);
        for row in self.rows(bytes)? {
            if bytes == 3 && r == 0 {
                pixels.extend_from_slice(row);
            } else {
                pixels.extend(row.chunks_exact(bytes).flat_map(|p| [p[r], p[g], p[b]]));
            }
        }
        Ok(RgbImage::from_raw(self.width, self.height, pixels).expect("one row of pixels per row"))
    }

    /// A depth image in millimetres: `16UC1` (or `mono16`) millimetres, or `32FC1` metres
    /// (rounded to the millimetre; not finite, negative or beyond 65.535 m is no reading, 0).
    pub fn to_depth(&self) -> Result<DepthMap> {
        let big = self.is_bigendian != 0;
        let mut mm = Vec::with_capacity(self.width as usize * self.height as usize);
        match self.encoding.as_str() {
            "16UC1" | "mono16" => {
                for row in self.rows(2)? {
                    mm.extend(row.chunks_exact(2).map(|b| {
                        let b = [b[0], b[1]];
                        if big {
                            u16::from_be_bytes(b)
                        } else {
                            u16::from_le_bytes(b)
                        }
                    }));
                }
            }
            "32FC1" => {
                for row in self.rows(4)? {
                    mm.extend(row.chunks_exact(4).map(|b| {
                        let b = [b[0], b[1], b[2], b[3]];
                        let metres = if big {
                            f32::from_be_bytes(b)
                        } else {
                            f32::from_le_bytes(b)
                        };
                        let millimetres = (f64::from(metres) * 1000.0).round();
                        if (0.0..=f64::from(u16::MAX)).contains(&millimetres) {
                            millimetres as u16
                        } else {
                            0
                        }
                    }));
                }
            }
            other => bail!("depth encoding {other:?} is not 16UC1 (millimetres) or 32FC1 (metres)"),
        }
        Ok(DepthMap::new(self.width as usize, self.height as usize, mm))
    }
}

/// A colour image and the depth image registered to it, as one frame.
pub fn frame(rgb: &Image, depth: &Image) -> Result<Frame> {
    use anyhow::Context;
    let colour = rgb.to_rgb().context("colour image")?;
    let depth = depth.to_depth().context("depth image")?;
    Frame::new(colour, depth)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(encoding: &str, width: u32, height: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            header: Header::default(),
            height,
            width,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data,
        }
    }

    #[test]
    fn colour_and_depth_images_decode_with_their_row_padding_and_byte_order() {
        // bgr8, 2×2, a padding byte per row.
        let bgr = image(
            "bgr8",
            2,
            2,
            7,
            vec![1, 2, 3, 4, 5, 6, 99, 7, 8, 9, 10, 11, 12],
        );
        let rgb = bgr.to_rgb().unwrap();
        assert_eq!(rgb.get_pixel(0, 0).0, [3, 2, 1]);
        assert_eq!(rgb.get_pixel(1, 1).0, [12, 11, 10]);
        let bgra = image("bgra8", 1, 1, 4, vec![1, 2, 3, 255]);
        assert_eq!(bgra.to_rgb().unwrap().get_pixel(0, 0).0, [3, 2, 1]);
        let mut be = image("16UC1", 2, 1, 4, vec![0x03, 0xE8, 0x00, 0x01]);
        be.is_bigendian = 1;
        assert_eq!(be.to_depth().unwrap().mm, vec![1000, 1]);
        let metres: Vec<u8> = [1.234f32, f32::NAN, -1.0, 70.0]
            .iter()
            .flat_map(|m| m.to_le_bytes())
            .collect();
        let depth = image("32FC1", 4, 1, 16, metres).to_depth().unwrap();
        assert_eq!(depth.mm, vec![1234, 0, 0, 0]);
        // Every millimetre survives the metres a 32FC1 driver sends.
        let all: Vec<u8> = (0..=u16::MAX)
            .flat_map(|mm| (mm as f32 / 1000.0).to_le_bytes())
            .collect();
        let back = image("32FC1", 65536, 1, 65536 * 4, all).to_depth().unwrap();
        assert!(back.mm.iter().enumerate().all(|(i, &mm)| mm as usize == i));
    }

    #[test]
    fn images_that_do_not_hold_their_pixels_are_refused_with_the_reason() {
        let short = image("rgb8", 2, 2, 6, vec![0; 11]);
        let err = format!("{:#}", short.to_rgb().unwrap_err());
        assert!(
            err.contains("11 bytes") && err.contains("needs 12"),
            "{err}"
        );
        let narrow = image("rgb8", 2, 2, 5, vec![0; 12]);
        assert!(format!("{:#}", narrow.to_rgb().unwrap_err()).contains("step 5"));
        let mono = image("mono8", 2, 2, 2, vec![0; 4]);
        assert!(format!("{:#}", mono.to_rgb().unwrap_err()).contains("\"mono8\""));
        let empty = image("16UC1", 0, 2, 0, vec![]);
        assert!(format!("{:#}", empty.to_depth().unwrap_err()).contains("no pixels"));
    }

    #[test]
    fn a_box_goes_to_a_bounding_box_and_back_and_bad_regions_are_refused() {
        let b = PixelBox {
            x: -3,
            y: 5,
            width: 7,
            height: 10,
        };
        let bbox = BoundingBox2D::of(b);
        assert_eq!(bbox.center.position, Point2D { x: 0.5, y: 10.0 });
        assert_eq!(bbox.pixels().unwrap(), b);
        let mut rotated = bbox;
        rotated.center.theta = 0.3;
        assert!(format!("{:#}", rotated.pixels().unwrap_err()).contains("upright"));
        let mut empty = bbox;
        empty.size_x = 0.0;
        assert!(format!("{:#}", empty.pixels().unwrap_err()).contains("no area"));
        let mut nan = bbox;
        nan.size_y = f64::NAN;
        assert!(nan.pixels().is_err());
    }
}
