//! The part of the Open Inference Protocol (KServe v2) the server speaks, apart from any
//! transport: the model's metadata, an inference request's tensors read into pairs (every
//! error naming the input, the pair and the problem), and the answer's tensors.

use anyhow::{Context, Result, anyhow, bail};
use serde::Deserialize;
use serde_json::{Value, json};

use image::RgbImage;

use super::request::{
    DepthKind, Encoded, EncodedFrame, EncodedPair, FrameDepth, FrameRgb, MAX_SIDE, check_inputs,
};
use crate::data::depth::{DepthMap, Intrinsics};
use crate::model::Modality;
use crate::model::checkpoint::CheckpointInfo;
use crate::predict::{InputSpec, PixelBox, Prediction, Region};

/// The one model this server serves.
pub const MODEL_NAME: &str = "rcfusion";

/// The answer's tensors, in the order they are given when a request names none.
const OUTPUTS: [&str; 4] = [
    "probabilities",
    "label",
    "top_k_labels",
    "top_k_probabilities",
];

/// `GET /v2/models/rcfusion`: the inputs and outputs, the classes, and the model and
/// preprocessing settings.
pub fn model_metadata(info: &CheckpointInfo, spec: &InputSpec) -> Value {
    let k = info.classes.len();
    let image = |name: &str| json!({"name": name, "datatype": "BYTES", "shape": [-1]});
    json!({
        "name": MODEL_NAME,
        "versions": ["1"],
        "platform": "rcfusion_burn",
        "inputs": [
            image("rgb"),
            image("depth"),
            image("normals"),
            {"name": "loc", "datatype": "INT32", "shape": [-1, 2]},
            {"name": "boxes", "datatype": "INT32", "shape": [-1, 4]},
        ],
        // A frame request: `rgb` a PNG [1] or UINT8 [H, W, 3], raw `depth` a 16-bit PNG [1]
        // or UINT16 [H, W] millimetres, and `boxes` in it; answered per box, with `region`
        // and `clipped`.
        "frame_inputs": [
            {"name": "rgb", "datatype": "UINT8", "shape": [-1, -1, 3]},
            {"name": "depth", "datatype": "UINT16", "shape": [-1, -1]},
            {"name": "boxes", "datatype": "INT32", "shape": [-1, 4]},
        ],
        "outputs": [
            {"name": "probabilities", "datatype": "FP32", "shape": [-1, k]},
            {"name": "label", "datatype": "BYTES", "shape": [-1]},
            {"name": "top_k_labels", "datatype": "BYTES", "shape": [-1, -1]},
            {"name": "top_k_probabilities", "datatype": "FP32", "shape": [-1, -1]},
            {"name": "region", "datatype": "INT32", "shape": [-1, 4]},
            {"name": "clipped", "datatype": "BOOL", "shape": [-1]},
        ],
        "classes": info.classes,
        "modality": spec.modality.name(),
        "image_size": spec.image_size,
        "model": info.network.model,
        "preprocessing": info.preprocessing,
    })
}

/// `POST /v2/models/rcfusion/infer`'s body.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InferRequest {
    #[serde(default)]
    id: Option<String>,
    inputs: Vec<InputTensor>,
    #[serde(default)]
    parameters: Parameters,
    #[serde(default)]
    outputs: Option<Vec<RequestedOutput>>,
}

#[derive(Deserialize)]
struct InputTensor {
    name: String,
    datatype: String,
    shape: Vec<i64>,
    #[serde(default)]
    data: Option<Value>,
    #[serde(default)]
    parameters: TensorParameters,
}

/// A tensor's parameters: where its data is in the binary part of the body, if there.
#[derive(Deserialize, Default)]
struct TensorParameters {
    binary_data_size: Option<u64>,
}

#[derive(Deserialize, Default)]
struct Parameters {
    top_k: Option<i64>,
    /// The camera's `[fx, fy, cx, cy]` for raw `depth` (default: the checkpoint's).
    intrinsics: Option<[f64; 4]>,
}

#[derive(Deserialize)]
struct RequestedOutput {
    name: String,
}

/// What the model being asked is: the inputs it needs and how many classes it ranks.
#[derive(Debug, Clone, Copy)]
pub struct Asked {
    pub modality: Modality,
    pub classes: usize,
    /// Classes ranked where a request does not say `top_k`.
    pub default_top_k: usize,
}

/// What a request asks to be classified.
pub enum Work {
    /// Crops, a pair each (`rgb`, `depth` or `normals` and `loc`, N of each).
    Pairs(Vec<EncodedPair>),
    /// Boxes in one full frame (`rgb`, `depth` and `boxes`).
    Frame(EncodedFrame),
}

