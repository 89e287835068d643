//! Depth crops to 3-channel images: the paper's surface normals (after Aakerberg et al. 2017)
//! and, as an alternative, the jet colormap of Eitel et al. (FusionNet).
//!
//! Everything here is single-threaded and integer-exact where it decides anything, so the same
//! depth crop gives the same bytes on every run and thread count.

use anyhow::{Result, bail};
use image::{GrayImage, RgbImage};
use serde::{Deserialize, Serialize};

/// The colour of a surface facing the camera, used to pad normal images.
pub const NEUTRAL_NORMAL: [u8; 3] = [128, 128, 255];

/// A depth crop in millimetres (0 = no reading), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    pub mm: Vec<u16>,
}

impl DepthMap {
    pub fn new(width: usize, height: usize, mm: Vec<u16>) -> Self {
        assert_eq!(mm.len(), width * height, "depth buffer size");
        Self { width, height, mm }
    }

    fn at(&self, x: usize, y: usize) -> u16 {
        self.mm[y * self.width + x]
    }
}

/// Pinhole intrinsics of the full frame the crop was cut from (Kinect defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// `[fx, fy, cx, cy]` in pixels of the full frame; the focal lengths must be positive.
    pub fn from_values([fx, fy, cx, cy]: [f64; 4]) -> anyhow::Result<Self> {
        if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) || fx <= 0.0 || fy <= 0.0 {
            anyhow::bail!(
                "intrinsics [{fx}, {fy}, {cx}, {cy}] are not a camera's: fx, fy, cx, cy in pixels, focal lengths positive"
            );
        }
        Ok(Self { fx, fy, cx, cy })
    }

    /// `fx,fy,cx,cy`, as `--intrinsics` takes them.
    pub fn parse(text: &str) -> anyhow::Result<Self> {
        let values: Vec<f64> = text
            .split(',')
            .map(|v| v.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .ok()
            .filter(|v: &Vec<f64>| v.len() == 4)
            .ok_or_else(|| {
                anyhow::anyhow!("expected fx,fy,cx,cy (four numbers, pixels), got {text:?}")
            })?;
        Self::from_values([values[0], values[1], values[2], values[3]])
    }
}

impl Default for Intrinsics {
    fn default() -> Self {
        Self {
            fx: 570.3,
            fy: 570.3,
            cx: 320.0,
            cy: 240.0,
        }
    }
}

/// Fills every hole (0) with the median of the non-zero pixels of its 5×5 window, pass after
/// pass, each pass reading only the previous one, until none are left. Fails if the crop has no
/// reading at all.
pub fn fill_holes(depth: &DepthMap) -> Result<DepthMap> {
    if depth.mm.iter().all(|&d| d == 0) {
        bail!("the depth crop has no valid reading");
    }
    let (w, h) = (depth.width, depth.height);
    let mut current = depth.clone();
    let mut window = Vec::with_capacity(25);
    loop {
        let holes: Vec<usize> = (0..w * h).filter(|&i| current.mm[i] == 0).collect();
        if holes.is_empty() {
            return Ok(current);
        }
        let mut next = current.clone();
        for &i in &holes {
            let (x, y) = (i % w, i / w);
            window.clear();
            for yy in y.saturating_sub(2)..(y + 3).min(h) {
                for xx in x.saturating_sub(2)..(x + 3).min(w) {
                    let d = current.at(xx, yy);
                    if d != 0 {
                        window.push(d);
                    }
                }
            }
            if !window.is_empty() {
                window.sort_unstable();
                // The lower median: an integer choice, identical everywhere.
                next.mm[i] = window[(window.len() - 1) / 2];
            }
        }
        current = next;
    }
}

