//! The REST API: routes, the error type every handler returns, and the
//! shared state.

use std::sync::Arc;

use axum::extract::rejection::JsonRejection;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::{Json, Router};
use serde_json::json;

use crate::blade::BladeReport;
use crate::config::Config;
use crate::machine::{BladeError, DeviceHandle, MachineStatus, StartError};
use crate::recoat::RecoatRequest;
use crate::runs::{RunRecord, RunStore};

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    /// The job queue (queued recoats, prints).
    pub jobs: crate::jobs::Jobs,
    /// The guided weight calibration.
    pub calibration: Arc<crate::jobs::calibration::CalibrationDesk>,
    /// The simulated machine, when the daemon runs on it.
    pub sim: Option<sim_hal::SimMachine>,
    /// The device task.
    pub device: DeviceHandle,
    /// The run records.
    pub runs: Arc<RunStore>,
    /// The validated configuration.
    pub config: Arc<Config>,
    /// Highest level blade height the positioner reaches, µm.
    pub max_level_um: f64,
    /// The positioner model in use (fixed for the daemon's life).
    pub positioner: Arc<crate::positioner::PositionerModel>,
}

/// An API error: a status and a message for a person.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    message: String,
    field: Option<&'static str>,
}

impl ApiError {
    fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
            field: None,
        }
    }

    fn not_found(what: impl std::fmt::Display) -> Self {
        Self::new(StatusCode::NOT_FOUND, format!("{what} not found"))
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() {
            tracing::error!(status = %self.status, "{}", self.message);
        } else {
            tracing::info!(status = %self.status, "{}", self.message);
        }
        let mut body = json!({ "error": self.message });
        if let Some(f) = self.field {
            body["field"] = json!(f);
        }
        (self.status, Json(body)).into_response()
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        Self::new(
            r.status(),
            format!("invalid request body: {}", r.body_text()),
        )
    }
}

impl From<StartError> for ApiError {
    fn from(e: StartError) -> Self {
        let status = match e {
            StartError::Busy(_) => StatusCode::CONFLICT,
            StartError::Store(_) => StatusCode::INTERNAL_SERVER_ERROR,
            StartError::Unavailable | StartError::NotReady(_) => StatusCode::SERVICE_UNAVAILABLE,
            StartError::Alarm(_) | StartError::Occupied(_) => StatusCode::CONFLICT,
        };
        Self::new(status, e.to_string())
    }
}

/// The OpenAPI document's frame; the paths come from the handlers.
#[derive(utoipa::OpenApi)]
#[openapi(
    info(
        title = "recoater",
        description = "Control daemon for an instrumented powder recoater: recoats, prints, sequences, calibration, run history and live streams."
    ),
    components(schemas(ErrorBody)),
    tags(
        (name = "machine", description = "Status, motion, blade and safety"),
        (name = "runs", description = "Recoats and the run history"),
        (name = "prints", description = "Multi-layer prints"),
        (name = "sequences", description = "Scripted sequences"),
        (name = "calibration", description = "The guided weight calibration"),
        (name = "sim", description = "The simulated machine only")
    )
)]
struct ApiDoc;

/// The body of every error answer.
#[derive(serde::Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    /// What was wrong, for a person.
    pub error: String,
    /// The request field at fault, when there is one.
    pub field: Option<String>,
}

/// Every route with its OpenAPI description. Routes are only ever added
/// here, through `routes!`, so the document cannot miss one.
fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa::OpenApi as _;
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(status))
        .routes(routes!(start_recoat))
        .routes(routes!(get_recoat))
        .routes(routes!(get_recoat_trace))
        .routes(routes!(list_runs))
        .routes(routes!(get_run))
        .routes(routes!(get_trace))
        .routes(routes!(stream::upgrade))
        .routes(routes!(metrics))
        .routes(routes!(prints::list, prints::create))
        .routes(routes!(prints::get_one))
        .routes(routes!(prints::continue_print))
        .routes(routes!(prints::pause))
        .routes(routes!(prints::resume))
        .routes(routes!(prints::cancel))
        .routes(routes!(sequences::start))
        .routes(routes!(sequences::get_one))
        .routes(routes!(sequences::confirm))
        .routes(routes!(sequences::cancel))
        .routes(routes!(stop))
        .routes(routes!(clear_alarm))
        .routes(routes!(get_blade, put_blade))
        .routes(routes!(blade_model))
        .routes(routes!(home))
        .routes(routes!(identify))
        .routes(routes!(
            calibration::get_session,
            calibration::start,
            calibration::cancel
        ))
        .routes(routes!(calibration::confirm))
        .routes(routes!(calibration::sim_place, calibration::sim_clear))
        .routes(routes!(discrepancy))
        .routes(routes!(discrepancy_file))
        .routes(routes!(openapi_json))
}

/// Body of `POST /api/v1/discrepancy`: a dataset inline or stored runs,
/// exactly one of the two.
#[derive(serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DiscrepancyRequest {
    /// dataset.json's fields, every run with its file's text in `content`:
    /// `{"kind": "positioner", "runs": [{"file": "a.csv", "protocol": "…", "content": "t_s,…"}]}`.
    #[schema(value_type = Option<Object>)]
    #[serde(default)]
    pub dataset: Option<serde_json::Value>,
    /// Ids of stored runs, in time order: identification sweeps (a
    /// positioner dataset), or calibration sessions and sequences with
    /// labelled readings (a force dataset).
    #[serde(default)]
    pub runs: Option<Vec<u64>>,
    /// Seed of the permutation test and the bootstrap (default 0).
    #[serde(default)]
    pub seed: u64,
}

