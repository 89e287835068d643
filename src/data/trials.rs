//! The trials that split a dataset into training and test instances, as distributed:
//! `testinstance_ids.txt` (one held-out instance per line under a header per trial) or a MATLAB
//! `splits.mat` (categories × trials of held-out instance numbers).

use std::path::Path;

use anyhow::{Context, Result, bail};

use super::dataset::Trial;
use super::matfile;

/// Trials from a `splits.mat` matrix of held-out instance numbers: one row per category (in
/// sorted folder order) and one column per trial, or the transpose.
pub fn trials_from_matrix(m: &matfile::Matrix, categories: &[String]) -> Result<Vec<Trial>> {
    let by_rows = m.rows == categories.len();
    if !by_rows && m.cols != categories.len() {
        bail!(
            "a {}×{} split matrix does not fit {} category folders",
            m.rows,
            m.cols,
            categories.len()
        );
    }
    let trials = if by_rows { m.cols } else { m.rows };
    (0..trials)
        .map(|t| {
            let test_instances = categories
                .iter()
                .enumerate()
                .map(|(c, name)| {
                    let v = if by_rows { m.at(c, t) } else { m.at(t, c) };
                    if v.fract() != 0.0 || v < 1.0 {
                        bail!("trial {}: {v} is not an instance number", t + 1);
                    }
                    Ok(format!("{name}_{}", v as u64))
                })
                .collect::<Result<Vec<_>>>()?;
            Ok(Trial {
                trial: t as u32 + 1,
                test_instances,
            })
        })
        .collect()
}

/// Parses `testinstance_ids.txt`: header lines such as `***** trial 1 *****` (spacing and case
/// vary between copies) each followed by held-out instance names, one per line.
pub fn parse_trials(text: &str, origin: &str) -> Result<Vec<Trial>> {
    let mut trials: Vec<Trial> = Vec::new();
    for (n, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() {
            continue;
        }
        let lower = line.to_ascii_lowercase();
        let header = lower.trim_matches(|c: char| c == '*' || c.is_whitespace());
        if let Some(rest) = header.strip_prefix("trial") {
            let number: u32 = rest.trim().parse().with_context(|| {
                format!(
                    "{origin}:{}: cannot read the trial number in {line:?}",
                    n + 1
                )
            })?;
            trials.push(Trial {
                trial: number,
                test_instances: Vec::new(),
            });
        } else if line.starts_with('*') {
            bail!("{origin}:{}: unrecognised header {line:?}", n + 1);
        } else {
            match trials.last_mut() {
                Some(t) => t.test_instances.push(line.to_string()),
                None => bail!(
                    "{origin}:{}: instance {line:?} before any trial header",
                    n + 1
                ),
            }
        }
    }
    if trials.is_empty() {
        bail!("{origin}: no trials found");
    }
    Ok(trials)
}

/// Reads the trials file at `path`.
pub fn read_trials(path: &Path) -> Result<Vec<Trial>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read split file {}", path.display()))?;
    parse_trials(&text, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trial_headers_vary_in_spacing_and_case() {
        let text = "******** trial 1 ********\napple_1\nball_2\n\n\
                    ***Trial  2***\r\napple_3\r\n\r\n  **********TRIAL 10********** \nball_1\n";
        let t = parse_trials(text, "ids.txt").unwrap();
        assert_eq!(t.len(), 3);
        assert_eq!(t[0].test_instances, ["apple_1", "ball_2"]);
        assert_eq!(t[1].trial, 2);
        assert_eq!(t[1].test_instances, ["apple_3"]);
        assert_eq!(t[2].trial, 10);
    }

    #[test]
    fn malformed_split_files_are_errors_with_line_numbers() {
        let e = parse_trials("apple_1\n", "ids.txt").unwrap_err();
        assert!(format!("{e:#}").contains("ids.txt:1"));
        let e = parse_trials("*** trial x ***\n", "ids.txt").unwrap_err();
        assert!(format!("{e:#}").contains("trial number"));
        assert!(parse_trials("\n\n", "ids.txt").is_err());
    }
}