/// Surface normals of a hole-free depth crop (`width`×`height` values in mm, row-major) whose
/// top-left pixel sits at `offset` (0-based column, row) in the full frame. Points are back-projected with `k`; tangents are central
/// differences (one-sided at the border) between rows (a) and between columns (b);
/// n = normalise(−(a × b)), so x points right, y down, and a surface facing the camera is
/// (0, 0, 1). Returns unit normals, row-major.
pub fn surface_normals(
    mm: &[f64],
    (w, h): (usize, usize),
    offset: (f64, f64),
    k: &Intrinsics,
) -> Vec<[f64; 3]> {
    assert_eq!(mm.len(), w * h, "depth buffer size");
    let point = |x: usize, y: usize| -> [f64; 3] {
        let z = mm[y * w + x] / 1000.0;
        let u = offset.0 + x as f64;
        let v = offset.1 + y as f64;
        [(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z]
    };
    let sub = |p: [f64; 3], q: [f64; 3]| [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
    let mut normals = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let a = sub(point(x, (y + 1).min(h - 1)), point(x, y.saturating_sub(1)));
            let b = sub(point((x + 1).min(w - 1), y), point(x.saturating_sub(1), y));
            let n = [
                -(a[1] * b[2] - a[2] * b[1]),
                -(a[2] * b[0] - a[0] * b[2]),
                -(a[0] * b[1] - a[1] * b[0]),
            ];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            normals.push(if len > 0.0 && len.is_finite() {
                [n[0] / len, n[1] / len, n[2] / len]
            } else {
                [0.0, 0.0, 1.0]
            });
        }
    }
    normals
}

/// (n + 1) / 2 · 255 per component, rounded.
pub fn normal_colour(n: [f64; 3]) -> [u8; 3] {
    n.map(|c| ((c + 1.0) / 2.0 * 255.0).round().clamp(0.0, 255.0) as u8)
}

/// How the depth crop becomes the depth stream's image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthEncoding {
    /// The paper's: surface normals as colours.
    #[default]
    SurfaceNormals,
    /// Depth normalised per crop through the jet colormap (Eitel et al.).
    Jet,
}

impl DepthEncoding {
    /// The colour that pads images of this encoding to a square.
    pub fn padding(self) -> [u8; 3] {
        match self {
            DepthEncoding::SurfaceNormals => NEUTRAL_NORMAL,
            DepthEncoding::Jet => [0, 0, 0],
        }
    }
}

/// The jet colormap at t ∈ [0, 1]: dark blue → cyan → yellow → dark red.
pub fn jet(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let channel = |centre: f64| (1.5 - (4.0 * t - centre).abs()).clamp(0.0, 1.0);
    [channel(3.0), channel(2.0), channel(1.0)].map(|c| (c * 255.0).round() as u8)
}