impl Work {
    /// The pairs it asks the network to run: one a crop, or a box.
    pub fn len(&self) -> usize {
        match self {
            Work::Pairs(pairs) => pairs.len(),
            Work::Frame(frame) => frame.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A request read: its id, what to classify (each image still encoded), how many classes to
/// rank and which outputs to answer with.
pub struct Parsed {
    pub id: Option<String>,
    pub work: Work,
    pub top_k: usize,
    pub outputs: Vec<&'static str>,
}

/// Reads an inference request's body: JSON, or with the protocol's binary tensor extension
/// (`Inference-Header-Content-Length`), a JSON header of `header_length` bytes followed by
/// the data of each input whose `parameters.binary_data_size` says it is there, in order.
pub fn parse(body: &[u8], header_length: Option<usize>, asked: Asked) -> Result<Parsed> {
    let (header, mut binary) = match header_length {
        None => (body, &[][..]),
        Some(n) if n <= body.len() => body.split_at(n),
        Some(n) => bail!(
            "Inference-Header-Content-Length is {n}, but the body has only {} bytes",
            body.len()
        ),
    };
    let request: InferRequest = serde_json::from_slice(header)
        .map_err(|e| anyhow!("the body is not an inference request: {e}"))?;
    let tensors = request
        .inputs
        .into_iter()
        .map(|input| Tensor::read(input, &mut binary))
        .collect::<Result<Vec<_>>>()?;
    if !binary.is_empty() {
        bail!(
            "{} bytes of binary data follow the header that no input claims (parameters.binary_data_size)",
            binary.len()
        );
    }
    let inputs = Inputs::named(tensors)?;
    let intrinsics = request
        .parameters
        .intrinsics
        .map(Intrinsics::from_values)
        .transpose()
        .context("parameters.intrinsics")?;
    let frame = inputs.boxes.is_some()
        || inputs.rgb.as_ref().is_some_and(|t| t.datatype == "UINT8")
        || inputs
            .depth
            .as_ref()
            .is_some_and(|t| t.datatype == "UINT16");
    let work = if frame {
        Work::Frame(frame_request(inputs, intrinsics)?)
    } else {
        Work::Pairs(pair_request(inputs, asked, intrinsics)?)
    };
    Ok(Parsed {
        id: request.id,
        work,
        top_k: top_k(request.parameters.top_k, asked)?,
        outputs: outputs(request.outputs, frame)?,
    })
}

/// The pairs of a request of crops.
fn pair_request(
    inputs: Inputs,
    asked: Asked,
    intrinsics: Option<Intrinsics>,
) -> Result<Vec<EncodedPair>> {
    let mut n = PairCount::default();
    let rgb = inputs
        .rgb
        .as_ref()
        .map(|t| n.rows(t, &[]).and_then(|()| t.images()))
        .transpose()?;
    let depth = match &inputs.depth {
        Some(t) => {
            let kind = if t.name == "depth" {
                DepthKind::Raw
            } else {
                DepthKind::Normals
            };
            n.rows(t, &[])?;
            Some((kind, t.images()?))
        }
        None => None,
    };
    let loc = inputs
        .loc
        .as_ref()
        .map(|t| n.rows(t, &[2]).and_then(|()| corners(t)))
        .transpose()?;
    let Some((_, n)) = n.0 else {
        bail!("the request has no inputs: give rgb and depth or normals");
    };
    if n == 0 {
        bail!("N is 0: the request has no pairs");
    }
    check_inputs(
        asked.modality,
        rgb.is_some(),
        depth.as_ref().map(|(k, _)| *k),
    )?;
    if loc.is_some() && !matches!(depth, Some((DepthKind::Raw, _))) {
        bail!("`loc` applies only to raw `depth`");
    }
    if intrinsics.is_some() && !matches!(depth, Some((DepthKind::Raw, _))) {
        bail!("parameters.intrinsics apply only to raw `depth`");
    }
    let mut rgb = rgb.map(Vec::into_iter);
    let (kind, mut depth) = depth.map_or((None, None), |(k, d)| (Some(k), Some(d.into_iter())));
    Ok((0..n)
        .map(|i| EncodedPair {
            rgb: rgb.as_mut().and_then(Iterator::next),
            depth: kind.zip(depth.as_mut().and_then(Iterator::next)),
            loc: loc.as_ref().map(|l| (l[2 * i], l[2 * i + 1])),
            intrinsics,
        })
        .collect())
}

/// The frame of a request of boxes in one frame: `rgb` as a PNG [1] or UINT8 [H, W, 3],
/// `depth` as a 16-bit PNG [1] or UINT16 [H, W] millimetres, `boxes` INT32 [N, 4].
fn frame_request(inputs: Inputs, intrinsics: Option<Intrinsics>) -> Result<EncodedFrame> {
    if inputs.loc.is_some() {
        bail!("`loc` locates a crop; a frame's regions are its `boxes`, located by them");
    }
    let (Some(rgb), Some(depth)) = (&inputs.rgb, &inputs.depth) else {
        bail!("a frame request needs `rgb` and its registered raw `depth` (and `boxes`)");
    };
    if depth.name != "depth" {
        bail!("a frame's depth is raw `depth` in millimetres, not `normals`");
    }
    let one_png = |t: &Tensor| -> Result<Encoded> {
        if t.shape != [1] {
            bail!(
                "input {:?} has shape {:?}; a frame's PNG is [1]",
                t.name,
                t.shape
            );
        }
        Ok(t.images()?.remove(0))
    };
    let side = |t: &Tensor, d: i64| -> Result<u32> {
        u32::try_from(d)
            .ok()
            .filter(|&d| (1..=MAX_SIDE).contains(&d))
            .with_context(|| {
                format!(
                    "input {:?} has shape {:?}: a side must be 1 to {MAX_SIDE} pixels",
                    t.name, t.shape
                )
            })
    };
    let rgb = match rgb.datatype.as_str() {
        "UINT8" => {
            let [h, w, 3] = rgb.shape[..] else {
                bail!(
                    "input \"rgb\" has shape {:?}; expected [H, W, 3]",
                    rgb.shape
                );
            };
            let (h, w) = (side(rgb, h)?, side(rgb, w)?);
            let bytes = rgb.integers(&["UINT8"], 0..=255)?;
            let bytes = bytes.into_iter().map(|v| v as u8).collect();
            FrameRgb::Raw(RgbImage::from_raw(w, h, bytes).expect("checked: H × W × 3 bytes"))
        }
        _ => FrameRgb::Png(one_png(rgb)?),
    };
    let depth = match depth.datatype.as_str() {
        "UINT16" => {
            let [h, w] = depth.shape[..] else {
                bail!(
                    "input \"depth\" has shape {:?}; expected [H, W]",
                    depth.shape
                );
            };
            let (h, w) = (side(depth, h)?, side(depth, w)?);
            let mm = depth.integers(&["UINT16"], 0..=i64::from(u16::MAX))?;
            let mm = mm.into_iter().map(|v| v as u16).collect();
            FrameDepth::Raw(DepthMap::new(w as usize, h as usize, mm))
        }
        _ => FrameDepth::Png(one_png(depth)?),
    };
    let boxes = match &inputs.boxes {
        None => None,
        Some(t) => {
            let &[n, 4] = &t.shape[..] else {
                bail!("input \"boxes\" has shape {:?}; expected [N, 4]", t.shape);
            };
            if n < 1 {
                bail!("input \"boxes\" has no boxes: N is 0");
            }
            let values = t.integers(
                &["INT32", "INT64"],
                i64::from(i32::MIN)..=i64::from(i32::MAX),
            )?;
            Some(
                values
                    .chunks(4)
                    .enumerate()
                    .map(|(i, b)| PixelBox::from_values(b, &format!("input \"boxes\" [{i}]")))
                    .collect::<Result<Vec<_>>>()?,
            )
        }
    };
    Ok(EncodedFrame {
        rgb,
        depth,
        boxes,
        intrinsics,
    })
}

/// An input tensor, its data found: in the JSON, or in the body's binary part.
struct Tensor<'a> {
    name: String,
    datatype: String,
    shape: Vec<i64>,
    data: Data<'a>,
}

enum Data<'a> {
    Json(Value),
    Binary(&'a [u8]),
}

impl<'a> Tensor<'a> {
    /// Takes the input's data: its JSON `data`, or its `binary_data_size` bytes off `binary`.
    fn read(input: InputTensor, binary: &mut &'a [u8]) -> Result<Self> {
        let name = input.name;
        if input.shape.iter().any(|&d| d < 0) {
            bail!(
                "input {name:?} has shape {:?}: a negative size",
                input.shape
            );
        }
        let data = match (input.data, input.parameters.binary_data_size) {
            (Some(json), None) => Data::Json(json),
            (None, Some(size)) => {
                let size = usize::try_from(size).unwrap_or(usize::MAX);
                if size > binary.len() {
                    bail!(
                        "input {name:?} claims {size} bytes of binary data, but {} are left after the header",
                        binary.len()
                    );
                }
                let (mine, rest) = binary.split_at(size);
                *binary = rest;
                Data::Binary(mine)
            }
            (Some(_), Some(_)) => {
                bail!("input {name:?} has both data and parameters.binary_data_size")
            }
            (None, None) => bail!("input {name:?} has no data"),
        };
        Ok(Tensor {
            name,
            datatype: input.datatype,
            shape: input.shape,
            data,
        })
    }

    /// Elements the shape holds.
    fn elements(&self) -> usize {
        self.shape.iter().map(|&d| d as usize).product()
    }

    /// The JSON data's elements in row-major order, as many as the shape holds.
    fn json_elements(&self, json: &Value) -> Result<Vec<Value>> {
        let mut data = Vec::new();
        flatten(json, &mut data);
        if data.len() != self.elements() {
            bail!(
                "input {:?} has shape {:?} but {} data elements",
                self.name,
                self.shape,
                data.len()
            );
        }
        Ok(data)
    }

    /// A `BYTES` input's images: base64 strings in JSON, or length-prefixed bytes in the
    /// binary part, as the protocol writes them.
    fn images(&self) -> Result<Vec<Encoded>> {
        if self.datatype != "BYTES" {
            let raw = match self.name.as_str() {
                "rgb" => " or UINT8 [H, W, 3] (a frame)",
                "depth" => " or UINT16 [H, W] (a frame in millimetres)",
                _ => "",
            };
            bail!(
                "input {:?} is {}; expected BYTES (base64 PNG){raw}",
                self.name,
                self.datatype
            );
        }
        let what = |i: usize| format!("input {:?} [{i}]", self.name);
        match &self.data {
            Data::Json(json) => self
                .json_elements(json)?
                .into_iter()
                .enumerate()
                .map(|(i, v)| match v {
                    Value::String(text) => Encoded::base64(what(i), &text),
                    other => bail!("{} is {other}; expected a base64 string", what(i)),
                })
                .collect(),
            &Data::Binary(mut bytes) => {
                let mut images = Vec::with_capacity(self.elements());
                for i in 0..self.elements() {
                    let length = bytes
                        .get(..4)
                        .map(|l| u32::from_le_bytes([l[0], l[1], l[2], l[3]]) as usize)
                        .filter(|&l| 4 + l <= bytes.len())
                        .with_context(|| {
                            format!("{}: the binary data ends inside its element", what(i))
                        })?;
                    images.push(Encoded {
                        what: what(i),
                        bytes: bytes[4..4 + length].to_vec(),
                    });
                    bytes = &bytes[4 + length..];
                }
                if !bytes.is_empty() {
                    bail!(
                        "input {:?} has {} bytes of binary data past its {} elements",
                        self.name,
                        bytes.len(),
                        self.elements()
                    );
                }
                Ok(images)
            }
        }
    }

    /// An integer input's elements, of one of `datatypes`, each within `range`.
    fn integers(
        &self,
        datatypes: &[&str],
        range: std::ops::RangeInclusive<i64>,
    ) -> Result<Vec<i64>> {
        if !datatypes.contains(&self.datatype.as_str()) {
            bail!(
                "input {:?} is {}; expected {}",
                self.name,
                self.datatype,
                datatypes[0]
            );
        }
        let values: Vec<i64> = match &self.data {
            Data::Json(json) => self
                .json_elements(json)?
                .into_iter()
                .map(|v| v.as_i64())
                .collect::<Option<_>>()
                .with_context(|| format!("input {:?} holds a non-integer", self.name))?,
            Data::Binary(bytes) => {
                let size = match self.datatype.as_str() {
                    "UINT8" => 1,
                    "UINT16" => 2,
                    "INT32" => 4,
                    _ => 8,
                };
                if bytes.len() != size * self.elements() {
                    bail!(
                        "input {:?} has shape {:?} of {}, {} bytes, but {} bytes of binary data",
                        self.name,
                        self.shape,
                        self.datatype,
                        size * self.elements(),
                        bytes.len()
                    );
                }
                bytes
                    .chunks_exact(size)
                    .map(|b| match b.len() {
                        1 => i64::from(b[0]),
                        2 => i64::from(u16::from_le_bytes([b[0], b[1]])),
                        4 => i64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                        _ => i64::from_le_bytes(b.try_into().expect("8 bytes")),
                    })
                    .collect()
            }
        };
        if let Some((i, v)) = values.iter().enumerate().find(|(_, v)| !range.contains(v)) {
            bail!(
                "input {:?} [{i}] is {v}; a {} is {} to {}",
                self.name,
                self.datatype,
                range.start(),
                range.end()
            );
        }
        Ok(values)
    }
}

/// A request's input tensors by what they are.
struct Inputs<'a> {
    rgb: Option<Tensor<'a>>,
    /// `depth` (raw) or `normals`: one input either way.
    depth: Option<Tensor<'a>>,
    loc: Option<Tensor<'a>>,
    boxes: Option<Tensor<'a>>,
}

impl<'a> Inputs<'a> {
    fn named(tensors: Vec<Tensor<'a>>) -> Result<Self> {
        let mut inputs = Inputs {
            rgb: None,
            depth: None,
            loc: None,
            boxes: None,
        };
        for input in tensors {
            let slot = match input.name.as_str() {
                "rgb" => &mut inputs.rgb,
                "depth" | "normals" => &mut inputs.depth,
                "loc" => &mut inputs.loc,
                "boxes" => &mut inputs.boxes,
                other => {
                    bail!(
                        "unknown input {other:?}: the inputs are rgb, depth or normals, loc, and boxes"
                    )
                }
            };
            if slot.is_some() {
                bail!(
                    "input {:?} is given twice (depth and normals are one input: give one)",
                    input.name
                );
            }
            *slot = Some(input);
        }
        Ok(inputs)
    }
}

/// The pair count N the inputs agree on: the first input's, with its name.
#[derive(Default)]
struct PairCount(Option<(String, usize)>);

impl PairCount {
    /// Checks the input's shape is `[N, per_pair…]`, with the N of the inputs read before.
    fn rows(&mut self, input: &Tensor, per_pair: &[i64]) -> Result<()> {
        let name = &input.name;
        let rank_ok = input.shape.len() == 1 + per_pair.len() && input.shape[1..] == *per_pair;
        if !rank_ok {
            let expected = if per_pair.is_empty() { "[N]" } else { "[N, 2]" };
            bail!(
                "input {name:?} has shape {:?}; expected {expected}",
                input.shape
            );
        }
        let pairs = input.shape[0] as usize;
        match &self.0 {
            None => self.0 = Some((name.clone(), pairs)),
            Some((first, m)) if *m != pairs => {
                bail!("inputs disagree on N: {first:?} has {m} pairs, {name:?} has {pairs}")
            }
            Some(_) => {}
        }
        Ok(())
    }
}

/// A tensor's data in row-major order, flattening nested arrays as the protocol allows.
fn flatten(data: &Value, out: &mut Vec<Value>) {
    match data {
        Value::Array(items) => items.iter().for_each(|v| flatten(v, out)),
        other => out.push(other.clone()),
    }
}

/// `loc`'s elements: 32-bit integers, two a pair.
fn corners(input: &Tensor) -> Result<Vec<f64>> {
    let range = i64::from(i32::MIN)..=i64::from(i32::MAX);
    Ok(input
        .integers(&["INT32", "INT64"], range)?
        .into_iter()
        .map(|x| x as f64)
        .collect())
}

/// How many classes to rank: the request's `top_k`, 1 to the model's classes, or the default.
fn top_k(requested: Option<i64>, asked: Asked) -> Result<usize> {
    let k = asked.classes;
    match requested {
        None => Ok(asked.default_top_k.min(k)),
        Some(t) if t >= 1 && t as usize <= k => Ok(t as usize),
        Some(t) => bail!("top_k is {t}; the model has {k} classes, so it must be 1 to {k}"),
    }
}

/// The outputs a frame request adds: the part of each box inside the frame, classified, and
/// whether the box was clipped to it.
const FRAME_OUTPUTS: [&str; 2] = ["region", "clipped"];

/// The outputs a request names, or all of them (with a frame's, for a frame request).
fn outputs(requested: Option<Vec<RequestedOutput>>, frame: bool) -> Result<Vec<&'static str>> {
    let known: Vec<&'static str> = if frame {
        OUTPUTS.iter().chain(&FRAME_OUTPUTS).copied().collect()
    } else {
        OUTPUTS.to_vec()
    };
    let Some(wanted) = requested else {
        return Ok(known);
    };
    wanted
        .iter()
        .map(|o| {
            known.iter().copied().find(|k| *k == o.name).ok_or_else(|| {
                let frame_only = if FRAME_OUTPUTS.contains(&o.name.as_str()) {
                    " (region and clipped answer a frame request, with boxes)"
                } else {
                    ""
                };
                anyhow!(
                    "unknown output {:?}: the outputs are {}{frame_only}",
                    o.name,
                    known.join(", ")
                )
            })
        })
        .collect()
}

