//! `serve --stdio`: one JSON request per line on stdin, one JSON answer per line on stdout, in
//! the order asked, for scripts and ROS bridges. A bad line gets an error line and the server
//! reads on; EOF answers what is queued and ends.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;

use anyhow::{Context, Result, anyhow, bail};
use serde::Deserialize;
use serde_json::{Value, json};
use tokio::sync::oneshot;

use super::batcher::{self, Answer, Job};
use super::request::{DepthKind, Encoded, EncodedPair, check_inputs, prepare};
use super::{Open, Options, inference_thread};
use crate::data::depth::Intrinsics;
use crate::data::encode::crop_offset;
use crate::predict::{DepthInput, InputSpec};

/// One request line: images as paths or as base64 PNG (`*_png`).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Line {
    #[serde(default)]
    id: Value,
    rgb: Option<PathBuf>,
    depth: Option<PathBuf>,
    normals: Option<PathBuf>,
    rgb_png: Option<String>,
    depth_png: Option<String>,
    normals_png: Option<String>,
    /// A raw depth crop's 1-based top-left corner in its frame.
    loc: Option<[f64; 2]>,
    /// The camera's `[fx, fy, cx, cy]` for raw depth (default: the checkpoint's).
    intrinsics: Option<[f64; 4]>,
    top_k: Option<usize>,
}

/// An answer still to come, or one already known (a bad line).
enum Pending {
    Waiting(Value, oneshot::Receiver<Answer>),
    Ready(Value),
}

fn error_line(id: Value, e: impl std::fmt::Display) -> Value {
    json!({"id": id, "error": format!("{e:#}")})
}

/// A file's bytes, named by its role and path.
fn file(role: &str, path: &Path) -> Result<Encoded> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read {role} {}", path.display()))?;
    Ok(Encoded {
        what: format!("{role} {}", path.display()),
        bytes,
    })
}

/// At most one of a path and a base64 image.
fn image(role: &str, path: Option<&Path>, png: Option<&str>) -> Result<Option<Encoded>> {
    match (path, png) {
        (Some(_), Some(_)) => bail!("give `{role}` or `{role}_png`, not both"),
        (Some(p), None) => file(role, p).map(Some),
        (None, Some(text)) => Encoded::base64(format!("{role}_png"), text).map(Some),
        (None, None) => Ok(None),
    }
}

impl Line {
    fn pair(&self) -> Result<EncodedPair> {
        let rgb = image("rgb", self.rgb.as_deref(), self.rgb_png.as_deref())?;
        let raw = image("depth", self.depth.as_deref(), self.depth_png.as_deref())?;
        let normals = image(
            "normals",
            self.normals.as_deref(),
            self.normals_png.as_deref(),
        )?;
        let depth = match (raw, normals) {
            (Some(_), Some(_)) => bail!("give depth or normals, not both"),
            (Some(d), None) => Some((DepthKind::Raw, d)),
            (None, Some(n)) => Some((DepthKind::Normals, n)),
            (None, None) => None,
        };
        // As `predict --depth` does: a `_depthcrop.png` finds its `_loc.txt`.
        let loc = match (self.loc, &self.depth) {
            (Some([x, y]), _) => Some((x, y)),
            (None, Some(path)) => match DepthInput::raw(path, None)? {
                DepthInput::Raw { loc: Some(l), .. } => {
                    let (x, y) = crop_offset(Some(&l))?;
                    Some((x + 1.0, y + 1.0))
                }
                _ => None,
            },
            (None, None) => None,
        };
        let intrinsics = self.intrinsics.map(Intrinsics::from_values).transpose()?;
        Ok(EncodedPair {
            rgb,
            depth,
            loc,
            intrinsics,
        })
    }
}

/// A request line, or why it is not one with the id it gave (null where none can be read).
fn read_line(text: &str) -> Result<Line, (Value, String)> {
    let value: Value =
        serde_json::from_str(text).map_err(|e| (Value::Null, format!("not a request: {e}")))?;
    let id = value.get("id").cloned().unwrap_or(Value::Null);
    Line::deserialize(value).map_err(|e| (id, format!("not a request: {e}")))
}

