//! `recoater ctl`: a command-line client of a running daemon.
//!
//! The address comes from `--url` or `RECOATER_URL` (default
//! `http://127.0.0.1:8470`), the token from `--token` or `RECOATER_TOKEN`.
//! Errors from the daemon are printed as it sent them; the exit code is 1
//! for a refused request and 2 for a daemon that cannot be reached.

use std::io::{BufRead, IsTerminal, Write};
use std::path::Path;
use std::time::Duration;

use serde_json::{Value, json};

/// A failed command: exit code and message.
pub type Failure = (u8, String);

/// A connection to the daemon.
pub struct Client {
    base: String,
    token: Option<String>,
    http: reqwest::blocking::Client,
}

impl Client {
    /// A client of the daemon at `base` (e.g. `http://127.0.0.1:8470`).
    ///
    /// # Errors
    /// The HTTP client cannot be built.
    pub fn new(base: &str, token: Option<String>) -> Result<Self, Failure> {
        let http = reqwest::blocking::Client::builder()
            .timeout(Duration::from_secs(600))
            .build()
            .map_err(|e| (2, format!("http client: {e}")))?;
        Ok(Self {
            base: base.trim_end_matches('/').to_string(),
            token,
            http,
        })
    }

    fn send(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<&Value>,
    ) -> Result<reqwest::blocking::Response, Failure> {
        let mut r = self.http.request(method, format!("{}{path}", self.base));
        if let Some(t) = &self.token {
            r = r.bearer_auth(t);
        }
        if let Some(b) = body {
            r = r.json(b);
        }
        r.send()
            .map_err(|e| (2, format!("cannot reach the daemon at {}: {e}", self.base)))
    }

    /// Sends a request and returns the JSON answer, or the daemon's error.
    ///
    /// # Errors
    /// Unreachable daemon (2) or a refused request (1, the daemon's message).
    pub fn call(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<&Value>,
    ) -> Result<Value, Failure> {
        let r = self.send(method, path, body)?;
        let status = r.status();
        let text = r
            .text()
            .map_err(|e| (2, format!("reading the answer: {e}")))?;
        if !status.is_success() {
            let msg = serde_json::from_str::<Value>(&text)
                .ok()
                .and_then(|v| v["error"].as_str().map(str::to_string))
                .unwrap_or(text);
            return Err((1, format!("{status}: {msg}")));
        }
        serde_json::from_str(&text).map_err(|e| {
            (
                2,
                format!("the daemon sent something that is not JSON: {e}"),
            )
        })
    }

    fn get(&self, path: &str) -> Result<Value, Failure> {
        self.call(reqwest::Method::GET, path, None)
    }

    fn post(&self, path: &str, body: &Value) -> Result<Value, Failure> {
        self.call(reqwest::Method::POST, path, Some(body))
    }
}

/// One line about the machine.
pub fn status_line(s: &Value) -> String {
    let x = s["stepper"]["position_mm"]
        .as_f64()
        .map_or("-".to_string(), |x| format!("{x:.2} mm"));
    let phase = s["phase"]
        .as_str()
        .map(|p| format!(" ({p})"))
        .unwrap_or_default();
    let run = s["current_run"]
        .as_u64()
        .map(|r| format!(", run {r}"))
        .unwrap_or_default();
    let err = s["last_error"]
        .as_str()
        .map(|e| format!("; last error: {e}"))
        .unwrap_or_default();
    format!(
        "{}{phase}{run}; x = {x}; piezos {:.2} / {:.2} V{err}",
        s["state"].as_str().unwrap_or("?"),
        s["piezo"]["left_v"].as_f64().unwrap_or(f64::NAN),
        s["piezo"]["right_v"].as_f64().unwrap_or(f64::NAN),
    )
}

/// `ctl status`.
///
/// # Errors
/// See [`Client::call`].
pub fn status(c: &Client) -> Result<String, Failure> {
    Ok(status_line(&c.get("/api/v1/status")?))
}

