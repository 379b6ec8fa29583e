//! The `recoater` binary as a subprocess: configuration errors, shutdown by
//! signal in the middle of a pass, and recovery after a crash.

mod common;

use std::process::Command;
use std::time::Duration;

use common::Daemon;
use serde_json::{Value, json};

fn recoater(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(args)
        .output()
        .unwrap()
}

/// `recoater serve` with `cfg` and `data` on a free port, to its exit.
fn serve(cfg: &std::path::Path, data: &std::path::Path) -> std::process::Output {
    recoater(&[
        "serve",
        "--config",
        cfg.to_str().unwrap(),
        "--port",
        "0",
        "--data-dir",
        data.to_str().unwrap(),
    ])
}

#[test]
fn a_bad_config_stops_the_daemon_with_the_key_and_range() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[axis]\nmax_velocity_mm_s = 250.0\n").unwrap();
    let data = dir.path().join("data");
    let out = serve(&cfg, &data);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("axis.max_velocity_mm_s") && err.contains("0 < v <= 150"),
        "{err}"
    );
    assert!(!data.exists(), "a refused start creates nothing");

    std::fs::write(&cfg, "[bridges]\nsample_rate_divisor = 40\n").unwrap();
    let out = recoater(&["check-config", cfg.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("bridges.sample_rate_divisor"));

    let out = recoater(&["check-config", "/nonexistent/recoater.toml"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/recoater.toml"));

    let d = Daemon::start(dir.path(), 1.0);
    let s = d.status();
    assert_eq!(s["state"], "idle");
    let port = d.base.rsplit(':').next().unwrap().to_string();
    let other = dir.path().join("other");
    let out = recoater(&[
        "serve",
        "--port",
        &port,
        "--data-dir",
        other.to_str().unwrap(),
    ]);
    assert!(!out.status.success(), "a port in use is an error");
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot listen"));
}

#[test]
fn shipped_configs_check_and_the_hardware_backend_needs_ni_daqmx() {
    let root = common::root();
    let out = recoater(&[
        "check-config",
        root.join("config/hamr.toml").to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    if hal::daqmx::Daqmx::load(None).is_ok() {
        // NI-DAQmx is installed here: serving hamr.toml would drive the
        // machine (tests/daq_hardware.rs covers a start without it).
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = recoater(&[
        "serve",
        "--config",
        root.join("config/hamr.toml").to_str().unwrap(),
        "--port",
        "0",
        "--data-dir",
        dir.path().to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("libnidaqmx.so") && stderr.contains("install NI-DAQmx"),
        "{stderr}"
    );
}

fn start_slow_recoat(d: &Daemon, past_mm: f64) -> u64 {
    let r = d.post_json(
        "/api/v1/recoats",
        &json!({"velocity_mm_s": 10, "layer_um": 50}),
    );
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    d.wait_status(Duration::from_secs(20), |s| {
        s["phase"] == "pass" && s["stepper"]["position_mm"].as_f64().unwrap() > past_mm
    });
    id
}

#[test]
fn sigterm_during_a_pass_aborts_the_run_keeps_the_trace_and_exits_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = Daemon::start(dir.path(), 5.0);
    let id = start_slow_recoat(&d, 20.0);
    d.signal("TERM");
    let status = d.wait_exit(Duration::from_secs(15));
    assert!(status.success(), "{status:?}");

    // The run is closed in the database file itself.
    let db = rusqlite::Connection::open(dir.path().join("recoater.db")).unwrap();
    let (state, json): (String, String) = db
        .query_row(
            "SELECT state, record FROM runs WHERE id = ?1",
            [id as i64],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .unwrap();
    assert_eq!(state, "aborted");
    let rec: Value = serde_json::from_str(&json).unwrap();
    assert_eq!(rec["state"], "aborted");
    assert!(rec["message"].as_str().unwrap().contains("shut down"));
    let trace = std::fs::read_to_string(dir.path().join(format!("runs/{id}/trace.csv"))).unwrap();
    assert!(trace.lines().count() > 100);

    // A restarted daemon serves the same run.
    let d = Daemon::start(dir.path(), 5.0);
    assert_eq!(
        d.get_json(&format!("/api/v1/recoats/{id}"))["state"],
        "aborted"
    );
}

#[test]
fn a_run_cut_short_by_a_crash_is_interrupted_after_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = Daemon::start(dir.path(), 5.0);
    // At 10 mm/s, x > 40 mm is more than 3.8 device-seconds into the pass;
    // rows wait at most `recording.flush_interval_s` = 0.5 wall-seconds
    // (2.5 device-seconds at 5×) before they reach the file.
    let id = start_slow_recoat(&d, 40.0);
    d.signal("KILL");
    d.wait_exit(Duration::from_secs(5));
    let d = Daemon::start(dir.path(), 5.0);
    let rec = d.get_json(&format!("/api/v1/recoats/{id}"));
    assert_eq!(rec["state"], "interrupted", "{rec}");
    let csv = d
        .get(&format!("/api/v1/recoats/{id}/trace"))
        .text()
        .unwrap();
    // Every row that reached the file is whole and in order.
    let trace = common::Trace::parse(&csv);
    assert!(
        trace.rows.len() >= 1000,
        "rows up to the last flush are kept: {}",
        trace.rows.len()
    );
    assert!(
        trace
            .rows
            .windows(2)
            .all(|w| w[1][0] > w[0][0] && w[1][1] >= w[0][1])
    );
    // The sidecar names the calibration the run record names.
    let side: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join(format!("runs/{id}/trace.json"))).unwrap(),
    )
    .unwrap();
    assert_eq!(side["calibration_id"], rec["calibration_id"]);
    assert_eq!(side["columns"].as_array().unwrap().len(), 9);
    // The next run gets a fresh id.
    let r = d.post_json(
        "/api/v1/recoats",
        &json!({"velocity_mm_s": 150, "layer_um": 50, "travel_mm": 10}),
    );
    assert_eq!(r.json::<Value>().unwrap()["id"], id + 1);
}

#[test]
fn json_logs_show_the_closed_run_and_the_safe_state_after_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("daemon.log");
    let mut d =
        Daemon::start_json_logged(&common::default_config(), &dir.path().join("data"), &log);
    let id = start_slow_recoat(&d, 5.0);
    d.signal("TERM");
    assert!(d.wait_exit(Duration::from_secs(15)).success());
    let text = std::fs::read_to_string(&log).unwrap();
    let events: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    assert!(events.len() >= 3, "{text}");
    for e in &events {
        assert!(e["timestamp"].is_string() && e["level"].is_string(), "{e}");
        assert!(e["fields"]["message"].is_string(), "{e}");
    }
    let run_logged = events.iter().any(|e| {
        e.to_string().contains(&format!("\"run\":{id}"))
            || e["fields"]["message"]
                .as_str()
                .unwrap()
                .contains(&id.to_string())
    });
    assert!(run_logged, "no event names run {id}: {text}");
    // The last word of the device task: both piezos at 0 V, the axis at
    // rest, after the pass SIGTERM cut short.
    let end = events
        .iter()
        .find(|e| e["fields"]["message"] == "device task ended in the safe state")
        .unwrap_or_else(|| panic!("no safe-state event: {text}"));
    assert_eq!(end["fields"]["left_v"], 0.0, "{end}");
    assert_eq!(end["fields"]["right_v"], 0.0, "{end}");
    assert_eq!(end["fields"]["axis_velocity_mm_s"], 0.0, "{end}");
}

/// A calibration file that is not a calibration stops the daemon before
/// anything starts, and the message names the file.
#[test]
fn an_unusable_calibration_file_stops_the_daemon_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("cal.json");
    std::fs::write(&cal, "{ not json").unwrap();
    let cfg = dir.path().join("cal.toml");
    std::fs::write(
        &cfg,
        format!("[calibration]\nfile = {:?}\n", cal.to_str().unwrap()),
    )
    .unwrap();
    let data = dir.path().join("data");
    let out = serve(&cfg, &data);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("calibration file") && err.contains(cal.to_str().unwrap()),
        "{err}"
    );
    assert!(!data.exists(), "a refused start creates nothing");
}
