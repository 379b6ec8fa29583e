//! Scripted sequences on a real daemon (simulated machine, SQLite file,
//! HTTP on a real port): a file of blade moves, waits, prompts, weighed
//! readings, a calibration fit and a recoat runs to completion with every
//! step in the run history; bad files are refused before anything moves;
//! cancel, stop and shutdown end a sequence `aborted` with the machine safe.

mod common;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::Daemon;
use serde_json::{Value, json};
use tungstenite::Message;

/// Three positions, both axes, two weights each (18 readings with the
/// zero readings), a blade move, a wait, a recoat and a plain reading.
const STUDY: &str = r#"
name = "test study"
samples = 100
settle_s = 0.05

[[step]]
do = "home"

[[step]]
do = "blade"
height_um = 20.0

[[step]]
do = "wait"
seconds = 0.5

[[step]]
do = "weights"
axis = "normal"
position = -1
masses_g = [20, 50]

[[step]]
do = "weights"
axis = "normal"
position = 0
masses_g = [20, 50]

[[step]]
do = "weights"
axis = "normal"
position = 1
masses_g = [20, 50]

[[step]]
do = "weights"
axis = "shear"
position = -1
masses_g = [100, 150]

[[step]]
do = "weights"
axis = "shear"
position = 0
masses_g = [100, 150]

[[step]]
do = "weights"
axis = "shear"
position = 1
masses_g = [100, 150]

[[step]]
do = "fit_calibration"

[[step]]
do = "prompt"
message = "Take the weights off; the recoat comes next."

[[step]]
do = "recoat"
velocity_mm_s = 50.0
layer_um = 50.0
travel_mm = 80.0

[[step]]
do = "record"
samples = 50
"#;

fn post_toml(d: &Daemon, text: &str) -> reqwest::blocking::Response {
    reqwest::blocking::Client::new()
        .post(d.url("/api/v1/sequences"))
        .header("content-type", "application/toml")
        .body(text.to_string())
        .send()
        .unwrap()
}

/// Does what each prompt asks on the simulated machine (placing the
/// weight it names through the simulator's weight endpoint) and confirms,
/// until the sequence ends; returns its final progress.
fn follow(d: &Daemon, id: u64, timeout: Duration) -> Value {
    let t0 = Instant::now();
    let mut prompts = 0;
    loop {
        let p = d.get_json(&format!("/api/v1/sequences/{id}"));
        match p["state"].as_str().unwrap() {
            "completed" | "failed" | "aborted" | "interrupted" => return p,
            "waiting_for_operator" => {
                let w = &p["weight"];
                match w["mass_g"].as_f64() {
                    Some(m) if m > 0.0 => {
                        let r = d.put_json(
                            "/api/v1/sim/load",
                            &json!({"mass_g": m, "axis": w["axis"], "position": w["position"]}),
                        );
                        assert_eq!(r.status(), 200);
                    }
                    _ => assert_eq!(d.delete("/api/v1/sim/load").status(), 200),
                }
                let r = d.post_json(&format!("/api/v1/sequences/{id}/confirm"), &json!({}));
                assert_eq!(r.status(), 200, "{}", r.text().unwrap());
                prompts += 1;
            }
            _ => std::thread::sleep(Duration::from_millis(20)),
        }
        assert!(
            t0.elapsed() < timeout,
            "sequence still {p} after {prompts} prompts"
        );
    }
}

