//! `recoater force fit|apply` as subprocesses on their file contract.

mod common;

use std::path::Path;

use sim_hal::flexure::FlexureResponse;
use std::process::Command;

fn recoater(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_recoater"))
        .current_dir(dir)
        .args(args)
        .output()
        .unwrap()
}

fn cal_csv(positions: &[f64]) -> String {
    common::weight_calibration_csv(positions)
}

#[test]
fn fit_and_apply_follow_the_contract() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    std::fs::write(p.join("cal.csv"), cal_csv(&[-1.0, 0.0, 1.0])).unwrap();
    let o = recoater(p, &["force", "fit", "cal.csv", "--out", "cal.json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cal: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p.join("cal.json")).unwrap()).unwrap();
    assert!(cal["id"].as_str().unwrap().starts_with("cal-"));
    assert_eq!(cal["thesis"].as_array().unwrap().len(), 6);

    let r = FlexureResponse::default();
    let uv = r.bridges_uv(0.5, -0.5, 0.0);
    let tiny = r.bridges_uv(0.0, -0.001, 0.0);
    std::fs::write(
        p.join("in.csv"),
        format!(
            "t_s,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv\n0,{},{},{},{}\n1,{},{},{},{}\n",
            uv[0], uv[1], uv[2], uv[3], tiny[0], tiny[1], tiny[2], tiny[3]
        ),
    )
    .unwrap();
    let o = recoater(
        p,
        &[
            "force",
            "apply",
            "--cal",
            "cal.json",
            "in.csv",
            "--out",
            "forces.csv",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = std::fs::read_to_string(p.join("forces.csv")).unwrap();
    let mut lines = out.lines();
    assert_eq!(lines.next(), Some("fx_n,fz_n,position"));
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert!((row[0].parse::<f64>().unwrap() - 0.5).abs() < 1e-3, "{out}");
    assert!((row[1].parse::<f64>().unwrap() - 0.5).abs() < 1e-3, "{out}");
    assert!(row[2].parse::<f64>().unwrap().abs() < 1e-3, "{out}");
    assert!(
        lines.next().unwrap().ends_with(','),
        "a tiny load is not placed: {out}"
    );
}

#[test]
fn bad_and_singular_calibrations_exit_2() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    std::fs::write(p.join("one.csv"), cal_csv(&[0.0])).unwrap();
    let o = recoater(p, &["force", "fit", "one.csv", "--out", "c.json"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("singular"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!p.join("c.json").exists());
    let head =
        "t_s,mass_g,axis,position,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv\n";
    for (body, want) in [
        ("0,1,sideways,0,0,0,0,0\n", "bad.csv:2: column `axis`"),
        ("0,1,normal,2,0,0,0,0\n", "bad.csv:2: column `position`"),
        ("0,x,normal,0,0,0,0,0\n", "bad.csv:2: column `mass_g`"),
        (
            "1,1,normal,0,0,0,0,0\n0,1,normal,0,0,0,0,0\n",
            "bad.csv:3: column `t_s`",
        ),
    ] {
        std::fs::write(p.join("bad.csv"), format!("{head}{body}")).unwrap();
        let o = recoater(p, &["force", "fit", "bad.csv", "--out", "c.json"]);
        assert_eq!(o.status.code(), Some(2));
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains(want), "{e} should contain {want}");
    }
    std::fs::write(
        p.join("bad.csv"),
        "t_s,mass_g,axis,position,normal_left_uv\n",
    )
    .unwrap();
    let o = recoater(p, &["force", "fit", "bad.csv", "--out", "c.json"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.csv:1: column `normal_right_uv`"));
}

/// The daemon records traces with a fitted calibration named in its
/// configuration, and names it in the run; an unusable file stops it at
/// start with the file's name.
#[test]
fn the_daemon_uses_a_fitted_calibration() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    std::fs::write(p.join("cal.csv"), cal_csv(&[-1.0, 0.0, 1.0])).unwrap();
    let o = recoater(p, &["force", "fit", "cal.csv", "--out", "cal.json"]);
    assert!(o.status.success());
    let cal: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p.join("cal.json")).unwrap()).unwrap();
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("config/default.toml")).unwrap();
    let mut cfg: toml::Table = toml::from_str(&text).unwrap();
    cfg["calibration"].as_table_mut().unwrap().insert(
        "file".into(),
        toml::Value::String(p.join("cal.json").display().to_string()),
    );
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    cfg["daemon"]
        .as_table_mut()
        .unwrap()
        .insert("port".into(), toml::Value::Integer(port.into()));
    cfg["sim"]
        .as_table_mut()
        .unwrap()
        .insert("time_scale".into(), toml::Value::Float(5.0));
    // The force checks below are sized for the analytic drag model: at a
    // 50 µm layer the DEM window spreads almost nothing (docs/dem.md).
    cfg["sim"].as_table_mut().unwrap()["powder"]
        .as_table_mut()
        .unwrap()
        .insert("model".into(), toml::Value::String("analytic".into()));
    std::fs::write(p.join("d.toml"), toml::to_string(&cfg).unwrap()).unwrap();
    let data = p.join("data");
    let mut child = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .current_dir(&root)
        .args(["serve", "--config"])
        .arg(p.join("d.toml"))
        .arg("--data-dir")
        .arg(&data)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let base = line
        .trim()
        .strip_prefix("recoater listening on ")
        .unwrap()
        .to_string();
    let http = reqwest::blocking::Client::new();
    let r: serde_json::Value = http
        .post(format!("{base}/api/v1/recoats"))
        .json(&serde_json::json!({"velocity_mm_s": 150, "layer_um": 50}))
        .send()
        .unwrap()
        .json()
        .unwrap();
    let id = r["id"].as_u64().unwrap();
    let t0 = std::time::Instant::now();
    let run = loop {
        let run: serde_json::Value = http
            .get(format!("{base}/api/v1/recoats/{id}"))
            .send()
            .unwrap()
            .json()
            .unwrap();
        if run["state"] != "queued" && run["state"] != "running" {
            break run;
        }
        assert!(t0.elapsed().as_secs() < 60);
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let _ = child.kill();
    let _ = child.wait();
    assert_eq!(run["state"], "completed", "{run}");
    assert_eq!(run["calibration_id"], cal["id"]);
    // The powder pushes back and lifts the blade: both means are positive.
    assert!(
        run["summary"]["fx_mean_n"].as_f64().unwrap() > 0.005,
        "{run}"
    );
    assert!(run["summary"]["fz_mean_n"].as_f64().unwrap() > 0.0, "{run}");

    std::fs::write(p.join("cal.json"), "{").unwrap();
    let o = recoater(
        &root,
        &[
            "serve",
            "--config",
            p.join("d.toml").to_str().unwrap(),
            "--data-dir",
            data.to_str().unwrap(),
        ],
    );
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("cal.json"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