/// The answer to the request `id`: the `outputs` it asked for of its `predictions`, ranked to
/// `top_k` of the model's `classes`; a frame request's `regions` too.
pub fn answer(
    id: Option<String>,
    predictions: &[Prediction],
    regions: Option<&[Region]>,
    top_k: usize,
    outputs: &[&str],
    classes: usize,
) -> Value {
    let n = predictions.len();
    let regions = regions.unwrap_or_default();
    let tensors: Vec<Value> = outputs
        .iter()
        .map(|&name| match name {
            "probabilities" => json!({
                "name": name, "datatype": "FP32", "shape": [n, classes],
                "data": predictions.iter().flat_map(|p| &p.probabilities).collect::<Vec<_>>(),
            }),
            "label" => json!({
                "name": name, "datatype": "BYTES", "shape": [n],
                "data": predictions.iter().map(|p| &p.top[0].label).collect::<Vec<_>>(),
            }),
            "top_k_labels" => json!({
                "name": name, "datatype": "BYTES", "shape": [n, top_k],
                "data": predictions.iter().flat_map(|p| p.top.iter().map(|r| &r.label)).collect::<Vec<_>>(),
            }),
            "region" => json!({
                "name": name, "datatype": "INT32", "shape": [regions.len(), 4],
                "data": regions.iter().flat_map(|r| r.as_array()).collect::<Vec<_>>(),
            }),
            "clipped" => json!({
                "name": name, "datatype": "BOOL", "shape": [regions.len()],
                "data": regions.iter().map(|r| r.clipped).collect::<Vec<_>>(),
            }),
            _ => json!({
                "name": name, "datatype": "FP32", "shape": [n, top_k],
                "data": predictions.iter().flat_map(|p| p.top.iter().map(|r| r.probability)).collect::<Vec<_>>(),
            }),
        })
        .collect();
    let mut body = json!({
        "model_name": MODEL_NAME,
        "model_version": "1",
        "outputs": tensors,
    });
    if let Some(id) = id {
        body["id"] = Value::String(id);
    }
    body
}

