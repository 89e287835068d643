//! The OCID and generic-list readers, through `preprocess`.

use std::path::Path;

use rcfusion::config::Config;
use rcfusion::data::preprocess::{self, Options};
use rcfusion::data::processed::{ProcessedSet, Subset};
use rcfusion::data::synth::{SynthSpec, generate};

fn write_config(dir: &Path, data: &str) -> Config {
    let path = dir.join("c.toml");
    std::fs::write(
        &path,
        format!("[model]\nimage_size = 32\n[data]\nprocessed = \"out\"\n{data}"),
    )
    .unwrap();
    Config::load(&path).unwrap()
}

fn run(c: &Config) -> anyhow::Result<preprocess::Summary> {
    preprocess::run(&c.data, c.model.image_size, Options::default())
}

fn png(path: &Path, colour: [u8; 3], w: u32, h: u32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::RgbImage::from_pixel(w, h, image::Rgb(colour))
        .save(path)
        .unwrap();
}

#[test]
fn ocid_crops_train_on_arid20_and_test_on_arid10() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ocid");
    let mut lists = [String::new(), String::new()];
    for (k, (tree, n)) in [("ARID20_crops", 6), ("ARID10_crops", 3)]
        .into_iter()
        .enumerate()
    {
        for i in 0..n {
            let rel = format!("table/seq{i}/crop_{i}.png");
            let label = [2, 10, 7][i % 3];
            png(
                &root.join(tree).join("squared_rgb").join(&rel),
                [i as u8 * 20, 0, 0],
                40,
                40,
            );
            png(
                &root.join(tree).join("surfnorm++").join(&rel),
                [128, 128, 255],
                40,
                40,
            );
            lists[k].push_str(&format!("{rel} {label}\n"));
        }
    }
    lists[1].push_str("table/seq9/missing.png 2\n");
    let split_dir = root.join("split_files_and_labels");
    std::fs::create_dir_all(&split_dir).unwrap();
    std::fs::write(split_dir.join("arid20_clean_sync_instances.txt"), &lists[0]).unwrap();
    std::fs::write(split_dir.join("arid10_clean_sync_instances.txt"), &lists[1]).unwrap();

    let c = write_config(dir.path(), "format = \"ocid\"\nroot = \"ocid\"\n");
    let summary = run(&c).unwrap();
    assert_eq!(
        (
            summary.samples,
            summary.classes,
            summary.splits,
            summary.skipped
        ),
        (9, 3, 1, 1)
    );
    let set = ProcessedSet::open(&dir.path().join("out")).unwrap();
    // Numeric labels keep their numeric order.
    assert_eq!(set.classes, ["2", "7", "10"]);
    let test = set.subset(1, Subset::Test, 0).unwrap();
    assert_eq!(test.len(), 3);
    assert!(
        test.iter()
            .all(|&i| set.samples[i].id.starts_with("test__"))
    );
    let train = set.subset(1, Subset::Train, 0).unwrap();
    let val = set.subset(1, Subset::Validation, 0).unwrap();
    assert_eq!(train.len() + val.len(), 6);
}

/// An OCID tree: `sequences` × `frames` crops of class 3 in ARID20, each sequence in its own
/// folder (or all in one when `folders` is false), two test crops; returns the root.
fn ocid_tree(dir: &Path, sequences: usize, frames: usize, folders: bool) -> std::path::PathBuf {
    let root = dir.join("ocid");
    let mut lists = [String::new(), String::new()];
    for (k, tree, n) in [(0, "ARID20_crops", sequences), (1, "ARID10_crops", 1)] {
        for seq in 0..n {
            for f in 0..frames.min(if k == 1 { 2 } else { frames }) {
                let rel = if folders {
                    format!("floor/top/seq{seq:02}/rgb_{f}.png")
                } else {
                    format!("seq{seq:02}_rgb_{f}.png")
                };
                png(
                    &root.join(tree).join("squared_rgb").join(&rel),
                    [seq as u8 * 30, f as u8, 0],
                    8,
                    8,
                );
                png(
                    &root.join(tree).join("surfnorm++").join(&rel),
                    [128, 128, 255],
                    8,
                    8,
                );
                lists[k].push_str(&format!("{rel} 3\n"));
            }
        }
    }
    let split_dir = root.join("split_files_and_labels");
    std::fs::create_dir_all(&split_dir).unwrap();
    std::fs::write(split_dir.join("arid20_clean_sync_instances.txt"), &lists[0]).unwrap();
    std::fs::write(split_dir.join("arid10_clean_sync_instances.txt"), &lists[1]).unwrap();
    root
}

