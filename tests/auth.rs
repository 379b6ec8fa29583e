//! API tokens on a real daemon: 401 without or with a bad token, 403 for a
//! viewer's write, stop for any valid token, the stream with a query token,
//! and no token in the logs.

mod common;

use std::process::Command;

use common::Daemon;
use serde_json::{Value, json};

const VIEWER: &str = "viewer-token-0123456789";
const OPERATOR: &str = "operator-token-9876543210";

fn config_with_tokens(dir: &std::path::Path) -> std::path::PathBuf {
    common::config_with_tokens(
        dir,
        &[
            ("bench pc", "viewer", VIEWER),
            ("operator", "operator", OPERATOR),
        ],
    )
}

fn call(
    d: &Daemon,
    method: reqwest::Method,
    path: &str,
    token: Option<&str>,
    body: Option<Value>,
) -> reqwest::blocking::Response {
    let mut r = reqwest::blocking::Client::new().request(method, d.url(path));
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    if let Some(b) = body {
        r = r.json(&b);
    }
    r.send().unwrap()
}

#[test]
fn tokens_and_roles_are_enforced_and_never_logged() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_with_tokens(dir.path());
    let log = dir.path().join("daemon.log");
    let d = Daemon::start_logged(&cfg, &dir.path().join("data"), 5.0, &log);
    let recoat = json!({"velocity_mm_s": 20, "layer_um": 50});
    use reqwest::Method;

    let r = call(&d, Method::GET, "/api/v1/status", None, None);
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    assert_eq!(
        call(&d, Method::GET, "/api/v1/status", Some("guess"), None).status(),
        401
    );
    assert_eq!(
        call(
            &d,
            Method::POST,
            "/api/v1/recoats",
            None,
            Some(recoat.clone())
        )
        .status(),
        401
    );
    assert_eq!(
        call(
            &d,
            Method::POST,
            "/api/v1/recoats",
            Some("guess"),
            Some(recoat.clone())
        )
        .status(),
        401
    );
    let r = call(
        &d,
        Method::POST,
        "/api/v1/recoats",
        Some(VIEWER),
        Some(recoat.clone()),
    );
    assert_eq!(r.status(), 403);
    assert!(r.text().unwrap().contains("operator token"));
    assert_eq!(
        call(&d, Method::GET, "/api/v1/status", Some(VIEWER), None).status(),
        200
    );
    // Nothing moved for the refused requests.
    let s: Value = call(&d, Method::GET, "/api/v1/status", Some(VIEWER), None)
        .json()
        .unwrap();
    assert_eq!(s["state"], "idle");
    assert!(s["current_run"].is_null());

    let r = call(
        &d,
        Method::POST,
        "/api/v1/recoats",
        Some(OPERATOR),
        Some(recoat),
    );
    assert_eq!(r.status(), 202);
    // Stop is allowed for a viewer.
    let r = call(
        &d,
        Method::POST,
        "/api/v1/stop",
        Some(VIEWER),
        Some(json!({})),
    );
    assert_eq!(r.status(), 200);

    // The stream: refused without a token, accepted with one in the query.
    let ws = d.url("/api/v1/stream").replace("http://", "ws://");
    match tungstenite::connect(&ws) {
        Err(tungstenite::Error::Http(resp)) => assert_eq!(resp.status(), 401),
        other => panic!("expected 401, got {:?}", other.map(|_| ())),
    }
    let (mut sock, _) = tungstenite::connect(format!("{ws}?access_token={VIEWER}")).unwrap();
    let first = sock.read().unwrap();
    assert!(first.to_text().unwrap().contains("\"status\""));
    drop(sock);
    drop(d);

    let text = std::fs::read_to_string(&log).unwrap();
    assert!(
        text.contains("bench pc") || text.contains("unknown token"),
        "the log has the refusals"
    );
    assert!(
        !text.contains(VIEWER) && !text.contains(OPERATOR),
        "no token in the log"
    );
}

#[test]
fn a_public_address_without_tokens_is_refused_and_token_commands_work() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("open.toml");
    std::fs::write(&cfg, "[daemon]\nlisten = \"0.0.0.0\"\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["check-config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("daemon.listen") && err.contains("tokens"),
        "{err}"
    );

    let out = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["token", "new", "--name", "lab", "--role", "operator"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let first_line = text.lines().next().unwrap();
    let token = first_line.rsplit(": ").next().unwrap().to_string();
    assert!(
        text.contains(&format!(
            "sha256 = \"{}\"",
            recoater::auth::hash_token(&token)
        )),
        "{text}"
    );
    // The printed entry is a valid configuration.
    let entry = &text[text.find("[[auth.tokens]]").unwrap()..];
    std::fs::write(&cfg, format!("[daemon]\nlisten = \"0.0.0.0\"\n{entry}\n")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["check-config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
