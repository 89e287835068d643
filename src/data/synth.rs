//! A procedural RGB-D dataset in the Washington RGB-D Object Dataset's layout.
//!
//! Every object has the same silhouette (a disc) and a flat, unshaded colour, so the RGB image
//! tells only its colour; the depth crop tells only its surface profile (dome, cone, flat top,
//! bowl). Categories are colour × profile pairs, so neither modality alone can separate them and
//! both together can.

use std::path::Path;

use anyhow::{Context, Result, bail};
use image::{GrayImage, ImageBuffer, Luma, Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

const COLOURS: [(&str, [f64; 3]); 6] = [
    ("red", [200.0, 40.0, 40.0]),
    ("green", [40.0, 170.0, 60.0]),
    ("blue", [40.0, 70.0, 200.0]),
    ("yellow", [220.0, 200.0, 40.0]),
    ("purple", [140.0, 50.0, 170.0]),
    ("orange", [240.0, 130.0, 30.0]),
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Profile {
    Dome,
    Cone,
    Flat,
    Bowl,
}

const PROFILES: [(&str, Profile); 4] = [
    ("dome", Profile::Dome),
    ("cone", Profile::Cone),
    ("flat", Profile::Flat),
    ("bowl", Profile::Bowl),
];

impl Profile {
    /// Height above the table, as a fraction of the object's full height, at normalised
    /// radius r ∈ [0, 1].
    fn height(self, r: f64) -> f64 {
        match self {
            Profile::Dome => (1.0 - r * r).max(0.0).sqrt(),
            Profile::Cone => 1.0 - r,
            Profile::Flat => 0.6,
            Profile::Bowl => 0.3 + 0.7 * r * r,
        }
    }
}

/// What to generate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SynthSpec {
    pub categories: usize,
    pub instances: usize,
    pub frames: usize,
    pub seed: u64,
    /// Smallest and largest crop side in pixels (Washington's crops are mostly 80–200).
    pub crop: [u32; 2],
}

impl Default for SynthSpec {
    fn default() -> Self {
        Self {
            categories: 4,
            instances: 5,
            frames: 12,
            seed: 7,
            crop: [48, 96],
        }
    }
}

/// A category: a colour and a profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Category {
    pub name: String,
    colour: [f64; 3],
    profile: Profile,
}

/// The categories for `n`: as many colours as profiles (or one more), so that each colour comes
/// in several profiles and each profile in several colours.
pub fn categories(n: usize) -> Result<Vec<Category>> {
    let max = COLOURS.len() * PROFILES.len();
    if n < 2 || n > max {
        bail!("--categories must be between 2 and {max}, got {n}");
    }
    let profiles = ((n as f64).sqrt().floor() as usize).clamp(1, PROFILES.len());
    let colours = n.div_ceil(profiles);
    if colours > COLOURS.len() {
        bail!("--categories {n} needs more colours than the generator has");
    }
    let mut out = Vec::with_capacity(n);
    'outer: for &(pname, profile) in &PROFILES[..profiles] {
        for &(cname, colour) in &COLOURS[..colours] {
            if out.len() == n {
                break 'outer;
            }
            out.push(Category {
                name: format!("{cname}_{pname}"),
                colour,
                profile,
            });
        }
    }
    Ok(out)
}

/// Washington's three video sequences per instance.
const VIDEOS: [u32; 3] = [1, 2, 4];

/// One frame: RGB crop, 16-bit millimetre depth crop, mask, and the crop's 1-based location.
struct Frame {
    rgb: RgbImage,
    depth: ImageBuffer<Luma<u16>, Vec<u16>>,
    mask: GrayImage,
    loc: (u32, u32),
}