/// What one line asks, checked against the model: its id, its job and the answer's receiver.
fn job(
    line: &Line,
    spec: &InputSpec,
    classes: usize,
    default_top_k: usize,
) -> Result<(Job, oneshot::Receiver<Answer>)> {
    let pair = line.pair()?;
    check_inputs(
        spec.modality,
        pair.rgb.is_some(),
        pair.depth.as_ref().map(|(k, _)| *k),
    )?;
    let top_k = match line.top_k {
        None => default_top_k.min(classes),
        Some(k) if (1..=classes).contains(&k) => k,
        Some(k) => {
            bail!("top_k is {k}; the model has {classes} classes, so it must be 1 to {classes}")
        }
    };
    let (reply, receiver) = oneshot::channel();
    Ok((Job::new(vec![prepare(spec, pair)?], top_k, reply), receiver))
}

/// Answers the request lines of `input` on `output`, in order, until EOF. Fails only when the
/// model cannot be loaded or `output` cannot be written.
pub fn run_stdio(
    open: Open,
    options: Options,
    input: impl BufRead,
    output: impl Write + Send + 'static,
) -> Result<()> {
    let metrics = super::metrics::Metrics::default();
    let (queue, jobs) = batcher::queue(options.queue, metrics.clone());
    let (loaded_tx, loaded_rx) = oneshot::channel();
    let worker = inference_thread(open, jobs, options.batching, metrics, loaded_tx);
    let (info, spec) = match loaded_rx.blocking_recv() {
        Ok(Ok(loaded)) => loaded,
        Ok(Err(e)) => return Err(e.context("cannot load the model")),
        Err(_) => bail!("the inference thread ended while loading"),
    };
    let classes = info.classes.len();

    let (pending_tx, pending_rx) = sync_channel::<Pending>(options.queue.max(1));
    let writer = std::thread::spawn(move || -> Result<()> {
        let mut output = output;
        for pending in pending_rx {
            let line = match pending {
                Pending::Ready(line) => line,
                Pending::Waiting(id, receiver) => {
                    match receiver.blocking_recv().map(|a| a.predictions) {
                        Ok(Ok(mut answers)) => {
                            let mut line = serde_json::to_value(answers.remove(0))?;
                            line["id"] = id;
                            line
                        }
                        Ok(Err(e)) => error_line(id, e),
                        Err(_) => error_line(id, "inference stopped"),
                    }
                }
            };
            writeln!(output, "{line}").context("cannot write to stdout")?;
            output.flush().context("cannot write to stdout")?;
        }
        Ok(())
    });

    for (n, bytes) in input.split(b'\n').enumerate() {
        let bytes = bytes.context("cannot read stdin")?;
        let Ok(text) = String::from_utf8(bytes) else {
            let e = format!("line {}: not UTF-8", n + 1);
            if pending_tx
                .send(Pending::Ready(error_line(Value::Null, e)))
                .is_err()
            {
                break;
            }
            continue;
        };
        let text = text.trim();
        if text.is_empty() {
            continue;
        }
        let pending = match read_line(text) {
            Err((id, e)) => Pending::Ready(error_line(id, format!("line {}: {e}", n + 1))),
            Ok(line) => match job(&line, &spec, classes, options.top_k) {
                Err(e) => Pending::Ready(error_line(line.id, e)),
                Ok((job, receiver)) => match queue.submit_waiting(job) {
                    Ok(()) => Pending::Waiting(line.id, receiver),
                    Err(e) => Pending::Ready(error_line(line.id, e)),
                },
            },
        };
        // The writer has stopped only when stdout failed; its error is the one to report.
        if pending_tx.send(pending).is_err() {
            break;
        }
    }
    drop(queue);
    drop(pending_tx);
    let written = writer
        .join()
        .map_err(|_| anyhow!("the output thread panicked"))?;
    worker
        .join()
        .map_err(|_| anyhow!("the inference thread panicked"))?;
    written
}