#[utoipa::path(post, path = "/api/v1/discrepancy", tag = "runs", summary = "Run the discrepancy workflow on a dataset",
    request_body(content = DiscrepancyRequest, description = "The dataset inline, or the ids of stored runs"),
    responses((status = 200, description = "report.json, with `id` and `report_dir` (under DATA_DIR/discrepancy)", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why (a bad dataset: 422 with file, line and column; an unknown run: 404)", body = ErrorBody)))]
async fn discrepancy(
    State(s): State<AppState>,
    body: axum::body::Bytes,
) -> Result<Json<serde_json::Value>, ApiError> {
    let req: DiscrepancyRequest = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("invalid request body: {e}"),
        )
    })?;
    let dataset = match (req.dataset, req.runs) {
        (Some(d), None) => d,
        (None, Some(ids)) => {
            use crate::discrepancy::RunsError;
            crate::discrepancy::dataset_from_runs(&s.runs, &ids).map_err(|e| {
                let status = match e {
                    RunsError::NotFound(_) => StatusCode::NOT_FOUND,
                    RunsError::Unusable(_) => StatusCode::UNPROCESSABLE_ENTITY,
                };
                ApiError::new(status, e.to_string())
            })?
        }
        _ => {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "give either `dataset` (inline) or `runs` (stored run ids), not both",
            ));
        }
    };
    let root = s.runs.data_dir().join("discrepancy");
    // The fit is CPU work of up to seconds: off the async workers.
    let r = tokio::task::spawn_blocking(move || {
        crate::discrepancy::run_inline(&root, &dataset, req.seed)
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    r.map(Json).map_err(|e| {
        let status = if e.is_bad_input() {
            StatusCode::UNPROCESSABLE_ENTITY
        } else {
            StatusCode::INTERNAL_SERVER_ERROR
        };
        ApiError::new(status, e.to_string())
    })
}

#[utoipa::path(get, path = "/api/v1/discrepancy/{id}/{file}", tag = "runs", summary = "A file of a discrepancy report",
    params(("id" = String, Path, description = "The report's `id`"), ("file" = String, Path, description = "`report.json`, `report.md` or `fit.svg`")),
    responses((status = 200, description = "The file", body = String), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn discrepancy_file(
    State(s): State<AppState>,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let content_type = match file.as_str() {
        "report.json" => "application/json",
        "report.md" => "text/markdown; charset=utf-8",
        "fit.svg" => "image/svg+xml",
        _ => {
            return Err(ApiError::not_found(format_args!(
                "report file {file:?} (report.json, report.md or fit.svg)"
            )));
        }
    };
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit() || b == b'-') {
        return Err(ApiError::not_found(format_args!(
            "discrepancy report {id:?}"
        )));
    }
    let path = s
        .runs
        .data_dir()
        .join("discrepancy")
        .join(&id)
        .join("report")
        .join(&file);
    match tokio::fs::read(&path).await {
        Ok(bytes) => Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(ApiError::not_found(
            format_args!("discrepancy report {id:?}"),
        )),
        Err(e) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("cannot read {}: {e}", path.display()),
        )),
    }
}

/// The OpenAPI 3 document of this API.
pub fn openapi() -> utoipa::openapi::OpenApi {
    routes().split_for_parts().1
}

#[utoipa::path(get, path = "/api/v1/openapi.json", tag = "machine", summary = "This document",
    responses((status = 200, description = "The OpenAPI 3 document", body = serde_json::Value)))]
async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    Json(openapi())
}

/// The whole API, and the dashboard at `/`.
pub fn app(state: AppState) -> Router {
    let (router, _) = routes().split_for_parts();
    router
        .merge(crate::dashboard::routes(crate::dashboard::PageConfig {
            auth: state.config.auth.enabled(),
            simulated: state.sim.is_some(),
        }))
        .fallback(|| async { ApiError::new(StatusCode::NOT_FOUND, "no such endpoint") })
        .layer(axum::middleware::from_fn_with_state(
            Arc::new(state.config.auth.clone()),
            crate::auth::check,
        ))
        .with_state(state)
}

#[utoipa::path(get, path = "/metrics", tag = "machine", summary = "Counters in the Prometheus text format",
    responses((status = 200, description = "Prometheus text exposition format 0.0.4", content_type = "text/plain", body = String)))]
async fn metrics(State(s): State<AppState>) -> Result<Response, ApiError> {
    let runs = s
        .runs
        .counts()
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    let st = s.device.status();
    let busy = f64::from(u8::from(st.state != crate::machine::DaemonState::Idle));
    let linked = st.link.map_or(1.0, |l| {
        f64::from(u8::from(l != hal::stepper::LinkState::Disconnected))
    });
    let text = s.device.metrics().render(
        &runs,
        &[
            (
                "recoater_live_subscribers",
                "Live stream subscribers.",
                s.device.live().subscribers() as f64,
            ),
            (
                "recoater_busy",
                "1 while a run or reading is in progress.",
                busy,
            ),
            (
                "recoater_stepper_link_up",
                "1 while the motion controller's link is up.",
                linked,
            ),
            (
                "recoater_bridge_sample_rate_hz",
                "Configured bridge sample rate, S/s.",
                hal::bridge::SampleRate::BASE_HZ / f64::from(s.config.bridges.sample_rate_divisor),
            ),
        ],
    );
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response())
}