#[cfg(test)]
mod tests {
    use super::*;

    const RGBD: Asked = Asked {
        modality: Modality::Rgbd,
        classes: 4,
        default_top_k: 5,
    };

    /// `AAAA` is base64 for three zero bytes: enough for a pair to be read (decoding the image
    /// is the next step's).
    fn request(inputs: Value, extra: Value) -> Vec<u8> {
        let mut body = json!({ "inputs": inputs });
        if let (Some(body), Some(extra)) = (body.as_object_mut(), extra.as_object()) {
            body.extend(extra.clone());
        }
        serde_json::to_vec(&body).unwrap()
    }

    fn images(name: &str, n: usize) -> Value {
        json!({"name": name, "datatype": "BYTES", "shape": [n], "data": vec!["AAAA"; n]})
    }

    fn error(body: &[u8]) -> String {
        format!("{:#}", parse(body, None, RGBD).err().expect("refused"))
    }

    #[test]
    fn a_request_is_read_into_its_pairs_top_k_and_outputs() {
        let loc =
            json!({"name": "loc", "datatype": "INT32", "shape": [2, 2], "data": [[3, 4], [5, 6]]});
        let body = request(
            json!([images("rgb", 2), images("depth", 2), loc]),
            json!({"id": "7", "parameters": {"top_k": 2}, "outputs": [{"name": "label"}]}),
        );
        let parsed = parse(&body, None, RGBD).unwrap();
        assert_eq!(parsed.id.as_deref(), Some("7"));
        let Work::Pairs(pairs) = &parsed.work else {
            panic!("a request of crops");
        };
        assert_eq!(pairs.len(), 2);
        assert_eq!(pairs[1].loc, Some((5.0, 6.0)));
        assert_eq!(pairs[0].depth.as_ref().unwrap().0, DepthKind::Raw);
        assert_eq!(pairs[0].rgb.as_ref().unwrap().bytes, [0, 0, 0]);
        assert_eq!((parsed.top_k, parsed.outputs), (2, vec!["label"]));
        // Without parameters or outputs: the default top-k, within the classes, and every output.
        let parsed = parse(
            &request(json!([images("rgb", 1), images("normals", 1)]), json!({})),
            None,
            RGBD,
        )
        .unwrap();
        assert_eq!((parsed.top_k, parsed.outputs.len()), (4, OUTPUTS.len()));
    }

