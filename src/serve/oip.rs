//! The part of the Open Inference Protocol (KServe v2) the server speaks, apart from any
//! transport: the model's metadata, an inference request's tensors read into pairs (every
//! error naming the input, the pair and the problem), and the answer's tensors.

use anyhow::{Context, Result, anyhow, bail};
use serde::Deserialize;
use serde_json::{Value, json};

use super::request::{DepthKind, Encoded, EncodedPair, check_inputs};
use crate::data::depth::Intrinsics;
use crate::model::Modality;
use crate::model::checkpoint::CheckpointInfo;
use crate::predict::{InputSpec, Prediction};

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
        ],
        "outputs": [
            {"name": "probabilities", "datatype": "FP32", "shape": [-1, k]},
            {"name": "label", "datatype": "BYTES", "shape": [-1]},
            {"name": "top_k_labels", "datatype": "BYTES", "shape": [-1, -1]},
            {"name": "top_k_probabilities", "datatype": "FP32", "shape": [-1, -1]},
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
    data: Value,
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

/// A request read: its id, its pairs (each still encoded), how many classes to rank and which
/// outputs to answer with.
pub struct Parsed {
    pub id: Option<String>,
    pub pairs: Vec<EncodedPair>,
    pub top_k: usize,
    pub outputs: Vec<&'static str>,
}

/// Reads an inference request's body.
pub fn parse(body: &[u8], asked: Asked) -> Result<Parsed> {
    let request: InferRequest = serde_json::from_slice(body)
        .map_err(|e| anyhow!("the body is not an inference request: {e}"))?;
    let inputs = Inputs::named(request.inputs)?;
    let mut n = PairCount::default();
    let rgb = inputs
        .rgb
        .as_ref()
        .map(|t| strings(t, n.rows(t, &[])?))
        .transpose()?;
    let depth = match &inputs.depth {
        Some(t) => {
            let kind = if t.name == "depth" {
                DepthKind::Raw
            } else {
                DepthKind::Normals
            };
            Some((kind, strings(t, n.rows(t, &[])?)?))
        }
        None => None,
    };
    let loc = inputs
        .loc
        .as_ref()
        .map(|t| corners(t, n.rows(t, &[2])?))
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
    let intrinsics = request
        .parameters
        .intrinsics
        .map(Intrinsics::from_values)
        .transpose()
        .context("parameters.intrinsics")?;
    if intrinsics.is_some() && !matches!(depth, Some((DepthKind::Raw, _))) {
        bail!("parameters.intrinsics apply only to raw `depth`");
    }
    let mut pairs = pairs(n, rgb, depth, loc)?;
    for pair in &mut pairs {
        pair.intrinsics = intrinsics;
    }
    Ok(Parsed {
        id: request.id,
        pairs,
        top_k: top_k(request.parameters.top_k, asked)?,
        outputs: outputs(request.outputs)?,
    })
}

/// A request's input tensors by what they are.
struct Inputs {
    rgb: Option<InputTensor>,
    /// `depth` (raw) or `normals`: one input either way.
    depth: Option<InputTensor>,
    loc: Option<InputTensor>,
}

impl Inputs {
    fn named(tensors: Vec<InputTensor>) -> Result<Self> {
        let mut inputs = Inputs {
            rgb: None,
            depth: None,
            loc: None,
        };
        for input in tensors {
            let slot = match input.name.as_str() {
                "rgb" => &mut inputs.rgb,
                "depth" | "normals" => &mut inputs.depth,
                "loc" => &mut inputs.loc,
                other => {
                    bail!("unknown input {other:?}: the inputs are rgb, depth or normals, and loc")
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
    /// The input's data in row-major order, checked to be `[N, per_pair…]` and to agree with
    /// the inputs read before on N.
    fn rows(&mut self, input: &InputTensor, per_pair: &[i64]) -> Result<Vec<Value>> {
        let name = &input.name;
        let rank_ok = input.shape.len() == 1 + per_pair.len()
            && input.shape[1..] == *per_pair
            && input.shape[0] >= 0;
        if !rank_ok {
            let expected = if per_pair.is_empty() { "[N]" } else { "[N, 2]" };
            bail!(
                "input {name:?} has shape {:?}; expected {expected}",
                input.shape
            );
        }
        let pairs = input.shape[0] as usize;
        let mut data = Vec::new();
        flatten(&input.data, &mut data);
        let expected = pairs * per_pair.iter().product::<i64>() as usize;
        if data.len() != expected {
            bail!(
                "input {name:?} has shape {:?} but {} data elements",
                input.shape,
                data.len()
            );
        }
        match &self.0 {
            None => self.0 = Some((name.clone(), pairs)),
            Some((first, m)) if *m != pairs => {
                bail!("inputs disagree on N: {first:?} has {m} pairs, {name:?} has {pairs}")
            }
            Some(_) => {}
        }
        Ok(data)
    }
}

/// A tensor's data in row-major order, flattening nested arrays as the protocol allows.
fn flatten(data: &Value, out: &mut Vec<Value>) {
    match data {
        Value::Array(items) => items.iter().for_each(|v| flatten(v, out)),
        other => out.push(other.clone()),
    }
}

/// A `BYTES` input's elements: base64 strings.
fn strings(input: &InputTensor, data: Vec<Value>) -> Result<Vec<String>> {
    if input.datatype != "BYTES" {
        bail!(
            "input {:?} is {}; expected BYTES (base64 PNG)",
            input.name,
            input.datatype
        );
    }
    data.into_iter()
        .enumerate()
        .map(|(i, v)| match v {
            Value::String(s) => Ok(s),
            other => bail!(
                "input {:?} [{i}] is {other}; expected a base64 string",
                input.name
            ),
        })
        .collect()
}

/// `loc`'s elements: 32-bit integers, two a pair.
fn corners(input: &InputTensor, data: Vec<Value>) -> Result<Vec<f64>> {
    if !matches!(input.datatype.as_str(), "INT32" | "INT64") {
        bail!("input \"loc\" is {}; expected INT32", input.datatype);
    }
    data.into_iter()
        .map(|v| {
            v.as_i64()
                .filter(|x| i32::try_from(*x).is_ok())
                .map(|x| x as f64)
        })
        .collect::<Option<Vec<f64>>>()
        .ok_or_else(|| anyhow!("input \"loc\" holds a non-integer"))
}

/// The `n` pairs, each image decoded from base64.
fn pairs(
    n: usize,
    rgb: Option<Vec<String>>,
    depth: Option<(DepthKind, Vec<String>)>,
    loc: Option<Vec<f64>>,
) -> Result<Vec<EncodedPair>> {
    let mut rgb = rgb.map(Vec::into_iter);
    let mut depth = depth.map(|(kind, d)| (kind, d.into_iter()));
    (0..n)
        .map(|i| {
            let rgb = match &mut rgb {
                Some(items) => {
                    let text = items.next().context("n items")?;
                    Some(Encoded::base64(format!("input \"rgb\" [{i}]"), &text)?)
                }
                None => None,
            };
            let depth = match &mut depth {
                Some((kind, items)) => {
                    let text = items.next().context("n items")?;
                    let what = format!("input {:?} [{i}]", kind.name());
                    Some((*kind, Encoded::base64(what, &text)?))
                }
                None => None,
            };
            Ok(EncodedPair {
                rgb,
                depth,
                loc: loc.as_ref().map(|l| (l[2 * i], l[2 * i + 1])),
                intrinsics: None,
            })
        })
        .collect()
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

/// The outputs a request names, or all of them.
fn outputs(requested: Option<Vec<RequestedOutput>>) -> Result<Vec<&'static str>> {
    let Some(wanted) = requested else {
        return Ok(OUTPUTS.to_vec());
    };
    wanted
        .iter()
        .map(|o| {
            OUTPUTS
                .iter()
                .copied()
                .find(|known| *known == o.name)
                .ok_or_else(|| {
                    anyhow!(
                        "unknown output {:?}: the outputs are {}",
                        o.name,
                        OUTPUTS.join(", ")
                    )
                })
        })
        .collect()
}

/// The answer to the request `id`: the `outputs` it asked for of its `predictions`, ranked to
/// `top_k` of the model's `classes`.
pub fn answer(
    id: Option<String>,
    predictions: &[Prediction],
    top_k: usize,
    outputs: &[&str],
    classes: usize,
) -> Value {
    let n = predictions.len();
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
        format!("{:#}", parse(body, RGBD).err().expect("refused"))
    }

    #[test]
    fn a_request_is_read_into_its_pairs_top_k_and_outputs() {
        let loc =
            json!({"name": "loc", "datatype": "INT32", "shape": [2, 2], "data": [[3, 4], [5, 6]]});
        let body = request(
            json!([images("rgb", 2), images("depth", 2), loc]),
            json!({"id": "7", "parameters": {"top_k": 2}, "outputs": [{"name": "label"}]}),
        );
        let parsed = parse(&body, RGBD).unwrap();
        assert_eq!(parsed.id.as_deref(), Some("7"));
        assert_eq!(parsed.pairs.len(), 2);
        assert_eq!(parsed.pairs[1].loc, Some((5.0, 6.0)));
        assert_eq!(parsed.pairs[0].depth.as_ref().unwrap().0, DepthKind::Raw);
        assert_eq!(parsed.pairs[0].rgb.as_ref().unwrap().bytes, [0, 0, 0]);
        assert_eq!((parsed.top_k, parsed.outputs), (2, vec!["label"]));
        // Without parameters or outputs: the default top-k, within the classes, and every output.
        let parsed = parse(
            &request(json!([images("rgb", 1), images("normals", 1)]), json!({})),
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
}
