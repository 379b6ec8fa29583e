//! The REST API: the shared state, one router per resource (each in its
//! own file, with its handlers and OpenAPI descriptions) merged in
//! [`app`], and the one error type every handler returns.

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

mod calibration;
mod discrepancy;
mod error;
pub(crate) mod guard;
mod machine;
mod prints;
mod runs;
mod sequences;
pub(crate) mod server;
mod stream;

pub use discrepancy::DiscrepancyRequest;
pub use error::{ApiError, ErrorBody};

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
    /// The progress of the latest discrepancy run started over the API
    /// (null before the first), sent on the live stream.
    pub discrepancy: Arc<tokio::sync::watch::Sender<serde_json::Value>>,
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

/// Every route with its OpenAPI description. Routes are only ever added
/// through `routes!` in the resources' `routes()`, so the document cannot
/// miss one.
fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa::OpenApi as _;
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::with_openapi(ApiDoc::openapi())
        .merge(machine::routes())
        .merge(runs::routes())
        .merge(stream::routes())
        .merge(prints::routes())
        .merge(sequences::routes())
        .merge(calibration::routes())
        .merge(discrepancy::routes())
        .routes(routes!(openapi_json))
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

/// The whole API, and the dashboard at `/`. `state.config.daemon.port`
/// must be the bound port (the `Host` rule checks it). Layers, outermost
/// first: every error as JSON, the browser rules (`guard`), the tokens.
pub fn app(state: AppState) -> Router {
    let (router, _) = routes().split_for_parts();
    let guard = Arc::new(guard::Guard::from_config(&state.config.daemon));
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
        .layer(axum::middleware::from_fn_with_state(guard, guard::check))
        .layer(axum::middleware::from_fn(error::json_errors))
        .with_state(state)
}