/// Waits (10 s at most) until sequence `id` is in `state`; returns it.
fn wait_state(d: &Daemon, id: u64, state: &str) -> Value {
    let t0 = Instant::now();
    loop {
        let p = d.get_json(&format!("/api/v1/sequences/{id}"));
        if p["state"] == state {
            return p;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "not {state}: {p}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn a_sequence_file_runs_to_completion_and_its_result_is_stored() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(dir.path(), 5.0);

    // Progress arrives on the live stream.
    let url = d.url("/api/v1/stream").replace("http://", "ws://");
    let (mut ws, _) = tungstenite::connect(url).unwrap();
    let seen: Arc<Mutex<Vec<Value>>> = Arc::default();
    let sink = Arc::clone(&seen);
    std::thread::spawn(move || {
        while let Ok(m) = ws.read() {
            if let Message::Text(t) = m {
                let v: Value = serde_json::from_str(&t).unwrap();
                if v["type"] == "sequence" {
                    sink.lock().unwrap().push(v["sequence"].clone());
                }
            }
        }
    });

    let r = post_toml(&d, STUDY);
    assert_eq!(r.status(), 202);
    let location = r.headers()["location"].to_str().unwrap().to_string();
    let p: Value = r.json().unwrap();
    let id = p["id"].as_u64().unwrap();
    assert_eq!(location, format!("/api/v1/sequences/{id}"));
    // home, blade, wait, 6 × 3 × (prompt + record), fit, prompt, recoat,
    // record.
    let steps = 3 + 6 * 3 * 2 + 4;
    assert_eq!(p["steps"], steps);

    let p = follow(&d, id, Duration::from_secs(180));
    assert_eq!(p["state"], "completed", "{p}");
    assert_eq!(p["step"], steps);
    let log = p["log"].as_array().unwrap();
    assert_eq!(log.len(), steps);
    assert!(log.iter().all(|s| s["outcome"] == "ok"), "{p}");

    // The fitted calibration is stored, from the sequence's readings.
    let cal_file = p["calibration_file"].as_str().unwrap();
    let cal: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(cal_file)).unwrap()).unwrap();
    assert_eq!(cal["id"], p["calibration_id"]);
    let readings =
        std::fs::read_to_string(dir.path().join(p["readings_file"].as_str().unwrap())).unwrap();
    assert_eq!(readings.lines().count(), 1 + 18);
    assert!(readings.starts_with("t_s,mass_g,axis,position,"));
    let fit = log
        .iter()
        .find(|s| s["action"].as_str().unwrap().starts_with("fit"))
        .unwrap();
    assert_eq!(fit["detail"]["calibration_id"], p["calibration_id"]);

    // The recoat is a run of its own, linked to the sequence, completed
    // with its trace.
    let step = log.iter().find(|s| s["run"].is_u64()).unwrap();
    let run = d.get_json(&format!("/api/v1/runs/{}", step["run"]));
    assert_eq!(run["state"], "completed");
    assert_eq!(run["kind"], "recoat");
    assert_eq!(run["sequence_id"], id);
    assert!(
        d.get(&format!("/api/v1/runs/{}/trace", step["run"]))
            .status()
            == 200
    );

    // The sequence itself is in the run history, and its file is kept.
    let seqs = d.get_json("/api/v1/runs?kind=sequence");
    let rec = &seqs["runs"][0];
    assert_eq!(rec["id"], id);
    assert_eq!(rec["state"], "completed");
    assert_eq!(rec["result"]["log"].as_array().unwrap().len(), steps);
    let kept =
        std::fs::read_to_string(dir.path().join(format!("runs/{id}/sequence.toml"))).unwrap();
    assert_eq!(kept, STUDY);

    // The stream showed the prompts and the end.
    std::thread::sleep(Duration::from_millis(200));
    let seen = seen.lock().unwrap();
    assert!(seen.iter().any(|s| s["state"] == "waiting_for_operator"));
    assert!(
        seen.iter()
            .any(|s| s["state"] == "completed" && s["id"] == id)
    );

    // Confirming a finished sequence is a conflict naming its state.
    let r = d.post_json(&format!("/api/v1/sequences/{id}/confirm"), &json!({}));
    assert_eq!(r.status(), 409);
    assert!(r.text().unwrap().contains("completed"));
}

