//! The HTTP transport: the Open Inference Protocol's routes ([`super::oip`] reads and writes
//! their bodies) for the one model `rcfusion`, and `/metrics`.

use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Result;
use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::{MatchedPath, Path, Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use http_body_util::BodyExt;
use serde_json::{Value, json};
use tokio::sync::oneshot;

use super::LogFormat;
use super::batcher::{Job, Queue, Refused};
use super::metrics::{Metrics, Route, RouteStatus};
use super::oip::{self, Asked, MODEL_NAME, Work};
use super::request::{prepare, prepare_frame};
use crate::model::checkpoint::CheckpointInfo;
use crate::predict::InputSpec;

/// What the routes need of the loaded model.
pub struct Loaded {
    pub spec: InputSpec,
    pub classes: Vec<String>,
    pub metadata: Value,
}

impl Loaded {
    pub fn new(info: &CheckpointInfo, spec: InputSpec) -> Self {
        Self {
            metadata: oip::model_metadata(info, &spec),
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
    /// How long a request body may take to arrive (408 after it).
    pub body_timeout: Duration,
    pub log_format: Option<LogFormat>,
}

/// What the infer route learnt of its request, for the request log.
#[derive(Debug, Clone, Copy, Default)]
struct Served {
    pairs: Option<usize>,
    queue_wait: Option<Duration>,
    inference: Option<Duration>,
}

fn milliseconds(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e4).round() / 10.0
}

/// One request's line of the log.
fn log_line(
    format: LogFormat,
    method: &str,
    route: &str,
    status: u16,
    served: Served,
    total: Duration,
) -> String {
    match format {
        LogFormat::Json => json!({
            "time": chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Millis, true),
            "method": method,
            "route": route,
            "status": status,
            "pairs": served.pairs,
            "queue_wait_ms": served.queue_wait.map(milliseconds),
            "inference_ms": served.inference.map(milliseconds),
            "total_ms": milliseconds(total),
        })
        .to_string(),
        LogFormat::Text => {
            let mut parts = Vec::new();
            if let Some(pairs) = served.pairs {
                parts.push(format!("{pairs} pair{}", if pairs == 1 { "" } else { "s" }));
            }
            if let Some(wait) = served.queue_wait {
                parts.push(format!("queue {:.1} ms", milliseconds(wait)));
            }
            if let Some(inference) = served.inference {
                parts.push(format!("inference {:.1} ms", milliseconds(inference)));
            }
            parts.push(format!("{:.1} ms in all", milliseconds(total)));
            format!("{method} {route} {status}: {}", parts.join(", "))
        }
    }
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

/// Counts every request by route and status, times it, and logs it.
async fn track(State(shared): State<Arc<Shared>>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or("unmatched", MatchedPath::as_str)
        .to_string();
    let method = request.method().clone();
    let start = Instant::now();
    let response = next.run(request).await;
    let status = response.status().as_u16();
    if let Some(format) = shared.log_format
        && crate::progress::talking()
    {
        let served = response.extensions().get::<Served>().copied();
        eprintln!(
            "{}",
            log_line(
                format,
                method.as_str(),
                &route,
                status,
                served.unwrap_or_default(),
                start.elapsed()
            )
        );
    }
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
        "extensions": ["binary_tensor_data"],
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

async fn infer(
    State(shared): State<Arc<Shared>>,
    Path(name): Path<String>,
    headers: header::HeaderMap,
    body: Body,
) -> Response {
    let mut served = Served::default();
    let mut response = infer_pairs(&shared, &name, &headers, body, &mut served)
        .await
        .unwrap_or_else(IntoResponse::into_response);
    // A client too slow to send its body loses its connection, not only its request.
    if response.status() == StatusCode::REQUEST_TIMEOUT {
        response.headers_mut().insert(
            header::CONNECTION,
            header::HeaderValue::from_static("close"),
        );
    }
    response.extensions_mut().insert(served);
    response
}

/// The infer route: `served` learns the pairs and the times as they become known.
async fn infer_pairs(
    shared: &Shared,
    name: &str,
    headers: &header::HeaderMap,
    body: Body,
    served: &mut Served,
) -> Result<Response, Failure> {
    let loaded = model(shared, name)?;
    // The binary tensor extension: the JSON header's length; the tensors' bytes follow it.
    let header_length = headers
        .get("inference-header-content-length")
        .map(|v| {
            v.to_str()
                .ok()
                .and_then(|v| v.trim().parse::<usize>().ok())
                .ok_or_else(|| {
                    bad_request("Inference-Header-Content-Length is not a byte count".to_string())
                })
        })
        .transpose()?;
    let body = tokio::time::timeout(shared.body_timeout, read_body(body, shared.max_body))
        .await
        .map_err(|_| {
            Failure(
                StatusCode::REQUEST_TIMEOUT,
                format!(
                    "the request body did not arrive within {} s (--body-timeout-s)",
                    shared.body_timeout.as_secs_f64()
                ),
            )
        })??;
    let asked = Asked {
        modality: loaded.spec.modality,
        classes: loaded.classes.len(),
        default_top_k: shared.default_top_k,
    };
    let parsed = oip::parse(&body, header_length, asked).map_err(bad_request)?;
    drop(body);
    served.pairs = Some(parsed.work.len());
    let slot = shared.queue.reserve(parsed.work.len()).map_err(refused)?;
    let spec = loaded.spec.clone();
    let (prepared, regions) = tokio::task::spawn_blocking(move || match parsed.work {
        Work::Pairs(pairs) => {
            use rayon::prelude::*;
            pairs
                .into_par_iter()
                .enumerate()
                .map(|(i, p)| prepare(&spec, p).map_err(|e| e.context(format!("pair {i}"))))
                .collect::<Result<Vec<_>>>()
                .map(|prepared| (prepared, None))
        }
        Work::Frame(frame) => prepare_frame(&spec, frame).map(|(p, r)| (p, Some(r))),
    })
    .await
    .map_err(|e| Failure(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    .map_err(bad_request)?;
    let (reply, answer) = oneshot::channel();
    shared
        .queue
        .submit(Job::new(prepared, parsed.top_k, reply), slot)
        .map_err(refused)?;
    let answer = answer.await.map_err(|_| {
        Failure(
            StatusCode::INTERNAL_SERVER_ERROR,
            "inference stopped".into(),
        )
    })?;
    served.queue_wait = Some(answer.queue_wait);
    served.inference = Some(answer.inference);
    let predictions = answer
        .predictions
        .map_err(|e| Failure(StatusCode::INTERNAL_SERVER_ERROR, e))?;
    Ok(axum::Json(oip::answer(
        parsed.id,
        &predictions,
        regions.as_deref(),
        parsed.top_k,
        &parsed.outputs,
        loaded.classes.len(),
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
            body_timeout: Duration::from_secs(30),
            log_format: None,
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