    #[test]
    fn each_bad_request_is_refused_naming_the_input_and_the_problem() {
        let rgb = images("rgb", 2);
        let cases = [
            (
                request(json!([rgb, images("depth", 3)]), json!({})),
                "inputs disagree on N",
            ),
            (
                request(json!([rgb, images("colour", 2)]), json!({})),
                "unknown input \"colour\"",
            ),
            (
                request(
                    json!([rgb, images("depth", 2), images("normals", 2)]),
                    json!({}),
                ),
                "given twice",
            ),
            (
                request(json!([rgb]), json!({})),
                "needs `depth` (raw 16-bit) or `normals`",
            ),
            (request(json!([]), json!({})), "no inputs"),
            (
                request(json!([images("rgb", 0), images("depth", 0)]), json!({})),
                "N is 0",
            ),
            (
                request(
                    json!([rgb, images("depth", 2)]),
                    json!({"parameters": {"top_k": 9}}),
                ),
                "top_k is 9; the model has 4 classes",
            ),
            (
                request(
                    json!([rgb, images("depth", 2)]),
                    json!({"outputs": [{"name": "logits"}]}),
                ),
                "unknown output \"logits\"",
            ),
            (
                request(
                    json!([rgb, {"name": "depth", "datatype": "BYTES", "shape": [2], "data": ["AAAA", "!!"]}]),
                    json!({}),
                ),
                "input \"depth\" [1] is not base64",
            ),
            (
                request(
                    json!([rgb, {"name": "depth", "datatype": "FP32", "shape": [2], "data": [1, 2]}]),
                    json!({}),
                ),
                "input \"depth\" is FP32; expected BYTES",
            ),
            (
                request(
                    json!([rgb, images("normals", 2), {"name": "loc", "datatype": "INT32", "shape": [2, 2], "data": [1, 2, 3, 4]}]),
                    json!({}),
                ),
                "`loc` applies only to raw `depth`",
            ),
            (
                request(
                    json!([rgb, images("depth", 2), {"name": "loc", "datatype": "INT32", "shape": [2], "data": [1, 2]}]),
                    json!({}),
                ),
                "input \"loc\" has shape [2]; expected [N, 2]",
            ),
            (b"{\"inputs\": 3}".to_vec(), "not an inference request"),
        ];
        for (body, says) in cases {
            let e = error(&body);
            assert!(e.contains(says), "{says:?} not in {e:?}");
        }
    }

