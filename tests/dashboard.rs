//! The operator dashboard (issue 10) in a real browser: the daemon on the
//! simulated machine with auth on, headless Chromium driven by Playwright
//! (`tests/e2e/dashboard.mjs`, a real Node.js subprocess) through the page
//! — token, recoat form, live chart, history, trace download, Stop,
//! calibration, positioner, discrepancy — with one screenshot per panel
//! written to `target/tmp/dashboard/` (or `$DASHBOARD_SCREENSHOTS`).
//! Needs `node`, `/usr/bin/chromium` and `npm ci --prefix tests/e2e`, which
//! `.ci/run` installs.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::Daemon;
use serde_json::Value;

const TOKEN: &str = "dashboard-operator-token-42";

fn config_with_token(dir: &Path) -> PathBuf {
    common::config_with_tokens(dir, &[("dashboard test", "operator", TOKEN)])
}

fn authed(d: &Daemon, path: &str) -> reqwest::blocking::Response {
    d.http.get(d.url(path)).bearer_auth(TOKEN).send().unwrap()
}

/// The page and its assets come from the daemon itself, without a token,
/// with their types and a content security policy that allows nothing
/// from elsewhere.
#[test]
fn the_page_and_its_assets_are_served_by_the_daemon() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start_with(&config_with_token(dir.path()), dir.path(), 20.0, "model");
    let page = d.get("/");
    assert_eq!(page.status(), 200);
    let csp = page.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(
        csp.contains("default-src 'self'") && csp.contains("script-src 'self'"),
        "{csp}"
    );
    assert!(
        page.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/html")
    );
    let html = page.text().unwrap();
    for asset in ["/dashboard/app.js", "/dashboard/style.css"] {
        assert!(html.contains(asset), "the page loads {asset}");
        let r = d.get(asset);
        assert_eq!(r.status(), 200, "{asset}");
        assert!(r.text().unwrap().len() > 1000, "{asset} is the real file");
    }
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "no outside URL"
    );
    assert_eq!(
        d.get("/dashboard/app.js").headers()["content-type"],
        "text/javascript; charset=utf-8"
    );
    let cfg: Value = d.get("/dashboard/config.json").json().unwrap();
    assert_eq!(cfg, serde_json::json!({"auth": true, "simulated": true}));
    // The API behind it still wants the token.
    assert_eq!(d.get("/api/v1/status").status(), 401);
    assert_eq!(authed(&d, "/api/v1/status").status(), 200);
    // The positioner page's model: both major loops, rising then falling,
    // from 0 to 10 V, within the model's stroke.
    let m: Value = authed(&d, "/api/v1/blade/model").json().unwrap();
    for side in ["left", "right"] {
        let up = m[side]["up"].as_array().unwrap();
        let down = m[side]["down"].as_array().unwrap();
        assert_eq!(up.len(), 51);
        assert_eq!(
            (up[0][0].as_f64(), up[50][0].as_f64()),
            (Some(0.0), Some(10.0))
        );
        assert_eq!(down[0][0].as_f64(), Some(10.0));
        let top = up[50][1].as_f64().unwrap();
        assert!(
            (top - m[side]["stroke_um"].as_f64().unwrap()).abs() < 1e-6,
            "{side}"
        );
        // Hysteresis: at mid voltage the falling branch is higher.
        assert!(
            down[25][1].as_f64().unwrap() > up[25][1].as_f64().unwrap(),
            "{side}"
        );
    }
    // A report file that does not exist, or a name outside the three.
    assert_eq!(authed(&d, "/api/v1/discrepancy/1-2/fit.svg").status(), 404);
    assert_eq!(
        authed(&d, "/api/v1/discrepancy/1-2/..%2Frecoater.db").status(),
        404
    );
    assert_eq!(
        authed(&d, "/api/v1/discrepancy/..%2F..%2Fx/fit.svg").status(),
        404
    );
}

