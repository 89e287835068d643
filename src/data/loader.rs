//! Batches of (RGB, normals, label) tensors from a processed set, decoded and augmented on
//! worker threads ahead of the consumer, with a bounded number of batches in flight.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, sync_channel};
use std::thread::JoinHandle;

use anyhow::{Context, Result, anyhow, bail};
use burn::tensor::{Device, Int, Tensor, TensorData};
use image::RgbImage;
use image::imageops::{self, FilterType};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dataset::{Trial, read_classes};
use super::depth::DepthEncoding;
use super::image::{batch, normalised_chw};
use super::preprocess::{Sample, Settings};

/// Which part of a trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subset {
    /// Training instances minus the validation carve-out.
    Train,
    /// Carved out of the training instances, never out of the test ones.
    Validation,
    /// The trial's held-out instances.
    Test,
}

/// How the validation subset is carved out of a trial's training instances (`[train]
/// validation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Validation {
    /// Per category, one whole training instance where the category has at least three, else
    /// a tenth of its training frames.
    #[default]
    Instances,
    /// Per category, a tenth of its training frames (seen instances, unseen frames).
    Frames,
    /// None: every training instance trains, and the last epoch is kept (no model selection).
    None,
}

impl Validation {
    pub fn name(self) -> &'static str {
        match self {
            Validation::Instances => "instances",
            Validation::Frames => "frames",
            Validation::None => "none",
        }
    }
}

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

/// A processed set as `preprocess` wrote it.
pub struct ProcessedSet {
    pub dir: PathBuf,
    pub samples: Vec<Sample>,
    pub classes: Vec<String>,
    pub trials: Vec<Trial>,
    pub settings: Settings,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!(
            "cannot read {} (run `rcfusion preprocess` first)",
            path.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("{} is malformed", path.display()))
}

impl ProcessedSet {
    pub fn open(dir: &Path) -> Result<Self> {
        let classes = read_classes(&dir.join("classes.txt"))?;
        let samples: Vec<Sample> = read_json(&dir.join("manifest.json"))?;
        if let Some(bad) = samples.iter().find(|s| s.label >= classes.len()) {
            bail!(
                "{}: sample {} has label {} but there are {} classes",
                dir.display(),
                bad.id,
                bad.label,
                classes.len()
            );
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            samples,
            classes,
            trials: read_json(&dir.join("splits.json"))?,
            settings: read_json(&dir.join("settings.json"))?,
        })
    }

    fn trial(&self, number: u32) -> Result<&Trial> {
        self.trials
            .iter()
            .find(|t| t.trial == number)
            .ok_or_else(|| {
                anyhow!(
                    "{} has no trial {number} ({} trials)",
                    self.dir.display(),
                    self.trials.len()
                )
            })
    }

    /// Sample indices of `subset` in trial `trial`, with validation carved out of the training
    /// instances one instance per category ([`Validation::Instances`]).
    pub fn subset(&self, trial: u32, subset: Subset, seed: u64) -> Result<Vec<usize>> {
        self.subset_with(trial, subset, seed, Validation::Instances)
    }

    /// Sample indices of `subset` in trial `trial`, with validation carved out as `mode` says;
    /// the choice is seeded.
    pub fn subset_with(
        &self,
        trial: u32,
        subset: Subset,
        seed: u64,
        mode: Validation,
    ) -> Result<Vec<usize>> {
        let held: BTreeSet<&str> = self
            .trial(trial)?
            .test_instances
            .iter()
            .map(String::as_str)
            .collect();
        if subset == Subset::Test {
            return Ok((0..self.samples.len())
                .filter(|&i| held.contains(self.samples[i].instance.as_str()))
                .collect());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((trial as u64) << 32));
        let mut by_category: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
        for (i, s) in self.samples.iter().enumerate() {
            if !held.contains(s.instance.as_str()) {
                by_category.entry(s.category.as_str()).or_default().push(i);
            }
        }
        let mut validation = BTreeSet::new();
        for indices in by_category.values() {
            let instances: Vec<&str> = indices
                .iter()
                .map(|&i| self.samples[i].instance.as_str())
                .collect::<BTreeSet<_>>()
                .into_iter()
                .collect();
            if mode == Validation::None {
                continue;
            }
            if mode == Validation::Instances && instances.len() >= 3 {
                let pick = instances[rng.random_range(0..instances.len())];
                validation.extend(
                    indices
                        .iter()
                        .filter(|&&i| self.samples[i].instance == pick),
                );
            } else {
                let mut shuffled = indices.clone();
                shuffled.shuffle(&mut rng);
                validation.extend(shuffled.into_iter().take(indices.len().div_ceil(10)));
            }
        }
        let keep_validation = subset == Subset::Validation;
        Ok(by_category
            .into_values()
            .flatten()
            .filter(|i| validation.contains(i) == keep_validation)
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect())
    }
}

/// How to iterate.
#[derive(Debug, Clone)]
pub struct LoaderOptions {
    pub batch_size: usize,
    pub shuffle: bool,
    pub augment: Option<Augment>,
    pub seed: u64,
    /// Batches decoded ahead of the consumer (memory bound).
    pub prefetch: usize,
}

