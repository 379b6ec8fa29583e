//! Prints and the job queue through the REST API of a real daemon on the
//! simulated machine: layers with `continue`, pause/resume/cancel, queued
//! recoats in order, and the operator's stop over a queue.

mod common;

use std::time::Duration;

use common::{Daemon, Trace};
use serde_json::{Value, json};

fn wait_print(d: &Daemon, id: u64, what: &str, cond: impl Fn(&Value) -> bool) -> Value {
    common::wait_print(d, id, what, 60, cond)
}

fn post(d: &Daemon, path: &str) -> reqwest::blocking::Response {
    d.post_json(path, &json!({}))
}

#[test]
fn a_five_layer_print_records_five_traces_linked_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_with(
        &common::analytic_config(dir.path()),
        dir.path(),
        5.0,
        "model",
    );
    let r = d.post_json(
        "/api/v1/prints",
        &json!({"layers": 5, "velocity_mm_s": 150, "layer_um": 40}),
    );
    assert_eq!(r.status(), 201);
    assert_eq!(r.headers()["location"], "/api/v1/prints/1");
    let p: Value = r.json().unwrap();
    let id = p["id"].as_u64().unwrap();
    for layer in 0..5u64 {
        let p = wait_print(&d, id, "layer done", |p| {
            p["next_layer"] == layer + 1 && p["state"] != "recoating"
        });
        if layer < 4 {
            assert_eq!(p["state"], "waiting", "{p}");
            // Between layers nothing else may take the machine, and the
            // machine is at rest with the blade up.
            let r = d.post_json(
                "/api/v1/recoats",
                &json!({"velocity_mm_s": 100, "layer_um": 50}),
            );
            assert_eq!(r.status(), 409);
            assert!(r.text().unwrap().contains("print 1 is waiting"));
            let s = d.status();
            assert_eq!(s["state"], "idle");
            assert_eq!(s["piezo"]["left_v"], 0.0);
            let r = post(&d, &format!("/api/v1/prints/{id}/continue"));
            assert_eq!(r.status(), 200, "{}", r.text().unwrap());
        } else {
            assert_eq!(p["state"], "completed", "{p}");
        }
    }
    let p = d.get_json(&format!("/api/v1/prints/{id}"));
    let runs: Vec<u64> = p["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(runs.len(), 5);
    for (layer, run) in runs.iter().enumerate() {
        let rec = d.get_json(&format!("/api/v1/runs/{run}"));
        assert_eq!(rec["kind"], "print_layer");
        assert_eq!(rec["print_id"], id);
        assert_eq!(rec["layer"], layer as u64);
        assert_eq!(rec["state"], "completed");
        assert_eq!(rec["params"]["layer_um"], 40.0);
        let trace = Trace::parse(&d.get(&format!("/api/v1/runs/{run}/trace")).text().unwrap());
        assert!(trace.rows.len() > 1000);
    }
    let listed = d.get_json("/api/v1/runs?kind=print_layer");
    assert_eq!(listed["runs"].as_array().unwrap().len(), 5);
    // A finished print refuses state changes, naming its state.
    let r = post(&d, &format!("/api/v1/prints/{id}/continue"));
    assert_eq!(r.status(), 409);
    assert!(r.text().unwrap().contains("is completed"));
    assert_eq!(post(&d, "/api/v1/prints/99/pause").status(), 404);
}

#[test]
fn pause_holds_the_machine_at_rest_resume_rearms_the_dwell_and_cancel_stops_a_layer() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_with(
        &common::analytic_config(dir.path()),
        dir.path(),
        5.0,
        "model",
    );
    let r = d.post_json(
        "/api/v1/prints",
        &json!({"layers": 4, "velocity_mm_s": 150, "layer_um": 40, "dwell_s": 0.3}),
    );
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    wait_print(&d, id, "recoating", |p| p["state"] == "recoating");
    // Pause during a layer takes effect after it.
    let p: Value = post(&d, &format!("/api/v1/prints/{id}/pause"))
        .json()
        .unwrap();
    assert_eq!(
        (p["state"].as_str(), p["pause_requested"].as_bool()),
        (Some("recoating"), Some(true))
    );
    let p = wait_print(&d, id, "paused", |p| p["state"] == "paused");
    assert_eq!(p["next_layer"], 1);
    // Paused: no dwell fires, the machine stays at rest with the blade up.
    std::thread::sleep(Duration::from_millis(800));
    let p = d.get_json(&format!("/api/v1/prints/{id}"));
    assert_eq!(
        (p["state"].as_str(), p["next_layer"].as_u64()),
        (Some("paused"), Some(1))
    );
    let s = d.status();
    assert_eq!(s["state"], "idle");
    assert_eq!(s["piezo"]["left_v"], 0.0);
    assert_eq!(s["piezo"]["right_v"], 0.0);
    assert_eq!(
        post(&d, &format!("/api/v1/prints/{id}/continue")).status(),
        409
    );
    // Resume: waiting again, and the dwell (0.3 s) starts the next layer.
    let p: Value = post(&d, &format!("/api/v1/prints/{id}/resume"))
        .json()
        .unwrap();
    assert_eq!(p["state"], "waiting");
    let p = wait_print(&d, id, "layer 1", |p| p["state"] == "recoating");
    assert_eq!(p["runs"].as_array().unwrap().len(), 2);
    // Cancel during the layer: it is stopped, the print is cancelled.
    d.wait_status(Duration::from_secs(20), |s| s["phase"] == "pass");
    let r = post(&d, &format!("/api/v1/prints/{id}/cancel"));
    assert_eq!(r.status(), 200);
    let p = wait_print(&d, id, "cancelled", |p| p["state"] == "cancelled");
    let layer_run = p["runs"][1].as_u64().unwrap();
    let rec = d.get_json(&format!("/api/v1/runs/{layer_run}"));
    assert_eq!(rec["state"], "aborted");
    assert!(
        d.get(&format!("/api/v1/runs/{layer_run}/trace"))
            .status()
            .is_success()
    );
    let s = d.status();
    assert_eq!(s["piezo"]["left_v"], 0.0);
    assert_eq!(
        post(&d, &format!("/api/v1/prints/{id}/resume")).status(),
        409
    );
}