/// Encodes a raw depth crop (holes allowed) as an RGB image. `mask`, when given, marks the
/// object: everything else gets the encoding's neutral colour.
pub fn encode(
    depth: &DepthMap,
    offset: (f64, f64),
    k: &Intrinsics,
    encoding: DepthEncoding,
    mask: Option<&GrayImage>,
) -> Result<RgbImage> {
    let filled = fill_holes(depth)?;
    let (w, h) = (depth.width, depth.height);
    let colours: Vec<[u8; 3]> = match encoding {
        DepthEncoding::SurfaceNormals => {
            let mm: Vec<f64> = filled.mm.iter().map(|&d| d as f64).collect();
            surface_normals(&mm, (w, h), offset, k)
                .into_iter()
                .map(normal_colour)
                .collect()
        }
        DepthEncoding::Jet => {
            let (lo, hi) = filled
                .mm
                .iter()
                .fold((u16::MAX, 0), |(lo, hi), &d| (lo.min(d), hi.max(d)));
            let span = (hi - lo).max(1) as f64;
            filled
                .mm
                .iter()
                .map(|&d| jet((d - lo) as f64 / span))
                .collect()
        }
    };
    let mut img = RgbImage::new(w as u32, h as u32);
    for (i, c) in colours.into_iter().enumerate() {
        let (x, y) = ((i % w) as u32, (i / w) as u32);
        let on_object = mask.is_none_or(|m| m.get_pixel(x, y).0[0] > 0);
        img.put_pixel(
            x,
            y,
            image::Rgb(if on_object { c } else { encoding.padding() }),
        );
    }
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact depths (mm) of a surface; `z_of` maps the ray direction (x/z, y/z) to its depth.
    fn render(w: usize, h: usize, offset: (f64, f64), z_of: impl Fn(f64, f64) -> f64) -> Vec<f64> {
        let k = Intrinsics::default();
        (0..w * h)
            .map(|i| {
                let (u, v) = (offset.0 + (i % w) as f64, offset.1 + (i / w) as f64);
                z_of((u - k.cx) / k.fx, (v - k.cy) / k.fy)
            })
            .collect()
    }

    fn quantised(w: usize, h: usize, mm: &[f64]) -> DepthMap {
        DepthMap::new(w, h, mm.iter().map(|d| d.round() as u16).collect())
    }

    #[test]
    fn hole_filling_takes_the_lower_median_and_repeats_until_done() {
        let mut mm = vec![0u16; 9 * 9];
        mm[0] = 10;
        mm[1] = 30;
        mm[9] = 20;
        let filled = fill_holes(&DepthMap::new(9, 9, mm)).unwrap();
        assert!(filled.mm.iter().all(|&d| d != 0));
        // (2, 2) sees 10, 30, 20 in its window: median 20.
        assert_eq!(filled.at(2, 2), 20);
        assert!(fill_holes(&DepthMap::new(3, 3, vec![0; 9])).is_err());
    }

    #[test]
    fn a_fronto_parallel_plane_faces_the_camera() {
        let depth = render(20, 20, (300.0, 200.0), |_, _| 800.0);
        for n in surface_normals(&depth, (20, 20), (300.0, 200.0), &Intrinsics::default()) {
            assert!((n[2] - 1.0).abs() < 1e-9, "{n:?}");
        }
        assert_eq!(normal_colour([0.0, 0.0, 1.0]), NEUTRAL_NORMAL);
    }

    #[test]
    fn a_tilted_plane_gives_its_analytic_normal() {
        // Plane n·P = d with n = (0.3, -0.2, -1) (normalised): z = d / (n · ray).
        let n = {
            let v = [0.3f64, -0.2, -1.0];
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            v.map(|c| c / l)
        };
        let depth = render(40, 30, (250.0, 180.0), |rx, ry| {
            -900.0 / (n[0] * rx + n[1] * ry + n[2])
        });
        let found = surface_normals(&depth, (40, 30), (250.0, 180.0), &Intrinsics::default());
        // Our convention faces the camera with +z: the plane's normal flipped to z > 0.
        let want = [-n[0], -n[1], -n[2]];
        for f in &found {
            let dot: f64 = (0..3).map(|c| f[c] * want[c]).sum();
            assert!(dot > 0.999, "{f:?} vs {want:?}");
        }
    }

    #[test]
    fn a_sphere_has_radial_normals() {
        // Sphere of radius 100 mm centred on the optical axis at 600 mm.
        let (r, c) = (100.0f64, 600.0f64);
        let offset = (270.0, 190.0);
        let depth = render(100, 100, offset, |rx, ry| {
            // Nearest intersection of the ray t·(rx, ry, 1) with the sphere.
            let a = rx * rx + ry * ry + 1.0;
            let disc = c * c - a * (c * c - r * r);
            if disc <= 0.0 {
                0.0
            } else {
                (c - disc.sqrt()) / a
            }
        });
        let k = Intrinsics::default();
        let normals = surface_normals(&depth, (100, 100), offset, &k);
        let mut checked = 0;
        for y in 30..70 {
            for x in 30..70 {
                let z = depth[y * 100 + x];
                let p = [
                    (offset.0 + x as f64 - k.cx) * z / k.fx,
                    (offset.1 + y as f64 - k.cy) * z / k.fy,
                    z,
                ];
                // Outward normal (p − centre)/r, flipped to our camera-facing convention.
                let want = [-p[0] / r, -p[1] / r, -(p[2] - c) / r];
                let f = normals[y * 100 + x];
                let dot: f64 = (0..3).map(|i| f[i] * want[i]).sum();
                assert!(dot > 0.98, "({x},{y}): {f:?} vs {want:?}");
                checked += 1;
            }
        }
        assert_eq!(checked, 1600);
    }

    #[test]
    fn encoding_is_deterministic_and_masks_background() {
        let depth = quantised(
            16,
            12,
            &render(16, 12, (100.0, 100.0), |rx, _| 700.0 + 200.0 * rx),
        );
        let k = Intrinsics::default();
        let mut mask = GrayImage::new(16, 12);
        mask.put_pixel(5, 5, image::Luma([255]));
        let run = || {
            encode(
                &depth,
                (100.0, 100.0),
                &k,
                DepthEncoding::SurfaceNormals,
                Some(&mask),
            )
            .unwrap()
        };
        let (a, b) = (run(), run());
        assert_eq!(a, b);
        assert_eq!(a.get_pixel(0, 0).0, NEUTRAL_NORMAL);
        assert_ne!(a.get_pixel(5, 5).0, NEUTRAL_NORMAL);
    }

    #[test]
    fn jet_runs_blue_to_red() {
        assert_eq!(jet(0.0), [0, 0, 128]);
        assert_eq!(jet(1.0), [128, 0, 0]);
        assert_eq!(jet(0.5), [128, 255, 128]);
    }
}