/// A decoded batch, still on the host.
struct HostBatch {
    rgb: Vec<Vec<f32>>,
    normals: Vec<Vec<f32>>,
    labels: Vec<i64>,
    indices: Vec<usize>,
}

/// A batch on the device.
#[derive(Clone)]
pub struct Batch {
    pub rgb: Tensor<4>,
    pub normals: Tensor<4>,
    pub labels: Tensor<1, Int>,
    /// Indices into the processed set's samples.
    pub indices: Vec<usize>,
}

/// Iterates batches of one pass (epoch); decoding runs on a producer thread using rayon.
pub struct Loader {
    receiver: Receiver<Result<HostBatch>>,
    worker: Option<JoinHandle<()>>,
    size: usize,
    device: Device,
}

fn load_pair(dir: &Path, s: &Sample) -> Result<(RgbImage, RgbImage)> {
    let read = |rel: &str| -> Result<RgbImage> {
        let p = dir.join(rel);
        Ok(image::open(&p)
            .with_context(|| format!("cannot read {}", p.display()))?
            .to_rgb8())
    };
    Ok((read(&s.rgb)?, read(&s.normals)?))
}

impl Loader {
    /// One pass over `indices` of `set`; `epoch` varies the shuffle and the augmentation.
    pub fn new(
        set: &ProcessedSet,
        indices: &[usize],
        options: &LoaderOptions,
        epoch: u64,
        device: &Device,
    ) -> Self {
        let mut order = indices.to_vec();
        let epoch_seed = options.seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        if options.shuffle {
            order.shuffle(&mut ChaCha8Rng::seed_from_u64(epoch_seed));
        }
        let (sender, receiver) = sync_channel(options.prefetch.max(1));
        let dir = set.dir.clone();
        let samples: Vec<Sample> = order.iter().map(|&i| set.samples[i].clone()).collect();
        let size = set.settings.image_size;
        let pad = set.settings.depth_encoding.padding();
        let depth_colours = match set.settings.depth_encoding {
            DepthEncoding::SurfaceNormals => Colours::Normals,
            DepthEncoding::Jet => Colours::Kept,
        };
        let augment = options.augment.clone();
        let batch_size = options.batch_size.max(1);
        let worker = std::thread::spawn(move || {
            for (chunk_samples, chunk_order) in
                samples.chunks(batch_size).zip(order.chunks(batch_size))
            {
                let decoded: Result<Vec<(Vec<f32>, Vec<f32>)>> = chunk_samples
                    .par_iter()
                    .zip(chunk_order)
                    .map(|(s, &index)| {
                        let (mut rgb, mut normals) = load_pair(&dir, s)?;
                        if let Some(aug) = &augment {
                            // Drawn from the sample and the epoch alone: thread-independent.
                            let mut rng = ChaCha8Rng::seed_from_u64(
                                epoch_seed ^ (index as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9),
                            );
                            let d = aug.draw(&mut rng);
                            rgb = apply(&rgb, &d, [0, 0, 0], Colours::Kept);
                            normals = apply(&normals, &d, pad, depth_colours);
                        }
                        Ok((normalised_chw(&rgb, size), normalised_chw(&normals, size)))
                    })
                    .collect();
                let message = decoded.map(|pairs| {
                    let (rgb, normals) = pairs.into_iter().unzip();
                    HostBatch {
                        rgb,
                        normals,
                        labels: chunk_samples.iter().map(|s| s.label as i64).collect(),
                        indices: chunk_order.to_vec(),
                    }
                });
                if sender.send(message).is_err() {
                    return; // the consumer is gone
                }
            }
        });
        Self {
            receiver,
            worker: Some(worker),
            size,
            device: device.clone(),
        }
    }
}

/// Waits for a finished worker thread; a panic in it is an error that says so.
fn ended(worker: JoinHandle<()>) -> Result<()> {
    worker.join().map_err(|panic| {
        let why = panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "no message".into());
        anyhow!("the loader's decoding thread panicked ({why}); the pass is incomplete")
    })
}

impl Iterator for Loader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        let message = match self.receiver.recv() {
            Ok(m) => m,
            // The worker is done: at the end of the pass, or because it panicked, which must
            // not pass for a short epoch.
            Err(_) => return self.worker.take().and_then(|w| ended(w).err().map(Err)),
        };
        Some(message.map(|b| {
            let n = b.labels.len();
            Batch {
                rgb: batch(&b.rgb, self.size, &self.device),
                normals: batch(&b.normals, self.size, &self.device),
                labels: Tensor::from_data(TensorData::new(b.labels, [n]), &self.device),
                indices: b.indices,
            }
        }))
    }
}

#[cfg(test)]
mod tests {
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

    #[test]
    fn a_panicking_worker_ends_the_pass_with_an_error_not_a_short_epoch() {
        let quiet = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let worker = std::thread::spawn(|| panic!("bad pixels"));
        let err = ended(worker).unwrap_err();
        std::panic::set_hook(quiet);
        assert!(err.to_string().contains("bad pixels"), "{err}");
        ended(std::thread::spawn(|| ())).unwrap();
    }
}