#[utoipa::path(get, path = "/api/v1/status", tag = "machine", summary = "The machine's status",
    responses((status = 200, description = "State, phase, current run, axis, piezo voltages, blade, link, last error", body = serde_json::Value)))]
async fn status(State(s): State<AppState>) -> Json<MachineStatus> {
    Json(s.device.status())
}

#[utoipa::path(post, path = "/api/v1/recoats", tag = "runs", summary = "Start or queue a recoat",
    request_body = RecoatRequest,
    responses((status = 202, description = "Accepted: `{id, state, location}`", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn start_recoat(
    State(s): State<AppState>,
    body: Result<Json<RecoatRequest>, JsonRejection>,
) -> Result<Response, ApiError> {
    let Json(req) = body?;
    let params = req
        .validate(&s.config, s.max_level_um)
        .map_err(|e| ApiError {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            message: e.to_string(),
            field: Some(e.field),
        })?;
    let id = if req.queue {
        s.jobs.enqueue_recoat(params)?.id
    } else {
        if let Some(why) = s.jobs.busy() {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                format!(
                    "the machine is taken by the job queue: {why}; send \"queue\": true to queue this recoat"
                ),
            ));
        }
        s.device.recoat(params).await?
    };
    let location = format!("/api/v1/recoats/{id}");
    let body = json!({ "id": id, "state": "queued", "location": location });
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(body),
    )
        .into_response())
}

/// Query of `GET /api/v1/runs`.
#[derive(Debug, serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct RunsQuery {
    /// Only runs of this kind (`recoat`, `print_layer`, `sequence`, …).
    kind: Option<String>,
    /// Only runs in this state.
    status: Option<String>,
    /// Only runs created at or after this time (RFC 3339, or a date).
    since: Option<String>,
    /// Runs per page, 1–1000 (100).
    limit: Option<String>,
    /// The previous page's `next_cursor`.
    cursor: Option<String>,
}

/// Most runs on one page.
const MAX_PAGE: usize = 1000;

#[utoipa::path(get, path = "/api/v1/runs", tag = "runs", summary = "The run history, newest first",
    params(RunsQuery),
    responses((status = 200, description = "`{runs, next_cursor}`", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn list_runs(
    State(s): State<AppState>,
    q: Result<axum::extract::Query<RunsQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let q = q
        .map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, e.body_text()))?
        .0;
    let bad = |field: &'static str, message: String| ApiError {
        status: StatusCode::UNPROCESSABLE_ENTITY,
        message,
        field: Some(field),
    };
    let state = q
        .status
        .as_deref()
        .filter(|v| !v.is_empty())
        .map(|v| {
            serde_json::from_value::<crate::runs::RunState>(json!(v)).map_err(|_| {
                bad(
                    "status",
                    format!(
                        "status = {v:?}: must be one of queued, running, completed, aborted, fault, disconnected, collision, interrupted"
                    ),
                )
            })
        })
        .transpose()?;
    let limit = match q.limit.as_deref().filter(|v| !v.is_empty()) {
        None => 100,
        Some(v) => v
            .parse::<usize>()
            .ok()
            .filter(|n| (1..=MAX_PAGE).contains(n))
            .ok_or_else(|| {
                bad(
                    "limit",
                    format!("limit = {v:?}: must be an integer in 1..={MAX_PAGE}"),
                )
            })?,
    };
    let before_id = q
        .cursor
        .as_deref()
        .filter(|v| !v.is_empty())
        .map(|v| {
            v.parse::<u64>().map_err(|_| {
                bad(
                    "cursor",
                    format!("cursor = {v:?}: use the next_cursor of the previous page"),
                )
            })
        })
        .transpose()?;
    let since = q
        .since
        .as_deref()
        .filter(|v| !v.is_empty())
        .map(|v| {
            // A bare date means its midnight, UTC.
            let full = if v.len() == 10 {
                format!("{v}T00:00:00Z")
            } else {
                v.to_string()
            };
            humantime::parse_rfc3339_weak(&full)
                .map(|t| humantime::format_rfc3339_millis(t).to_string())
                .map_err(|e| {
                    bad(
                        "since",
                        format!("since = {v:?}: {e} (RFC 3339, e.g. 2026-12-01T00:00:00Z)"),
                    )
                })
        })
        .transpose()?;
    let query = crate::runs::RunQuery {
        kind: q.kind.filter(|k| !k.is_empty()),
        state,
        since,
        before_id,
        limit,
    };
    let runs = s
        .runs
        .list(&query)
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    let next_cursor = (runs.len() == limit)
        .then(|| runs.last().map(|r| r.id.to_string()))
        .flatten();
    Ok(Json(json!({ "runs": runs, "next_cursor": next_cursor })))
}

fn run_id(raw: &str) -> Result<u64, ApiError> {
    raw.parse()
        .map_err(|_| ApiError::not_found(format_args!("recoat {raw:?}")))
}

