//! Multi-layer prints.

use super::*;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// The routes of this resource, each with its OpenAPI description.
pub(super) fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list, create))
        .routes(routes!(get_one))
        .routes(routes!(layers))
        .routes(routes!(continue_print))
        .routes(routes!(pause))
        .routes(routes!(resume))
        .routes(routes!(cancel))
}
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
    /// The layer monitor for this print: any of the `[monitor]` settings
    /// (docs/monitor.md), `policy` among them, over the configured ones;
    /// `{"enabled": false}` turns it off.
    #[schema(value_type = Option<Object>)]
    monitor: Option<serde_json::Value>,
    /// Simulated machine only: the defects it makes in this print's layers
    /// (docs/monitor.md: `dose_factor`, `parts`, `debris`, `debris_rate`,
    /// `hopping`, `drag_drift`).
    #[schema(value_type = Option<Object>)]
    sim: Option<serde_json::Value>,
}

/// The configured monitor settings with a request's overrides on top (one
/// level deep, and inside `policy`).
fn monitor_settings(
    base: &crate::monitor::MonitorSettings,
    overrides: Option<serde_json::Value>,
) -> Result<crate::monitor::MonitorSettings, ApiError> {
    let bad = ApiError::invalid;
    let Some(over) = overrides else {
        return Ok(base.clone());
    };
    let serde_json::Value::Object(over) = over else {
        return Err(bad(
            "monitor",
            "monitor: must be an object of settings".into(),
        ));
    };
    let mut merged = serde_json::to_value(base).expect("settings serialise");
    for (k, v) in over {
        match (k.as_str(), v) {
            ("policy", serde_json::Value::Object(p)) => {
                for (pk, pv) in p {
                    merged["policy"][pk] = pv;
                }
            }
            (_, v) => merged[k] = v,
        }
    }
    let settings: crate::monitor::MonitorSettings =
        serde_json::from_value(merged).map_err(|e| bad("monitor", format!("monitor: {e}")))?;
    settings
        .validate()
        .map_err(|(_, why)| bad("monitor", why))?;
    Ok(settings)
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
    let bad = ApiError::invalid;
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
    let monitor = monitor_settings(&s.config.monitor, req.monitor)?;
    let sim = match (req.sim, &s.sim) {
        (None, _) => None,
        (Some(_), None) => {
            return Err(bad(
                "sim",
                "sim: only the simulated machine makes defects; this daemon drives the hardware"
                    .into(),
            ));
        }
        (Some(v), Some(m)) => {
            let d: sim_hal::defects::PrintDefects =
                serde_json::from_value(v).map_err(|e| bad("sim", format!("sim: {e}")))?;
            d.validate(&m.params().powder)
                .map_err(|e| bad("sim", e.to_string()))?;
            Some(d)
        }
    };
    s.runs.check_space()?;
    let p = s
        .jobs
        .create_print(req.layers, params, req.dwell_s, Some(monitor), sim)?;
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

/// Query of `GET /api/v1/prints/{id}/layers`.
#[derive(Debug, serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub(super) struct LayersQuery {
    /// First layer listed (0).
    from: Option<String>,
    /// Layers per page, 1–1000 (1000).
    limit: Option<String>,
}

/// Most layers listed per page.
const MAX_LAYER_PAGE: u32 = 1000;

#[utoipa::path(get, path = "/api/v1/prints/{id}/layers", tag = "prints", summary = "A print's layers with the layer monitor's verdicts",
    params(("id" = u64, Path, description = "Print id"), LayersQuery),
    responses((status = 200, description = "`{print_id, layers: [{layer, run, state, verdict, monitor}], next_from}`: `next_from` is the next page's `from`, null after the last", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
pub(super) async fn layers(
    State(s): State<AppState>,
    Path(raw): Path<String>,
    q: Result<axum::extract::Query<LayersQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let id = print_id(&raw)?;
    let q = q
        .map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, e.body_text()))?
        .0;
    let number = |field: &'static str,
                  v: Option<&str>,
                  default: u32,
                  range: std::ops::RangeInclusive<u32>| {
        match v.filter(|v| !v.is_empty()) {
            None => Ok(default),
            Some(v) => v
                .parse::<u32>()
                .ok()
                .filter(|n| range.contains(n))
                .ok_or_else(|| {
                    ApiError::invalid(
                        field,
                        format!(
                            "{field} = {v:?}: must be an integer in {}..={}",
                            range.start(),
                            range.end()
                        ),
                    )
                }),
        }
    };
    let from = number("from", q.from.as_deref(), 0, 0..=u32::MAX)?;
    let limit = number(
        "limit",
        q.limit.as_deref(),
        MAX_LAYER_PAGE,
        1..=MAX_LAYER_PAGE,
    )?;
    let jobs = s.jobs.clone();
    let (layers, next) = tokio::task::spawn_blocking(move || jobs.print_layers(id, from, limit))
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("layers: {e}")))??;
    Ok(Json(
        json!({ "print_id": id, "layers": layers, "next_from": next }),
    ))
}

#[utoipa::path(get, path = "/api/v1/prints", tag = "prints", summary = "The newest 100 prints",
    responses((status = 200, description = "`{prints}`", body = serde_json::Value), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
pub(super) async fn list(State(s): State<AppState>) -> Result<Json<serde_json::Value>, ApiError> {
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
