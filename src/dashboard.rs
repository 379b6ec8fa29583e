//! The operator dashboard: one page served at `/`, its script and style
//! compiled into the binary (the lab network may be offline, so nothing
//! comes from elsewhere). The page talks to the same REST API and live
//! stream as every other client; see docs/dashboard.md.

use axum::Router;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;

const INDEX: &str = include_str!("dashboard/index.html");
const SCRIPT: &str = include_str!("dashboard/app.js");
const STYLE: &str = include_str!("dashboard/style.css");

/// A static asset with its type; the binary is the version, so a browser
/// revalidates rather than keeping a stale page after an upgrade.
fn asset(content_type: &'static str, body: &'static str) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        body,
    )
}

/// What the page needs to know before its first API call (public, like
/// the page itself: it holds no machine data).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct PageConfig {
    /// Whether the API asks for a token (the page then asks for one first).
    pub auth: bool,
    /// Whether the machine is simulated (the page then offers to place the
    /// calibration weights on the simulated blade).
    pub simulated: bool,
}

/// The dashboard's routes: `/`, `/dashboard/app.js`, `/dashboard/style.css`
/// and `/dashboard/config.json`.
pub fn routes<S: Clone + Send + Sync + 'static>(page: PageConfig) -> Router<S> {
    Router::new()
        .route(
            "/dashboard/config.json",
            get(move || async move {
                (
                    [(header::CACHE_CONTROL, "no-cache")],
                    axum::Json(page),
                )
            }),
        )
        .route(
            "/",
            get(|| async {
                (
                    [(
                        header::CONTENT_SECURITY_POLICY,
                        "default-src 'self'; img-src 'self' blob: data:; connect-src 'self' ws: wss:; style-src 'self'; script-src 'self'",
                    )],
                    asset("text/html; charset=utf-8", INDEX),
                )
            }),
        )
        .route(
            "/dashboard/app.js",
            get(|| async { asset("text/javascript; charset=utf-8", SCRIPT) }),
        )
        .route(
            "/dashboard/style.css",
            get(|| async { asset("text/css; charset=utf-8", STYLE) }),
        )
}