#[utoipa::path(get, path = "/api/v1/recoats/{id}", tag = "runs", summary = "One recoat run",
    params(("id" = u64, Path, description = "Run id")),
    responses((status = 200, description = "The run record", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn get_recoat(state: State<AppState>, id: Path<String>) -> Result<Json<RunRecord>, ApiError> {
    run_record(state, id).await
}

#[utoipa::path(get, path = "/api/v1/runs/{id}", tag = "runs", summary = "One run of any kind",
    params(("id" = u64, Path, description = "Run id")),
    responses((status = 200, description = "The run record", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn get_run(state: State<AppState>, id: Path<String>) -> Result<Json<RunRecord>, ApiError> {
    run_record(state, id).await
}

async fn run_record(
    State(s): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<RunRecord>, ApiError> {
    let id = run_id(&raw)?;
    s.runs
        .get(id)
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format_args!("recoat {id}")))
}

#[utoipa::path(get, path = "/api/v1/recoats/{id}/trace", tag = "runs", summary = "A recoat's force trace",
    params(("id" = u64, Path, description = "Run id")),
    responses((status = 200, description = "The trace CSV", content_type = "text/csv", body = String), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn get_recoat_trace(state: State<AppState>, id: Path<String>) -> Result<Response, ApiError> {
    trace_csv(state, id).await
}

#[utoipa::path(get, path = "/api/v1/runs/{id}/trace", tag = "runs", summary = "A run's force trace",
    params(("id" = u64, Path, description = "Run id")),
    responses((status = 200, description = "The trace CSV", content_type = "text/csv", body = String), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn get_trace(state: State<AppState>, id: Path<String>) -> Result<Response, ApiError> {
    trace_csv(state, id).await
}

async fn trace_csv(
    State(s): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Response, ApiError> {
    let id = run_id(&raw)?;
    if s.runs.get(id).is_none() {
        return Err(ApiError::not_found(format_args!("recoat {id}")));
    }
    match tokio::fs::read(s.runs.trace_path(id)).await {
        Ok(bytes) => {
            Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], bytes).into_response())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(ApiError::not_found(
            format_args!("trace of recoat {id} (recording has not started)"),
        )),
        Err(e) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("cannot read the trace of recoat {id}: {e}"),
        )),
    }
}

#[utoipa::path(post, path = "/api/v1/stop", tag = "machine", summary = "Stop everything: the safe state",
    responses((status = 200, description = "`{stopped, aborted_run}` once the machine is safe", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn stop(State(s): State<AppState>) -> Result<Json<serde_json::Value>, ApiError> {
    let aborted = s.jobs.stop_all().await?;
    Ok(Json(json!({ "stopped": true, "aborted_run": aborted })))
}

#[utoipa::path(post, path = "/api/v1/alarm/clear", tag = "machine", summary = "Clear a motion-controller alarm",
    responses((status = 200, description = "`{cleared: true}`", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn clear_alarm(State(s): State<AppState>) -> Result<Json<serde_json::Value>, ApiError> {
    s.device.clear_alarm().await?;
    Ok(Json(json!({ "cleared": true })))
}

/// A blade move request.
#[derive(Debug, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct BladeRequest {
    /// Level height, µm down from the raised blade.
    height_um: f64,
    /// Right minus left, µm.
    #[serde(default)]
    tilt_um: f64,
}

impl From<BladeError> for ApiError {
    fn from(e: BladeError) -> Self {
        let status = match e {
            BladeError::Unreachable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            BladeError::NeedsParking(_) | BladeError::Busy(_) | BladeError::Occupied(_) => {
                StatusCode::CONFLICT
            }
            BladeError::Device(_) => StatusCode::SERVICE_UNAVAILABLE,
            BladeError::Stopped(_) => StatusCode::CONFLICT,
        };
        let field = matches!(e, BladeError::Unreachable(_)).then_some("height_um");
        Self {
            status,
            message: e.to_string(),
            field,
        }
    }
}

#[utoipa::path(get, path = "/api/v1/blade", tag = "machine", summary = "The blade: commanded and predicted heights",
    responses((status = 200, description = "Commanded height and tilt, predicted left/right, model, reach, volts", body = serde_json::Value)))]
async fn get_blade(State(s): State<AppState>) -> Json<BladeReport> {
    Json(s.device.status().blade)
}

/// Points of a major loop per volt step.
const LOOP_STEPS: usize = 50;

/// The major loop of one side: heights on 0 → 10 V from the wiped state,
/// then back to 0 V.
fn major_loop(side: &crate::positioner::model::PreisachSide) -> serde_json::Value {
    use crate::positioner::model::FULL_SCALE_V;
    let mut m = side.clone();
    m.wipe();
    let v = |k: usize| FULL_SCALE_V * k as f64 / LOOP_STEPS as f64;
    let up: Vec<[f64; 2]> = (0..=LOOP_STEPS).map(|k| [v(k), m.apply(v(k))]).collect();
    let down: Vec<[f64; 2]> = (0..=LOOP_STEPS)
        .rev()
        .map(|k| [v(k), m.apply(v(k))])
        .collect();
    json!({
        "linear_um_per_v": side.linear_um_per_v,
        "stroke_um": side.stroke_um(),
        "up": up,
        "down": down,
    })
}

#[utoipa::path(get, path = "/api/v1/blade/model", tag = "machine", summary = "The positioner model in use and its major loops",
    responses((status = 200, description = "`{id, max_level_um, left, right, fit_left, fit_right}`; each side `{linear_um_per_v, stroke_um, up, down}` with `[volts, µm]` points of its major loop", body = serde_json::Value)))]
async fn blade_model(State(s): State<AppState>) -> Json<serde_json::Value> {
    let m = &s.positioner;
    Json(json!({
        "id": m.id,
        "max_level_um": m.max_level_um(),
        "left": major_loop(&m.left),
        "right": major_loop(&m.right),
        "fit_left": m.fit_left,
        "fit_right": m.fit_right,
    }))
}

#[utoipa::path(put, path = "/api/v1/blade", tag = "machine", summary = "Move the blade through the positioner",
    request_body = BladeRequest,
    responses((status = 200, description = "The blade afterwards", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn put_blade(
    State(s): State<AppState>,
    body: Result<Json<BladeRequest>, JsonRejection>,
) -> Result<Json<BladeReport>, ApiError> {
    let Json(req) = body?;
    if !(req.height_um.is_finite() && req.tilt_um.is_finite()) {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "height_um and tilt_um must be finite numbers",
        ));
    }
    Ok(Json(s.device.set_blade(req.height_um, req.tilt_um).await?))
}

#[utoipa::path(post, path = "/api/v1/home", tag = "machine", summary = "Home the axis, blade raised",
    responses((status = 200, description = "`{homed: true}`", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn home(State(s): State<AppState>) -> Result<Json<serde_json::Value>, ApiError> {
    s.device.home().await?;
    Ok(Json(json!({ "homed": true })))
}

#[utoipa::path(post, path = "/api/v1/blade/identify", tag = "machine", summary = "Positioner identification sweep",
    responses((status = 200, description = "Sweep file, rows, model file and fit", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn identify(
    State(s): State<AppState>,
) -> Result<Json<crate::machine::IdentifyReport>, ApiError> {
    // The machine task records the sweep as a run of its own (kind
    // `identification`), as it does for a sequence's identify step.
    let out = s.device.identify().await;
    Ok(Json(out?))
}

/// The scripted weight calibration and the simulated machine's weights.
mod calibration {
    use super::*;
    use crate::calseq::Axis;
    use crate::jobs::calibration::{CalibrationError, SequenceSource};

    /// Body of `POST /api/v1/calibration/sequence` (all optional).
    #[derive(Debug, Default, serde::Deserialize, utoipa::ToSchema)]
    #[serde(deny_unknown_fields)]
    pub(super) struct StartRequest {
        /// A sequence file on the daemon's machine.
        #[schema(value_type = Option<String>)]
        file: Option<std::path::PathBuf>,
        /// The sequence itself, as TOML text.
        sequence: Option<String>,
    }

    impl From<CalibrationError> for ApiError {
        fn from(e: CalibrationError) -> Self {
            let status = match &e {
                CalibrationError::Unprocessable(_) => StatusCode::UNPROCESSABLE_ENTITY,
                CalibrationError::Conflict(_) => StatusCode::CONFLICT,
                CalibrationError::NoSession => return ApiError::not_found(e),
                CalibrationError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            };
            ApiError::new(status, e.to_string())
        }
    }

    #[utoipa::path(post, path = "/api/v1/calibration/sequence", tag = "calibration", summary = "Start a guided weight calibration",
        request_body(content = Option<StartRequest>, description = "Empty: the configured sequence file"),
        responses((status = 201, description = "The session", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn start(
        State(s): State<AppState>,
        body: axum::body::Bytes,
    ) -> Result<Response, ApiError> {
        let req: StartRequest = if body.iter().all(u8::is_ascii_whitespace) {
            StartRequest::default()
        } else {
            serde_json::from_slice(&body).map_err(|e| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("invalid request body: {e}"),
                )
            })?
        };
        let source = match (req.file, req.sequence) {
            (Some(_), Some(_)) => {
                return Err(ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "give either `file` or `sequence`, not both",
                ));
            }
            (None, Some(text)) => SequenceSource::Text(text),
            (Some(f), None) => SequenceSource::File(f),
            (None, None) => SequenceSource::Configured,
        };
        let body = Json(s.calibration.start(source).await?);
        Ok((StatusCode::CREATED, body).into_response())
    }

    #[utoipa::path(get, path = "/api/v1/calibration/sequence", tag = "calibration", summary = "The latest calibration session",
        responses((status = 200, description = "The session", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn get_session(
        State(s): State<AppState>,
    ) -> Result<Json<serde_json::Value>, ApiError> {
        Ok(Json(s.calibration.session().await?))
    }

    #[utoipa::path(post, path = "/api/v1/calibration/sequence/confirm", tag = "calibration", summary = "Confirm the prompt and take the reading",
        responses((status = 200, description = "The session after the reading", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn confirm(
        State(s): State<AppState>,
    ) -> Result<Json<serde_json::Value>, ApiError> {
        Ok(Json(s.calibration.confirm().await?))
    }

    #[utoipa::path(delete, path = "/api/v1/calibration/sequence", tag = "calibration", summary = "Cancel the session (its readings stay)",
        responses((status = 200, description = "The session, cancelled", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn cancel(
        State(s): State<AppState>,
    ) -> Result<Json<serde_json::Value>, ApiError> {
        Ok(Json(s.calibration.cancel().await?))
    }

    /// A weight on the simulated blade.
    #[derive(Debug, serde::Deserialize, utoipa::ToSchema)]
    #[serde(deny_unknown_fields)]
    pub(super) struct SimLoad {
        /// Mass, g (0–5000).
        mass_g: f64,
        /// Loading direction.
        #[schema(value_type = String, example = "normal")]
        axis: Axis,
        /// Where along the blade, −1 left flexure … +1 right.
        position: f64,
    }

    fn sim(s: &AppState) -> Result<&sim_hal::SimMachine, ApiError> {
        s.sim
            .as_ref()
            .ok_or_else(|| ApiError::not_found("simulated machine (backend is not \"sim\")"))
    }

    #[utoipa::path(put, path = "/api/v1/sim/load", tag = "sim", summary = "Put a weight on the simulated blade",
        request_body = SimLoad,
        responses((status = 200, description = "The load placed", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn sim_place(
        State(s): State<AppState>,
        body: Result<Json<SimLoad>, JsonRejection>,
    ) -> Result<Json<serde_json::Value>, ApiError> {
        let m = sim(&s)?;
        let Json(l) = body?;
        if !(l.mass_g.is_finite() && (0.0..=5000.0).contains(&l.mass_g)) {
            return Err(ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                format!("mass_g = {}: must be in 0..=5000 g", l.mass_g),
            ));
        }
        if !(l.position.is_finite() && (-1.0..=1.0).contains(&l.position)) {
            return Err(ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                format!("position = {}: must be in -1..=1", l.position),
            ));
        }
        let f = l.mass_g * 1e-3 * crate::force::G;
        let load = match l.axis {
            Axis::Normal => sim_hal::ExternalLoad {
                fx_n: 0.0,
                fz_n: -f,
                position: l.position,
            },
            Axis::Shear => sim_hal::ExternalLoad {
                fx_n: f,
                fz_n: 0.0,
                position: l.position,
            },
        };
        m.place_load(Some(load));
        Ok(Json(serde_json::to_value(load).expect("serialisable")))
    }

    #[utoipa::path(delete, path = "/api/v1/sim/load", tag = "sim", summary = "Take the weight off the simulated blade",
        responses((status = 200, description = "`{load: null}`", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn sim_clear(
        State(s): State<AppState>,
    ) -> Result<Json<serde_json::Value>, ApiError> {
        sim(&s)?.place_load(None);
        Ok(Json(json!({ "load": null })))
    }
}

/// The live stream: a WebSocket of machine status changes and the force
/// samples of the current pass.
mod stream {
    use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};

    use super::*;

    #[utoipa::path(get, path = "/api/v1/stream", tag = "runs", summary = "Live stream (WebSocket): status changes, samples, sequence progress",
        responses((status = 101, description = "Switching to the WebSocket protocol"), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn upgrade(State(s): State<AppState>, ws: WebSocketUpgrade) -> Response {
        ws.on_upgrade(move |socket| serve(socket, s))
    }

    fn samples_message(run: Option<u64>, b: &crate::acquisition::Batch) -> String {
        let samples: Vec<serde_json::Value> = b
            .rows
            .iter()
            .map(|r| {
                json!({
                    "t_s": r.t_s,
                    "x_mm": r.x_mm,
                    "fx_n": r.fx_n,
                    "fz_n": r.fz_n,
                    "position": r.position,
                })
            })
            .collect();
        json!({
            "type": "samples",
            "run": run,
            "lost_before": b.lost_before,
            "samples": samples,
        })
        .to_string()
    }

    /// Sends the current status, then every change and every batch. The
    /// status is a watch (a slow client sees the latest, skipping the
    /// ones in between); samples come through a bounded queue of the live
    /// hub (a slow client misses batches and is told how many samples).
    async fn serve(mut socket: WebSocket, s: AppState) {
        let mut status = s.device.watch();
        let mut samples = s.device.subscribe();
        let mut sequences = s.jobs.watch_sequences();
        sequences.mark_unchanged();
        let mut send_status = true;
        loop {
            if send_status {
                let st = status.borrow_and_update().clone();
                let msg = json!({ "type": "status", "status": st }).to_string();
                if socket.send(Message::Text(msg.into())).await.is_err() {
                    return;
                }
                send_status = false;
            }
            tokio::select! {
                changed = status.changed() => {
                    if changed.is_err() {
                        let _ = socket.send(Message::Close(None)).await;
                        return;
                    }
                    send_status = true;
                }
                changed = sequences.changed() => {
                    if changed.is_err() {
                        return;
                    }
                    let p = sequences.borrow_and_update().clone();
                    let msg = json!({ "type": "sequence", "sequence": p }).to_string();
                    if socket.send(Message::Text(msg.into())).await.is_err() {
                        return;
                    }
                }
                batch = samples.recv() => {
                    let Some(b) = batch else { return };
                    let run = s.device.status().current_run;
                    let text = samples_message(run, &b);
                    if socket.send(Message::Text(text.into())).await.is_err() {
                        return;
                    }
                }
                incoming = socket.recv() => {
                    match incoming {
                        None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return,
                        // Anything a client sends is ignored (pings are
                        // answered by the library).
                        Some(Ok(_)) => {}
                    }
                }
            }
        }
    }
}

impl From<crate::jobs::JobError> for ApiError {
    fn from(e: crate::jobs::JobError) -> Self {
        use crate::jobs::JobError;
        let status = match e {
            JobError::NotFound(_) | JobError::NoSequence(_) => StatusCode::NOT_FOUND,
            JobError::Conflict { .. } | JobError::SequenceConflict { .. } => StatusCode::CONFLICT,
            JobError::Store(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        Self::new(status, e.to_string())
    }
}

/// Multi-layer prints.
mod prints {
    use super::*;
    use crate::jobs::PrintRecord;

    /// Body of `POST /api/v1/prints`.
    #[derive(Debug, serde::Deserialize, utoipa::ToSchema)]
    #[serde(deny_unknown_fields)]
    pub(super) struct PrintRequest {
        /// Number of layers, 1–100000.
        layers: u32,
        /// Blade velocity, mm/s.
        velocity_mm_s: f64,
        /// Layer thickness, µm.
        layer_um: f64,
        /// Pass length, mm (the configured travel if absent).
        travel_mm: Option<f64>,
        /// Blade height, µm (the configured one if absent).
        blade_height_um: Option<f64>,
        /// Wait after each layer instead of a `continue` call, s.
        dwell_s: Option<f64>,
    }

    /// Most layers in one print.
    const MAX_LAYERS: u32 = 100_000;

    #[utoipa::path(post, path = "/api/v1/prints", tag = "prints", summary = "Queue a print",
        request_body = PrintRequest,
        responses((status = 201, description = "The print", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn create(
        State(s): State<AppState>,
        body: Result<Json<PrintRequest>, JsonRejection>,
    ) -> Result<Response, ApiError> {
        let Json(req) = body?;
        let bad = |field: &'static str, message: String| ApiError {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            message,
            field: Some(field),
        };
        if !(1..=MAX_LAYERS).contains(&req.layers) {
            return Err(bad(
                "layers",
                format!("layers = {}: must be in 1..={MAX_LAYERS}", req.layers),
            ));
        }
        if let Some(d) = req.dwell_s {
            if !(d.is_finite() && (0.0..=86_400.0).contains(&d)) {
                return Err(bad(
                    "dwell_s",
                    format!("dwell_s = {d}: must be in 0..=86400 s"),
                ));
            }
        }
        let recoat = RecoatRequest {
            velocity_mm_s: req.velocity_mm_s,
            layer_um: req.layer_um,
            travel_mm: req.travel_mm,
            blade_height_um: req.blade_height_um,
            queue: true,
        };
        let params = recoat
            .validate(&s.config, s.max_level_um)
            .map_err(|e| bad(e.field, e.to_string()))?;
        let p = s.jobs.create_print(req.layers, params, req.dwell_s)?;
        let location = format!("/api/v1/prints/{}", p.id);
        Ok((StatusCode::CREATED, [(header::LOCATION, location)], Json(p)).into_response())
    }

    fn print_id(raw: &str) -> Result<u64, ApiError> {
        raw.parse()
            .map_err(|_| ApiError::not_found(format_args!("print {raw:?}")))
    }

    #[utoipa::path(get, path = "/api/v1/prints/{id}", tag = "prints", summary = "One print",
        params(("id" = u64, Path, description = "Print id")),
        responses((status = 200, description = "The print", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn get_one(
        State(s): State<AppState>,
        Path(raw): Path<String>,
    ) -> Result<Json<PrintRecord>, ApiError> {
        Ok(Json(s.jobs.print(print_id(&raw)?)?))
    }

    #[utoipa::path(get, path = "/api/v1/prints", tag = "prints", summary = "The newest 100 prints",
        responses((status = 200, description = "`{prints}`", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn list(
        State(s): State<AppState>,
    ) -> Result<Json<serde_json::Value>, ApiError> {
        Ok(Json(json!({ "prints": s.jobs.prints(100)? })))
    }

    #[utoipa::path(post, path = "/api/v1/prints/{id}/continue", tag = "prints", summary = "The layer is exposed: start the next",
        params(("id" = u64, Path, description = "Print id")),
        responses((status = 200, description = "The print", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn continue_print(
        State(s): State<AppState>,
        Path(raw): Path<String>,
    ) -> Result<Json<PrintRecord>, ApiError> {
        let id = print_id(&raw)?;
        Ok(Json(s.jobs.continue_print(id)?))
    }

    #[utoipa::path(post, path = "/api/v1/prints/{id}/pause", tag = "prints", summary = "Pause between layers",
        params(("id" = u64, Path, description = "Print id")),
        responses((status = 200, description = "The print", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn pause(
        State(s): State<AppState>,
        Path(raw): Path<String>,
    ) -> Result<Json<PrintRecord>, ApiError> {
        let id = print_id(&raw)?;
        Ok(Json(s.jobs.pause(id)?))
    }

    #[utoipa::path(post, path = "/api/v1/prints/{id}/resume", tag = "prints", summary = "Resume a paused print",
        params(("id" = u64, Path, description = "Print id")),
        responses((status = 200, description = "The print", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn resume(
        State(s): State<AppState>,
        Path(raw): Path<String>,
    ) -> Result<Json<PrintRecord>, ApiError> {
        let id = print_id(&raw)?;
        Ok(Json(s.jobs.resume(id)?))
    }

    #[utoipa::path(post, path = "/api/v1/prints/{id}/cancel", tag = "prints", summary = "Cancel a print",
        params(("id" = u64, Path, description = "Print id")),
        responses((status = 200, description = "The print", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn cancel(
        State(s): State<AppState>,
        Path(raw): Path<String>,
    ) -> Result<Json<PrintRecord>, ApiError> {
        let id = print_id(&raw)?;
        Ok(Json(s.jobs.cancel(id).await?))
    }
}

/// Scripted sequences.
mod sequences {
    use super::*;
    use crate::sequence::{Plan, Progress};

    /// JSON body of `POST /api/v1/sequences` (a TOML body is the file itself).
    #[derive(Debug, serde::Deserialize, utoipa::ToSchema)]
    #[schema(as = SequenceStartRequest)]
    #[serde(deny_unknown_fields)]
    pub(super) struct StartRequest {
        /// A sequence file on the daemon's machine.
        #[schema(value_type = Option<String>)]
        file: Option<std::path::PathBuf>,
        /// The sequence itself, as TOML text.
        sequence: Option<String>,
    }

    #[utoipa::path(post, path = "/api/v1/sequences", tag = "sequences", summary = "Queue a sequence file",
        request_body(content(
            (String = "application/toml"),
            (StartRequest = "application/json")
        ), description = "The sequence file (TOML), or JSON naming a file or carrying the text"),
        responses((status = 202, description = "The queued sequence's progress", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn start(
        State(s): State<AppState>,
        headers: axum::http::HeaderMap,
        body: axum::body::Bytes,
    ) -> Result<Response, ApiError> {
        let unprocessable = |m: String| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, m);
        let content_type = headers
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_ascii_lowercase();
        let plan = if content_type.starts_with("application/json") {
            let req: StartRequest = serde_json::from_slice(&body).map_err(|e| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("invalid request body: {e}"),
                )
            })?;
            match (req.file, req.sequence) {
                (Some(f), None) => {
                    Plan::load(&f, &s.config, s.max_level_um).map_err(unprocessable)?
                }
                (None, Some(text)) => Plan::parse(&text, &s.config, s.max_level_um)
                    .map_err(|e| unprocessable(format!("sequence: {e}")))?,
                _ => {
                    return Err(unprocessable(
                        "give exactly one of `file` (a path on the daemon's machine) or `sequence` (the TOML text)".into(),
                    ));
                }
            }
        } else if content_type.starts_with("application/toml")
            || content_type.starts_with("text/plain")
            || content_type.is_empty()
        {
            let text = std::str::from_utf8(&body).map_err(|e| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("the sequence is not UTF-8 text: {e}"),
                )
            })?;
            Plan::parse(text, &s.config, s.max_level_um)
                .map_err(|e| unprocessable(format!("sequence: {e}")))?
        } else {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                format!(
                    "content type {content_type:?}: send the sequence file as application/toml (or text/plain), or JSON {{\"file\"|\"sequence\": …}}"
                ),
            ));
        };
        let p = s.jobs.enqueue_sequence(plan)?;
        let location = format!("/api/v1/sequences/{}", p.id);
        Ok((
            StatusCode::ACCEPTED,
            [(header::LOCATION, location)],
            Json(p),
        )
            .into_response())
    }

    fn sequence_id(raw: &str) -> Result<u64, ApiError> {
        raw.parse()
            .map_err(|_| ApiError::not_found(format_args!("sequence {raw:?}")))
    }

    #[utoipa::path(get, path = "/api/v1/sequences/{id}", tag = "sequences", summary = "A sequence's progress",
        params(("id" = u64, Path, description = "Sequence (run) id")),
        responses((status = 200, description = "Its progress and step log", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn get_one(
        State(s): State<AppState>,
        Path(raw): Path<String>,
    ) -> Result<Json<Progress>, ApiError> {
        Ok(Json(s.jobs.sequence(sequence_id(&raw)?)?))
    }

    #[utoipa::path(post, path = "/api/v1/sequences/{id}/confirm", tag = "sequences", summary = "Confirm the prompt the sequence waits at",
        params(("id" = u64, Path, description = "Sequence (run) id")),
        responses((status = 200, description = "Its progress", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn confirm(
        State(s): State<AppState>,
        Path(raw): Path<String>,
    ) -> Result<Json<Progress>, ApiError> {
        let id = sequence_id(&raw)?;
        Ok(Json(s.jobs.confirm_sequence(id)?))
    }

    #[utoipa::path(post, path = "/api/v1/sequences/{id}/cancel", tag = "sequences", summary = "Cancel a queued or running sequence",
        params(("id" = u64, Path, description = "Sequence (run) id")),
        responses((status = 200, description = "Its progress", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
    pub(super) async fn cancel(
        State(s): State<AppState>,
        Path(raw): Path<String>,
    ) -> Result<Json<Progress>, ApiError> {
        let id = sequence_id(&raw)?;
        Ok(Json(s.jobs.cancel_sequence(id).await?))
    }
}
