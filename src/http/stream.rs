//! The live stream: a WebSocket of machine status changes and the force
//! samples of the current pass.

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};

use super::*;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// The routes of this resource, each with its OpenAPI description.
pub(super) fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(upgrade))
}

#[utoipa::path(get, path = "/api/v1/stream", tag = "runs", summary = "Live stream (WebSocket): status changes, samples, sequence progress, judged print layers, discrepancy progress",
    responses((status = 101, description = "Switching to the WebSocket protocol"), (status = 4XX, description = "Refused; the message says why", body = ErrorBody)))]
pub(super) async fn upgrade(State(s): State<AppState>, ws: WebSocketUpgrade) -> Response {
    let Ok(permit) = STREAMS.try_acquire() else {
        return ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("{MAX_STREAMS} live streams are open already; close one first"),
        )
        .into_response();
    };
    // The server reads nothing from a client but pings and close frames:
    // anything bigger than INBOUND_MAX ends that connection (the read
    // fails with a capacity error and the stream ends), instead of
    // tungstenite's default of buffering up to 64 MiB.
    ws.max_message_size(INBOUND_MAX)
        .max_frame_size(INBOUND_MAX)
        .on_upgrade(move |socket| async move {
            serve(socket, s).await;
            drop(permit);
        })
}

/// Largest inbound WebSocket message and frame, bytes.
const INBOUND_MAX: usize = 64 * 1024;

/// Most live streams at once: an upgraded connection leaves the server's
/// connection count, so streams have their own cap.
const MAX_STREAMS: usize = 64;

static STREAMS: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(MAX_STREAMS);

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
    let mut layers = s.jobs.subscribe_layers();
    let mut discrepancy = s.discrepancy.subscribe();
    discrepancy.mark_unchanged();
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
            changed = discrepancy.changed() => {
                if changed.is_err() {
                    return;
                }
                let p = discrepancy.borrow_and_update().clone();
                let msg = json!({ "type": "discrepancy", "progress": p }).to_string();
                if socket.send(Message::Text(msg.into())).await.is_err() {
                    return;
                }
            }
            layer = layers.recv() => {
                use tokio::sync::broadcast::error::RecvError;
                let msg = match layer {
                    Ok(m) => json!({
                        "type": "layer",
                        "print_id": m.print_id,
                        "run": m.run,
                        "revised": m.revised,
                        "report": m.report,
                    }),
                    // A client too slow for the layers is told how many it
                    // missed (they are in GET /api/v1/prints/{id}/layers).
                    Err(RecvError::Lagged(n)) => json!({ "type": "layers_missed", "missed": n }),
                    Err(RecvError::Closed) => return,
                };
                if socket.send(Message::Text(msg.to_string().into())).await.is_err() {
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
