//! Datasets described by list files: the RCFusion authors' OCID crops (ARID20 → ARID10), and a
//! generic CSV/TSV list (JHUIT-50 or any private dataset).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use anyhow::{Context, Result, bail};

use super::config::{DataConfig, ListDepth, ListGroup};
use super::dataset::{
    Dataset, DepthSource, Location, RawSample, Skip, Trial, id_from_path, inside,
};
use super::trials::read_trials;

fn read_text(path: &Path, what: &str) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {what} {}", path.display()))
}

/// One trial holding out every `test/<category>` group.
fn fixed_split(samples: &[RawSample]) -> Vec<Trial> {
    let test: BTreeSet<String> = samples
        .iter()
        .filter(|s| s.instance.starts_with("test/"))
        .map(|s| s.instance.clone())
        .collect();
    vec![Trial {
        trial: 1,
        test_instances: test.into_iter().collect(),
    }]
}

/// Drops samples whose files are missing (a skip each) and keeps every n-th of the rest;
/// returns them with the number found before that.
fn existing(
    candidates: Vec<RawSample>,
    every_nth: usize,
    skips: &mut Vec<Skip>,
) -> (Vec<RawSample>, usize) {
    let mut kept = Vec::new();
    for s in candidates {
        match s.inputs().into_iter().find(|p| !p.is_file()) {
            Some(missing) => skips.push(Skip {
                item: s.id.clone(),
                reason: match super::image::broken_link(missing) {
                    Some(target) => format!(
                        "{} is a broken link (to {})",
                        missing.display(),
                        target.display()
                    ),
                    None => format!("incomplete: missing {}", missing.display()),
                },
            }),
            None => kept.push(s),
        }
    }
    let found = kept.len();
    (kept.into_iter().step_by(every_nth.max(1)).collect(), found)
}

/// The group an OCID crop belongs to: `<split>/<label>/<sequence>`, the sequence being the
/// folder its relative path names (OCID records each sequence in a folder of its own), so that
/// validation by instances holds out whole sequences and never a frame beside its neighbours;
/// `<split>/<label>` for a crop listed without a folder, which carries no sequence.
fn ocid_group(split: &str, label: &str, rel: &str) -> String {
    match rel.rsplit_once('/') {
        Some((folder, _)) if !folder.is_empty() => format!("{split}/{label}/{folder}"),
        _ => format!("{split}/{label}"),
    }
}

/// The RCFusion authors' OCID crops: an RGB tree and a surface-normal tree with the same
/// relative paths, and `relpath label` lists for train (ARID20) and test (ARID10).
pub fn read_ocid(data: &DataConfig) -> Result<Dataset> {
    let layout = &data.ocid;
    if !data.root.is_dir() {
        bail!("dataset root {} is not a folder", data.root.display());
    }
    let (mut candidates, mut skips) = (Vec::new(), Vec::new());
    for (split, list, tree) in [
        ("train", &layout.train_list, &layout.train_root),
        ("test", &layout.test_list, &layout.test_root),
    ] {
        let list_path = data.root.join(list);
        let text = read_text(&list_path, "OCID list")?;
        let tree = data.root.join(tree);
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let Some((rel, label)) = line.rsplit_once(char::is_whitespace) else {
                skips.push(Skip {
                    item: format!("{}:{}", list_path.display(), n + 1),
                    reason: format!("expected `relative/path label`, found {line:?}"),
                });
                continue;
            };
            let rel = rel.trim();
            let where_ = || format!("{}:{}", list_path.display(), n + 1);
            let rgb = inside(&tree.join(&layout.rgb_dir), rel).with_context(where_)?;
            let normals = inside(&tree.join(&layout.normals_dir), rel).with_context(where_)?;
            candidates.push(RawSample {
                id: id_from_path(&format!("{split}__"), rel),
                category: label.to_string(),
                instance: ocid_group(split, label, rel),
                video: None,
                frame: None,
                rgb,
                depth: DepthSource::Encoded(normals),
            });
        }
    }
    let (samples, found) = existing(candidates, data.every_nth, &mut skips);
    let trials = fixed_split(&samples);
    Ok(Dataset {
        samples,
        skips,
        trials,
        found,
    })
}

