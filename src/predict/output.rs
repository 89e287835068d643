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

/// The best class and its probability, as a text line shows it.
fn best(p: &Prediction) -> String {
    format!(
        "{} ({:.2}%)",
        p.top.first().map_or("", |r| r.label.as_str()),
        100.0 * p.top.first().map_or(0.0, |r| r.probability)
    )
}

/// One answer of many: with `json` its JSON line (`line`, from the answer or its error) on
/// stdout; else `text` on stdout, or the error after `failed` on stderr. Returns whether it
/// failed.
fn print_answer<P>(
    answer: Result<P>,
    json: bool,
    line: impl FnOnce(Option<&P>, Option<String>) -> serde_json::Result<String>,
    text: impl FnOnce(&P) -> String,
    failed: &str,
) -> Result<bool> {
    match (answer, json) {
        (Ok(p), true) => println!("{}", line(Some(&p), None)?),
        (Ok(p), false) => println!("{}", text(&p)),
        (Err(e), true) => {
            println!("{}", line(None, Some(format!("{e:#}")))?);
            return Ok(true);
        }
        (Err(e), false) => {
            eprintln!("{failed}: {e:#}");
            return Ok(true);
        }
    }
    Ok(false)
}

/// One line per pair (the best class, or the JSON line); a pair that failed is reported on
/// stderr, or as a JSON line with `error`. Returns how many failed.
pub fn print_many(pairs: &[Pair], answers: Vec<Result<Prediction>>, json: bool) -> Result<usize> {
    let mut failed = 0;
    for (pair, answer) in pairs.iter().zip(answers) {
        let (rgb, depth) = pair.describe();
        let name = |p: Option<&Path>| p.map(|p| p.display().to_string());
        let shown = name(rgb).unwrap_or_default();
        let line = |prediction: Option<&Prediction>, error| {
            serde_json::to_string(&Line {
                rgb: name(rgb),
                depth: name(depth),
                prediction,
                error,
            })
        };
        let text = |p: &Prediction| format!("{shown}: {}", best(p));
        if print_answer(answer, json, line, text, &format!("skipped {shown}"))? {
            failed += 1;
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
        let shown = format!("box {} [{x}, {y}, {w}, {h}]", i + 1);
        let line = |answered: Option<&(Region, Prediction)>, error| {
            serde_json::to_string(&BoxLine {
                asked: asked.as_array(),
                region: answered.map(|(r, _)| r.as_array()),
                clipped: answered.map(|(r, _)| r.clipped),
                prediction: answered.map(|(_, p)| p),
                error,
            })
        };
        let text = |(region, p): &(Region, Prediction)| {
            let clipped = if region.clipped {
                let [rx, ry, rw, rh] = region.as_array();
                format!(" clipped to [{rx}, {ry}, {rw}, {rh}]")
            } else {
                String::new()
            };
            format!("{shown}{clipped}: {}", best(p))
        };
        if print_answer(answer, json, line, text, &format!("skipped {shown}"))? {
            failed += 1;
        }
    }
    Ok(failed)
}
