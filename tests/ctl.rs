//! `recoater ctl` as a subprocess against a real daemon.

mod common;

use std::io::Write;
use std::process::{Command, Output, Stdio};

use common::Daemon;

fn ctl(d: &Daemon, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["ctl", "--url", &d.url("")])
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn the_client_drives_a_daemon_and_reports_errors_with_exit_codes() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(dir.path(), 5.0);

    let o = ctl(&d, &["status"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).starts_with("idle"), "{}", text(&o));

    let o = ctl(
        &d,
        &[
            "recoat",
            "--velocity",
            "150",
            "--layer",
            "50",
            "--travel",
            "100",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("run 1 completed"), "{}", text(&o));

    let o = ctl(&d, &["runs"]);
    assert!(o.status.success());
    let t = text(&o);
    assert!(
        t.lines()
            .nth(1)
            .unwrap()
            .starts_with("1\trecoat\tcompleted"),
        "{t}"
    );

    let out = dir.path().join("t1.csv");
    let o = ctl(&d, &["trace", "1", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let csv = std::fs::read_to_string(&out).unwrap();
    assert!(csv.starts_with("t_s,x_mm,"));
    assert!(text(&o).contains(&format!("{} rows", csv.lines().count() - 1)));

    // A refused request: exit 1 with the daemon's message, nothing written.
    let o = ctl(&d, &["recoat", "--velocity", "500", "--layer", "50"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("velocity_mm_s"), "{}", text(&o));
    let missing = dir.path().join("t9.csv");
    let o = ctl(&d, &["trace", "9", "--out", missing.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(!missing.exists() && !missing.with_extension("part").exists());

    let o = ctl(&d, &["watch", "--count", "1"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).starts_with("idle"), "{}", text(&o));

    let o = ctl(&d, &["stop"]);
    assert!(o.status.success());
    assert!(text(&o).contains("safe state"));

    // The calibration prompts come on the terminal; `q` cancels.
    let mut child = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["ctl", "--url", &d.url(""), "calibrate"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(b"q\n").unwrap();
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let t = text(&o);
    assert!(
        t.contains("[1/42] Take all weights off") && t.contains("cancelled"),
        "{t}"
    );
    assert_eq!(
        d.get_json("/api/v1/calibration/sequence")["state"],
        "cancelled"
    );
}

#[test]
fn an_unreachable_daemon_is_exit_code_2() {
    let o = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["ctl", "--url", "http://127.0.0.1:9", "status"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot reach the daemon"));
}

#[test]
fn ctl_sequence_follows_the_steps_and_asks_at_prompts() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(dir.path(), 5.0);
    let file = dir.path().join("seq.toml");
    std::fs::write(
        &file,
        "name = 'two speeds'\n\
         [[step]]\ndo = 'home'\n\
         [[step]]\ndo = 'prompt'\nmessage = 'Level the bed'\n\
         [[step]]\ndo = 'recoat'\nvelocity_mm_s = 150\nlayer_um = 50\ntravel_mm = 60\n\
         [[step]]\ndo = 'wait'\nseconds = 0.5\n\
         [[step]]\ndo = 'recoat'\nvelocity_mm_s = 100\nlayer_um = 50\ntravel_mm = 60\n",
    )
    .unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["ctl", "--url", &d.url(""), "sequence"])
        .arg(&file)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(b"\n").unwrap();
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("Level the bed"), "{t}");
    assert!(t.contains("[5/5] recoat at 100 mm/s"), "{t}");
    assert!(t.contains("sequence 1 completed"), "{t}");
    let runs = d.get_json("/api/v1/runs?kind=recoat")["runs"].clone();
    assert_eq!(runs.as_array().unwrap().len(), 2);
    assert!(
        runs.as_array()
            .unwrap()
            .iter()
            .all(|r| r["sequence_id"] == 1 && r["state"] == "completed")
    );

    // A bad file is refused with its step; no run is made.
    std::fs::write(&file, "name = 'x'\n[[step]]\ndo = 'wait'\nseconds = -3\n").unwrap();
    let o = ctl(&d, &["sequence", file.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("step 1: seconds = -3"), "{}", text(&o));
    assert_eq!(
        d.get_json("/api/v1/runs")["runs"].as_array().unwrap().len(),
        3
    );
}