/// `ctl recoat`: starts (or queues) a recoat and follows it to its end.
///
/// # Errors
/// See [`Client::call`]; a run that does not complete is exit code 1.
pub fn recoat(c: &Client, body: &Value, wait: bool) -> Result<String, Failure> {
    let r = c.post("/api/v1/recoats", body)?;
    let id = r["id"]
        .as_u64()
        .ok_or((2, "no run id in the answer".to_string()))?;
    if !wait {
        return Ok(format!("run {id} {}", r["state"].as_str().unwrap_or("")));
    }
    let tty = std::io::stderr().is_terminal();
    loop {
        let run = c.get(&format!("/api/v1/runs/{id}"))?;
        let state = run["state"].as_str().unwrap_or("?").to_string();
        if tty {
            let s = c.get("/api/v1/status")?;
            eprint!("\r\x1b[2Krun {id}: {state}; {}", status_line(&s));
            let _ = std::io::stderr().flush();
        }
        if !matches!(state.as_str(), "queued" | "running") {
            if tty {
                eprintln!();
            }
            let msg = run["message"]
                .as_str()
                .map(|m| format!(": {m}"))
                .unwrap_or_default();
            let line = format!("run {id} {state}{msg}");
            return if state == "completed" {
                Ok(line)
            } else {
                Err((1, line))
            };
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// `ctl runs`: a table of recent runs.
///
/// # Errors
/// See [`Client::call`].
pub fn runs(c: &Client, query: &str) -> Result<String, Failure> {
    let page = c.get(&format!("/api/v1/runs?{query}"))?;
    let mut out = String::from("id\tkind\tstate\tcreated_at\tmessage\n");
    for r in page["runs"].as_array().into_iter().flatten() {
        out += &format!(
            "{}\t{}\t{}\t{}\t{}\n",
            r["id"],
            r["kind"].as_str().unwrap_or(""),
            r["state"].as_str().unwrap_or(""),
            r["created_at"].as_str().unwrap_or(""),
            r["message"].as_str().unwrap_or("")
        );
    }
    if let Some(next) = page["next_cursor"].as_str() {
        out += &format!("(more: --cursor {next})\n");
    }
    Ok(out.trim_end().to_string())
}

/// `ctl layers PRINT_ID`: one line per layer, the monitor's verdict and
/// what it found (tab-separated, with a header).
///
/// # Errors
/// See [`Client::call`].
pub fn layers(c: &Client, print_id: u64) -> Result<String, Failure> {
    let mut all = Vec::new();
    let mut from = Some(0);
    while let Some(f) = from {
        let page = c.get(&format!(
            "/api/v1/prints/{print_id}/layers?from={f}&limit=1000"
        ))?;
        all.extend(page["layers"].as_array().cloned().unwrap_or_default());
        from = page["next_from"].as_u64();
    }
    let mut out = String::from("layer\trun\tstate\tverdict\tdrag_mN\tdrag_ratio\tfindings\n");
    for l in &all {
        let m = &l["monitor"];
        let mut findings = Vec::new();
        if let Some(sf) = m["short_feed"].as_object() {
            findings.push(format!(
                "short feed at x {:.1} mm ({:.1} mm uncovered)",
                sf["x_mm"].as_f64().unwrap_or(f64::NAN),
                sf["uncovered_mm"].as_f64().unwrap_or(f64::NAN)
            ));
        }
        for e in m["events"].as_array().into_iter().flatten() {
            let y = e["y"]
                .as_f64()
                .map_or(String::new(), |y| format!(", y {y:+.2}"));
            findings.push(format!(
                "{} at x {:.1} mm{y}, Fz {:.1} mN",
                e["class"].as_str().unwrap_or("?"),
                e["x_mm"].as_f64().unwrap_or(f64::NAN),
                e["peak_fz_n"].as_f64().unwrap_or(f64::NAN) * 1e3
            ));
        }
        if let Some(h) = m["hopping"].as_object() {
            findings.push(format!(
                "hopping {:.1} Hz, {:.1} mN",
                h["frequency_hz"].as_f64().unwrap_or(f64::NAN),
                h["amplitude_n"].as_f64().unwrap_or(f64::NAN) * 1e3
            ));
        }
        if m["learning"].as_bool() == Some(true) {
            findings.push("learning the expected drag".into());
        }
        let num = |v: &Value, k: f64, digits: usize| {
            v.as_f64()
                .map_or("-".to_string(), |x| format!("{:.*}", digits, x * k))
        };
        out += &format!(
            "{}\t{}\t{}\t{}\t{}\t{}\t{}\n",
            l["layer"],
            l["run"],
            l["state"].as_str().unwrap_or(""),
            l["verdict"].as_str().unwrap_or("-"),
            num(&m["drag_n"], 1e3, 1),
            num(&m["drag_ratio"], 1.0, 3),
            findings.join("; ")
        );
    }
    Ok(out.trim_end().to_string())
}

/// `ctl trace ID --out FILE`: downloads a trace; the file appears whole or
/// not at all.
///
/// # Errors
/// See [`Client::call`]; the file cannot be written.
pub fn trace(c: &Client, id: u64, out: &Path) -> Result<String, Failure> {
    let r = c.send(
        reqwest::Method::GET,
        &format!("/api/v1/runs/{id}/trace"),
        None,
    )?;
    let status = r.status();
    let bytes = r
        .bytes()
        .map_err(|e| (2, format!("reading the trace: {e}")))?;
    if !status.is_success() {
        return Err((1, format!("{status}: {}", String::from_utf8_lossy(&bytes))));
    }
    crate::fsutil::write_atomic(out, &bytes).map_err(|e| (1, e.to_string()))?;
    let rows = bytes
        .iter()
        .filter(|b| **b == b'\n')
        .count()
        .saturating_sub(1);
    Ok(format!("{}: {rows} rows", out.display()))
}

/// `ctl stop`.
///
/// # Errors
/// See [`Client::call`].
pub fn stop(c: &Client) -> Result<String, Failure> {
    let r = c.post("/api/v1/stop", &json!({}))?;
    Ok(match r["aborted_run"].as_u64() {
        Some(id) => format!("stopped; run {id} aborted; the machine is in the safe state"),
        None => "stopped; the machine is in the safe state".into(),
    })
}

/// `ctl calibrate [FILE]`: runs the weight sequence with prompts on the
/// terminal (Enter confirms a step, `q` cancels).
///
/// # Errors
/// See [`Client::call`]; a cancelled or failed session is exit code 1.
pub fn calibrate(c: &Client, file: Option<&Path>) -> Result<String, Failure> {
    let body = match file {
        Some(f) => {
            let text =
                std::fs::read_to_string(f).map_err(|e| (1, format!("{}: {e}", f.display())))?;
            json!({ "sequence": text })
        }
        None => json!({}),
    };
    let mut s = c.post("/api/v1/calibration/sequence", &body)?;
    let stdin = std::io::stdin();
    while s["state"] == "waiting_for_operator" {
        eprint!(
            "[{}/{}] {} [Enter = done, q = cancel] ",
            s["step"].as_u64().unwrap_or(0) + 1,
            s["steps"],
            s["prompt"].as_str().unwrap_or("")
        );
        let mut line = String::new();
        let n = stdin
            .lock()
            .read_line(&mut line)
            .map_err(|e| (2, e.to_string()))?;
        if n == 0 || line.trim() == "q" {
            c.call(
                reqwest::Method::DELETE,
                "/api/v1/calibration/sequence",
                None,
            )?;
            return Err((
                1,
                "calibration cancelled; the readings taken are kept".into(),
            ));
        }
        s = c.post("/api/v1/calibration/sequence/confirm", &json!({}))?;
    }
    match s["state"].as_str() {
        Some("completed") => Ok(format!(
            "calibration {} stored as {} (name it in calibration.file to use it)",
            s["result"]["calibration_id"].as_str().unwrap_or("?"),
            s["result"]["calibration_file"].as_str().unwrap_or("?")
        )),
        _ => Err((1, format!("calibration {}: {}", s["state"], s["error"]))),
    }
}

/// `ctl sequence`: queues a sequence file, prints each step as it ends,
/// asks at each prompt on this terminal (Enter confirms, `q` cancels) and
/// returns when the sequence has ended.
///
/// # Errors
/// The file cannot be read, the daemon refused it, or the sequence did not
/// complete (exit 1).
pub fn sequence(c: &Client, file: &Path) -> Result<String, Failure> {
    let text =
        std::fs::read_to_string(file).map_err(|e| (1, format!("{}: {e}", file.display())))?;
    let p = c.post("/api/v1/sequences", &json!({ "sequence": text }))?;
    let id = p["id"]
        .as_u64()
        .ok_or((2, "the daemon sent no id".to_string()))?;
    let steps = p["steps"].as_u64().unwrap_or(0);
    eprintln!(
        "sequence {id} ({}) queued: {steps} steps",
        p["name"].as_str().unwrap_or("")
    );
    let path = format!("/api/v1/sequences/{id}");
    let stdin = std::io::stdin();
    let mut shown = 0;
    loop {
        let p = c.get(&path)?;
        let log = p["log"].as_array().cloned().unwrap_or_default();
        for s in log.iter().skip(shown) {
            let run = s["run"]
                .as_u64()
                .map(|r| format!(" (run {r})"))
                .unwrap_or_default();
            eprintln!(
                "[{}/{steps}] {}: {}{run}",
                s["step"],
                s["action"].as_str().unwrap_or(""),
                s["outcome"].as_str().unwrap_or("")
            );
        }
        shown = log.len();
        match p["state"].as_str().unwrap_or("") {
            "completed" => {
                let mut out = format!("sequence {id} completed");
                if let Some(cal) = p["calibration_file"].as_str() {
                    out += &format!(
                        "; calibration stored as {cal} (name it in calibration.file to use it)"
                    );
                }
                if let Some(m) = p["positioner_model_file"].as_str() {
                    out += &format!("; positioner model {m}");
                }
                return Ok(out);
            }
            "failed" | "aborted" | "interrupted" => {
                return Err((
                    1,
                    format!(
                        "sequence {id} {}: {}",
                        p["state"].as_str().unwrap_or(""),
                        p["error"].as_str().unwrap_or("")
                    ),
                ));
            }
            "waiting_for_operator" => {
                eprint!(
                    "[{}/{steps}] {} [Enter = done, q = cancel] ",
                    p["step"].as_u64().unwrap_or(0) + 1,
                    p["prompt"].as_str().unwrap_or("")
                );
                let mut line = String::new();
                let n = stdin
                    .lock()
                    .read_line(&mut line)
                    .map_err(|e| (2, e.to_string()))?;
                let action = if n == 0 || line.trim() == "q" {
                    "cancel"
                } else {
                    "confirm"
                };
                c.post(&format!("{path}/{action}"), &json!({}))?;
            }
            _ => std::thread::sleep(std::time::Duration::from_millis(200)),
        }
    }
}

/// `ctl watch`: prints the live stream (status changes and a line per
/// sample batch) until interrupted or `limit` messages.
///
/// # Errors
/// The stream cannot be opened.
pub fn watch(base: &str, token: Option<&str>, limit: Option<usize>) -> Result<String, Failure> {
    let mut url = format!("{}/api/v1/stream", base.trim_end_matches('/')).replacen("http", "ws", 1);
    if let Some(t) = token {
        url += &format!("?access_token={t}");
    }
    let (mut ws, _) = tungstenite::connect(&url).map_err(|e| (2, format!("stream {base}: {e}")))?;
    let mut n = 0;
    let stdout = std::io::stdout();
    loop {
        let msg = match ws.read() {
            Ok(tungstenite::Message::Text(t)) => t,
            Ok(tungstenite::Message::Close(_)) | Err(_) => return Ok("stream closed".into()),
            Ok(_) => continue,
        };
        let v: Value = serde_json::from_str(&msg).unwrap_or(Value::Null);
        let line = match v["type"].as_str() {
            Some("status") => status_line(&v["status"]),
            Some("samples") => {
                let s = v["samples"].as_array().cloned().unwrap_or_default();
                let last = s.last().cloned().unwrap_or(Value::Null);
                format!(
                    "run {}: {} samples (missed {}); t = {:.3} s, x = {:.2} mm, Fx = {:.4} N, Fz = {:.4} N",
                    v["run"],
                    s.len(),
                    v["lost_before"],
                    last["t_s"].as_f64().unwrap_or(f64::NAN),
                    last["x_mm"].as_f64().unwrap_or(f64::NAN),
                    last["fx_n"].as_f64().unwrap_or(f64::NAN),
                    last["fz_n"].as_f64().unwrap_or(f64::NAN)
                )
            }
            _ => msg.to_string(),
        };
        if writeln!(stdout.lock(), "{line}").is_err() {
            return Ok(String::new());
        }
        n += 1;
        if limit.is_some_and(|l| n >= l) {
            return Ok(String::new());
        }
    }
}

/// What `ctl discrepancy` sends: a dataset directory or stored runs.
#[derive(Debug, Clone, Copy)]
pub enum DiscrepancyInput<'a> {
    /// A directory with dataset.json and the run files, sent inline.
    Dataset(&'a Path),
    /// Ids of runs stored by the daemon.
    Runs(&'a [u64]),
}

/// `ctl discrepancy (DATASET_DIR | --runs ID,…) [--out REPORT.json]
/// [--seed N]`: sends the dataset, or the run ids, to
/// `POST /api/v1/discrepancy` and prints the verdict; `--out` keeps
/// report.json.
///
/// # Errors
/// Code 2 for a bad dataset (checked here first, then by the daemon) or
/// runs the daemon cannot compare.
pub fn discrepancy(
    c: &Client,
    input: DiscrepancyInput<'_>,
    out: Option<&Path>,
    seed: u64,
) -> Result<String, Failure> {
    let body = match input {
        DiscrepancyInput::Dataset(dir) => {
            let inline = crate::discrepancy::read_inline(dir)
                .map_err(|e| (if e.is_bad_input() { 2 } else { 1 }, e.to_string()))?;
            json!({"dataset": inline, "seed": seed})
        }
        DiscrepancyInput::Runs(ids) => json!({"runs": ids, "seed": seed}),
    };
    let r = c.post("/api/v1/discrepancy", &body)?;
    if let Some(out) = out {
        let text = serde_json::to_string_pretty(&r).map_err(|e| (1, e.to_string()))?;
        std::fs::write(out, text + "\n").map_err(|e| (1, format!("{}: {e}", out.display())))?;
    }
    let effects: Vec<&str> = r["accepted"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x["effect"].as_str()).collect())
        .unwrap_or_default();
    Ok(format!(
        "verdict {}{}; held-out {} {:.4} → {:.4}; report in {} on the daemon",
        r["verdict"].as_str().unwrap_or("?"),
        if effects.is_empty() {
            String::new()
        } else {
            format!(" ({})", effects.join(", "))
        },
        r["gap"]["metric"].as_str().unwrap_or(""),
        r["gap"]["heldout_before"].as_f64().unwrap_or(f64::NAN),
        r["gap"]["heldout_after"].as_f64().unwrap_or(f64::NAN),
        r["report_dir"].as_str().unwrap_or("?")
    ))
}
