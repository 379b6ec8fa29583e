//! The run history: listings with cursors, one run, its trace.

use super::*;
use crate::runs::StoreError;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// The routes of this resource, each with its OpenAPI description.
pub(super) fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(get_recoat))
        .routes(routes!(get_recoat_trace))
        .routes(routes!(list_runs))
        .routes(routes!(get_run))
        .routes(routes!(get_trace))
        .routes(routes!(get_trace_sidecar))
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
    responses((status = 200, description = "`{runs, damaged, next_cursor}`: `damaged` lists the page's runs whose stored record cannot be read (`id`, `kind`, `state`, `created_at`, `error`)", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn list_runs(
    State(s): State<AppState>,
    q: Result<axum::extract::Query<RunsQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let q = q
        .map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, e.body_text()))?
        .0;
    let bad = ApiError::invalid;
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
    let page = s.runs.page(&query).map_err(store_error)?;
    // The cursor counts rows, damaged ones too, so paging walks past them.
    let next_cursor = (page.rows == limit)
        .then(|| page.last_id.map(|id| id.to_string()))
        .flatten();
    Ok(Json(json!({
        "runs": page.runs,
        "damaged": page.damaged,
        "next_cursor": next_cursor,
    })))
}

/// A store failure as a 500 that names what failed in the database but
/// not where the database lives.
fn store_error(e: StoreError) -> ApiError {
    let message = match e {
        StoreError::Corrupt { id, message, .. } => {
            format!("run {id} is damaged in the run database: {message}")
        }
        StoreError::Db { source, .. } => format!("run database: {source}"),
        StoreError::Io { source, .. } => format!("run store: {source}"),
        other => other.to_string(),
    };
    ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, message)
}

fn run_id(raw: &str) -> Result<u64, ApiError> {
    raw.parse()
        .map_err(|_| ApiError::not_found(format_args!("recoat {raw:?}")))
}

#[utoipa::path(get, path = "/api/v1/recoats/{id}", tag = "runs", summary = "One recoat run",
    params(("id" = u64, Path, description = "Run id")),
    responses((status = 200, description = "The run record", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody), (status = 500, description = "The run exists but its stored record is damaged; the message says what is wrong", body = ErrorBody)))]
async fn get_recoat(state: State<AppState>, id: Path<String>) -> Result<Json<RunRecord>, ApiError> {
    run_record(state, id).await
}

#[utoipa::path(get, path = "/api/v1/runs/{id}", tag = "runs", summary = "One run of any kind",
    params(("id" = u64, Path, description = "Run id")),
    responses((status = 200, description = "The run record", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody), (status = 500, description = "The run exists but its stored record is damaged; the message says what is wrong", body = ErrorBody)))]
async fn get_run(state: State<AppState>, id: Path<String>) -> Result<Json<RunRecord>, ApiError> {
    run_record(state, id).await
}

async fn run_record(
    State(s): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<RunRecord>, ApiError> {
    let id = run_id(&raw)?;
    s.runs
        .lookup(id)
        .map_err(store_error)?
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

#[utoipa::path(get, path = "/api/v1/runs/{id}/trace.json", tag = "runs", summary = "A trace's sidecar: its columns, calibration, rates and tare",
    params(("id" = u64, Path, description = "Run id")),
    responses((status = 200, description = "The run's trace.json: `columns`, `run_id`, `calibration_id`, `positioner_model_id`, `sample_rate_hz`, `decimation`, `tare_uv`, `t0_device_s`, `raw_file`", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
async fn get_trace_sidecar(
    State(s): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Response, ApiError> {
    let (id, bytes) = run_file(&s, &raw, "trace.json", "run", "trace sidecar").await?;
    // Served as stored, after checking that it is JSON: the recorder writes
    // it whole (atomically) when recording starts.
    if serde_json::from_slice::<serde_json::Value>(&bytes).is_err() {
        return Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("the trace sidecar of run {id} is not JSON"),
        ));
    }
    Ok(([(header::CONTENT_TYPE, "application/json")], bytes).into_response())
}

async fn trace_csv(
    State(s): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Response, ApiError> {
    let (_, bytes) = run_file(&s, &raw, "trace.csv", "recoat", "trace").await?;
    Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], bytes).into_response())
}

/// Reads `file` of the run whose id is `raw`: 404 for no such run (named
/// `noun {id}`) or no such file yet (recording has not started), 500 for
/// any other read error, naming `what` but not where it lives. A run whose
/// record is damaged still has its files.
async fn run_file(
    s: &AppState,
    raw: &str,
    file: &str,
    noun: &str,
    what: &str,
) -> Result<(u64, Vec<u8>), ApiError> {
    let id = run_id(raw)?;
    if !s.runs.exists(id).map_err(store_error)? {
        return Err(ApiError::not_found(format_args!("{noun} {id}")));
    }
    match tokio::fs::read(s.runs.run_dir(id).join(file)).await {
        Ok(bytes) => Ok((id, bytes)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(ApiError::not_found(
            format_args!("{what} of {noun} {id} (recording has not started)"),
        )),
        Err(e) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("cannot read the {what} of {noun} {id}: {e}"),
        )),
    }
}