/// `check` on `c` (untimed), and its check named `name`.
fn checked(c: &Config, name: &str) -> (rcfusion::check::Report, rcfusion::check::Check) {
    let report = rcfusion::check::run(
        c,
        rcfusion::check::Options {
            timing: false,
            splits: None,
        },
    );
    let found = report
        .checks
        .iter()
        .find(|k| k.name == name)
        .unwrap()
        .clone();
    (report, found)
}

/// Validation by instances on OCID holds out one whole ARID20 sequence: none of its frames
/// trains. Crops listed without sequence folders make `check` warn of near-duplicates.
#[test]
fn ocid_validation_holds_out_whole_sequences() {
    let dir = tempfile::tempdir().unwrap();
    ocid_tree(dir.path(), 4, 5, true);
    let ocid = "format = \"ocid\"\nroot = \"ocid\"\n[train]\nvalidation = \"instances\"\n";
    let c = write_config(dir.path(), ocid);
    run(&c).unwrap();
    let set = ProcessedSet::open(&dir.path().join("out")).unwrap();
    let val = set.subset(1, Subset::Validation, 0).unwrap();
    let train = set.subset(1, Subset::Train, 0).unwrap();
    let sequence = |i: usize| set.samples[i].instance.clone();
    let held: std::collections::BTreeSet<String> = val.iter().map(|&i| sequence(i)).collect();
    assert_eq!(held.len(), 1, "{held:?}");
    assert_eq!(val.len(), 5, "one sequence's five frames");
    assert!(
        held.iter()
            .next()
            .unwrap()
            .starts_with("train/3/floor/top/seq"),
        "{held:?}"
    );
    assert!(train.iter().all(|&i| !held.contains(&sequence(i))));
    assert_eq!(train.len(), 15);
    let (_, validation) = checked(&c, "validation");
    assert_eq!(
        validation.status,
        rcfusion::check::Status::Ok,
        "{}",
        validation.message
    );

    let flat = tempfile::tempdir().unwrap();
    ocid_tree(flat.path(), 4, 5, false);
    let c = write_config(flat.path(), ocid);
    let (report, validation) = checked(&c, "validation");
    assert_eq!(validation.status, rcfusion::check::Status::Warning);
    assert!(
        validation.message.contains("near-duplicates")
            && validation.message.contains("without a sequence folder"),
        "{}",
        validation.message
    );
    let dataset = report.checks.iter().find(|c| c.name == "dataset").unwrap();
    assert!(
        dataset
            .message
            .contains("published with 49 classes (this is not all of it)"),
        "{}",
        dataset.message
    );
}

/// A generic list over a synthetic Washington set's raw files.
fn synthetic_list(dir: &Path, sep: &str, extra: &str) -> String {
    let spec = SynthSpec {
        categories: 2,
        instances: 2,
        frames: 2,
        seed: 3,
        ..SynthSpec::default()
    };
    generate(&dir.join("raw"), &spec).unwrap();
    let mut list = format!("rgb{sep}depth{sep}label{sep}split\n# a comment\n");
    for cat in ["red_dome", "green_dome"] {
        for inst in 1..=2 {
            for (video, frame) in [(1, 1), (2, 1)] {
                let stem = format!("raw/{cat}/{cat}_{inst}/{cat}_{inst}_{video}_{frame}");
                let split = if inst == 2 { "test" } else { "train" };
                list.push_str(&format!(
                    "{stem}_crop.png{sep}{stem}_depthcrop.png{sep}{cat}{sep}{split}\n"
                ));
            }
        }
    }
    list.push_str(extra);
    list
}

