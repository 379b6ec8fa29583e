//! The REST API of a real daemon process: bad input changes nothing,
//! conflicts and unknown ids, and the stop endpoint.

mod common;

use std::time::Duration;

use common::{Daemon, Trace};
use serde_json::{Value, json};

fn assert_error(r: reqwest::blocking::Response, status: u16, mention: &str) {
    assert_eq!(r.status().as_u16(), status);
    let body: Value = r.json().expect("JSON error body");
    let msg = body["error"].as_str().expect("error message");
    assert!(msg.contains(mention), "{msg:?} should mention {mention:?}");
}

#[test]
fn bad_recoat_requests_are_refused_and_nothing_moves() {
    bad_requests_change_nothing("model");
}

#[test]
fn bad_recoat_requests_are_refused_and_nothing_moves_through_the_tinyg_emulator() {
    bad_requests_change_nothing("emulator");
}

fn bad_requests_change_nothing(stepper: &str) {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_stepper(dir.path(), 20.0, stepper);
    let before = d.wait_status(Duration::from_secs(5), |s| !s["stepper"].is_null());
    let x0 = before["stepper"]["position_mm"].as_f64().unwrap();
    assert_eq!(before["stepper"]["homed"], false);

    let p = "/api/v1/recoats";
    for (body, field) in [
        (json!({"velocity_mm_s": 0, "layer_um": 50}), "velocity_mm_s"),
        (
            json!({"velocity_mm_s": 151, "layer_um": 50}),
            "velocity_mm_s",
        ),
        (
            json!({"velocity_mm_s": -10, "layer_um": 50}),
            "velocity_mm_s",
        ),
        (json!({"velocity_mm_s": 100, "layer_um": -5}), "layer_um"),
        (json!({"velocity_mm_s": 100, "layer_um": 500}), "layer_um"),
        (
            json!({"velocity_mm_s": 100, "layer_um": 50, "travel_mm": 400}),
            "travel_mm",
        ),
        (
            json!({"velocity_mm_s": 100, "layer_um": 50, "blade_height_um": 100}),
            "blade_height_um",
        ),
    ] {
        let r = d.post_json(p, &body);
        assert_eq!(r.status().as_u16(), 422, "{body}");
        let e: Value = r.json().unwrap();
        assert_eq!(e["field"], field, "{e}");
        assert!(e["error"].as_str().unwrap().contains("must be"), "{e}");
    }
    assert_error(
        d.post_raw(p, "application/json", "{\"velocity_mm_s\": 100,"),
        400,
        "invalid request body",
    );
    assert_error(
        d.post_json(
            p,
            &json!({"velocity_mm_s": 100, "layer_um": 50, "speed": 3}),
        ),
        422,
        "unknown field `speed`",
    );
    assert_error(
        d.post_json(p, &json!({"velocity_mm_s": 100})),
        422,
        "layer_um",
    );
    assert_error(
        d.post_json(p, &json!({"velocity_mm_s": "fast", "layer_um": 50})),
        422,
        "velocity_mm_s",
    );
    assert_error(d.post_raw(p, "text/plain", "{}"), 415, "Content-Type");

    // No run was created and the axis never moved (it was not even homed).
    assert_error(d.get("/api/v1/recoats/1"), 404, "not found");
    std::thread::sleep(Duration::from_millis(300));
    let after = d.status();
    assert_eq!(after["stepper"]["position_mm"].as_f64().unwrap(), x0);
    assert_eq!(after["stepper"]["homed"], false);
    assert_eq!(after["state"], "idle");
    assert_eq!(after["piezo"]["left_v"], 0.0);
}

#[test]
fn unknown_ids_and_paths_are_404() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(dir.path(), 20.0);
    assert_error(d.get("/api/v1/recoats/999"), 404, "recoat 999 not found");
    assert_error(d.get("/api/v1/recoats/999/trace"), 404, "not found");
    assert_error(
        d.get("/api/v1/runs/999/trace.json"),
        404,
        "run 999 not found",
    );
    assert_error(d.get("/api/v1/recoats/abc"), 404, "not found");
    assert_error(d.get("/api/v2/nothing"), 404, "no such endpoint");
}

#[test]
fn a_second_recoat_conflicts_and_stop_aborts_into_the_safe_state() {
    conflict_and_stop("model");
}

#[test]
fn a_second_recoat_conflicts_and_stop_aborts_into_the_safe_state_through_the_tinyg_emulator() {
    conflict_and_stop("emulator");
}

fn conflict_and_stop(stepper: &str) {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_stepper(dir.path(), 5.0, stepper);
    let r = d.post_json(
        "/api/v1/recoats",
        &json!({"velocity_mm_s": 10, "layer_um": 80}),
    );
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();

    d.wait_status(Duration::from_secs(20), |s| s["phase"] == "pass");
    assert_error(
        d.post_json(
            "/api/v1/recoats",
            &json!({"velocity_mm_s": 50, "layer_um": 50}),
        ),
        409,
        &format!("run {id} is in progress"),
    );
    // Let the blade get well into the powder, then stop.
    d.wait_status(Duration::from_secs(30), |s| {
        s["stepper"]["position_mm"].as_f64().unwrap() > 60.0
    });
    let r = d.post_json("/api/v1/stop", &json!({}));
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<Value>().unwrap()["aborted_run"], id);

    // Safe state: blade up, axis stopped and staying where it stopped.
    let run = d.get_json(&format!("/api/v1/recoats/{id}"));
    assert_eq!(run["state"], "aborted", "{run}");
    assert!(run["message"].as_str().unwrap().contains("operator"));
    let s1 = d.wait_status(Duration::from_secs(5), |s| s["state"] == "idle");
    assert_eq!(s1["piezo"]["left_v"], 0.0);
    assert_eq!(s1["piezo"]["right_v"], 0.0);
    std::thread::sleep(Duration::from_millis(400));
    let s2 = d.status();
    let (x1, x2) = (
        s1["stepper"]["position_mm"].as_f64().unwrap(),
        s2["stepper"]["position_mm"].as_f64().unwrap(),
    );
    assert!(x1 > 60.0 && x1 < 310.0, "{s1}");
    assert_eq!(x1, x2, "the axis is held where it stopped");

    // The trace up to the stop is kept.
    let csv = d
        .get(&format!("/api/v1/recoats/{id}/trace"))
        .text()
        .unwrap();
    let trace = Trace::parse(&csv);
    assert!(trace.rows.len() > 100);
    assert!(trace.rows.last().unwrap()[1] > 59.0);
    // Its sidecar is served as stored, naming the trace's columns.
    let sidecar = d.get_json(&format!("/api/v1/runs/{id}/trace.json"));
    let stored: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join(format!("runs/{id}/trace.json"))).unwrap(),
    )
    .unwrap();
    assert_eq!(sidecar, stored);
    assert_eq!(sidecar["run_id"], id);
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    assert_eq!(sidecar["columns"], json!(header));

    // The machine accepts a new recoat after a stop.
    let r = d.post_json(
        "/api/v1/recoats",
        &json!({"velocity_mm_s": 150, "layer_um": 50, "travel_mm": 20}),
    );
    assert_eq!(r.status(), 202);
    let id2 = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    assert_eq!(id2, id + 1);
    let run = d.wait_run(id2, Duration::from_secs(30), |r| {
        r["state"] != "queued" && r["state"] != "running"
    });
    assert_eq!(run["state"], "completed", "{run}");
}
