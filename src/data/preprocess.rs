//! `rcfusion preprocess`: a dataset as distributed → the processed set: encoded, squared and
//! resized image pairs, a manifest, the class list, the splits, per-trial channel statistics and
//! a report of everything skipped.
//!
//! Each output file is written under a temporary name and renamed into place, so an interrupted
//! run leaves no half-written file, and a second run redoes only what is missing or older than
//! its inputs (all of it if the settings changed).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::{Context, Result, anyhow, bail};
use image::imageops::FilterType;
use image::{DynamicImage, GrayImage, ImageFormat, RgbImage};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::config::{DataConfig, Square};
use super::dataset::{self, Dataset, DepthSource, Location, RawSample, Skip};
use super::depth::{DepthEncoding, DepthMap, Intrinsics, encode};
use crate::{atomic, progress};

/// Everything that decides the bytes of an output image; a change reprocesses everything.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub image_size: usize,
    pub depth_encoding: DepthEncoding,
    pub intrinsics: Intrinsics,
    pub use_mask: bool,
    pub square: Square,
}

impl Settings {
    pub fn new(data: &DataConfig, image_size: usize) -> Self {
        Self {
            image_size,
            depth_encoding: data.depth_encoding,
            intrinsics: data.intrinsics(),
            use_mask: data.use_mask,
            square: data.square,
        }
    }
}

/// One training-ready pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub id: String,
    pub category: String,
    pub instance: String,
    pub video: Option<u32>,
    pub frame: Option<u32>,
    /// Paths relative to the processed folder.
    pub rgb: String,
    pub normals: String,
    pub label: usize,
}

/// Per-channel mean and standard deviation of pixel values in [0, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelStats {
    pub rgb_mean: [f64; 3],
    pub rgb_std: [f64; 3],
    pub normals_mean: [f64; 3],
    pub normals_std: [f64; 3],
}

/// The statistics of one trial's training images.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialStats {
    pub trial: u32,
    pub training_samples: usize,
    #[serde(flatten)]
    pub stats: ChannelStats,
}

/// What `preprocess` prints with `--json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub samples: usize,
    pub classes: usize,
    pub skipped: usize,
    pub splits: usize,
    pub processed: String,
    /// Pairs written by this run (the rest were up to date).
    pub written: usize,
    /// Complete pairs found in the dataset, and how many of them `every_nth` selected
    /// (`samples` is what is left of those after the skips).
    pub found: usize,
    pub selected: usize,
    pub every_nth: usize,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} pairs in {} classes, {} trials, {} skipped ({} written now) -> {}\n\
             every_nth = {} selected {} of the {} complete pairs found",
            self.samples,
            self.classes,
            self.splits,
            self.skipped,
            self.written,
            self.processed,
            self.every_nth,
            self.selected,
            self.found
        )
    }
}

/// Σx and Σx² per channel for RGB then normals, and the pixel count.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Sums {
    sum: [f64; 6],
    sq: [f64; 6],
    pixels: f64,
}

impl Sums {
    fn of(rgb: &RgbImage, normals: &RgbImage) -> Self {
        let mut s = Sums::default();
        for (a, b) in rgb.pixels().zip(normals.pixels()) {
            for c in 0..3 {
                for (slot, v) in [(c, a.0[c]), (c + 3, b.0[c])] {
                    let v = v as f64 / 255.0;
                    s.sum[slot] += v;
                    s.sq[slot] += v * v;
                }
            }
            s.pixels += 1.0;
        }
        s
    }

    fn add(mut self, o: &Sums) -> Self {
        for i in 0..6 {
            self.sum[i] += o.sum[i];
            self.sq[i] += o.sq[i];
        }
        self.pixels += o.pixels;
        self
    }

    fn stats(&self) -> ChannelStats {
        let n = self.pixels.max(1.0);
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = (0..6)
            .map(|i| (self.sq[i] / n - mean[i] * mean[i]).max(0.0).sqrt())
            .collect();
        ChannelStats {
            rgb_mean: [mean[0], mean[1], mean[2]],
            rgb_std: [std[0], std[1], std[2]],
            normals_mean: [mean[3], mean[4], mean[5]],
            normals_std: [std[3], std[4], std[5]],
        }
    }
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    atomic::write(path, serde_json::to_string_pretty(value)?.as_bytes())
}

fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    atomic::write_with(path, |tmp| {
        img.save_with_format(tmp, ImageFormat::Png)
            .with_context(|| format!("cannot write {}", tmp.display()))
    })
}

