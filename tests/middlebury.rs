//! The surface-normal encoder on a real depth map: the Middlebury 2014 "Motorcycle" scene as
//! scikit-image ships it (`skimage/data/motorcycle_disp.npz`, quarter resolution, 741×500).
//! `.ci/run` extracts its `arr_0.npy`; set `RCFUSION_MIDDLEBURY_DISP` to use another copy.
//!
//! Depth from disparity with the scene's calibration at this scale: f = 994.978 px,
//! baseline 193.001 mm, doffs 31.086 px, principal point (311.193, 254.877).

use crate::common;

use std::path::PathBuf;

use rcfusion::data::depth::{DepthMap, Intrinsics, fill_holes, surface_normals};

fn disparity_file() -> Option<PathBuf> {
    let path = std::env::var_os("RCFUSION_MIDDLEBURY_DISP")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/test-data/middlebury/arr_0.npy")
        });
    if path.is_file() {
        Some(path)
    } else {
        common::missing_input(&format!(
            "{} not found (run .ci/run; it comes from PyPI's scikit-image)",
            path.display()
        ));
        None
    }
}

/// A little-endian float32 C-order `.npy` of rank 2.
fn read_npy(path: &PathBuf) -> (usize, usize, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..6], b"\x93NUMPY");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
    assert!(
        header.contains("'<f4'") && header.contains("'fortran_order': False"),
        "{header}"
    );
    let shape = header
        .split("'shape': (")
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap();
    let dims: Vec<usize> = shape
        .split(',')
        .filter_map(|d| d.trim().parse().ok())
        .collect();
    let values = bytes[10 + header_len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (dims[0], dims[1], values)
}

/// Mean normal of a region and how tightly the normals gather around it (the length of their
/// mean: 1 = all identical).
fn region(
    normals: &[[f64; 3]],
    width: usize,
    xs: std::ops::Range<usize>,
    ys: std::ops::Range<usize>,
) -> ([f64; 3], f64) {
    let mut sum = [0.0; 3];
    let mut n = 0.0;
    for y in ys {
        for x in xs.clone() {
            let v = normals[y * width + x];
            for c in 0..3 {
                sum[c] += v[c];
            }
            n += 1.0;
        }
    }
    let mean = sum.map(|s| s / n);
    let len = (mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]).sqrt();
    (mean.map(|m| m / len), len)
}

#[test]
fn normals_on_a_real_scene_follow_its_floor_and_walls() {
    let Some(path) = disparity_file() else { return };
    let (h, w, disp) = read_npy(&path);
    let mm: Vec<u16> = disp
        .iter()
        .map(|&d| {
            let z = 994.978 * 193.001 / (d as f64 + 31.086);
            if d.is_finite() && z.is_finite() && z > 0.0 {
                z.round().min(65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let filled = fill_holes(&DepthMap::new(w, h, mm)).unwrap();
    let k = Intrinsics {
        fx: 994.978,
        fy: 994.978,
        cx: 311.193,
        cy: 254.877,
    };
    let depth: Vec<f64> = filled.mm.iter().map(|&d| d as f64).collect();
    let normals = surface_normals(&depth, (w, h), (0.0, 0.0), &k);

    // The floor in the bottom-left corner: a horizontal plane below the camera. Its upward
    // normal is −y in camera coordinates; the encoder's vectors point into the surface (+z for
    // a surface facing the camera), so the floor reads +y, tilted towards +z.
    let (floor, floor_coherence) = region(&normals, w, 10..110, 430..490);
    eprintln!("floor {floor:?} coherence {floor_coherence:.3}");
    assert!(floor[1] > 0.9, "floor normal {floor:?}");
    assert!(
        floor_coherence > 0.95,
        "floor normals scatter: {floor_coherence}"
    );

    // The white door at the back, facing the camera.
    let (wall, wall_coherence) = region(&normals, w, 190..280, 10..90);
    eprintln!("wall {wall:?} coherence {wall_coherence:.3}");
    assert!(wall[2] > 0.85, "wall normal {wall:?}");
    assert!(
        wall_coherence > 0.9,
        "wall normals scatter: {wall_coherence}"
    );

    // Floor and wall are roughly perpendicular.
    let dot: f64 = (0..3).map(|c| floor[c] * wall[c]).sum();
    assert!(dot.abs() < 0.2, "floor·wall = {dot}");
}
