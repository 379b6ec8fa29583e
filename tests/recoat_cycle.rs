//! A whole recoat cycle through the REST API of a real daemon process on the
//! simulated machine: timing, position, forces and piezo range of the trace.

mod common;

use std::time::Duration;

use common::{Daemon, Trace};
use recoater::config::Config;
use serde_json::json;

#[test]
fn a_recoat_produces_a_consistent_trace_on_the_model_axis() {
    recoat_produces_a_consistent_trace("model");
}

#[test]
fn a_recoat_produces_a_consistent_trace_through_the_tinyg_emulator() {
    recoat_produces_a_consistent_trace("emulator");
}

fn recoat_produces_a_consistent_trace(stepper: &str) {
    // The force checks below are sized for the analytic drag model (the
    // DEM-driven forces have their own test, tests/dem_daemon.rs).
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(common::default_config()).unwrap();
    let mut cfg: toml::Table = toml::from_str(&text).unwrap();
    cfg["sim"].as_table_mut().unwrap()["powder"]
        .as_table_mut()
        .unwrap()
        .insert("model".into(), toml::Value::String("analytic".into()));
    let path = dir.path().join("analytic.toml");
    std::fs::write(&path, toml::to_string(&cfg).unwrap()).unwrap();
    let config = Config::load(&path).unwrap();
    let d = Daemon::start_with(&path, &dir.path().join("data"), 5.0, stepper);
    let (v, layer) = (100.0, 50.0);

    let r = d.post_json(
        "/api/v1/recoats",
        &json!({"velocity_mm_s": v, "layer_um": layer}),
    );
    assert_eq!(r.status(), 202);
    let location = r.headers()["location"].to_str().unwrap().to_string();
    let body: serde_json::Value = r.json().unwrap();
    let id = body["id"].as_u64().unwrap();
    assert_eq!(location, format!("/api/v1/recoats/{id}"));

    // Watch the piezo outputs while the cycle runs.
    let mut piezo_seen = Vec::new();
    let run = loop {
        let s = d.status();
        piezo_seen.push((
            s["piezo"]["left_v"].as_f64().unwrap(),
            s["piezo"]["right_v"].as_f64().unwrap(),
        ));
        let run = d.get_json(&location);
        if run["state"] != "queued" && run["state"] != "running" {
            break run;
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(run["state"], "completed", "{run}");
    assert!(
        piezo_seen.iter().any(|&(l, r)| l > 1.0 && r > 1.0),
        "blade went down for the pass"
    );
    for &(l, r) in &piezo_seen {
        assert!(
            (0.0..=10.0).contains(&l) && (0.0..=10.0).contains(&r),
            "{l} {r}"
        );
    }
    let range = run["piezo_range_v"].as_array().unwrap();
    assert!(
        range[0].as_f64().unwrap() >= 0.0 && range[1].as_f64().unwrap() <= 10.0,
        "{run}"
    );

    let csv = d.get(&format!("{location}/trace")).text().unwrap();
    let trace = Trace::parse(&csv);
    assert!(trace.rows.len() > 1000);

    // Duration of the pass: a trapezoid from rest to rest over D at v with
    // acceleration a takes D/v + v/a (here 3.1 s + 0.1 s). Tolerance 10 %.
    let travel = config.axis.travel_mm;
    let expected = travel / v + v / config.sim.accel_mm_s2;
    let start = trace.rows.iter().find(|r| r[1] > 0.01).unwrap()[0];
    let end = trace.rows.iter().find(|r| r[1] >= travel - 0.01).unwrap()[0];
    let took = end - start;
    assert!(
        (took - expected).abs() < 0.1 * expected,
        "pass took {took} s, expected {expected} s"
    );
    // The pass phase runs from the start of recording to the status read
    // that finds the axis arrived: the trace's arrival time, plus at most
    // the latency of that read. It also holds the time the board took to
    // accept the move, which on a busy machine (device time runs 5× wall
    // time here) can be tenths of a device second, so it is checked
    // against the trace's own clock rather than the kinematics.
    let pass_s = run["timings"]["pass_s"].as_f64().unwrap();
    assert!(
        pass_s >= end - 0.01 && pass_s - end < 0.1 * expected,
        "pass_s {pass_s}, arrival in the trace at {end} s"
    );

    // x(t) never goes back during the pass, and ends at the travel.
    for w in trace.rows.windows(2) {
        assert!(w[1][0] > w[0][0], "time increases");
        assert!(w[1][1] >= w[0][1], "x went back: {:?} -> {:?}", w[0], w[1]);
    }
    assert!((trace.rows.last().unwrap()[1] - travel).abs() < 0.01);

    // The powder's forces come from the simulated plant; the stand-in DAQ
    // of the hardware-backend run produces only bridge offsets and ripple.
    if !common::hardware_backend() {
        // Forces: zero (noise only) where the blade is not over powder, clearly
        // non-zero over the build platform. Expected noise of one decimated
        // sample: 0.3 µV/√50 per bridge, two bridges summed, / 20.9 µV/N ≈ 2.9 mN
        // in Fx and / 32.7 µV/N ≈ 1.8 mN in Fz; the analytic drag model gives
        // tens of mN over the build platform.
        let bed = &config.sim.powder;
        let margin = 1.0;
        let off: Vec<_> = trace
            .rows
            .iter()
            .filter(|r| r[1] < bed.supply_start_mm - margin || r[1] > bed.overflow_mm + margin)
            .collect();
        let on: Vec<_> = trace
            .rows
            .iter()
            .filter(|r| r[1] > bed.build_start_mm && r[1] < bed.build_end_mm)
            .collect();
        assert!(off.len() > 100 && on.len() > 100);
        let rms = |rows: &[&[f64; 8]], k: usize| {
            (rows.iter().map(|r| r[k] * r[k]).sum::<f64>() / rows.len() as f64).sqrt()
        };
        let mean = |rows: &[&[f64; 8]], k: usize| {
            rows.iter().map(|r| r[k]).sum::<f64>() / rows.len() as f64
        };
        let worst = off
            .iter()
            .max_by(|a, b| a[2].abs().total_cmp(&b[2].abs()))
            .unwrap();
        assert!(
            rms(&off, 2) < 0.006,
            "fx off powder {}, worst row {worst:?}",
            rms(&off, 2)
        );
        assert!(rms(&off, 3) < 0.004, "fz off powder {}", rms(&off, 3));
        assert!(
            mean(&on, 2) > 0.02,
            "fx over the build platform {}",
            mean(&on, 2)
        );
        assert!(
            mean(&on, 3) > 0.005,
            "fz over the build platform {}",
            mean(&on, 3)
        );
    }

    // The summary agrees with the trace.
    let n = run["summary"]["samples"].as_u64().unwrap();
    assert_eq!(n as usize, trace.rows.len());
    assert_eq!(run["lost_samples"], 0);
    assert!(
        run["calibration_id"]
            .as_str()
            .unwrap()
            .starts_with("combined("),
        "{run}"
    );
    assert!(
        run["positioner_model_id"]
            .as_str()
            .unwrap()
            .starts_with("pz-"),
        "{run}"
    );

    // The cycle ends at home with the blade up.
    let s = d.wait_status(Duration::from_secs(5), |s| s["state"] == "idle");
    assert!(
        s["stepper"]["position_mm"].as_f64().unwrap().abs() < 0.01,
        "{s}"
    );
    assert_eq!(s["piezo"]["left_v"], 0.0);
    assert_eq!(s["piezo"]["right_v"], 0.0);
}
