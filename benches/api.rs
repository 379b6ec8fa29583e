//! HTTP API benchmark (issue #7 targets), on the real daemon served
//! in-process on port 0 (`recoater::serve`, its own runtime) with the
//! simulated machine at time scale 1:
//!
//! 1. `status`: 50 keep-alive clients send `GET /api/v1/status` back to
//!    back, with the machine idle and while a recoat records at the full
//!    bridge rate (4 × 50 kS/s); afterwards the run's recording statistics.
//! 2. `list`: 10,000 runs stored through `RunStore`, then pages of 100
//!    timed through the store and over HTTP.
//!
//! Run: `cargo bench --bench api` (both); `-- status` or `-- list` for one;
//! `--quick` for short windows.

#[path = "../tests/common/api_load.rs"]
mod api_load;
#[path = "../tests/common/collision_latency.rs"]
mod collision_latency;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use api_load::{InProcessDaemon, Load, LoadSpec, fill_runs, hammer};
use collision_latency::{cpu_pressure_s, quantile};
use recoater::runs::{RunQuery, RunState, RunStore};
use serde_json::{Value, json};

/// Kernel clock ticks per second of `/proc/self/stat` (USER_HZ).
const CLK_TCK: f64 = 100.0;

/// CPU time of this process (all threads, user + system), s.
fn process_cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").expect("/proc/self/stat");
    let rest = &stat[stat.rfind(')').expect("comm") + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    let ticks = |i: usize| f[i - 3].parse::<f64>().expect("ticks");
    (ticks(14) + ticks(15)) / CLK_TCK
}

/// Time this process's threads spent waiting for a CPU, s, split into the
/// daemon's runtime workers, the clients' runtime workers and the rest
/// (recorder thread, blocking pool, probe, main).
fn runqueue_wait_by_group_s() -> [f64; 3] {
    let mut out = [0.0; 3];
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return out;
    };
    for t in tasks.flatten() {
        let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
        let Some(wait) = std::fs::read_to_string(t.path().join("schedstat"))
            .ok()
            .and_then(|s| s.split_whitespace().nth(1)?.parse::<f64>().ok())
        else {
            continue;
        };
        let k = if comm.starts_with("daemon-rt") {
            0
        } else if comm.starts_with("client-rt") {
            1
        } else {
            2
        };
        out[k] += wait * 1e-9;
    }
    out
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

/// `some avg10=… avg60=…` of `/proc/pressure/cpu`.
fn pressure_avgs() -> String {
    std::fs::read_to_string("/proc/pressure/cpu")
        .ok()
        .and_then(|t| {
            let l = t.lines().find(|l| l.starts_with("some"))?;
            Some(
                l.split_whitespace()
                    .skip(1)
                    .take(2)
                    .collect::<Vec<_>>()
                    .join(" "),
            )
        })
        .unwrap_or_else(|| "?".into())
}

fn machine_line(when: &str) {
    println!(
        "  machine {when}: load average {}, CPU pressure some {}",
        loadavg(),
        pressure_avgs()
    );
}

/// What the machine did during a measured window.
struct Window {
    wall: Instant,
    cpu_s: f64,
    wait_s: [f64; 3],
    pressure_s: Option<f64>,
}

impl Window {
    fn open() -> Self {
        Self {
            wall: Instant::now(),
            cpu_s: process_cpu_s(),
            wait_s: runqueue_wait_by_group_s(),
            pressure_s: cpu_pressure_s(),
        }
    }

    fn close(self) -> String {
        let wall = self.wall.elapsed().as_secs_f64();
        let wait = runqueue_wait_by_group_s();
        let pressure = cpu_pressure_s()
            .zip(self.pressure_s)
            .map_or(f64::NAN, |(b, a)| 100.0 * (b - a) / wall);
        format!(
            "process CPU {:.0} % of one core; threads waiting for a CPU: daemon runtime {:.2} s, clients' runtime {:.2} s, others {:.2} s (per s of wall: {:.2}, {:.2}, {:.2}); machine CPU pressure (some) {pressure:.0} % of the window",
            100.0 * (process_cpu_s() - self.cpu_s) / wall,
            wait[0] - self.wait_s[0],
            wait[1] - self.wait_s[1],
            wait[2] - self.wait_s[2],
            (wait[0] - self.wait_s[0]) / wall,
            (wait[1] - self.wait_s[1]) / wall,
            (wait[2] - self.wait_s[2]) / wall,
        )
    }
}

/// A thread that sleeps 1 ms at a time and records how late it wakes, s:
/// how promptly this machine runs a thread that asks for the CPU.
struct Probe {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Vec<f64>>,
}

