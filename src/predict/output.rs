//! `predict`'s answers as a person or a script reads them: a ranked table, or JSON.

use std::path::Path;

use anyhow::Result;
use serde::Serialize;

use super::{Pair, Prediction};

/// One pair's answer: the top classes with their probabilities, or the JSON object.
pub fn print_one(prediction: &Prediction, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(prediction)?);
        return Ok(());
    }
    let width = prediction
        .top
        .iter()
        .map(|r| r.label.len())
        .max()
        .unwrap_or(5);
    for (i, r) in prediction.top.iter().enumerate() {
        println!(
            "{:>2}. {:<width$}  {:6.2}%",
            i + 1,
            r.label,
            100.0 * r.probability
        );
    }
    Ok(())
}

/// One line of `--input-dir` / `--list` JSON output.
#[derive(Serialize)]
struct Line<'a> {
    rgb: Option<String>,
    depth: Option<String>,
    #[serde(flatten)]
    prediction: Option<&'a Prediction>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

/// One line per pair (the best class, or the JSON line); a pair that failed is reported on
/// stderr, or as a JSON line with `error`. Returns how many failed.
pub fn print_many(pairs: &[Pair], answers: Vec<Result<Prediction>>, json: bool) -> Result<usize> {
    let mut failed = 0;
    for (pair, answer) in pairs.iter().zip(answers) {
        let (rgb, depth) = pair.describe();
        let name = |p: Option<&Path>| p.map(|p| p.display().to_string());
        let line = |prediction, error| Line {
            rgb: name(rgb),
            depth: name(depth),
            prediction,
            error,
        };
        match (answer, json) {
            (Ok(p), true) => println!("{}", serde_json::to_string(&line(Some(&p), None))?),
            (Ok(p), false) => println!(
                "{}: {} ({:.2}%)",
                name(rgb).unwrap_or_default(),
                p.top.first().map_or("", |r| r.label.as_str()),
                100.0 * p.top.first().map_or(0.0, |r| r.probability)
            ),
            (Err(e), true) => {
                failed += 1;
                println!(
                    "{}",
                    serde_json::to_string(&line(None, Some(format!("{e:#}"))))?
                );
            }
            (Err(e), false) => {
                failed += 1;
                eprintln!("skipped {}: {e:#}", name(rgb).unwrap_or_default());
            }
        }
    }
    Ok(failed)
}
