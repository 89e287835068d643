//! The fuzz targets' bodies, one function a target, and how each target's binary runs them:
//! under `cargo fuzz` (which builds with `--cfg fuzzing`) as libFuzzer's target, else as a
//! program that runs each file named on its command line (or each file of a folder) once,
//! which is how `.ci/run` replays the committed seeds on the test build's artifacts.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use rcfusion::data::DataConfig;
use rcfusion::data::encode::{DepthPixels, depth_map, encode_images};
use rcfusion::data::image::{decode_bytes, normalised_chw};
use rcfusion::data::processed::Settings;

/// A target's entry point: `target!(body)` in its binary's file.
#[macro_export]
macro_rules! target {
    ($body:path) => {
        #[cfg(fuzzing)]
        libfuzzer_sys::fuzz_target!(|data: &[u8]| $body(data));

        #[cfg(not(fuzzing))]
        fn main() -> std::process::ExitCode {
            $crate::replay($body)
        }
    };
}

/// Runs `body` once on each file the command line names, and on each file of each folder it
/// names, in name order. A panic in `body` ends the program with a failure, as a crash does.
pub fn replay(body: fn(&[u8])) -> ExitCode {
    let mut inputs = 0;
    for arg in std::env::args_os().skip(1) {
        let files = match files(Path::new(&arg)) {
            Ok(files) => files,
            Err(e) => {
                eprintln!("error: cannot read {}: {e}", Path::new(&arg).display());
                return ExitCode::FAILURE;
            }
        };
        for file in files {
            match std::fs::read(&file) {
                Ok(data) => body(&data),
                Err(e) => {
                    eprintln!("error: cannot read {}: {e}", file.display());
                    return ExitCode::FAILURE;
                }
            }
            inputs += 1;
        }
    }
    if inputs == 0 {
        eprintln!("error: no input ran: name the seed files or folders to run");
        return ExitCode::FAILURE;
    }
    println!("{inputs} inputs ran");
    ExitCode::SUCCESS
}

/// `path` itself, or the files in the folder `path`, in name order.
fn files(path: &Path) -> std::io::Result<Vec<PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(path)? {
        let entry = entry?.path();
        if entry.is_file() {
            files.push(entry);
        }
    }
    files.sort();
    Ok(files)
}

/// The configuration file: any text is a checked config or an error, never a panic.
pub fn config(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = rcfusion::config::Config::parse(text, "fuzz.toml", Path::new("/nonexistent"));
    }
}

/// A dataset list file: any text gives samples and skips or an error, never a panic; every
/// sample it names stays inside the list's folder.
pub fn list_file(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let list = Path::new("/nonexistent/root/list.csv");
    let config = DataConfig::default();
    if let Ok((samples, _)) = rcfusion::data::lists::list_candidates(text, list, &config) {
        for s in samples {
            assert!(
                s.rgb.starts_with("/nonexistent/root"),
                "{:?} escaped",
                s.rgb
            );
        }
    }
}

/// `_loc.txt`: any text is a finite offset or an error, never a panic.
pub fn loc_file(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data)
        && let Ok((x, y)) = rcfusion::data::encode::parse_loc(text, "fuzz_loc.txt")
    {
        assert!(x.is_finite() && y.is_finite());
    }
}

/// A `.mat` splits file: any bytes are a matrix or an error, never a panic; a matrix's trials
/// come out or are refused.
pub fn mat_file(data: &[u8]) {
    if let Ok(m) = rcfusion::data::matfile::parse(data) {
        assert_eq!(m.values.len(), m.rows * m.cols);
        let categories = vec!["apple".to_string(), "ball".to_string()];
        let _ = rcfusion::data::trials::trials_from_matrix(&m, &categories);
    }
}

/// The path a served or predicted image takes: bytes → decoded image (within the pixel
/// limits) → raw depth encoded as `preprocess` does, or an encoded image → network input.
pub fn png_input(data: &[u8]) {
    // Small enough that one input runs in milliseconds.
    const MAX_SIDE: u32 = 256;
    const SIZE: usize = 32;
    let Ok(img) = decode_bytes(data, "fuzz.png", MAX_SIDE) else {
        return;
    };
    assert!(img.width() <= MAX_SIDE && img.height() <= MAX_SIDE);
    let settings = Settings::new(&DataConfig::default(), SIZE);
    let rgb = image::RgbImage::new(img.width(), img.height());
    let depth = match depth_map(img.clone(), "fuzz.png") {
        Ok(depth) => DepthPixels::Raw {
            depth,
            offset: (3.0, 5.0),
            mask: None,
        },
        Err(_) => DepthPixels::Encoded(img.to_rgb8()),
    };
    if let Ok((rgb, normals)) = encode_images(&rgb, depth, &settings) {
        let values = normalised_chw(&rgb, SIZE)
            .into_iter()
            .chain(normalised_chw(&normals, SIZE));
        for v in values {
            assert!(v.is_finite());
        }
    }
}

/// `testinstance_ids.txt`: any text is trials or an error, never a panic.
pub fn split_file(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = rcfusion::data::trials::parse_trials(text, "fuzz.txt");
    }
}