/// The whole page in headless Chromium: see tests/e2e/dashboard.mjs for
/// the steps. Afterwards the daemon's own record agrees with what the page
/// showed: the first recoat completed with its trace, the second aborted
/// by Stop with the blade at 0 V.
#[test]
fn the_dashboard_works_in_a_real_browser() {
    let root = common::root();
    let e2e = root.join("tests/e2e");
    assert!(
        e2e.join("node_modules/playwright-core").is_dir(),
        "Playwright is missing: run `npm ci --prefix tests/e2e` (as .ci/run does)"
    );
    let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    assert!(
        Path::new(&chromium).exists(),
        "{chromium} is missing: install Debian's chromium package (as .ci/run does)"
    );
    let shots = std::env::var_os("DASHBOARD_SCREENSHOTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard"));
    let _ = std::fs::remove_dir_all(&shots);
    let dir = tempfile::tempdir().unwrap();
    // Time runs 40× faster than on the machine: the identification sweeps
    // take seconds, not minutes. The second recoat, which the page stops
    // mid-pass, runs at 1 mm/s (below the default minimum of 5 mm/s): its
    // pass lasts 7.75 s of wall time, long enough for a browser on a busy
    // machine to see it start and press Stop.
    let config = config_with_token(dir.path());
    let text = std::fs::read_to_string(&config).unwrap();
    assert!(
        text.contains("min_velocity_mm_s = 5.0"),
        "default.toml changed"
    );
    // The print step's layer-monitor verdicts are sized to the closed-form
    // heap model (common::with_analytic_powder).
    std::fs::write(
        &config,
        common::with_analytic_powder(
            &text.replace("min_velocity_mm_s = 5.0", "min_velocity_mm_s = 1.0"),
        ),
    )
    .unwrap();
    let d = Daemon::start_with(&config, dir.path(), 40.0, "model");
    let out = Command::new("node")
        .arg(e2e.join("dashboard.mjs"))
        .current_dir(&e2e)
        .env("RECOATER_URL", &d.base)
        .env("RECOATER_TOKEN", TOKEN)
        .env("SCREENSHOT_DIR", &shots)
        .env("CHROMIUM", &chromium)
        .output()
        .expect("node runs (install Node.js)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: Value = serde_json::from_str(stdout.trim().lines().last().unwrap()).unwrap();
    assert_eq!(seen["consoleErrors"], serde_json::json!([]));
    assert_eq!(seen["foreignRequests"], serde_json::json!([]));
    assert_eq!(seen["tokenKept"], true);
    assert!(seen["liveSamples"].as_u64().unwrap() >= 200, "{seen}");
    assert!(
        seen["errorMessage"]
            .as_str()
            .unwrap()
            .contains("outside the achievable range"),
        "{seen}"
    );
    let run = |id: &Value| -> Value { authed(&d, &format!("/api/v1/runs/{id}")).json().unwrap() };
    let run1 = run(&seen["run1"]);
    assert_eq!(run1["state"], "completed", "{run1}");
    let trace = authed(&d, &format!("/api/v1/runs/{}/trace", seen["run1"]))
        .text()
        .unwrap();
    assert_eq!(
        seen["traceRows"].as_u64().unwrap() as usize,
        trace.trim().lines().count() - 1,
        "the downloaded trace is the stored one"
    );
    assert_eq!(seen["traceFile"], format!("run-{}-trace.csv", seen["run1"]));
    let run2 = run(&seen["run2"]);
    assert_eq!(run2["state"], "aborted", "{run2}");
    let st: Value = authed(&d, "/api/v1/status").json().unwrap();
    assert_eq!(st["piezo"]["left_v"], 0.0);
    assert_eq!(st["piezo"]["right_v"], 0.0);
    // The prints tab: the monitored print's layers, the plate map's
    // growing contact opening its layer's trace around 192 mm, the
    // residual image's last row opening layer 11.
    let layers: Value = authed(&d, &format!("/api/v1/prints/{}/layers", seen["printId"]))
        .json()
        .unwrap();
    let verdicts: Vec<Value> = layers["layers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["verdict"].clone())
        .collect();
    assert_eq!(seen["printLayers"], serde_json::json!(verdicts), "{seen}");
    let title = seen["layerTrace"].as_str().unwrap();
    assert!(title.contains("at x 19"), "{title}");
    assert!(
        seen["imageTrace"]
            .as_str()
            .unwrap()
            .starts_with("Layer 11 "),
        "{seen}"
    );
    assert_eq!(seen["liveTicks"]["unit"], "mN", "{seen}");
    for panel in [
        "operate",
        "history",
        "prints",
        "calibration",
        "positioner",
        "discrepancy",
    ] {
        let png = shots.join(format!("{panel}.png"));
        let bytes = std::fs::read(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
        assert!(
            bytes.starts_with(b"\x89PNG") && bytes.len() > 10_000,
            "{panel}"
        );
    }
}
