//! The run history: records in the SQLite file, paged and filtered over the
//! HTTP API of a real daemon.

mod common;

use common::Daemon;
use recoater::recoat::RecoatParams;
use recoater::runs::{RunState, RunStore};
use serde_json::Value;

fn params() -> RecoatParams {
    RecoatParams {
        velocity_mm_s: 50.0,
        layer_um: 50.0,
        travel_mm: 310.0,
        blade_height_um: 30.0,
    }
}

#[test]
fn runs_page_newest_first_and_filter_by_kind_status_and_time() {
    let dir = tempfile::tempdir().unwrap();
    {
        // 250 recoats (every tenth a collision, one left running as if the
        // daemon had died) and 3 calibrations.
        let store = RunStore::open(dir.path()).unwrap();
        for i in 0..250 {
            let r = store.create(params()).unwrap();
            let state = match i {
                249 => RunState::Running,
                i if i % 10 == 0 => RunState::Collision,
                _ => RunState::Completed,
            };
            if state.is_final() {
                store.finish(r.id, state, None, |_| {}).unwrap();
            } else {
                store.start(r.id, |_| {}).unwrap();
            }
        }
        for _ in 0..3 {
            let r = store.create_kind("calibration", None, |_| {}).unwrap();
            store
                .finish(r.id, RunState::Completed, None, |_| {})
                .unwrap();
        }
    }
    let d = Daemon::start(dir.path(), 5.0);

    // All of them, 100 per page, by following the cursor.
    let mut ids = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let path = match &cursor {
            Some(c) => format!("/api/v1/runs?limit=100&cursor={c}"),
            None => "/api/v1/runs?limit=100".to_string(),
        };
        let page = d.get_json(&path);
        let runs = page["runs"].as_array().unwrap();
        assert!(runs.len() <= 100);
        ids.extend(runs.iter().map(|r| r["id"].as_u64().unwrap()));
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(ids, (1..=253).rev().collect::<Vec<u64>>());

    let page = d.get_json("/api/v1/runs?kind=recoat&status=collision&limit=1000");
    let runs = page["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 25);
    assert!(runs.iter().all(|r| r["state"] == "collision"));
    assert!(page["next_cursor"].is_null());
    // The run a crash left running is interrupted at start-up.
    let page = d.get_json("/api/v1/runs?status=interrupted");
    assert_eq!(page["runs"][0]["id"], 250);
    let page = d.get_json("/api/v1/runs?kind=calibration");
    assert_eq!(page["runs"].as_array().unwrap().len(), 3);
    assert!(page["runs"][0]["params"].is_null());
    assert!(
        d.get_json("/api/v1/runs?since=2999-01-01T00:00:00Z")["runs"]
            .as_array()
            .unwrap()
            .is_empty()
    );
    assert_eq!(
        d.get_json("/api/v1/runs?since=2000-01-01")["runs"]
            .as_array()
            .unwrap()
            .len(),
        100
    );
    assert_eq!(d.get_json("/api/v1/runs/251")["kind"], "calibration");

    // Bad queries name the parameter; DELETE is not offered.
    for (q, field) in [
        ("status=done", "status"),
        ("limit=0", "limit"),
        ("limit=100000", "limit"),
        ("cursor=-3", "cursor"),
        ("since=yesterday", "since"),
    ] {
        let r = d.get(&format!("/api/v1/runs?{q}"));
        assert_eq!(r.status(), 422, "{q}");
        let body: Value = r.json().unwrap();
        assert_eq!(body["field"], field, "{q}: {body}");
    }
    assert_eq!(d.get("/api/v1/runs?colour=red").status(), 400);
    let r = d.delete("/api/v1/runs/1");
    assert_eq!(r.status(), 405);
    assert_eq!(d.get_json("/api/v1/runs/1")["id"], 1);
}