    /// A frame request's body with the binary extension: the JSON header, then each
    /// binary input's bytes; and the header's length.
    fn binary_request(inputs: Value, data: &[&[u8]]) -> (Vec<u8>, usize) {
        let mut body = serde_json::to_vec(&json!({ "inputs": inputs })).unwrap();
        let header = body.len();
        for d in data {
            body.extend_from_slice(d);
        }
        (body, header)
    }

    #[test]
    fn a_frame_is_read_from_raw_tensors_in_json_or_binary_or_from_pngs() {
        // 2×3 pixels: UINT8 [2, 3, 3] colour, UINT16 [2, 3] millimetres, two boxes.
        let rgb: Vec<u8> = (0..18).collect();
        let mm: Vec<u16> = (0..6).map(|i| 1000 + i).collect();
        let boxes = json!({"name": "boxes", "datatype": "INT32", "shape": [2, 4], "data": [[0, 0, 2, 2], [-1, 1, 9, 1]]});
        let json_frame = request(
            json!([
                {"name": "rgb", "datatype": "UINT8", "shape": [2, 3, 3], "data": rgb},
                {"name": "depth", "datatype": "UINT16", "shape": [2, 3], "data": mm},
                boxes,
            ]),
            json!({"parameters": {"intrinsics": [300.0, 300.0, 1.5, 1.0]}}),
        );
        let mm_bytes: Vec<u8> = mm.iter().flat_map(|v| v.to_le_bytes()).collect();
        let box_bytes: Vec<u8> = [0i32, 0, 2, 2, -1, 1, 9, 1]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let (binary_frame, header) = binary_request(
            json!([
                {"name": "rgb", "datatype": "UINT8", "shape": [2, 3, 3], "parameters": {"binary_data_size": 18}},
                {"name": "depth", "datatype": "UINT16", "shape": [2, 3], "parameters": {"binary_data_size": 12}},
                {"name": "boxes", "datatype": "INT32", "shape": [2, 4], "parameters": {"binary_data_size": 32}},
            ]),
            &[&rgb, &mm_bytes, &box_bytes],
        );
        for (body, header) in [(json_frame, None), (binary_frame, Some(header))] {
            let parsed = parse(&body, header, RGBD).unwrap();
            assert_eq!(parsed.work.len(), 2);
            assert!(parsed.outputs.contains(&"region") && parsed.outputs.contains(&"clipped"));
            let Work::Frame(frame) = parsed.work else {
                panic!("a frame request");
            };
            let FrameRgb::Raw(image) = &frame.rgb else {
                panic!("raw colour");
            };
            assert_eq!(image.get_pixel(2, 1).0, [15, 16, 17]);
            let FrameDepth::Raw(depth) = &frame.depth else {
                panic!("raw depth");
            };
            assert_eq!((depth.width, depth.height, depth.mm[5]), (3, 2, 1005));
            let boxes = frame.boxes.unwrap();
            assert_eq!(boxes[1].as_array(), [-1, 1, 9, 1]);
        }
        // PNGs [1], in the binary part as a length-prefixed element; no boxes: the whole frame.
        let png = [4u8, 0, 0, 0, 1, 2, 3, 4];
        let (body, header) = binary_request(
            json!([
                {"name": "rgb", "datatype": "BYTES", "shape": [1], "parameters": {"binary_data_size": 8}},
                {"name": "depth", "datatype": "UINT16", "shape": [1, 1], "data": [7]},
            ]),
            &[&png],
        );
        let parsed = parse(&body, Some(header), RGBD).unwrap();
        let Work::Frame(frame) = parsed.work else {
            panic!("a frame request");
        };
        assert!(frame.boxes.is_none() && frame.len() == 1);
        let FrameRgb::Png(encoded) = frame.rgb else {
            panic!("a PNG");
        };
        assert_eq!(encoded.bytes, [1, 2, 3, 4]);
    }