/// The samples a list file's `text` names (not yet checked on disk), and the lines it skips;
/// `list_path` is where the text came from, which its paths are relative to.
pub fn list_candidates(
    text: &str,
    list_path: &Path,
    data: &DataConfig,
) -> Result<(Vec<RawSample>, Vec<Skip>)> {
    let base = list_path.parent().unwrap_or(Path::new("."));
    let (mut candidates, mut skips) = (Vec::new(), Vec::new());
    let mut ids = BTreeMap::new();
    for (n, raw_line) in text.lines().enumerate() {
        let line = raw_line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let here = format!("{}:{}", list_path.display(), n + 1);
        let cols: Vec<&str> = if line.contains('\t') {
            line.split('\t')
        } else {
            line.split(',')
        }
        .map(str::trim)
        .collect();
        if matches!(cols.len(), 4 | 6) && cols[2].eq_ignore_ascii_case("label") {
            continue; // header
        }
        if !matches!(cols.len(), 4 | 6) {
            skips.push(Skip {
                item: here,
                reason: format!(
                    "expected 4 columns (rgb, depth, label, split or instance) or 6 (and x, y), found {}",
                    cols.len()
                ),
            });
            continue;
        }
        // The crop's 1-based top-left corner in the full frame, as in Washington's _loc.txt.
        let loc = match cols.get(4..6) {
            Some([x, y]) => match (x.parse::<f64>(), y.parse::<f64>()) {
                (Ok(x), Ok(y)) if x.is_finite() && y.is_finite() => Some(Location::Corner(x, y)),
                _ => {
                    skips.push(Skip {
                        item: here,
                        reason: format!("x, y must be numbers, found {x:?}, {y:?}"),
                    });
                    continue;
                }
            },
            _ => None,
        };
        let (label, group) = (cols[2], cols[3]);
        let instance = match data.list_group {
            ListGroup::Split => match group.to_ascii_lowercase().as_str() {
                split @ ("train" | "test") => format!("{split}/{label}"),
                _ => {
                    skips.push(Skip {
                        item: here,
                        reason: format!("split must be train or test, found {group:?}"),
                    });
                    continue;
                }
            },
            ListGroup::Instance => group.to_string(),
        };
        let rgb = inside(base, cols[0]).with_context(|| here.clone())?;
        let depth_path = inside(base, cols[1]).with_context(|| here.clone())?;
        let id = id_from_path("", cols[0]);
        if let Some(first) = ids.insert(id.clone(), n + 1) {
            skips.push(Skip {
                item: here,
                reason: format!("same RGB file as line {first}"),
            });
            continue;
        }
        candidates.push(RawSample {
            id,
            category: label.to_string(),
            instance,
            video: None,
            frame: None,
            rgb,
            depth: match data.list_depth {
                ListDepth::Raw => DepthSource::Raw {
                    depth: depth_path,
                    mask: None,
                    loc,
                },
                ListDepth::Encoded => DepthSource::Encoded(depth_path),
            },
        });
    }
    Ok((candidates, skips))
}

/// A generic list: `rgb, depth, label, split-or-instance[, x, y]` per line (comma- or
/// tab-separated, `#` comments, an optional header), paths relative to the list file; `x, y`
/// is the crop's 1-based top-left corner in the full frame, which raw depth is back-projected
/// from with `[data]`'s intrinsics (without it, the crop is taken to start at the corner).
pub fn read_list(data: &DataConfig) -> Result<Dataset> {
    let Some(list_path) = &data.list else {
        bail!("format = \"list\" needs data.list, the path of the list file");
    };
    let text = read_text(list_path, "list file")?;
    let (candidates, mut skips) = list_candidates(&text, list_path, data)?;
    let (samples, found) = existing(candidates, data.every_nth, &mut skips);
    let trials = match data.list_group {
        ListGroup::Split => fixed_split(&samples),
        ListGroup::Instance => match &data.splits {
            Some(path) => read_trials(path)?,
            None => bail!(
                "list_group = \"instance\" needs data.splits, a testinstance_ids-style trials file"
            ),
        },
    };
    if samples.is_empty() && skips.is_empty() {
        bail!("list file {} names no sample", list_path.display());
    }
    Ok(Dataset {
        samples,
        skips,
        trials,
        found,
    })
}