fn open_image(path: &Path, what: &str) -> Result<DynamicImage> {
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
    let size = settings.image_size as u32;
    Ok((
        fit(rgb, size, settings.square, [0, 0, 0]),
        fit(
            &encoded,
            size,
            settings.square,
            settings.depth_encoding.padding(),
        ),
    ))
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

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

/// The output images of `raw` are there and newer than every input.
fn up_to_date(raw: &RawSample, outputs: &[PathBuf; 2]) -> bool {
    let oldest_output = outputs.iter().map(|p| modified(p)).min().flatten();
    let newest_input = raw.inputs().into_iter().map(modified).max().flatten();
    matches!((oldest_output, newest_input), (Some(o), Some(i)) if o >= i)
}

/// What became of one sample.
enum Outcome {
    /// Its sums, and whether its images were written now (not reused).
    Kept(Sums, bool),
    /// Its inputs could not be encoded: a skip, reported with the reason.
    Skipped(anyhow::Error),
}

/// One sample through encoding and writing. A bad input is a skip; a failure to write the
/// outputs (a full disk, a read-only mount) is an error that stops the run, since every
/// sample after it would fail the same way and the processed set would be silently short.
fn process_one(raw: &RawSample, settings: &Settings, out: &Path, reuse: bool) -> Result<Outcome> {
    let rel = relative_outputs(raw);
    let outputs = [out.join(&rel[0]), out.join(&rel[1])];
    if reuse && up_to_date(raw, &outputs) {
        let read = |p: &Path| open_image(p, "processed image").map(|i| i.to_rgb8());
        if let (Ok(a), Ok(b)) = (read(&outputs[0]), read(&outputs[1])) {
            return Ok(Outcome::Kept(Sums::of(&a, &b), false));
        }
    }
    let (rgb, normals) = match encode_pair(raw, settings) {
        Ok(pair) => pair,
        Err(e) => return Ok(Outcome::Skipped(e)),
    };
    if let Some(dir) = outputs[0].parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    save_png(&rgb, &outputs[0])?;
    save_png(&normals, &outputs[1])?;
    Ok(Outcome::Kept(Sums::of(&rgb, &normals), true))
}

fn relative_outputs(raw: &RawSample) -> [String; 2] {
    [
        format!("images/{}/{}_rgb.png", raw.category, raw.id),
        format!("images/{}/{}_normals.png", raw.category, raw.id),
    ]
}

/// Category names in class-index order: numerically where every name is a number (OCID's
/// labels), alphabetically otherwise.
fn class_order(names: BTreeSet<String>) -> Vec<String> {
    let mut names: Vec<String> = names.into_iter().collect();
    if names.iter().all(|n| n.parse::<u64>().is_ok()) {
        names.sort_by_key(|n| n.parse::<u64>().unwrap_or(0));
    }
    names
}

/// Options of one run.
#[derive(Debug, Clone, Copy, Default)]
pub struct Options {
    /// Any skip fails the run (after the report is written).
    pub strict: bool,
    /// Draw a progress bar (only shown on a terminal).
    pub progress: bool,
}

/// Runs the whole preprocessing of `data` at `image_size`.
pub fn run(data: &DataConfig, image_size: usize, options: Options) -> Result<Summary> {
    let Dataset {
        samples: raw,
        mut skips,
        trials,
        found,
    } = dataset::read(data)?;

    let out = &data.processed;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    // A run killed part-way leaves its unfinished files under temporary names.
    atomic::remove_leftovers(out)?;
    let settings = Settings::new(data, image_size);
    let settings_path = out.join("settings.json");
    let previous: Option<Settings> = std::fs::read_to_string(&settings_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let reuse = previous.as_ref() == Some(&settings);
    // Written first: outputs from here on follow these settings.
    write_json(&settings_path, &settings)?;

    let bar = progress::bar(
        raw.len() as u64,
        options.progress,
        "{bar:40} {pos}/{len} pairs  {per_sec}  eta {eta}",
    );
    // The first write failure ends the loop (rayon stops handing out samples).
    let outcomes: Result<Vec<Outcome>> = raw
        .par_iter()
        .map(|s| {
            let r = process_one(s, &settings, out, reuse);
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();

    let mut kept: Vec<(&RawSample, Sums)> = Vec::new();
    let mut written = 0;
    for (s, outcome) in raw.iter().zip(outcomes?) {
        match outcome {
            Outcome::Kept(sums, fresh) => {
                written += fresh as usize;
                kept.push((s, sums));
            }
            Outcome::Skipped(e) => skips.push(Skip {
                item: s.id.clone(),
                reason: format!("{e:#}"),
            }),
        }
    }
    if kept.is_empty() {
        write_json(&out.join("report.json"), &skips)?;
        bail!(
            "no usable sample in {} (see {})",
            data.root.display(),
            out.join("report.json").display()
        );
    }
    let classes = class_order(kept.iter().map(|(s, _)| s.category.clone()).collect());
    let label: BTreeMap<&str, usize> = classes
        .iter()
        .enumerate()
        .map(|(i, c)| (c.as_str(), i))
        .collect();
    let samples: Vec<Sample> = kept
        .iter()
        .map(|(s, _)| {
            let [rgb, normals] = relative_outputs(s);
            Sample {
                id: s.id.clone(),
                category: s.category.clone(),
                instance: s.instance.clone(),
                video: s.video,
                frame: s.frame,
                rgb,
                normals,
                label: label[s.category.as_str()],
            }
        })
        .collect();
    let stats: Vec<TrialStats> = trials
        .iter()
        .map(|t| {
            let held: BTreeSet<&str> = t.test_instances.iter().map(String::as_str).collect();
            let train: Vec<&Sums> = kept
                .iter()
                .filter(|(s, _)| !held.contains(s.instance.as_str()))
                .map(|(_, sums)| sums)
                .collect();
            TrialStats {
                trial: t.trial,
                training_samples: train.len(),
                stats: train.iter().fold(Sums::default(), |a, b| a.add(b)).stats(),
            }
        })
        .collect();

    write_json(&out.join("manifest.json"), &samples)?;
    atomic::write(
        &out.join("classes.txt"),
        format!("{}\n", classes.join("\n")).as_bytes(),
    )?;
    write_json(&out.join("splits.json"), &trials)?;
    write_json(&out.join("stats.json"), &stats)?;
    write_json(&out.join("report.json"), &skips)?;

    let summary = Summary {
        samples: samples.len(),
        classes: classes.len(),
        skipped: skips.len(),
        splits: trials.len(),
        processed: out.display().to_string(),
        written,
        found,
        selected: raw.len(),
        every_nth: data.every_nth,
    };
    if options.strict && !skips.is_empty() {
        bail!(
            "--strict: {} item(s) skipped, first: {}: {} (all in {})",
            skips.len(),
            skips[0].item,
            skips[0].reason,
            out.join("report.json").display()
        );
    }
    Ok(summary)
}
