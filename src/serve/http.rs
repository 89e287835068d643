//! The HTTP routes: a subset of the Open Inference Protocol (KServe v2) for the one model
//! `rcfusion`, and `/metrics`.

use std::sync::{Arc, OnceLock};
use std::time::Instant;

use anyhow::{Result, bail};
use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::{MatchedPath, Path, Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use http_body_util::BodyExt;
use serde::Deserialize;
use serde_json::{Value, json};
use tokio::sync::oneshot;

use super::batcher::{Job, Queue, Refused};
use super::metrics::{Metrics, Route, RouteStatus};
use super::request::{DepthKind, Encoded, EncodedPair, check_inputs, prepare};
use crate::model::checkpoint::CheckpointInfo;
use crate::predict::{InputSpec, Prediction};

pub const MODEL_NAME: &str = "rcfusion";

/// What the routes need of the loaded model.
pub struct Loaded {
    pub spec: InputSpec,
    pub classes: Vec<String>,
    pub metadata: Value,
}

impl Loaded {
    pub fn new(info: &CheckpointInfo, spec: InputSpec) -> Self {
        let k = info.classes.len();
        let image = |name: &str| json!({"name": name, "datatype": "BYTES", "shape": [-1]});
        Self {
            metadata: json!({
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
            }),
            spec,
            classes: info.classes.clone(),
        }
    }
}

/// What every handler shares.
pub struct Shared {
    pub model: OnceLock<Loaded>,
    pub queue: Queue,
    pub metrics: Metrics,
    pub default_top_k: usize,
    /// The largest request body, in bytes.
    pub max_body: usize,
}

/// An error answer: `{"error": "..."}` with its status.
struct Failure(StatusCode, String);

impl IntoResponse for Failure {
    fn into_response(self) -> Response {
        (self.0, axum::Json(json!({"error": self.1}))).into_response()
    }
}

fn bad_request(e: impl std::fmt::Display) -> Failure {
    Failure(StatusCode::BAD_REQUEST, format!("{e:#}"))
}

pub fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/v2", get(server_metadata))
        .route("/v2/health/live", get(|| async { StatusCode::OK }))
        .route("/v2/health/ready", get(ready))
        .route("/v2/models/{name}", get(model_metadata))
        .route("/v2/models/{name}/ready", get(model_ready))
        .route("/v2/models/{name}/infer", post(infer))
        .route("/metrics", get(metrics))
        .fallback(|| async { Failure(StatusCode::NOT_FOUND, "no such route".into()) })
        .layer(middleware::from_fn_with_state(shared.clone(), track))
        .with_state(shared)
}

/// Counts every request by route and status, and times it.
async fn track(State(shared): State<Arc<Shared>>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or("unmatched", MatchedPath::as_str)
        .to_string();
    let start = Instant::now();
    let response = next.run(request).await;
    let status = response.status().as_u16();
    shared
        .metrics
        .request_seconds
        .get_or_create(&Route {
            route: route.clone(),
        })
        .observe(start.elapsed().as_secs_f64());
    shared
        .metrics
        .requests
        .get_or_create(&RouteStatus { route, status })
        .inc();
    response
}

async fn server_metadata() -> impl IntoResponse {
    axum::Json(json!({
        "name": "rcfusion",
        "version": env!("CARGO_PKG_VERSION"),
        "extensions": [],
    }))
}

async fn ready(State(shared): State<Arc<Shared>>) -> StatusCode {
    match shared.model.get() {
        Some(_) => StatusCode::OK,
        None => StatusCode::SERVICE_UNAVAILABLE,
    }
}

/// The model, if `name` is ours and it is loaded.
fn model<'a>(shared: &'a Shared, name: &str) -> Result<&'a Loaded, Failure> {
    if name != MODEL_NAME {
        return Err(Failure(
            StatusCode::NOT_FOUND,
            format!("no model {name:?}: this server serves {MODEL_NAME:?}"),
        ));
    }
    shared.model.get().ok_or(Failure(
        StatusCode::SERVICE_UNAVAILABLE,
        "the model is still loading".into(),
    ))
}

async fn model_ready(
    State(shared): State<Arc<Shared>>,
    Path(name): Path<String>,
) -> Result<StatusCode, Failure> {
    model(&shared, &name).map(|_| StatusCode::OK)
}

async fn model_metadata(
    State(shared): State<Arc<Shared>>,
    Path(name): Path<String>,
) -> Result<impl IntoResponse, Failure> {
    Ok(axum::Json(model(&shared, &name)?.metadata.clone()))
}

async fn metrics(State(shared): State<Arc<Shared>>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        shared.metrics.encode(),
    )
}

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
}

#[derive(Deserialize)]
struct RequestedOutput {
    name: String,
}

const OUTPUTS: [&str; 4] = [
    "probabilities",
    "label",
    "top_k_labels",
    "top_k_probabilities",
];