impl Probe {
    fn start() -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let s = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("probe".into())
            .spawn(move || {
                let mut late = Vec::new();
                while !s.load(Ordering::Relaxed) {
                    let t0 = Instant::now();
                    std::thread::sleep(Duration::from_millis(1));
                    late.push(t0.elapsed().as_secs_f64() - 1e-3);
                }
                late
            })
            .expect("probe thread");
        Self { stop, thread }
    }

    fn finish(self) -> String {
        self.stop.store(true, Ordering::Relaxed);
        let late = self.thread.join().expect("probe");
        format!(
            "probe thread (1 ms sleeps, {} wake-ups) late by median {:.2} ms, p99 {:.2} ms, max {:.1} ms; {} wake-ups more than 5 ms late",
            late.len(),
            quantile(&late, 0.5) * 1e3,
            quantile(&late, 0.99) * 1e3,
            quantile(&late, 1.0) * 1e3,
            late.iter().filter(|&&l| l > 5e-3).count()
        )
    }
}

fn ms(v: f64) -> String {
    format!("{:.2}", v * 1e3)
}

fn latency_row(name: &str, load: &Load) {
    let l = &load.latencies_s;
    println!(
        "| {name} | {} | {} | {} | {} | {:.0} | {} |",
        ms(quantile(l, 0.5)),
        ms(quantile(l, 0.99)),
        ms(quantile(l, 0.999)),
        ms(quantile(l, 1.0)),
        load.rate_per_s(),
        load.errors
    );
}

fn latency_header() {
    println!(
        "| Load | median ms | p99 ms | p99.9 ms | max ms | requests/s | errors |\n|---|---|---|---|---|---|---|"
    );
}

/// A counter of `GET /metrics`.
async fn metric(http: &reqwest::Client, daemon: &InProcessDaemon, name: &str) -> f64 {
    let text = http
        .get(daemon.url("/metrics"))
        .send()
        .await
        .expect("metrics")
        .text()
        .await
        .expect("metrics text");
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or_else(|| panic!("metric {name} missing"))
}

async fn get_json(http: &reqwest::Client, url: &str) -> Value {
    let r = http.get(url).send().await.expect("GET");
    assert!(r.status().is_success(), "GET {url}: {}", r.status());
    r.json().await.expect("json")
}

