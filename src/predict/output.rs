//! `predict`'s answers as a person or a script reads them: a ranked table, or JSON.

use std::path::Path;

use anyhow::Result;
use serde::Serialize;

use super::{Pair, PixelBox, Prediction, Region};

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

/// One line of the boxes' JSON output.
#[derive(Serialize)]
struct BoxLine<'a> {
    #[serde(rename = "box")]
    asked: [i64; 4],
    /// The part of the box inside the frame, which was classified.
    #[serde(skip_serializing_if = "Option::is_none")]
    region: Option<[u32; 4]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    clipped: Option<bool>,
    #[serde(flatten)]
    prediction: Option<&'a Prediction>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

/// One line per box, in order (the best class, or the JSON line with the region classified
/// and whether the box was clipped to the frame); a box that failed is reported on stderr,
/// or as a JSON line with `error`. Returns how many failed.
pub fn print_boxes(
    boxes: &[PixelBox],
    answers: Vec<Result<(Region, Prediction)>>,
    json: bool,
) -> Result<usize> {
    let mut failed = 0;
    for (i, (asked, answer)) in boxes.iter().zip(answers).enumerate() {
        let [x, y, w, h] = asked.as_array();
        match (answer, json) {
            (Ok((region, p)), true) => println!(
                "{}",
                serde_json::to_string(&BoxLine {
                    asked: asked.as_array(),
                    region: Some(region.as_array()),
                    clipped: Some(region.clipped),
                    prediction: Some(&p),
                    error: None,
                })?
            ),
            (Ok((region, p)), false) => {
                let clipped = if region.clipped {
                    let [rx, ry, rw, rh] = region.as_array();
                    format!(" clipped to [{rx}, {ry}, {rw}, {rh}]")
                } else {
                    String::new()
                };
                println!(
                    "box {} [{x}, {y}, {w}, {h}]{clipped}: {} ({:.2}%)",
                    i + 1,
                    p.top.first().map_or("", |r| r.label.as_str()),
                    100.0 * p.top.first().map_or(0.0, |r| r.probability)
                );
            }
            (Err(e), true) => {
                failed += 1;
                println!(
                    "{}",
                    serde_json::to_string(&BoxLine {
                        asked: asked.as_array(),
                        region: None,
                        clipped: None,
                        prediction: None,
                        error: Some(format!("{e:#}")),
                    })?
                );
            }
            (Err(e), false) => {
                failed += 1;
                eprintln!("skipped box {} [{x}, {y}, {w}, {h}]: {e:#}", i + 1);
            }
        }
    }
    Ok(failed)
}
