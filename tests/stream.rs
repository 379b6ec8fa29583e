//! The live WebSocket stream of a real daemon: status changes and the
//! force samples of a pass, with exact accounting of anything skipped.

mod common;

use std::time::{Duration, Instant};

use common::{Daemon, Trace};
use serde_json::{Value, json};
use tungstenite::Message;

fn connect(
    d: &Daemon,
) -> tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>> {
    let url = d.url("/api/v1/stream").replace("http://", "ws://");
    let (ws, _) = tungstenite::connect(url).expect("websocket");
    ws
}

fn next_json(
    ws: &mut tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>,
) -> Value {
    loop {
        match ws.read().expect("stream open") {
            Message::Text(t) => return serde_json::from_str(&t).unwrap(),
            Message::Ping(_) | Message::Pong(_) => {}
            other => panic!("unexpected {other:?}"),
        }
    }
}

#[test]
fn a_subscriber_sees_the_states_and_every_sample_of_the_pass() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(dir.path(), 5.0);
    let mut ws = connect(&d);
    // A second subscriber that never reads must not slow anything down.
    let _stalled = connect(&d);
    let first = next_json(&mut ws);
    assert_eq!(first["type"], "status");
    assert_eq!(first["status"]["state"], "idle");

    let r = d.post_json(
        "/api/v1/recoats",
        &json!({"velocity_mm_s": 100, "layer_um": 50}),
    );
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();

    let mut phases = Vec::new();
    let (mut received, mut skipped) = (0u64, 0u64);
    let mut last_t = f64::NEG_INFINITY;
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        assert!(Instant::now() < deadline, "the run did not end");
        let m = next_json(&mut ws);
        match m["type"].as_str().unwrap() {
            "status" => {
                let p = m["status"]["phase"].clone();
                if !p.is_null() && phases.last() != Some(&p) {
                    phases.push(p);
                }
                if m["status"]["state"] == "idle" && !phases.is_empty() {
                    break;
                }
            }
            "samples" => {
                assert_eq!(m["run"], id);
                skipped += m["lost_before"].as_u64().unwrap();
                for s in m["samples"].as_array().unwrap() {
                    let t = s["t_s"].as_f64().unwrap();
                    assert!(t > last_t, "samples in order");
                    last_t = t;
                    for k in ["x_mm", "fx_n", "fz_n"] {
                        assert!(s[k].is_number(), "{s}");
                    }
                    received += 1;
                }
            }
            other => panic!("unknown message type {other}"),
        }
    }
    let phases: Vec<&str> = phases.iter().map(|p| p.as_str().unwrap()).collect();
    assert_eq!(
        phases,
        ["homing", "preparing", "taring", "pass", "returning"]
    );

    let run = d.get_json(&format!("/api/v1/recoats/{id}"));
    assert_eq!(run["state"], "completed", "{run}");
    let trace = Trace::parse(
        &d.get(&format!("/api/v1/recoats/{id}/trace"))
            .text()
            .unwrap(),
    );
    // Every row of the trace reached this subscriber or was counted as
    // skipped; the recorder lost nothing.
    assert_eq!(received + skipped, trace.rows.len() as u64);
    assert!(
        received > trace.rows.len() as u64 / 2,
        "{received} of {}",
        trace.rows.len()
    );
    assert_eq!(run["recording"]["recorder_lost_samples"], 0);
}