#[test]
fn bad_files_are_refused_and_cancel_stop_and_shutdown_end_a_sequence_safely() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = Daemon::start(dir.path(), 5.0);

    // A bad step anywhere refuses the whole file: nothing runs.
    let r = post_toml(
        &d,
        "name = 'x'\n[[step]]\ndo = 'home'\n[[step]]\ndo = 'recoat'\nvelocity_mm_s = 400\nlayer_um = 50",
    );
    assert_eq!(r.status(), 422);
    let e: Value = r.json().unwrap();
    assert!(
        e["error"]
            .as_str()
            .unwrap()
            .contains("step 2: velocity_mm_s"),
        "{e}"
    );
    assert!(
        d.get_json("/api/v1/runs")["runs"]
            .as_array()
            .unwrap()
            .is_empty()
    );
    assert_eq!(d.get("/api/v1/sequences/1").status(), 404);
    assert_eq!(d.status()["state"], "idle");

    // Cancel at a prompt.
    let r = post_toml(
        &d,
        "name = 'p'\n[[step]]\ndo = 'prompt'\nmessage = 'wait for me'\n[[step]]\ndo = 'home'",
    );
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    wait_state(&d, id, "waiting_for_operator");
    let r = d.post_json(&format!("/api/v1/sequences/{id}/cancel"), &json!({}));
    assert_eq!(r.status(), 200);
    let p: Value = r.json().unwrap();
    assert_eq!(p["state"], "aborted", "{p}");
    assert_eq!(p["log"][0]["outcome"], "aborted");
    assert_eq!(p["log"].as_array().unwrap().len(), 1, "home never ran");
    assert_eq!(
        d.get_json(&format!("/api/v1/runs/{id}"))["state"],
        "aborted"
    );

    // Stop during a recoat step: the recoat and the sequence both end
    // aborted, the blade up.
    let r = post_toml(
        &d,
        "name = 's'\n[[step]]\ndo = 'home'\n[[step]]\ndo = 'recoat'\nvelocity_mm_s = 10\nlayer_um = 50\n[[step]]\ndo = 'home'",
    );
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    d.wait_status(Duration::from_secs(30), |s| {
        s["phase"] == "pass" && s["stepper"]["position_mm"].as_f64().unwrap() > 10.0
    });
    assert_eq!(d.post_json("/api/v1/stop", &json!({})).status(), 200);
    let p = wait_state(&d, id, "aborted");
    assert_eq!(p["log"].as_array().unwrap().len(), 2, "{p}");
    let recoat = d.get_json("/api/v1/runs?kind=recoat")["runs"][0].clone();
    assert_eq!(recoat["sequence_id"], id);
    assert_eq!(recoat["state"], "aborted");
    let s = d.status();
    assert_eq!(s["piezo"]["left_v"], 0.0);
    assert_eq!(s["piezo"]["right_v"], 0.0);

    // SIGTERM while a sequence waits for the operator: the daemon exits
    // cleanly and the sequence is closed in the database file.
    let r = post_toml(
        &d,
        "name = 't'\n[[step]]\ndo = 'prompt'\nmessage = 'forever'",
    );
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    wait_state(&d, id, "waiting_for_operator");
    // A guided weight calibration open at the same time.
    let r = d.post_json("/api/v1/calibration/sequence", &json!({}));
    assert_eq!(r.status(), 201);
    d.signal("TERM");
    assert!(d.wait_exit(Duration::from_secs(15)).success());
    let db = rusqlite::Connection::open(dir.path().join("recoater.db")).unwrap();
    let open: i64 = db
        .query_row(
            "SELECT COUNT(*) FROM runs WHERE state IN ('queued', 'running')",
            [],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(open, 0, "every run is closed");
    let (state, msg): (String, String) = db
        .query_row(
            "SELECT state, json_extract(record, '$.message') FROM runs WHERE id = ?1",
            [id as i64],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .unwrap();
    assert_eq!(state, "aborted");
    assert!(msg.contains("shut down"), "{msg}");
}

/// The identification step of a sequence and `POST /api/v1/blade/identify`
/// leave the same record: a run of kind `identification`, completed, with
/// the sweep's report as its result (issue 18).
#[test]
fn an_identify_step_records_the_same_run_as_the_http_request() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(dir.path(), 400.0);
    let r = post_toml(
        &d,
        "name = 'id'\n[[step]]\ndo = 'home'\n[[step]]\ndo = 'identify'",
    );
    assert_eq!(r.status(), 202, "{}", r.text().unwrap());
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    let p = follow(&d, id, Duration::from_secs(180));
    assert_eq!(p["state"], "completed", "{p}");

    // The sweep's model fit takes seconds of CPU: longer than the harness
    // client's timeout on a busy machine.
    let r = reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(180))
        .build()
        .unwrap()
        .post(d.url("/api/v1/blade/identify"))
        .json(&json!({}))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().unwrap());

    let runs = d.get_json("/api/v1/runs?kind=identification")["runs"].clone();
    let runs = runs.as_array().unwrap();
    assert_eq!(runs.len(), 2, "one run per identification: {runs:?}");
    for run in runs {
        assert_eq!(run["state"], "completed", "{run}");
        assert!(run["started_at"].is_string() && run["finished_at"].is_string());
        let result = &run["result"];
        assert!(result["sweep_file"].is_string(), "{run}");
        assert!(result["rows"].as_u64().unwrap() > 0, "{run}");
    }
    let keys = |r: &Value| {
        let mut k: Vec<String> = r["result"].as_object().unwrap().keys().cloned().collect();
        k.sort();
        k
    };
    assert_eq!(keys(&runs[0]), keys(&runs[1]));
}