#[test]
fn a_csv_or_tsv_list_with_raw_depth_is_encoded_like_washington() {
    for sep in [",", "\t"] {
        let dir = tempfile::tempdir().unwrap();
        let list = synthetic_list(
            dir.path(),
            sep,
            &format!("a.png{sep}b.png{sep}x\nbad line\n"),
        );
        std::fs::write(dir.path().join("list.csv"), list).unwrap();
        let c = write_config(
            dir.path(),
            "format = \"list\"\nlist = \"list.csv\"\nlist_depth = \"raw\"\n",
        );
        let summary = run(&c).unwrap();
        assert_eq!(summary.samples, 8, "{sep:?}");
        assert_eq!(summary.classes, 2);
        assert_eq!(summary.skipped, 2, "a 3-column row and a 1-column row");
        let set = ProcessedSet::open(&dir.path().join("out")).unwrap();
        assert_eq!(set.subset(1, Subset::Test, 0).unwrap().len(), 4);
        let normals = image::open(dir.path().join("out").join(&set.samples[0].normals))
            .unwrap()
            .to_rgb8();
        assert_ne!(normals.get_pixel(16, 16).0, [0, 0, 0]);
    }
}

#[test]
fn list_paths_that_leave_the_root_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    for (row, needle) in [
        ("../outside.png,raw/x.png,a,train\n", "../outside.png"),
        ("/etc/hostname,raw/x.png,a,train\n", "/etc/hostname"),
    ] {
        let list = synthetic_list(dir.path(), ",", row);
        std::fs::write(dir.path().join("list.csv"), list).unwrap();
        let c = write_config(dir.path(), "format = \"list\"\nlist = \"list.csv\"\n");
        let msg = format!("{:#}", run(&c).unwrap_err());
        assert!(msg.contains(needle) && msg.contains("list.csv:"), "{msg}");
    }
}

#[test]
fn instance_lists_need_a_trials_file() {
    let dir = tempfile::tempdir().unwrap();
    let list = synthetic_list(dir.path(), ",", "");
    std::fs::write(
        dir.path().join("list.csv"),
        list.replace(",train\n", ",red_dome_1\n"),
    )
    .unwrap();
    let c = write_config(
        dir.path(),
        "format = \"list\"\nlist = \"list.csv\"\nlist_group = \"instance\"\n",
    );
    assert!(format!("{:#}", run(&c).unwrap_err()).contains("data.splits"));
    let c = write_config(
        dir.path(),
        "format = \"list\"\nlist = \"list.csv\"\nlist_group = \"instance\"\nsplits = \"raw/testinstance_ids.txt\"\n",
    );
    assert_eq!(run(&c).unwrap().splits, 10);
}

/// The decoded normal images of a processed set, sorted (the readers name samples apart).
fn normal_images(set_dir: &Path) -> Vec<Vec<u8>> {
    let set = ProcessedSet::open(set_dir).unwrap();
    let mut images: Vec<Vec<u8>> = set
        .samples
        .iter()
        .map(|s| {
            image::open(set_dir.join(&s.normals))
                .unwrap()
                .to_rgb8()
                .into_raw()
        })
        .collect();
    images.sort();
    images
}