    #[test]
    fn each_bad_frame_request_is_refused_naming_the_input_and_the_problem() {
        let rgb = json!({"name": "rgb", "datatype": "UINT8", "shape": [1, 2, 3], "data": [0, 1, 2, 3, 4, 5]});
        let depth = json!({"name": "depth", "datatype": "UINT16", "shape": [1, 2], "data": [1, 2]});
        let boxes = |shape: Value, data: Value| json!({"name": "boxes", "datatype": "INT32", "shape": shape, "data": data});
        let cases = [
            (
                json!([rgb, depth, boxes(json!([1, 3]), json!([0, 0, 1]))]),
                "expected [N, 4]",
            ),
            (
                json!([rgb, depth, boxes(json!([1, 4]), json!([0, 0, 0, 1]))]),
                "input \"boxes\" [0]: [0, 0, 0, 1] has no area",
            ),
            (
                json!([rgb, depth, boxes(json!([0, 4]), json!([]))]),
                "N is 0",
            ),
            (
                json!([rgb, {"name": "depth", "datatype": "UINT16", "shape": [1, 2], "data": [1, 70000]}]),
                "input \"depth\" [1] is 70000",
            ),
            (
                json!([rgb, {"name": "depth", "datatype": "UINT16", "shape": [1, 2], "data": [1]}]),
                "has shape [1, 2] but 1 data elements",
            ),
            (
                json!([{"name": "rgb", "datatype": "UINT8", "shape": [1, 2], "data": [0, 1]}, depth]),
                "expected [H, W, 3]",
            ),
            (
                json!([{"name": "rgb", "datatype": "UINT8", "shape": [5000, 1, 3], "data": [0]}, depth]),
                "a side must be 1 to 4096",
            ),
            (json!([rgb]), "needs `rgb` and its registered raw `depth`"),
            (
                json!([rgb, {"name": "normals", "datatype": "BYTES", "shape": [1], "data": ["AAAA"]}]),
                "not `normals`",
            ),
            (
                json!([rgb, depth, {"name": "loc", "datatype": "INT32", "shape": [1, 2], "data": [1, 1]}]),
                "a frame's regions are its `boxes`",
            ),
            (
                json!([{"name": "rgb", "datatype": "BYTES", "shape": [2], "data": ["AAAA", "AAAA"]}, depth]),
                "a frame's PNG is [1]",
            ),
            (
                json!([rgb, {"name": "depth", "datatype": "UINT16", "shape": [1, 2]}]),
                "input \"depth\" has no data",
            ),
        ];
        for (inputs, says) in cases {
            let e = error(&request(inputs, json!({})));
            assert!(e.contains(says), "{says:?} not in {e:?}");
        }
        // The binary part: too short for a claim, longer than the claims, an element cut off.
        let claim = |size: u64| json!([{"name": "rgb", "datatype": "UINT8", "shape": [1, 2, 3], "parameters": {"binary_data_size": size}}, depth]);
        let binary = [
            (
                binary_request(claim(6), &[&[0; 4]]),
                "claims 6 bytes of binary data, but 4 are left",
            ),
            (
                binary_request(claim(6), &[&[0; 9]]),
                "3 bytes of binary data follow the header that no input claims",
            ),
            (
                binary_request(claim(4), &[&[0; 4]]),
                "6 bytes, but 4 bytes of binary data",
            ),
            (
                binary_request(
                    json!([{"name": "rgb", "datatype": "BYTES", "shape": [1], "parameters": {"binary_data_size": 6}}, depth]),
                    &[&[9, 0, 0, 0, 1, 2]],
                ),
                "input \"rgb\" [0]: the binary data ends inside its element",
            ),
        ];
        for ((body, header), says) in binary {
            let e = format!(
                "{:#}",
                parse(&body, Some(header), RGBD).err().expect("refused")
            );
            assert!(e.contains(says), "{says:?} not in {e:?}");
        }
        let e = format!("{:#}", parse(b"{}", Some(9), RGBD).err().unwrap());
        assert!(e.contains("Inference-Header-Content-Length is 9"), "{e}");
        // A crop request cannot ask for a frame's outputs.
        let crops = request(
            json!([images("rgb", 1), images("depth", 1)]),
            json!({"outputs": [{"name": "region"}]}),
        );
        assert!(error(&crops).contains("region and clipped answer a frame request"));
    }
}