fn render(category: &Category, crop: [u32; 2], instance_rng_seed: u64, frame_seed: u64) -> Frame {
    // Per-instance traits (tint, size) stay fixed across its frames.
    let mut inst = ChaCha8Rng::seed_from_u64(instance_rng_seed);
    let tint: [f64; 3] = [0, 1, 2].map(|_| inst.random_range(-25.0..25.0));
    let scale = inst.random_range(0.85..1.15);
    let tall = inst.random_range(0.6..1.0);

    let mut rng = ChaCha8Rng::seed_from_u64(frame_seed);
    let (w, h) = (
        rng.random_range(crop[0]..=crop[1]),
        rng.random_range(crop[0]..=crop[1]),
    );
    let loc = (rng.random_range(1..=640 - w), rng.random_range(1..=480 - h));
    let centre = (
        w as f64 / 2.0 + rng.random_range(-3.0..3.0),
        h as f64 / 2.0 + rng.random_range(-3.0..3.0),
    );
    let radius = 0.34 * w.min(h) as f64 * scale;
    let table = rng.random_range(750.0..1050.0);
    let slope = (rng.random_range(-1.0..1.0), rng.random_range(-2.5..-0.5));
    // Object height in mm: a fraction of its width in the world at that distance.
    let height_mm = tall * 2.0 * radius * table / 570.3;
    let brightness = rng.random_range(0.85..1.15);
    let background = rng.random_range(80.0..170.0);

    let mut rgb = RgbImage::new(w, h);
    let mut depth = ImageBuffer::<Luma<u16>, Vec<u16>>::new(w, h);
    let mut mask = GrayImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = (x as f64 + 0.5 - centre.0, y as f64 + 0.5 - centre.1);
            let r = (dx * dx + dy * dy).sqrt() / radius;
            let inside = r <= 1.0;
            let base = table + slope.0 * dx + slope.1 * dy;
            let noise = (rng.random::<f64>() + rng.random::<f64>() - 1.0) * 2.5;
            let z = if inside {
                base - height_mm * category.profile.height(r)
            } else {
                base
            };
            // Kinect-like dropouts: scattered, and more often on the object's rim.
            let hole_rate = if (0.92..=1.08).contains(&r) {
                0.25
            } else {
                0.02
            };
            let mm = if rng.random::<f64>() < hole_rate {
                0
            } else {
                (z + noise).round().clamp(1.0, 65535.0) as u16
            };
            depth.put_pixel(x, y, Luma([mm]));
            mask.put_pixel(x, y, Luma([if inside { 255 } else { 0 }]));
            let colour: [f64; 3] = if inside {
                [0, 1, 2].map(|c| (category.colour[c] + tint[c]) * brightness)
            } else {
                [background * brightness; 3]
            };
            let px = colour.map(|c| {
                (c + rng.random_range(-12.0..12.0))
                    .round()
                    .clamp(0.0, 255.0) as u8
            });
            rgb.put_pixel(x, y, Rgb(px));
        }
    }
    Frame {
        rgb,
        depth,
        mask,
        loc,
    }
}

/// Writes the dataset under `out`: `<category>/<category>_<n>/<category>_<n>_<video>_<frame>_*`
/// and `testinstance_ids.txt` with ten trials. Returns the number of frames written.
pub fn generate(out: &Path, spec: &SynthSpec) -> Result<usize> {
    if spec.instances < 2 {
        bail!("--instances must be at least 2 (one is held out per trial)");
    }
    if spec.frames == 0 {
        bail!("--frames must be at least 1");
    }
    if spec.crop[0] < 8 || spec.crop[0] > spec.crop[1] || spec.crop[1] > 400 {
        bail!(
            "crop sides must satisfy 8 <= min <= max <= 400, got {:?}",
            spec.crop
        );
    }
    let cats = categories(spec.categories)?;
    let jobs: Vec<(usize, usize, usize)> = (0..cats.len())
        .flat_map(|c| {
            (0..spec.instances).flat_map(move |i| (0..spec.frames).map(move |f| (c, i, f)))
        })
        .collect();
    jobs.par_iter().try_for_each(|&(c, i, f)| -> Result<()> {
        let cat = &cats[c];
        let instance = format!("{}_{}", cat.name, i + 1);
        let dir = out.join(&cat.name).join(&instance);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let key = |salt: u64| {
            spec.seed
                .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                .wrapping_add(((c as u64) << 40) | ((i as u64) << 20) | salt)
        };
        let frame = render(cat, spec.crop, key(0xFFFFF), key(f as u64));
        let stem = format!("{instance}_{}_{}", VIDEOS[f % 3], f / 3 + 1);
        let path = |suffix: &str| dir.join(format!("{stem}_{suffix}"));
        frame.rgb.save(path("crop.png"))?;
        frame.depth.save(path("depthcrop.png"))?;
        frame.mask.save(path("maskcrop.png"))?;
        std::fs::write(
            path("loc.txt"),
            format!("{},{}\n", frame.loc.0, frame.loc.1),
        )?;
        Ok(())
    })?;
    let mut splits = String::new();
    for trial in 0..10 {
        splits.push_str(&format!(
            "********************** trial {} **********************\n",
            trial + 1
        ));
        for cat in &cats {
            splits.push_str(&format!("{}_{}\n", cat.name, trial % spec.instances + 1));
        }
        splits.push('\n');
    }
    std::fs::write(out.join("testinstance_ids.txt"), splits)?;
    Ok(jobs.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn categories_cross_colours_and_profiles() {
        let names: Vec<String> = categories(4).unwrap().into_iter().map(|c| c.name).collect();
        assert_eq!(names, ["red_dome", "green_dome", "red_cone", "green_cone"]);
        assert_eq!(categories(24).unwrap().len(), 24);
        assert!(categories(1).is_err());
        assert!(categories(25).is_err());
    }

    #[test]
    fn rendering_is_deterministic_and_profile_only_shows_in_depth() {
        let cats = categories(4).unwrap();
        let (dome, cone) = (&cats[0], &cats[2]);
        let a = render(dome, [48, 96], 1, 2);
        let b = render(dome, [48, 96], 1, 2);
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(a.depth, b.depth);
        // Same seeds, other profile: the RGB crop and mask are identical, the depth is not.
        let c = render(cone, [48, 96], 1, 2);
        assert_eq!(a.rgb, c.rgb);
        assert_eq!(a.mask, c.mask);
        assert_ne!(a.depth, c.depth);
    }
}