#[test]
fn list_locations_back_project_raw_depth_as_washington_does() {
    let dir = tempfile::tempdir().unwrap();
    let plain = synthetic_list(dir.path(), ",", "");
    // The same rows with each crop's corner, from its _loc.txt.
    let mut located = String::from("rgb,depth,label,split,x,y\n");
    for line in plain.lines().filter(|l| l.starts_with("raw/")) {
        let rgb = line.split(',').next().unwrap();
        let loc =
            std::fs::read_to_string(dir.path().join(rgb.replace("_crop.png", "_loc.txt"))).unwrap();
        let (x, y) = loc.trim().split_once(',').unwrap();
        located.push_str(&format!("{line},{x},{y}\n"));
    }
    let first = plain.lines().find(|l| l.starts_with("raw/")).unwrap();
    located.push_str(&format!("{},left,3\n", first.replace("_1_crop", "_9_crop")));
    std::fs::write(dir.path().join("plain.csv"), &plain).unwrap();
    std::fs::write(dir.path().join("located.csv"), &located).unwrap();

    let list = |name: &str, out: &str| {
        let c = write_config(
            dir.path(),
            &format!("format = \"list\"\nlist = \"{name}\"\nlist_depth = \"raw\"\n"),
        );
        let mut c = c;
        c.data.processed = dir.path().join(out);
        run(&c).unwrap()
    };
    let summary = list("located.csv", "out_located");
    assert_eq!(summary.samples, 8);
    let report = std::fs::read_to_string(dir.path().join("out_located/report.json")).unwrap();
    assert!(report.contains("x, y must be numbers"), "{report}");
    list("plain.csv", "out_plain");
    let mut washington = write_config(dir.path(), "root = \"raw\"\n");
    washington.data.processed = dir.path().join("out_washington");
    run(&washington).unwrap();

    let washington = normal_images(&dir.path().join("out_washington"));
    assert_eq!(normal_images(&dir.path().join("out_located")), washington);
    assert_ne!(
        normal_images(&dir.path().join("out_plain")),
        washington,
        "without x, y the crops are back-projected from the frame's corner"
    );
}

/// `scripts/jhuit50_list.py` over a made-up tree: each object's fixed-viewpoint frames train and
/// its free-motion frames test, and a frame without its depth frame is reported and left out.
#[test]
fn the_jhuit50_list_script_splits_fixed_viewpoints_from_free_motion() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("jhuit50");
    for object in ["drill", "hammer"] {
        for (sequence, frames) in [("fixed_30", 3), ("fixed_60", 2), ("free_1", 2)] {
            for f in 0..frames {
                let stem = root.join(object).join(sequence).join(format!("{f:04}"));
                png(
                    &stem.with_file_name(format!("{f:04}_rgb.png")),
                    [40, 80, f as u8],
                    12,
                    10,
                );
                std::fs::create_dir_all(stem.parent().unwrap()).unwrap();
                image::ImageBuffer::<image::Luma<u16>, _>::from_fn(12, 10, |x, y| {
                    image::Luma([700 + (x + y) as u16])
                })
                .save(stem.with_file_name(format!("{f:04}_depth.png")))
                .unwrap();
            }
        }
    }
    png(&root.join("drill/free_1/0009_rgb.png"), [1, 2, 3], 12, 10);
    let list = dir.path().join("jhuit50/list.csv");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/jhuit50_list.py");
    let out = std::process::Command::new("python3")
        .arg(&script)
        .args(["--root", root.to_str().unwrap(), "--rgb", "**/*_rgb.png"])
        .args(["--depth-from", "_rgb.png", "--depth-to", "_depth.png"])
        .args(["--label-part", "0", "--test-pattern", "/free_"])
        .args(["--out", list.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("skipped:") && err.contains("0009_rgb.png"),
        "{err}"
    );
    assert!(
        err.contains("10 train and 4 test frames of 2 objects (1 skipped)"),
        "{err}"
    );

    let c = write_config(
        dir.path(),
        "format = \"list\"\nlist = \"jhuit50/list.csv\"\nroot = \"jhuit50\"\nlist_group = \"split\"\nlist_depth = \"raw\"\nexpected_classes = 50\n",
    );
    let (_, dataset) = checked(&c, "dataset");
    assert_eq!(dataset.status, rcfusion::check::Status::Warning);
    assert!(
        dataset.message.contains("2 categories")
            && dataset
                .message
                .contains("published with 50 classes (this is not all of it)"),
        "{}",
        dataset.message
    );
    let summary = run(&c).unwrap();
    assert_eq!(
        (summary.samples, summary.classes, summary.splits),
        (14, 2, 1)
    );
    let set = ProcessedSet::open(&dir.path().join("out")).unwrap();
    let test = set.subset(1, Subset::Test, 0).unwrap();
    assert_eq!(test.len(), 4);
    let train = set.subset(1, Subset::Train, 0).unwrap().len()
        + set.subset(1, Subset::Validation, 0).unwrap().len();
    assert_eq!(train, 10);
}
