//! `rcfusion synth` + `rcfusion preprocess`: the processed set, resumability, determinism, and
//! every kind of bad input.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Output;

use rcfusion::config::Config;
use rcfusion::data::preprocess::{self, Options};
use rcfusion::data::synth::{SynthSpec, generate};

fn rcfusion(args: &[&str], threads: &str) -> Output {
    common::command()
        .args(args)
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .expect("binary runs")
}

const SPEC: SynthSpec = SynthSpec {
    categories: 4,
    instances: 3,
    frames: 3,
    seed: 11,
    crop: [48, 96],
};

/// A synthetic dataset and a config pointing at it.
fn dataset(dir: &Path) -> PathBuf {
    generate(&dir.join("raw"), &SPEC).unwrap();
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        "[model]\nimage_size = 32\n[data]\nroot = \"raw\"\nprocessed = \"out\"\n",
    )
    .unwrap();
    config
}

fn run(config: &Path) -> anyhow::Result<preprocess::Summary> {
    let c = Config::load(config).unwrap();
    preprocess::run(&c.data, c.model.image_size, Options::default())
}

fn report(dir: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("out/report.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn skipped_with(dir: &Path, item: &str, reason: &str) -> bool {
    report(dir).iter().any(|s| {
        s["item"].as_str().unwrap().contains(item) && s["reason"].as_str().unwrap().contains(reason)
    })
}

#[test]
fn synth_then_preprocess_gives_ten_trials_and_a_clean_report() {
    let dir = tempfile::tempdir().unwrap();
    let config = dataset(dir.path());
    let out = rcfusion(
        &["preprocess", "--config", config.to_str().unwrap(), "--json"],
        "2",
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["samples"], 4 * 3 * 3);
    assert_eq!(v["classes"], 4);
    assert_eq!(v["skipped"], 0);
    assert_eq!(v["splits"], 10);
    let p = dir.path().join("out");
    let classes = std::fs::read_to_string(p.join("classes.txt")).unwrap();
    assert_eq!(
        classes.lines().collect::<Vec<_>>(),
        ["green_cone", "green_dome", "red_cone", "red_dome"]
    );
    let manifest: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(p.join("manifest.json")).unwrap()).unwrap();
    let first = &manifest[0];
    let rgb = image::open(p.join(first["rgb"].as_str().unwrap())).unwrap();
    assert_eq!((rgb.width(), rgb.height()), (32, 32));
    assert!(p.join(first["normals"].as_str().unwrap()).is_file());
    let splits: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(p.join("splits.json")).unwrap()).unwrap();
    assert_eq!(splits[0]["test_instances"].as_array().unwrap().len(), 4);
    let stats: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(p.join("stats.json")).unwrap()).unwrap();
    assert_eq!(stats.len(), 10);
    assert_eq!(stats[0]["training_samples"], 4 * 2 * 3);
}

#[test]
fn a_second_run_does_nothing_and_a_changed_input_is_redone() {
    let dir = tempfile::tempdir().unwrap();
    let config = dataset(dir.path());
    assert_eq!(run(&config).unwrap().written, 36);
    assert_eq!(run(&config).unwrap().written, 0);
    // Rewriting one input makes its sample stale.
    std::thread::sleep(std::time::Duration::from_millis(20));
    let loc = dir
        .path()
        .join("raw/red_dome/red_dome_1/red_dome_1_1_1_loc.txt");
    let text = std::fs::read_to_string(&loc).unwrap();
    std::fs::write(&loc, text).unwrap();
    assert_eq!(run(&config).unwrap().written, 1);
    // No temporary file is left behind.
    let leftovers = walk(&dir.path().join("out"))
        .into_iter()
        .filter(|p| p.to_string_lossy().ends_with(".tmp"))
        .count();
    assert_eq!(leftovers, 0);
}

#[test]
fn a_processed_set_made_with_other_settings_is_remade_only_with_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let config = dataset(dir.path());
    run(&config).unwrap();
    let c = config.to_str().unwrap();
    let image = dir
        .path()
        .join("out/images/red_dome/red_dome_1_1_1_normals.png");
    let before = std::fs::read(&image).unwrap();
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(
        &config,
        text.replace("image_size = 32", "image_size = 64").replace(
            "processed = \"out\"",
            "processed = \"out\"\nsquare = \"stretch\"",
        ),
    )
    .unwrap();
    let err = common::failure(rcfusion(&["preprocess", "--config", c], "2"));
    assert!(
        err.contains("image_size: 32 → 64")
            && err.contains("square: \"pad\" → \"stretch\"")
            && err.contains(dir.path().join("out").to_str().unwrap())
            && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read(&image).unwrap(), before);
    let out = rcfusion(&["preprocess", "--config", c, "--overwrite", "--json"], "2");
    let summary: serde_json::Value = serde_json::from_str(&common::ok(out)).unwrap();
    assert_eq!(summary["written"], 36);
    let remade = image::open(&image).unwrap();
    assert_eq!((remade.width(), remade.height()), (64, 64));
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out.sort();
    out
}