/// A tensor's data in row-major order, flattening nested arrays as OIP allows.
fn flatten(data: &Value, out: &mut Vec<Value>) {
    match data {
        Value::Array(items) => items.iter().for_each(|v| flatten(v, out)),
        other => out.push(other.clone()),
    }
}

/// The request's pairs, each still encoded, and its top-k.
struct Parsed {
    pairs: Vec<EncodedPair>,
    top_k: usize,
    outputs: Vec<&'static str>,
}

fn parse(request: InferRequest, loaded: &Loaded, default_top_k: usize) -> Result<Parsed> {
    let mut rgb = None;
    let mut depth = None;
    let mut loc = None;
    for input in request.inputs {
        let slot = match input.name.as_str() {
            "rgb" => &mut rgb,
            "depth" | "normals" => &mut depth,
            "loc" => &mut loc,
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
    let mut n = None;
    let mut count = |input: &InputTensor, per_pair: &[i64]| -> Result<Vec<Value>> {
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
        match n {
            None => n = Some((name.clone(), pairs)),
            Some((ref first, m)) if m != pairs => {
                bail!("inputs disagree on N: {first:?} has {m} pairs, {name:?} has {pairs}")
            }
            Some(_) => {}
        }
        Ok(data)
    };
    let strings = |input: &InputTensor, data: Vec<Value>| -> Result<Vec<String>> {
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
    };
    let rgb = match &rgb {
        Some(t) => Some(strings(t, count(t, &[])?)?),
        None => None,
    };
    let depth = match &depth {
        Some(t) => {
            let kind = if t.name == "depth" {
                DepthKind::Raw
            } else {
                DepthKind::Normals
            };
            Some((kind, strings(t, count(t, &[])?)?))
        }
        None => None,
    };
    let loc = match &loc {
        Some(t) => {
            if !matches!(t.datatype.as_str(), "INT32" | "INT64") {
                bail!("input \"loc\" is {}; expected INT32", t.datatype);
            }
            let values = count(t, &[2])?
                .into_iter()
                .map(|v| {
                    v.as_i64()
                        .filter(|x| i32::try_from(*x).is_ok())
                        .map(|x| x as f64)
                })
                .collect::<Option<Vec<f64>>>();
            Some(values.ok_or_else(|| anyhow::anyhow!("input \"loc\" holds a non-integer"))?)
        }
        None => None,
    };
    let Some((_, n)) = n else {
        bail!("the request has no inputs: give rgb and depth or normals");
    };
    if n == 0 {
        bail!("N is 0: the request has no pairs");
    }
    check_inputs(
        loaded.spec.modality,
        rgb.is_some(),
        depth.as_ref().map(|(k, _)| *k),
    )?;
    if loc.is_some() && !matches!(depth, Some((DepthKind::Raw, _))) {
        bail!("`loc` applies only to raw `depth`");
    }
    let k = loaded.classes.len();
    let top_k = match request.parameters.top_k {
        None => default_top_k.min(k),
        Some(t) if t >= 1 && t as usize <= k => t as usize,
        Some(t) => bail!("top_k is {t}; the model has {k} classes, so it must be 1 to {k}"),
    };
    let outputs = match request.outputs {
        None => OUTPUTS.to_vec(),
        Some(wanted) => wanted
            .iter()
            .map(|o| {
                OUTPUTS
                    .iter()
                    .copied()
                    .find(|known| *known == o.name)
                    .ok_or_else(|| {
                        anyhow::anyhow!(
                            "unknown output {:?}: the outputs are {}",
                            o.name,
                            OUTPUTS.join(", ")
                        )
                    })
            })
            .collect::<Result<_>>()?,
    };
    let mut rgb = rgb.map(Vec::into_iter);
    let mut depth = depth.map(|(kind, d)| (kind, d.into_iter()));
    let pairs = (0..n)
        .map(|i| {
            Ok(EncodedPair {
                rgb: match &mut rgb {
                    Some(items) => Some(Encoded::base64(
                        format!("input \"rgb\" [{i}]"),
                        &items.next().expect("n items"),
                    )?),
                    None => None,
                },
                depth: match &mut depth {
                    Some((kind, items)) => Some((
                        *kind,
                        Encoded::base64(
                            format!("input {:?} [{i}]", kind.name()),
                            &items.next().expect("n items"),
                        )?,
                    )),
                    None => None,
                },
                loc: loc.as_ref().map(|l| (l[2 * i], l[2 * i + 1])),
            })
        })
        .collect::<Result<_>>()?;
    Ok(Parsed {
        pairs,
        top_k,
        outputs,
    })
}

async fn infer(
    State(shared): State<Arc<Shared>>,
    Path(name): Path<String>,
    body: Body,
) -> Result<Response, Failure> {
    let loaded = model(&shared, &name)?;
    let body = read_body(body, shared.max_body).await?;
    let request: InferRequest = serde_json::from_slice(&body)
        .map_err(|e| bad_request(format!("the body is not an inference request: {e}")))?;
    let id = request.id.clone();
    let parsed = parse(request, loaded, shared.default_top_k).map_err(bad_request)?;
    drop(body);
    let slot = shared.queue.reserve(parsed.pairs.len()).map_err(refused)?;
    let spec = loaded.spec.clone();
    let pairs = parsed.pairs;
    let prepared = tokio::task::spawn_blocking(move || {
        use rayon::prelude::*;
        pairs
            .into_par_iter()
            .enumerate()
            .map(|(i, p)| prepare(&spec, p).map_err(|e| e.context(format!("pair {i}"))))
            .collect::<Result<Vec<_>>>()
    })
    .await
    .map_err(|e| Failure(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    .map_err(bad_request)?;
    let (reply, answer) = oneshot::channel();
    shared
        .queue
        .submit(Job::new(prepared, parsed.top_k, reply), slot)
        .map_err(refused)?;
    let predictions = answer
        .await
        .map_err(|_| {
            Failure(
                StatusCode::INTERNAL_SERVER_ERROR,
                "inference stopped".into(),
            )
        })?
        .map_err(|e| Failure(StatusCode::INTERNAL_SERVER_ERROR, e))?;
    Ok(axum::Json(answer_body(
        id,
        &predictions,
        parsed.top_k,
        &parsed.outputs,
        loaded,
    ))
    .into_response())
}

/// How much of a body over the limit is read and dropped before the 413, so that a client
/// still sending it can read the answer instead of a broken connection.
const DRAIN: usize = 4;

/// The request body, at most `limit` bytes (413 above it).
async fn read_body(mut body: Body, limit: usize) -> Result<Bytes, Failure> {
    let mut data = Vec::new();
    let mut seen = 0usize;
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| bad_request(format!("cannot read the body: {e}")))?;
        let Ok(chunk) = frame.into_data() else {
            continue;
        };
        seen += chunk.len();
        if seen <= limit {
            data.extend_from_slice(&chunk);
        } else {
            data = Vec::new();
            if seen > DRAIN * limit {
                break;
            }
        }
    }
    if seen > limit {
        return Err(Failure(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!(
                "the body is larger than the {} MiB limit (--max-body-mib)",
                limit >> 20
            ),
        ));
    }
    Ok(data.into())
}

fn refused(r: Refused) -> Failure {
    let status = match r {
        Refused::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
        Refused::Full | Refused::Stopped => StatusCode::SERVICE_UNAVAILABLE,
    };
    Failure(status, r.to_string())
}

fn answer_body(
    id: Option<String>,
    predictions: &[Prediction],
    top_k: usize,
    outputs: &[&str],
    loaded: &Loaded,
) -> Value {
    let n = predictions.len();
    let k = loaded.classes.len();
    let tensors: Vec<Value> = outputs
        .iter()
        .map(|&name| match name {
            "probabilities" => json!({
                "name": name, "datatype": "FP32", "shape": [n, k],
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
    use axum::body::Body;
    use axum::http::Request;
    use tower::ServiceExt;

    use super::*;
    use crate::serve::batcher;

    /// A router whose model has not loaded yet.
    fn loading() -> Router {
        let metrics = Metrics::default();
        let (queue, _jobs) = batcher::queue(4, metrics.clone());
        router(Arc::new(Shared {
            model: OnceLock::new(),
            queue,
            metrics,
            default_top_k: 5,
            max_body: 1 << 20,
        }))
    }

    async fn status(app: Router, method: &str, uri: &str) -> (StatusCode, String) {
        let request = Request::builder()
            .method(method)
            .uri(uri)
            .body(Body::from("{}"))
            .unwrap();
        let response = app.oneshot(request).await.unwrap();
        let status = response.status();
        let body = response.into_body().collect().await.unwrap().to_bytes();
        (status, String::from_utf8_lossy(&body).into_owned())
    }

    #[tokio::test]
    async fn live_at_once_but_not_ready_or_serving_before_the_model_loads() {
        assert_eq!(
            status(loading(), "GET", "/v2/health/live").await.0,
            StatusCode::OK
        );
        for (method, uri) in [
            ("GET", "/v2/health/ready"),
            ("GET", "/v2/models/rcfusion/ready"),
            ("GET", "/v2/models/rcfusion"),
            ("POST", "/v2/models/rcfusion/infer"),
        ] {
            let (code, body) = status(loading(), method, uri).await;
            assert_eq!(code, StatusCode::SERVICE_UNAVAILABLE, "{uri}: {body}");
        }
        let (_, body) = status(loading(), "POST", "/v2/models/rcfusion/infer").await;
        assert!(body.contains("still loading"), "{body}");
        let (code, body) = status(loading(), "GET", "/v2/nothing").await;
        assert_eq!(code, StatusCode::NOT_FOUND);
        assert!(body.contains("no such route"), "{body}");
    }
}