/// Starts a 10 mm/s recoat (a 31 s pass over the bed), loads the status
/// as `spec` says once the pass records, and reports what the acquisition
/// did meanwhile and the run's recording statistics at its end.
async fn while_recording(http: &reqwest::Client, daemon: &InProcessDaemon, spec: LoadSpec) -> Load {
    let status_url = daemon.url("/api/v1/status");
    let r = http
        .post(daemon.url("/api/v1/recoats"))
        .json(&json!({ "velocity_mm_s": 10.0, "layer_um": 50.0 }))
        .send()
        .await
        .expect("POST recoat");
    assert_eq!(r.status().as_u16(), 202, "recoat refused");
    let id = r.json::<Value>().await.expect("json")["id"]
        .as_u64()
        .expect("run id");
    let t_wait = Instant::now();
    loop {
        let st = get_json(http, &status_url).await;
        if st["phase"] == "pass" {
            break;
        }
        assert!(t_wait.elapsed() < Duration::from_secs(60), "no pass: {st}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let blocks0 = metric(http, daemon, "recoater_bridge_blocks_total").await;
    let lost0 = metric(http, daemon, "recoater_bridge_lost_samples_total").await;
    let t0 = Instant::now();
    let w = Window::open();
    let probe = Probe::start();
    let load = hammer(&status_url, 200, spec).await;
    let stats = w.close();
    let probe = probe.finish();
    let t_window = t0.elapsed().as_secs_f64();
    let blocks1 = metric(http, daemon, "recoater_bridge_blocks_total").await;
    let lost1 = metric(http, daemon, "recoater_bridge_lost_samples_total").await;
    let still = get_json(http, &status_url).await;
    println!("recording, {}: {stats}", describe(&spec));
    println!("  {probe}");
    machine_line("after");
    println!(
        "  during the {t_window:.1} s of load (warm-up included): {} bridge blocks read ({:.0} blocks/s; the bridges make 500/s), {} samples lost; phase at the end: {}",
        blocks1 - blocks0,
        (blocks1 - blocks0) / t_window,
        lost1 - lost0,
        still["phase"]
    );
    assert_eq!(still["phase"], "pass", "the pass ended during the load");
    let run_url = daemon.url(&format!("/api/v1/runs/{id}"));
    let run = loop {
        let run = get_json(http, &run_url).await;
        if run["state"] != "queued" && run["state"] != "running" {
            break run;
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    };
    let rec = &run["recording"];
    println!(
        "  run {id}: state {}, pass {:.2} s; lost_samples {}; recording: trace_rows {}, recorder_lost_samples {}, recorder_lost_raw_blocks {}, live_lost_samples {}",
        run["state"],
        run["timings"]["pass_s"].as_f64().unwrap_or(f64::NAN),
        run["lost_samples"],
        rec["trace_rows"],
        rec["recorder_lost_samples"],
        rec["recorder_lost_raw_blocks"],
        rec["live_lost_samples"],
    );
    load
}

fn describe(spec: &LoadSpec) -> String {
    let pace = match spec.pace {
        None => "back to back".to_string(),
        Some(p) => format!(
            "each every {} ms ({:.0} requests/s offered)",
            p.as_millis(),
            spec.clients as f64 / p.as_secs_f64()
        ),
    };
    let s = if spec.clients == 1 { "" } else { "s" };
    format!("{} client{s}, {pace}", spec.clients)
}

async fn status_bench(quick: bool) {
    let (window, short) = if quick {
        (Duration::from_secs(5), Duration::from_secs(2))
    } else {
        (Duration::from_secs(20), Duration::from_secs(10))
    };
    let warmup = Duration::from_secs(1);
    let clients = 50;
    let dir = tempfile::tempdir().expect("tempdir");
    let daemon = InProcessDaemon::start(dir.path(), 1.0);
    let http = reqwest::Client::new();
    let status_url = daemon.url("/api/v1/status");
    get_json(&http, &status_url).await;
    println!(
        "# GET /api/v1/status, daemon in-process on {} (own runtime, {} worker threads), clients on a second runtime (2 worker threads); time scale 1\n",
        daemon.base,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    machine_line("at the start");
    println!();
    let back_to_back = LoadSpec::back_to_back(clients, warmup, window);
    let paced = LoadSpec {
        pace: Some(Duration::from_millis(10)),
        ..back_to_back
    };

    let mut rows = Vec::new();
    let idle_runs = [
        (
            LoadSpec::back_to_back(1, warmup, short),
            "/api/v1/status",
            200,
            "",
        ),
        (back_to_back, "/api/v1/status", 200, ""),
        (
            LoadSpec {
                window: short,
                ..paced
            },
            "/api/v1/status",
            200,
            "",
        ),
        // The same HTTP path without the handler: the router's fallback
        // answers 404 and touches no state.
        (
            LoadSpec {
                window: short,
                ..back_to_back
            },
            "/api/v1/none",
            404,
            ", `GET /api/v1/none` (404 fallback, no handler)",
        ),
    ];
    for (spec, path, expect, note) in idle_runs {
        let w = Window::open();
        let probe = Probe::start();
        let load = hammer(&daemon.url(path), expect, spec).await;
        println!("idle, {}{note}: {}", describe(&spec), w.close());
        println!("  {}", probe.finish());
        rows.push((format!("machine idle, {}{note}", describe(&spec)), load));
    }
    machine_line("after");
    println!();
    for spec in [back_to_back, paced] {
        let load = while_recording(&http, &daemon, spec).await;
        rows.push((format!("recoat recording, {}", describe(&spec)), load));
        println!();
    }
    println!(
        "bridge samples lost over the daemon's life: {}\n",
        metric(&http, &daemon, "recoater_bridge_lost_samples_total").await
    );
    latency_header();
    for (name, load) in &rows {
        latency_row(name, load);
    }
    println!();
    drop(http);
    daemon.stop().expect("daemon shutdown");
}

/// Median and p99 of `f` run `n` times after 10 unmeasured runs, s.
async fn time_n<F, Fut>(n: usize, mut f: F) -> (f64, f64, f64)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    for _ in 0..10 {
        f().await;
    }
    let mut v = Vec::with_capacity(n);
    for _ in 0..n {
        let t = Instant::now();
        f().await;
        v.push(t.elapsed().as_secs_f64());
    }
    (quantile(&v, 0.5), quantile(&v, 0.99), quantile(&v, 1.0))
}

async fn list_bench(quick: bool) {
    let n_runs = 10_000;
    let reps = if quick { 50 } else { 200 };
    let dir = tempfile::tempdir().expect("tempdir");
    let store = RunStore::open(dir.path()).expect("store");
    machine_line("before filling the store");
    let t = Instant::now();
    fill_runs(&store, n_runs);
    println!(
        "# Run listing: {n_runs} runs stored through RunStore::create_kind in {:.1} s (one transaction each, WAL, synchronous = FULL); database {:.1} MB\n",
        t.elapsed().as_secs_f64(),
        std::fs::metadata(store.db_path()).map_or(0, |m| m.len()) as f64 / 1e6
            + std::fs::metadata(store.db_path().with_extension("db-wal")).map_or(0, |m| m.len())
                as f64
                / 1e6
    );
    let today = &recoater::runs::now_rfc3339()[..10];
    let middle = n_runs / 2 + 1;
    let queries: Vec<(String, RunQuery, String)> = vec![
        (
            "first page".into(),
            RunQuery {
                limit: 100,
                ..RunQuery::default()
            },
            "limit=100".into(),
        ),
        (
            format!("middle page (cursor {middle})"),
            RunQuery {
                before_id: Some(middle),
                limit: 100,
                ..RunQuery::default()
            },
            format!("limit=100&cursor={middle}"),
        ),
        (
            "kind=recoat".into(),
            RunQuery {
                kind: Some("recoat".into()),
                limit: 100,
                ..RunQuery::default()
            },
            "limit=100&kind=recoat".into(),
        ),
        (
            format!("kind=recoat, middle page (cursor {middle})"),
            RunQuery {
                kind: Some("recoat".into()),
                before_id: Some(middle),
                limit: 100,
                ..RunQuery::default()
            },
            format!("limit=100&kind=recoat&cursor={middle}"),
        ),
        (
            "status=completed".into(),
            RunQuery {
                state: Some(RunState::Completed),
                limit: 100,
                ..RunQuery::default()
            },
            "limit=100&status=completed".into(),
        ),
        (
            "kind=recoat&status=collision".into(),
            RunQuery {
                kind: Some("recoat".into()),
                state: Some(RunState::Collision),
                limit: 100,
                ..RunQuery::default()
            },
            "limit=100&kind=recoat&status=collision".into(),
        ),
        (
            "kind=print_layer&status=collision".into(),
            RunQuery {
                kind: Some("print_layer".into()),
                state: Some(RunState::Collision),
                limit: 100,
                ..RunQuery::default()
            },
            "limit=100&kind=print_layer&status=collision".into(),
        ),
        (
            "kind=identification (1 run in 100)".into(),
            RunQuery {
                kind: Some("identification".into()),
                limit: 100,
                ..RunQuery::default()
            },
            "limit=100&kind=identification".into(),
        ),
        (
            format!("since={today} (all match)"),
            RunQuery {
                since: Some(format!("{today}T00:00:00.000Z")),
                limit: 100,
                ..RunQuery::default()
            },
            format!("limit=100&since={today}"),
        ),
        (
            "since=2999-01-01 (none match)".into(),
            RunQuery {
                since: Some("2999-01-01T00:00:00.000Z".into()),
                limit: 100,
                ..RunQuery::default()
            },
            "limit=100&since=2999-01-01".into(),
        ),
    ];
    machine_line("before timing");
    println!(
        "\n| Page of up to 100 | runs | store median ms | store p99 ms | HTTP median ms | HTTP p99 ms | HTTP max ms | body kB |\n|---|---|---|---|---|---|---|---|"
    );
    let mut store_times = Vec::new();
    for (_, q, _) in &queries {
        let rows = store.list(q).expect("list").len();
        let s = &store;
        let t = time_n(reps, move || async move {
            s.list(q).expect("list");
        })
        .await;
        store_times.push((rows, t));
    }
    drop(store);
    let daemon = InProcessDaemon::start(dir.path(), 1.0);
    let http = reqwest::Client::new();
    for ((name, _, qs), (rows, st)) in queries.iter().zip(store_times) {
        let url = daemon.url(&format!("/api/v1/runs?{qs}"));
        let body = http
            .get(&url)
            .send()
            .await
            .expect("GET")
            .bytes()
            .await
            .expect("body");
        let page: Value = serde_json::from_slice(&body).expect("json");
        assert_eq!(page["runs"].as_array().map(Vec::len), Some(rows), "{name}");
        let (h, u) = (&http, &url);
        let ht = time_n(reps, move || async move {
            let r = h.get(u).send().await.expect("GET");
            assert!(r.status().is_success());
            r.bytes().await.expect("body");
        })
        .await;
        println!(
            "| {name} | {rows} | {} | {} | {} | {} | {} | {:.0} |",
            ms(st.0),
            ms(st.1),
            ms(ht.0),
            ms(ht.1),
            ms(ht.2),
            body.len() as f64 / 1e3
        );
    }
    println!("\n{reps} timed requests each (one client, sequential, keep-alive) after 10 untimed");
    machine_line("after");
    drop(http);
    daemon.stop().expect("daemon shutdown");
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    let only = |m: &str| args.iter().any(|a| a == m);
    let (status, list) = match (only("status"), only("list")) {
        (false, false) => (true, true),
        x => x,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("client-rt")
        .enable_all()
        .build()
        .expect("tokio runtime");
    rt.block_on(async {
        if status {
            status_bench(quick).await;
        }
        if list {
            list_bench(quick).await;
        }
    });
}