#[test]
fn outputs_are_byte_identical_across_thread_counts() {
    let dir = tempfile::tempdir().unwrap();
    let config = dataset(dir.path());
    let c = config.to_str().unwrap();
    assert!(
        rcfusion(&["preprocess", "--config", c], "1")
            .status
            .success()
    );
    let one: Vec<(PathBuf, Vec<u8>)> = walk(&dir.path().join("out"))
        .into_iter()
        .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
        .collect();
    std::fs::remove_dir_all(dir.path().join("out")).unwrap();
    assert!(
        rcfusion(&["preprocess", "--config", c], "2")
            .status
            .success()
    );
    for (path, bytes) in &one {
        assert_eq!(
            &std::fs::read(path).unwrap(),
            bytes,
            "{} differs",
            path.display()
        );
    }
    assert_eq!(walk(&dir.path().join("out")).len(), one.len());
}

#[test]
fn every_bad_input_is_a_named_skip() {
    let dir = tempfile::tempdir().unwrap();
    let config = dataset(dir.path());
    let raw = dir.path().join("raw");
    let file = |inst: &str, stem: &str, part: &str| {
        let cat = inst.rsplit_once('_').unwrap().0;
        raw.join(cat)
            .join(inst)
            .join(format!("{inst}_{stem}_{part}"))
    };
    // Truncated RGB PNG.
    let crop = file("red_dome_1", "1_1", "crop.png");
    let bytes = std::fs::read(&crop).unwrap();
    std::fs::write(&crop, &bytes[..bytes.len() / 2]).unwrap();
    // 8-bit depth.
    image::GrayImage::new(60, 60)
        .save(file("red_dome_2", "1_1", "depthcrop.png"))
        .unwrap();
    // RGB / depth size mismatch.
    let rgb = file("red_dome_3", "1_1", "crop.png");
    let (w, h) = image::image_dimensions(&rgb).unwrap();
    image::RgbImage::new(w + 3, h).save(&rgb).unwrap();
    // Missing partner file.
    std::fs::remove_file(file("green_dome_1", "1_1", "maskcrop.png")).unwrap();
    // Unparsable loc.
    std::fs::write(file("green_dome_2", "1_1", "loc.txt"), "left-ish\n").unwrap();
    // An empty category folder.
    std::fs::create_dir_all(raw.join("empty_thing")).unwrap();
    // A split naming an instance that does not exist.
    let ids = raw.join("testinstance_ids.txt");
    let text = std::fs::read_to_string(&ids).unwrap();
    std::fs::write(
        &ids,
        text.replacen("red_dome_1\n", "red_dome_1\nghost_9\n", 1),
    )
    .unwrap();

    let summary = run(&config).unwrap();
    let d = dir.path();
    for (item, reason) in [
        ("red_dome_1_1_1", "not a readable image"),
        ("red_dome_2_1_1", "8-bit"),
        ("red_dome_3_1_1", "RGB crop is"),
        ("green_dome_1_1_1", "missing green_dome_1_1_1_maskcrop.png"),
        ("green_dome_2_1_1", "expected `x,y`"),
        ("empty_thing", "no complete sample"),
        ("ghost_9", "does not have"),
    ] {
        assert!(
            skipped_with(d, item, reason),
            "{item}: {reason}\n{:#?}",
            report(d)
        );
    }
    assert_eq!(summary.skipped, 7);
    assert_eq!(summary.samples, 36 - 5);
    assert_eq!(summary.classes, 4);

    // --strict turns the skips into a failure, after writing the report.
    let out = rcfusion(
        &[
            "preprocess",
            "--config",
            config.to_str().unwrap(),
            "--strict",
        ],
        "2",
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--strict") && err.contains("report.json"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn an_unusable_dataset_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("c.toml");
    std::fs::write(&config, "[data]\nroot = \"nothing\"\nprocessed = \"out\"\n").unwrap();
    let msg = format!("{:#}", run(&config).unwrap_err());
    assert!(
        msg.contains("nothing") && msg.contains("not a folder"),
        "{msg}"
    );

    std::fs::create_dir_all(dir.path().join("nothing")).unwrap();
    let msg = format!("{:#}", run(&config).unwrap_err());
    assert!(msg.contains("no category folders"), "{msg}");

    let config = dataset(dir.path());
    std::fs::remove_file(dir.path().join("raw/testinstance_ids.txt")).unwrap();
    let msg = format!("{:#}", run(&config).unwrap_err());
    assert!(msg.contains("testinstance_ids.txt"), "{msg}");
}

/// A PNG whose header declares `width`×`height` 16-bit grey pixels, with almost no data: what
/// a decoder that trusts the header would try to allocate gigabytes for.
fn png_bomb(path: &Path, width: u32, height: u32) {
    use std::io::Write;
    let chunk = |kind: &[u8], data: &[u8]| -> Vec<u8> {
        let mut crc = flate2::Crc::new();
        crc.update(kind);
        crc.update(data);
        let mut out = (data.len() as u32).to_be_bytes().to_vec();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend_from_slice(&crc.sum().to_be_bytes());
        out
    };
    let mut header = width.to_be_bytes().to_vec();
    header.extend(height.to_be_bytes());
    header.extend([16, 0, 0, 0, 0]);
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    z.write_all(&[0u8; 4096]).unwrap();
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(chunk(b"IHDR", &header));
    png.extend(chunk(b"IDAT", &z.finish().unwrap()));
    png.extend(chunk(b"IEND", &[]));
    std::fs::write(path, png).unwrap();
}

#[test]
fn a_png_bomb_is_refused_by_its_declared_size_not_by_running_out_of_memory() {
    let dir = tempfile::tempdir().unwrap();
    let config = dataset(dir.path());
    let depth = dir
        .path()
        .join("raw/red_dome/red_dome_1/red_dome_1_1_1_depthcrop.png");
    png_bomb(&depth, 100_000, 100_000);
    let rgb = dir
        .path()
        .join("raw/green_dome/green_dome_1/green_dome_1_1_1_crop.png");
    png_bomb(&rgb, 60_000, 40);
    let summary = run(&config).unwrap();
    for (item, reason) in [
        ("red_dome_1_1_1", "not a readable image"),
        ("green_dome_1_1_1", "not a readable image"),
    ] {
        assert!(
            skipped_with(dir.path(), item, reason),
            "{item}: {reason}\n{:#?}",
            report(dir.path())
        );
    }
    assert_eq!(summary.skipped, 2);
    // The same limits guard what predict reads.
    let err = rcfusion::data::image::read_rgb(&rgb).unwrap_err();
    assert!(
        format!("{err:#}").contains(rgb.to_str().unwrap()),
        "{err:#}"
    );
}

/// How many files are under `dir` (0 while it does not exist).
fn count_files(dir: &Path) -> usize {
    if dir.is_dir() { walk(dir).len() } else { 0 }
}

#[test]
fn preprocess_killed_again_and_again_then_rerun_equals_an_uninterrupted_run_byte_for_byte() {
    // Enough crops at 224² that a run lasts long enough to be killed part-way, several times.
    let spec = SynthSpec {
        categories: 4,
        instances: 3,
        frames: 40,
        seed: 5,
        crop: [80, 140],
    };
    let make = |dir: &Path| {
        generate(&dir.join("raw"), &spec).unwrap();
        let config = dir.join("c.toml");
        std::fs::write(
            &config,
            "[data]\nroot = \"raw\"\nprocessed = \"out\"\nevery_nth = 1\n",
        )
        .unwrap();
        config
    };
    let straight = tempfile::tempdir().unwrap();
    let c = make(straight.path());
    assert!(
        rcfusion(&["preprocess", "--config", c.to_str().unwrap()], "2")
            .status
            .success()
    );
    let expected: Vec<(PathBuf, Vec<u8>)> = walk(&straight.path().join("out"))
        .into_iter()
        .map(|p| {
            let bytes = std::fs::read(&p).unwrap();
            (
                p.strip_prefix(straight.path()).unwrap().to_path_buf(),
                bytes,
            )
        })
        .collect();
    let total = expected.len();

    let killed = tempfile::tempdir().unwrap();
    let c = make(killed.path());
    let out = killed.path().join("out");
    let mut kills = 0;
    for fraction in [0.1, 0.4, 0.7] {
        let before = count_files(&out);
        let mut child = common::command()
            .args(["preprocess", "--config", c.to_str().unwrap()])
            .env("RAYON_NUM_THREADS", "2")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let target = before.max((fraction * total as f64) as usize);
        let finished = loop {
            if let Some(status) = child.try_wait().unwrap() {
                assert!(status.success());
                break true;
            }
            if count_files(&out) > target {
                break false;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        };
        if !finished {
            child.kill().unwrap();
            child.wait().unwrap();
            kills += 1;
        }
    }
    assert!(
        kills >= 2,
        "the run finished before it could be killed ({kills} kills)"
    );
    assert!(
        rcfusion(&["preprocess", "--config", c.to_str().unwrap()], "2")
            .status
            .success()
    );
    let found = walk(&out);
    for (rel, bytes) in &expected {
        let path = killed.path().join(rel);
        assert!(
            std::fs::read(&path).unwrap() == *bytes,
            "{} differs from the uninterrupted run's",
            rel.display()
        );
    }
    assert_eq!(found.len(), total, "left over: {found:#?}");
}

#[test]
fn links_odd_names_and_degenerate_depth_are_followed_or_named_skips() {
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::fs::symlink;
    let dir = tempfile::tempdir().unwrap();
    let config = dataset(dir.path());
    let raw = dir.path().join("raw");
    let part = |inst: &str, stem: &str, part: &str| {
        let cat = inst.rsplit_once('_').unwrap().0;
        raw.join(cat)
            .join(inst)
            .join(format!("{inst}_{stem}_{part}"))
    };
    // An instance folder that lives on another disk, linked in: followed.
    let elsewhere = dir.path().join("other_disk");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let moved = elsewhere.join("red_dome_2");
    std::fs::rename(raw.join("red_dome/red_dome_2"), &moved).unwrap();
    symlink(&moved, raw.join("red_dome/red_dome_2")).unwrap();
    // A linked file: followed.
    let crop = part("green_dome_3", "2_1", "crop.png");
    let target = elsewhere.join("crop.png");
    std::fs::rename(&crop, &target).unwrap();
    symlink(&target, &crop).unwrap();
    // A broken link: a named skip.
    let depth = part("red_cone_1", "1_1", "depthcrop.png");
    std::fs::remove_file(&depth).unwrap();
    symlink(dir.path().join("gone.png"), &depth).unwrap();
    // A file name that is not UTF-8 beside the crops: passed over without a panic.
    let odd = raw
        .join("red_cone/red_cone_2")
        .join(std::ffi::OsStr::from_bytes(b"red_cone_2_1_\xff_crop.png"));
    std::fs::write(&odd, b"x").unwrap();
    // Depth with no valid reading, and with a single one.
    let (w, h) = image::image_dimensions(part("green_cone_1", "1_1", "crop.png")).unwrap();
    image::ImageBuffer::<image::Luma<u16>, _>::new(w, h)
        .save(part("green_cone_1", "1_1", "depthcrop.png"))
        .unwrap();
    let (w, h) = image::image_dimensions(part("green_cone_2", "1_1", "crop.png")).unwrap();
    let mut single = image::ImageBuffer::<image::Luma<u16>, _>::new(w, h);
    single.put_pixel(w / 2, h / 2, image::Luma([900]));
    single
        .save(part("green_cone_2", "1_1", "depthcrop.png"))
        .unwrap();

    // Depth saved as a 3-channel image: a named skip.
    let (w, h) = image::image_dimensions(part("green_dome_1", "1_1", "crop.png")).unwrap();
    image::RgbImage::new(w, h)
        .save(part("green_dome_1", "1_1", "depthcrop.png"))
        .unwrap();

    let summary = run(&config).unwrap();
    let d = dir.path();
    for (item, reason) in [
        ("red_cone_1_1_1", "is a broken link (to"),
        ("green_dome_1_1_1", "expected 16-bit grey millimetres"),
    ] {
        assert!(skipped_with(d, item, reason), "{item}: {:#?}", report(d));
    }
    assert!(
        skipped_with(d, "green_cone_1_1_1", "no valid reading"),
        "{:#?}",
        report(d)
    );
    assert!(
        skipped_with(d, "_\u{fffd}_crop.png", "file name is not"),
        "{:#?}",
        report(d)
    );
    assert_eq!(summary.skipped, 4, "{:#?}", report(d));
    assert_eq!(summary.samples, 36 - 3);
    let manifest = std::fs::read_to_string(d.join("out/manifest.json")).unwrap();
    for kept in ["red_dome_2_1_1", "green_dome_3_2_1", "green_cone_2_1_1"] {
        assert!(manifest.contains(kept), "{kept} missing from the manifest");
    }
}

#[test]
fn a_split_file_with_no_trials_or_unknown_instances_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let config = dataset(dir.path());
    let ids = dir.path().join("raw/testinstance_ids.txt");
    std::fs::write(&ids, "\n\n").unwrap();
    let msg = format!("{:#}", run(&config).unwrap_err());
    assert!(
        msg.contains("testinstance_ids.txt") && msg.contains("no trials"),
        "{msg}"
    );
    std::fs::write(&ids, "apple_1\n***** trial 1 *****\n").unwrap();
    let msg = format!("{:#}", run(&config).unwrap_err());
    assert!(msg.contains("before any trial header"), "{msg}");
    std::fs::write(&ids, "***** trial 1 *****\nghost_1\nghost_2\n").unwrap();
    let summary = run(&config);
    let d = dir.path();
    match summary {
        Ok(_) => assert!(
            skipped_with(d, "ghost_1", "does not have"),
            "{:#?}",
            report(d)
        ),
        Err(e) => assert!(format!("{e:#}").contains("ghost"), "{e:#}"),
    }
}
