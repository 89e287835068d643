//! The Washington RGB-D Object Dataset (evaluation set): `<category>/<category>_<n>/` holding
//! `<category>_<n>_<video>_<frame>_{crop,depthcrop,maskcrop}.png` and `_loc.txt`, and the
//! ten category-recognition trials of `testinstance_ids.txt`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use super::config::DataConfig;
use super::dataset::{Dataset, DepthSource, Location, RawSample, Skip};
use super::matfile;
use super::trials::{read_trials, trials_from_matrix};

const PARTS: [&str; 4] = ["_crop.png", "_depthcrop.png", "_maskcrop.png", "_loc.txt"];

/// The numeric suffix of an instance folder (`coffee_mug_3` → 3), for numeric ordering.
fn instance_number(category: &str, name: &str) -> Option<u32> {
    name.strip_prefix(category)?.strip_prefix('_')?.parse().ok()
}

fn sorted_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    Ok(dirs)
}

fn name_of(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Scans `root`. Incomplete tuples, unparsable names and empty category folders are skips;
/// a missing or empty root is an error.
/// Returns the samples kept, the skips and the number of complete pairs found before
/// `every_nth`.
pub fn scan(root: &Path, every_nth: usize) -> Result<(Vec<RawSample>, Vec<Skip>, usize)> {
    if !root.is_dir() {
        bail!("dataset root {} is not a folder", root.display());
    }
    let every_nth = every_nth.max(1);
    let (mut samples, mut skips, mut found) = (Vec::new(), Vec::new(), 0);
    let categories = sorted_dirs(root)?;
    if categories.is_empty() {
        bail!("dataset root {} holds no category folders", root.display());
    }
    for cat_dir in categories {
        let category = name_of(&cat_dir);
        let mut instances: Vec<(u32, PathBuf)> = Vec::new();
        for inst_dir in sorted_dirs(&cat_dir)? {
            match instance_number(&category, &name_of(&inst_dir)) {
                Some(n) => instances.push((n, inst_dir)),
                None => skips.push(Skip {
                    item: inst_dir.display().to_string(),
                    reason: format!("folder name is not {category}_<number>"),
                }),
            }
        }
        instances.sort();
        let before = samples.len();
        for (_, inst_dir) in instances {
            let instance = name_of(&inst_dir);
            // stem -> which of the four parts exist
            let mut tuples: BTreeMap<(u32, u32), (String, [bool; 4])> = BTreeMap::new();
            for entry in std::fs::read_dir(&inst_dir)
                .with_context(|| format!("cannot read {}", inst_dir.display()))?
            {
                let file = name_of(&entry?.path());
                let Some((part, stem)) = PARTS
                    .iter()
                    .enumerate()
                    .find_map(|(i, suffix)| file.strip_suffix(suffix).map(|s| (i, s)))
                else {
                    continue;
                };
                let parsed = stem
                    .strip_prefix(&instance)
                    .and_then(|rest| rest.strip_prefix('_'))
                    .and_then(|rest| rest.split_once('_'))
                    .and_then(|(v, f)| Some((v.parse().ok()?, f.parse().ok()?)));
                match parsed {
                    Some(key) => {
                        tuples
                            .entry(key)
                            .or_insert_with(|| (stem.to_string(), [false; 4]))
                            .1[part] = true
                    }
                    None => skips.push(Skip {
                        item: inst_dir.join(&file).display().to_string(),
                        reason: format!(
                            "file name is not {instance}_<video>_<frame>{}",
                            PARTS[part]
                        ),
                    }),
                }
            }
            for (i, ((video, frame), (stem, present))) in tuples.into_iter().enumerate() {
                if present.iter().any(|p| !p) {
                    let missing: Vec<String> = PARTS
                        .iter()
                        .zip(present)
                        .filter(|(_, p)| !p)
                        .map(|(s, _)| format!("{stem}{s}"))
                        .collect();
                    skips.push(Skip {
                        item: stem,
                        reason: format!("incomplete: missing {}", missing.join(", ")),
                    });
                    continue;
                }
                found += 1;
                if i % every_nth != 0 {
                    continue;
                }
                let file = |suffix: &str| inst_dir.join(format!("{stem}{suffix}"));
                samples.push(RawSample {
                    rgb: file(PARTS[0]),
                    depth: DepthSource::Raw {
                        depth: file(PARTS[1]),
                        mask: Some(file(PARTS[2])),
                        loc: Some(Location::File(file(PARTS[3]))),
                    },
                    id: stem,
                    category: category.clone(),
                    instance: instance.clone(),
                    video: Some(video),
                    frame: Some(frame),
                });
            }
        }
        if samples.len() == before {
            skips.push(Skip {
                item: cat_dir.display().to_string(),
                reason: "category folder holds no complete sample".into(),
            });
        }
    }
    Ok((samples, skips, found))
}

/// Reads a Washington-layout dataset and its trials; a trial naming an instance the dataset
/// lacks is reported.
pub fn read(data: &DataConfig) -> Result<Dataset> {
    let (samples, mut skips, found) = scan(&data.root, data.every_nth)?;
    let splits = data.splits_path();
    let trials = if splits
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mat"))
    {
        let categories: Vec<String> = sorted_dirs(&data.root)?
            .iter()
            .map(|p| name_of(p))
            .collect();
        trials_from_matrix(&matfile::read_matrix(&splits)?, &categories)
            .with_context(|| splits.display().to_string())?
    } else {
        read_trials(&splits)?
    };
    let instances: std::collections::BTreeSet<&str> =
        samples.iter().map(|s| s.instance.as_str()).collect();
    for t in &trials {
        for inst in &t.test_instances {
            if !instances.contains(inst.as_str()) {
                skips.push(Skip {
                    item: inst.clone(),
                    reason: format!(
                        "trial {} holds out instance {inst}, which the dataset does not have",
                        t.trial
                    ),
                });
            }
        }
    }
    Ok(Dataset {
        samples,
        skips,
        trials,
        found,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_mat_holds_out_the_listed_instance_numbers() {
        let dir = tempfile::tempdir().unwrap();
        let spec = crate::data::synth::SynthSpec {
            categories: 4,
            instances: 3,
            frames: 1,
            ..Default::default()
        };
        crate::data::synth::generate(dir.path(), &spec).unwrap();
        // 4 categories (sorted: green_cone, green_dome, red_cone, red_dome) × 2 trials.
        let numbers = [1.0, 2.0, 3.0, 1.0, 2.0, 2.0, 2.0, 3.0];
        for (rows, cols, values) in [(4, 2, numbers.to_vec()), (2, 4, transpose(&numbers, 4, 2))] {
            let mat = dir.path().join("splits.mat");
            std::fs::write(
                &mat,
                crate::data::matfile::tests::mat_file(rows, cols, &values, true),
            )
            .unwrap();
            let data = DataConfig {
                root: dir.path().to_path_buf(),
                splits: Some(mat),
                ..DataConfig::default()
            };
            let dataset = read(&data).unwrap();
            assert_eq!(dataset.trials.len(), 2);
            assert_eq!(
                dataset.trials[1].test_instances,
                ["green_cone_2", "green_dome_2", "red_cone_2", "red_dome_3"]
            );
            assert!(dataset.skips.is_empty(), "{:?}", dataset.skips);
        }
        let bad = dir.path().join("bad.mat");
        std::fs::write(
            &bad,
            crate::data::matfile::tests::mat_file(3, 2, &[1.0; 6], false),
        )
        .unwrap();
        let data = DataConfig {
            root: dir.path().to_path_buf(),
            splits: Some(bad),
            ..DataConfig::default()
        };
        let msg = format!("{:#}", read(&data).unwrap_err());
        assert!(
            msg.contains("bad.mat") && msg.contains("does not fit 4 category folders"),
            "{msg}"
        );
    }

    /// Column-major `rows`×`cols` values → the column-major values of the transpose.
    fn transpose(v: &[f64], rows: usize, cols: usize) -> Vec<f64> {
        let mut out = vec![0.0; v.len()];
        for r in 0..rows {
            for c in 0..cols {
                out[c + r * cols] = v[r + c * rows];
            }
        }
        out
    }

    #[test]
    fn instance_numbers_allow_underscored_categories() {
        assert_eq!(instance_number("coffee_mug", "coffee_mug_12"), Some(12));
        assert_eq!(instance_number("coffee_mug", "coffee_mugs_1"), None);
    }
}
