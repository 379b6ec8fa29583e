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
