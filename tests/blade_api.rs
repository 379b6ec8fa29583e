//! The blade over the REST API of a real daemon process: targets outside
//! the stroke change nothing, a move lands where the model says, and the
//! positioner's state survives a restart (or a wipe-out runs).

mod common;

use std::time::Duration;

use common::Daemon;
use serde_json::{Value, json};

fn put_blade(d: &Daemon, body: Value) -> reqwest::blocking::Response {
    d.http
        .put(d.url("/api/v1/blade"))
        .json(&body)
        .send()
        .unwrap()
}

#[test]
fn blade_moves_through_the_model_and_its_state_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = Daemon::start(dir.path(), 5.0);
    let b = d.get_json("/api/v1/blade");
    assert_eq!(b["state_known"], false, "{b}");
    assert!(
        b["model_id"].as_str().unwrap().starts_with("pz-"),
        "the configured model: {b}"
    );
    let max = b["max_level_um"].as_f64().unwrap();
    assert!(max > 60.0 && max < 66.0, "{max}");

    // Unknown state and not parked at home: the wipe-out cannot run.
    let r = put_blade(&d, json!({"height_um": 30}));
    assert_eq!(r.status(), 409);
    assert!(
        r.json::<Value>().unwrap()["error"]
            .as_str()
            .unwrap()
            .contains("wipe-out")
    );

    // Out of range: 422 naming the achievable range; nothing changes.
    for h in [100.0, -5.0] {
        let r = put_blade(&d, json!({"height_um": h}));
        assert_eq!(r.status(), 422);
        let e: Value = r.json().unwrap();
        assert!(
            e["error"]
                .as_str()
                .unwrap()
                .contains("achievable range 0.000..="),
            "{e}"
        );
    }
    let r = put_blade(&d, json!({"height_um": 30, "tilt_um": 80}));
    assert_eq!(r.status(), 422);
    let r = put_blade(&d, json!({"height": 30}));
    assert_eq!(r.status(), 422);
    let s = d.status();
    assert_eq!(s["piezo"]["left_v"], 0.0);
    assert_eq!(s["piezo"]["right_v"], 0.0);

    // Homed at x = 0 the wipe-out runs, then the blade goes where asked.
    assert_eq!(d.post_json("/api/v1/home", &json!({})).status(), 200);
    let r = put_blade(&d, json!({"height_um": 30, "tilt_um": 2}));
    assert_eq!(r.status(), 200);
    let b: Value = r.json().unwrap();
    assert_eq!(b["state_known"], true);
    assert_eq!(b["commanded_height_um"], 30.0);
    let (l, r_) = (
        b["predicted_left_um"].as_f64().unwrap(),
        b["predicted_right_um"].as_f64().unwrap(),
    );
    assert!((l - 29.0).abs() < 0.01 && (r_ - 31.0).abs() < 0.01, "{b}");
    // Different stacks need different voltages for the same height.
    let v = &b["volts"];
    assert!(
        v["left_v"].as_f64().unwrap() > v["right_v"].as_f64().unwrap(),
        "{b}"
    );
    let r = put_blade(&d, json!({"height_um": 12}));
    assert_eq!(r.status(), 200);

    // Restart: outputs start at 0 V and the saved state is known again, so
    // the blade moves without a wipe-out even away from home.
    d.signal("TERM");
    d.wait_exit(Duration::from_secs(10));
    let d = Daemon::start(dir.path(), 5.0);
    let b = d.get_json("/api/v1/blade");
    assert_eq!(b["state_known"], true, "{b}");
    assert!(
        b["commanded_height_um"].is_null(),
        "blade raised at start: {b}"
    );
    assert_eq!(
        put_blade(&d, json!({"height_um": 20})).status(),
        200,
        "no wipe-out needed"
    );

    // Without the state file the state is unknown again.
    drop(d);
    std::fs::remove_file(dir.path().join("positioner-state.json")).unwrap();
    let d = Daemon::start(dir.path(), 5.0);
    assert_eq!(d.get_json("/api/v1/blade")["state_known"], false);
}