#[test]
fn queued_recoats_run_in_order_and_stop_clears_the_queue() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_with(
        &common::analytic_config(dir.path()),
        dir.path(),
        5.0,
        "model",
    );
    let queue = |v: u32| {
        let r = d.post_json(
            "/api/v1/recoats",
            &json!({"velocity_mm_s": v, "layer_um": 50, "travel_mm": 100, "queue": true}),
        );
        assert_eq!(r.status(), 202);
        r.json::<Value>().unwrap()["id"].as_u64().unwrap()
    };
    let ids: Vec<u64> = [150, 140, 130].into_iter().map(queue).collect();
    let last = d.wait_run(ids[2], Duration::from_secs(60), |r| {
        r["state"] == "completed"
    });
    let started = |id: u64| {
        d.get_json(&format!("/api/v1/runs/{id}"))["started_at"]
            .as_str()
            .unwrap()
            .to_string()
    };
    assert!(started(ids[0]) < started(ids[1]) && started(ids[1]) < started(ids[2]));
    assert_eq!(last["params"]["velocity_mm_s"], 130.0);

    // Two more queued, then a stop: the running one is aborted, the one
    // behind it never starts.
    let a = queue(20);
    let b = queue(20);
    d.wait_status(Duration::from_secs(20), |s| s["phase"] == "pass");
    let r = d.post_json("/api/v1/stop", &json!({}));
    assert_eq!(r.status(), 200);
    assert_eq!(d.get_json(&format!("/api/v1/runs/{a}"))["state"], "aborted");
    let rb = d.get_json(&format!("/api/v1/runs/{b}"));
    assert_eq!(rb["state"], "aborted");
    assert!(
        rb["message"]
            .as_str()
            .unwrap()
            .contains("before it started")
    );
    assert!(rb["started_at"].is_null());
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(d.status()["state"], "idle");
}

/// A recoat queued while a direct one (started on an idle machine, outside
/// the queue) is running waits for it and then runs, instead of being
/// refused by the machine; a print queued behind them does the same. A
/// stop while they wait aborts them before they start.
#[test]
fn queued_jobs_wait_for_a_direct_recoat_in_progress() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_with(
        &common::analytic_config(dir.path()),
        dir.path(),
        5.0,
        "model",
    );
    let start = |body: Value| {
        let r = d.post_json("/api/v1/recoats", &body);
        assert_eq!(r.status(), 202);
        r.json::<Value>().unwrap()["id"].as_u64().unwrap()
    };
    let direct = start(json!({"velocity_mm_s": 50, "layer_um": 50, "travel_mm": 100}));
    let queued =
        start(json!({"velocity_mm_s": 150, "layer_um": 50, "travel_mm": 20, "queue": true}));
    let r = d.post_json(
        "/api/v1/prints",
        &json!({"layers": 1, "velocity_mm_s": 150, "layer_um": 50, "travel_mm": 20, "monitor": {"enabled": false}}),
    );
    assert_eq!(r.status(), 201);
    let print = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    // While they wait, a direct recoat is refused: the queue holds the machine.
    let r = d.post_json(
        "/api/v1/recoats",
        &json!({"velocity_mm_s": 150, "layer_um": 50}),
    );
    assert_eq!(r.status(), 409);

    let a = d.wait_run(direct, Duration::from_secs(60), |r| {
        r["state"] != "running" && r["state"] != "queued"
    });
    let b = d.wait_run(queued, Duration::from_secs(60), |r| {
        r["state"] != "running" && r["state"] != "queued"
    });
    assert_eq!(a["state"], "completed", "{a}");
    assert_eq!(b["state"], "completed", "{b}");
    assert!(b["started_at"].as_str().unwrap() >= a["finished_at"].as_str().unwrap());
    let p = common::wait_print(&d, print, "the print", 60, |p| {
        p["state"] == "completed" || p["state"] == "failed"
    });
    assert_eq!(p["state"], "completed", "{p}");

    // Stopped while waiting behind a direct recoat: aborted, never started.
    let direct = start(json!({"velocity_mm_s": 20, "layer_um": 50}));
    let queued =
        start(json!({"velocity_mm_s": 150, "layer_um": 50, "travel_mm": 20, "queue": true}));
    d.wait_status(Duration::from_secs(20), |s| s["phase"] == "pass");
    assert_eq!(d.post_json("/api/v1/stop", &json!({})).status(), 200);
    assert_eq!(
        d.get_json(&format!("/api/v1/runs/{direct}"))["state"],
        "aborted"
    );
    std::thread::sleep(Duration::from_millis(300));
    let q = d.get_json(&format!("/api/v1/runs/{queued}"));
    let dr = d.get_json(&format!("/api/v1/runs/{direct}"));
    assert_eq!(q["state"], "aborted", "{q}\n{dr}");
    assert!(q["started_at"].is_null(), "{q}");
    let s = d.status();
    assert_eq!(s["state"], "idle");
    assert_eq!(s["piezo"]["left_v"], 0.0);
}
