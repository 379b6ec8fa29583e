//! The layer monitor in a real daemon on the simulated machine: a print
//! whose simulated bed runs short and grows a warping part is paused by the
//! monitor with the reason, its layers' verdicts are in
//! `GET /api/v1/prints/{id}/layers`, the run records, the live stream,
//! `/metrics` and `recoater ctl layers`; bad monitor or simulator settings
//! are refused and queue nothing; a long print loses nothing.

mod common;

use std::process::Command;

use common::{Daemon, wait_print};
use serde_json::{Value, json};
use tungstenite::Message;

/// The daemon with a load-position calibration fitted from a weight
/// session at three positions (`recoater force fit`), so that its traces
/// place the load along the blade.
fn daemon_with_calibration(dir: &std::path::Path) -> Daemon {
    std::fs::write(
        dir.join("cal.csv"),
        common::weight_calibration_csv(&[-1.0, 0.0, 1.0]),
    )
    .unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .current_dir(dir)
        .args(["force", "fit", "cal.csv", "--out", "cal.json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text =
        common::with_analytic_powder(&std::fs::read_to_string(common::default_config()).unwrap());
    let mut cfg: toml::Table = toml::from_str(&text).unwrap();
    cfg["calibration"].as_table_mut().unwrap().insert(
        "file".into(),
        toml::Value::String(dir.join("cal.json").display().to_string()),
    );
    let config = dir.join("monitor.toml");
    std::fs::write(&config, toml::to_string(&cfg).unwrap()).unwrap();
    let data = dir.join("data");
    Daemon::start_with(&config, &data, 20.0, "model")
}

fn layers(d: &Daemon, id: u64) -> Vec<Value> {
    d.get_json(&format!("/api/v1/prints/{id}/layers"))["layers"]
        .as_array()
        .unwrap()
        .clone()
}

#[test]
fn a_short_feed_and_a_growing_contact_pause_the_print_and_say_where() {
    let dir = tempfile::tempdir().unwrap();
    let d = daemon_with_calibration(dir.path());
    let url = d.url("/api/v1/stream").replace("http://", "ws://");
    let (mut ws, _) = tungstenite::connect(url).expect("websocket");

    // Blade mount 30 µm down under a 30 µm reference: the gap is the layer,
    // 40 µm. The part's top reaches it after layer 8 and rises 1.5 µm a
    // layer (0.075 N a layer at the bed's 0.05 N/µm); layer 6 gets 0.6 of the
    // powder it needs.
    let r = d.post_json(
        "/api/v1/prints",
        &json!({
            "layers": 14, "velocity_mm_s": 150, "layer_um": 40, "dwell_s": 0,
            "sim": {
                "dose_factor": 0.6, "dose_from_layer": 6, "dose_to_layer": 6,
                "parts": [{"x_mm": 190, "y": 0.5, "length_mm": 4, "top_um": 27.5, "rise_um_per_layer": 1.5}]
            }
        }),
    );
    assert_eq!(r.status(), 201, "{}", r.text().unwrap());
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();

    // The short feed pauses the print after layer 6 and says where.
    let p = wait_print(&d, id, "the short-feed pause", 120, |p| {
        p["state"] == "paused"
            || p["state"]
                .as_str()
                .is_some_and(|s| s != "recoating" && s != "waiting" && s != "queued")
    });
    assert_eq!(p["state"], "paused", "{p}");
    assert_eq!(p["next_layer"], 7, "{p}");
    let msg = p["message"].as_str().unwrap();
    assert!(
        msg.starts_with("paused by the layer monitor: layer 6: short feed"),
        "{msg}"
    );
    let l6 = &layers(&d, id)[6];
    assert_eq!(l6["verdict"], "short_feed", "{l6}");
    // 0.6 of the layer's need runs out 0.6 along the 140 mm build platform
    // (120–260 mm): at 204 mm, 56 mm uncovered (± 2 mm for the dose's 2 %
    // scatter, and a few bins for the fit).
    let sf = &l6["monitor"]["short_feed"];
    let x = sf["x_mm"].as_f64().unwrap();
    assert!((199.0..209.0).contains(&x), "run-out at {x} mm: {sf}");
    let uncovered = sf["uncovered_mm"].as_f64().unwrap();
    assert!((51.0..61.0).contains(&uncovered), "{sf}");
    // The first five layers taught the monitor.
    for l in &layers(&d, id)[..5] {
        assert_eq!(l["monitor"]["learning"], true, "{l}");
        assert_eq!(l["verdict"], "ok", "{l}");
    }
    let r = d.post_json(&format!("/api/v1/prints/{id}/resume"), &json!({}));
    assert_eq!(r.status(), 200, "{}", r.text().unwrap());
    assert!(
        r.json::<Value>().unwrap()["message"].is_null(),
        "the reason is answered"
    );

    // The part: first a contact, then growing, which pauses again.
    let p = wait_print(&d, id, "the growing-contact pause", 120, |p| {
        p["state"] == "paused" || p["state"] == "completed"
    });
    assert_eq!(p["state"], "paused", "{p}");
    let msg = p["message"].as_str().unwrap().to_string();
    assert!(msg.contains("growing contact at x"), "{msg}");
    let all = layers(&d, id);
    let grown = all
        .iter()
        .find(|l| l["verdict"] == "growing_contact")
        .expect("a growing contact");
    let at = grown["layer"].as_u64().unwrap() as usize;
    assert_eq!(all[at - 1]["verdict"], "contact", "{}", all[at - 1]);
    for l in &all[7..at - 1] {
        assert_eq!(l["verdict"], "ok", "{l}");
    }
    let e = &grown["monitor"]["events"][0];
    // The part spans 190–194 mm at +0.5 along the blade.
    let ex = e["x_mm"].as_f64().unwrap();
    assert!((ex - 192.0).abs() <= 2.0, "x {ex}: {e}");
    let ey = e["y"]
        .as_f64()
        .unwrap_or_else(|| panic!("placed along the blade: {e}"));
    assert!((ey - 0.5).abs() <= 0.2, "y {ey}: {e}");
    assert!(e["layers_seen"].as_u64().unwrap() >= 2, "{e}");
    assert!(
        e["peak_fz_n"].as_f64().unwrap() < 1.0,
        "before the collision limit: {e}"
    );
    // The run record carries the same report.
    let run = grown["run"].as_u64().unwrap();
    let rec = d.get_json(&format!("/api/v1/runs/{run}"));
    assert_eq!(rec["monitor"], grown["monitor"]);

    // The live stream sent every judged layer.
    let mut seen = Vec::new();
    while seen.len() <= at {
        match ws.read().expect("stream open") {
            Message::Text(t) => {
                let m: Value = serde_json::from_str(&t).unwrap();
                if m["type"] == "layer" && m["print_id"] == id {
                    seen.push(m["report"]["layer"].as_u64().unwrap());
                }
            }
            _ => continue,
        }
    }
    assert_eq!(seen, (0..=at as u64).collect::<Vec<_>>());

    // Counters.
    let metrics = d.get("/metrics").text().unwrap();
    for line in [
        "recoater_monitor_layers_total{class=\"short_feed\"} 1",
        "recoater_monitor_layers_total{class=\"growing_contact\"} 1",
        "recoater_monitor_layers_total{class=\"contact\"} 1",
    ] {
        assert!(metrics.contains(line), "{line} in\n{metrics}");
    }

    // The table.
    let out = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["ctl", "--url", &d.base, "layers", &id.to_string()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines[0].starts_with("layer\trun\tstate\tverdict"), "{text}");
    assert_eq!(lines.len(), at + 2, "{text}");
    assert!(
        lines[7].contains("short_feed") && lines[7].contains("short feed at x"),
        "{text}"
    );
    assert!(lines[at + 1].contains("growing_contact at x 19"), "{text}");

    let r = d.post_json(&format!("/api/v1/prints/{id}/cancel"), &json!({}));
    assert_eq!(r.status(), 200);
    let s = d.status();
    assert_eq!(s["piezo"]["left_v"], 0.0);
    assert_eq!(s["piezo"]["right_v"], 0.0);
}

#[test]
fn bad_monitor_and_simulator_settings_are_refused_and_queue_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_with(
        &common::analytic_config(dir.path()),
        dir.path(),
        20.0,
        "model",
    );
    let base = json!({"layers": 3, "velocity_mm_s": 150, "layer_um": 40});
    let cases = [
        (json!({"monitor": {"bin_mm": 0}}), "monitor.bin_mm = 0"),
        (
            json!({"monitor": {"policy": {"contact": "explode"}}}),
            "unknown variant `explode`",
        ),
        (
            json!({"monitor": {"thresholds": 1}}),
            "unknown field `thresholds`",
        ),
        (json!({"monitor": 3}), "monitor: must be an object"),
        (
            json!({"sim": {"parts": [{"x_mm": 900, "y": 0, "top_um": 0}]}}),
            "sim.parts[0].x_mm",
        ),
        (
            json!({"sim": {"hopping": {"frequency_hz": 50}}}),
            "missing field `amplitude_um`",
        ),
        (json!({"sim": {"dose_factor": -1}}), "sim.dose_factor"),
    ];
    for (extra, says) in cases {
        let mut body = base.clone();
        for (k, v) in extra.as_object().unwrap() {
            body[k] = v.clone();
        }
        let r = d.post_json("/api/v1/prints", &body);
        assert_eq!(r.status(), 422, "{body}");
        let text = r.text().unwrap();
        assert!(text.contains(says), "{says} in {text}");
    }
    assert_eq!(d.get_json("/api/v1/prints")["prints"], json!([]));
    // A policy of `stop` ends the print at the finding, in the safe state.
    let r = d.post_json(
        "/api/v1/prints",
        &json!({"layers": 10, "velocity_mm_s": 150, "layer_um": 40, "dwell_s": 0,
                "monitor": {"policy": {"short_feed": "stop"}},
                "sim": {"dose_factor": 0.5, "dose_from_layer": 6}}),
    );
    assert_eq!(r.status(), 201);
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    let p = wait_print(&d, id, "the stop", 120, |p| {
        p["state"]
            .as_str()
            .is_some_and(|s| !matches!(s, "queued" | "recoating" | "waiting"))
    });
    assert_eq!(p["state"], "stopped", "{p}");
    assert_eq!(p["next_layer"], 7, "{p}");
    assert!(
        p["message"]
            .as_str()
            .unwrap()
            .starts_with("stopped by the layer monitor: layer 6: short feed"),
        "{p}"
    );
    assert_eq!(p["alerts"][0]["action"], "stop", "{p}");
    // The layers come in pages.
    let page = d.get_json(&format!("/api/v1/prints/{id}/layers?from=2&limit=3"));
    let listed: Vec<u64> = page["layers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["layer"].as_u64().unwrap())
        .collect();
    assert_eq!(listed, [2, 3, 4], "{page}");
    assert_eq!(page["next_from"], 5);
    let last = d.get_json(&format!("/api/v1/prints/{id}/layers?from=6&limit=5"));
    assert_eq!(last["layers"].as_array().unwrap().len(), 1, "{last}");
    assert!(last["next_from"].is_null(), "{last}");
    for (q, status, says) in [
        (
            "limit=0",
            422,
            "limit = \"0\": must be an integer in 1..=1000",
        ),
        ("from=-1", 422, "from = \"-1\""),
        ("bogus=1", 400, "unknown field `bogus`"),
    ] {
        let r = d.get(&format!("/api/v1/prints/{id}/layers?{q}"));
        assert_eq!(r.status(), status, "{q}");
        let body: Value = r.json().unwrap();
        let error = body["error"].as_str().unwrap();
        assert!(error.contains(says), "{q}: {body}");
    }
    let s = d.status();
    assert_eq!(s["state"], "idle", "{s}");
    assert_eq!(s["piezo"]["left_v"], 0.0);
    assert_eq!(s["piezo"]["right_v"], 0.0);
}

#[test]
fn a_long_print_with_the_monitor_running_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_with(
        &common::analytic_config(dir.path()),
        dir.path(),
        20.0,
        "model",
    );
    let layers_n = std::env::var("MONITOR_LONG_LAYERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200u64);
    let r = d.post_json(
        "/api/v1/prints",
        &json!({"layers": layers_n, "velocity_mm_s": 150, "layer_um": 40, "dwell_s": 0}),
    );
    assert_eq!(r.status(), 201);
    let id = r.json::<Value>().unwrap()["id"].as_u64().unwrap();
    let p = wait_print(&d, id, "the print", 1200, |p| {
        p["state"]
            .as_str()
            .is_some_and(|s| !matches!(s, "queued" | "recoating" | "waiting"))
    });
    assert_eq!(p["state"], "completed", "{p}");
    let all = layers(&d, id);
    assert_eq!(all.len() as u64, layers_n);
    let mut cost = Vec::new();
    for l in &all {
        assert_eq!(l["state"], "completed", "{l}");
        assert_eq!(l["verdict"], "ok", "a clean print: {l}");
        cost.push(l["monitor"]["cost_ms"].as_f64().unwrap());
        let rec = d.get_json(&format!("/api/v1/runs/{}", l["run"]));
        assert_eq!(rec["lost_samples"], 0, "{rec}");
        assert_eq!(rec["recording"]["recorder_lost_samples"], 0, "{rec}");
        assert!(
            rec["recording"]["trace_rows"].as_u64().unwrap() > 1000,
            "{rec}"
        );
    }
    cost.sort_by(f64::total_cmp);
    println!(
        "{layers_n} layers; monitor cost per layer median {:.2} ms, max {:.2} ms",
        cost[cost.len() / 2],
        cost[cost.len() - 1]
    );
}
