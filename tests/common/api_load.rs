//! Load on the HTTP API: a daemon served in-process on port 0, many
//! keep-alive clients timing their requests, and a run store filled with
//! thousands of runs. Shared by `tests/api_perf.rs` and `benches/api.rs`.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use recoater::config::Config;
use recoater::recoat::RecoatParams;
use recoater::runs::{RecordingStats, RunState, RunStore};
use recoater::trace::ForceSummary;

/// The daemon (`recoater::serve`, the default configuration) on its own
/// tokio runtime and threads, as it would run in its own process, so the
/// clients' runtime does not share its workers.
pub struct InProcessDaemon {
    /// `http://127.0.0.1:PORT`.
    pub base: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), String>>>,
}

impl InProcessDaemon {
    /// Serves `config/default.toml` with `data_dir` at `time_scale`.
    pub fn start(data_dir: &Path, time_scale: f64) -> Self {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        let mut cfg = Config::load(&root.join("config/default.toml")).expect("default config");
        cfg.daemon.data_dir = data_dir.to_path_buf();
        cfg.daemon.port = 0;
        cfg.sim.time_scale = time_scale;
        cfg.validate().expect("valid config");
        let (addr_tx, addr_rx) = std::sync::mpsc::channel::<SocketAddr>();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("daemon".into())
            .spawn(move || {
                let rt = tokio::runtime::Builder::new_multi_thread()
                    .enable_all()
                    .thread_name("daemon-rt")
                    .build()
                    .map_err(|e| e.to_string())?;
                rt.block_on(async move {
                    let listener = tokio::net::TcpListener::bind((cfg.daemon.listen, 0))
                        .await
                        .map_err(|e| e.to_string())?;
                    let _ = addr_tx.send(listener.local_addr().map_err(|e| e.to_string())?);
                    recoater::serve(cfg, listener, async {
                        let _ = stopped.await;
                    })
                    .await
                    .map_err(|e| e.to_string())
                })
            })
            .expect("daemon thread");
        let addr = match addr_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(a) => a,
            Err(_) => panic!(
                "the daemon did not start: {:?}",
                thread.join().expect("daemon thread")
            ),
        };
        Self {
            base: format!("http://{addr}"),
            stop: Some(stop),
            thread: Some(thread),
        }
    }

    /// `base` + `path`.
    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// Shuts the daemon down (outputs to the safe state first) and waits.
    pub fn stop(mut self) -> Result<(), String> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), String> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.thread.take() {
            Some(t) => t
                .join()
                .map_err(|_| "the daemon thread panicked".to_string())?,
            None => Ok(()),
        }
    }
}

impl Drop for InProcessDaemon {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

/// What a set of clients saw.
#[derive(Debug, Clone, Default)]
pub struct Load {
    /// Latency of every successful request, s (send to the last byte of
    /// the body).
    pub latencies_s: Vec<f64>,
    /// Requests that failed or answered another status than expected.
    pub errors: u64,
    /// Length of the measured window, s.
    pub window_s: f64,
}

impl Load {
    /// Successful requests per second of the window.
    pub fn rate_per_s(&self) -> f64 {
        self.latencies_s.len() as f64 / self.window_s
    }
}

/// How [`hammer`] loads the API.
#[derive(Debug, Clone, Copy)]
pub struct LoadSpec {
    /// Concurrent clients, each with its own keep-alive connection.
    pub clients: usize,
    /// `None`: each client sends its next request as soon as it has the
    /// answer to the last. `Some(p)`: one request every `p` per client
    /// (the clients' schedules spread over `p`), a poller's pattern.
    pub pace: Option<Duration>,
    /// Requests before the measured window, not counted.
    pub warmup: Duration,
    /// The measured window.
    pub window: Duration,
}

impl LoadSpec {
    /// `clients` back to back for `window` after a warm-up of `warmup`.
    pub fn back_to_back(clients: usize, warmup: Duration, window: Duration) -> Self {
        Self {
            clients,
            pace: None,
            warmup,
            window,
        }
    }
}

/// Loads `GET url` as `spec` says and times every request sent in the
/// window; an answer with status `expect` is a success. Runs on the
/// caller's runtime.
pub async fn hammer(url: &str, expect: u16, spec: LoadSpec) -> Load {
    let start = Instant::now() + spec.warmup;
    let end = start + spec.window;
    let mut tasks = tokio::task::JoinSet::new();
    for k in 0..spec.clients {
        let client = reqwest::Client::builder()
            .pool_max_idle_per_host(1)
            .timeout(Duration::from_secs(30))
            .build()
            .expect("http client");
        let url = url.to_string();
        let mut ticks = spec.pace.map(|p| {
            let first = tokio::time::Instant::now() + p.mul_f64(k as f64 / spec.clients as f64);
            let mut i = tokio::time::interval_at(first, p);
            i.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            i
        });
        tasks.spawn(async move {
            let mut lat = Vec::with_capacity(1 << 14);
            let mut errors = 0;
            loop {
                if let Some(i) = ticks.as_mut() {
                    i.tick().await;
                }
                let t0 = Instant::now();
                if t0 >= end {
                    break;
                }
                let ok = match client.get(&url).send().await {
                    Ok(r) => r.status().as_u16() == expect && r.bytes().await.is_ok(),
                    Err(_) => false,
                };
                let dt = t0.elapsed().as_secs_f64();
                if t0 >= start {
                    if ok {
                        lat.push(dt);
                    } else {
                        errors += 1;
                    }
                }
            }
            (lat, errors)
        });
    }
    let mut load = Load {
        window_s: spec.window.as_secs_f64(),
        ..Load::default()
    };
    while let Some(r) = tasks.join_next().await {
        let (lat, errors) = r.expect("client task");
        load.latencies_s.extend(lat);
        load.errors += errors;
    }
    load
}

/// Kinds of run the daemon stores, with the share of each in
/// [`fill_runs`] (per 100 runs).
pub const RUN_MIX: [(&str, u64); 4] = [
    ("recoat", 70),
    ("print_layer", 25),
    ("calibration", 4),
    ("identification", 1),
];

/// The kind and final state of run `i` (from 0) of [`fill_runs`]: a
/// fixed pattern, so counts are known. Of recoats, one in 10 ends in a
/// collision and one in 50 aborted; a few of every kind end otherwise.
pub fn run_kind_state(i: u64) -> (&'static str, RunState) {
    let mut k = i % 100;
    let mut kind = RUN_MIX[0].0;
    for (name, share) in RUN_MIX {
        if k < share {
            kind = name;
            break;
        }
        k -= share;
    }
    let state = match i % 50 {
        3 | 13 | 23 | 33 | 43 => RunState::Collision,
        7 => RunState::Aborted,
        17 => RunState::Fault,
        27 => RunState::Disconnected,
        37 => RunState::Interrupted,
        _ => RunState::Completed,
    };
    (kind, state)
}

/// Stores `n` finished runs through [`RunStore::create_kind`], one
/// transaction each as the daemon does, with records as full as a real
/// recoat's (parameters, timings, voltages, tare, summary, recording
/// statistics).
pub fn fill_runs(store: &RunStore, n: u64) {
    for i in 0..n {
        let (kind, state) = run_kind_state(i);
        let params = (kind == "recoat" || kind == "print_layer").then(|| RecoatParams {
            velocity_mm_s: [10.0, 25.0, 50.0, 100.0][(i % 4) as usize],
            layer_um: 50.0,
            travel_mm: 310.0,
            blade_height_um: 30.0,
        });
        let x = i as f64;
        store
            .create_kind(kind, params, |r| {
                r.state = state;
                if kind == "print_layer" {
                    r.print_id = Some(i / 25 + 1);
                    r.layer = Some((i % 25) as u32);
                }
                r.started_at = Some(r.created_at.clone());
                r.finished_at = Some(r.created_at.clone());
                r.timings.homing_s = Some(0.48);
                r.timings.prepare_s = Some(0.61);
                r.timings.pass_s = Some(31.1);
                r.timings.return_s = Some(2.2);
                r.piezo_v = Some(hal::piezo::PiezoVolts {
                    left_v: 4.4 + 1e-4 * x,
                    right_v: 3.9,
                });
                r.piezo_range_v = Some([0.0, 4.4]);
                r.tare_uv = Some([14.2, -9.5, 21.3, -16.8]);
                r.summary = Some(ForceSummary {
                    samples: 31_100,
                    fx_mean_n: 0.123 + 1e-6 * x,
                    fx_max_n: 0.456,
                    fx_std_n: 0.0789,
                    fz_mean_n: -0.0321,
                    fz_max_n: 0.0654,
                    fz_std_n: 0.0098,
                });
                r.recording = Some(RecordingStats {
                    trace_rows: 31_100,
                    ..RecordingStats::default()
                });
                r.calibration_id = Some("combined".into());
                r.positioner_model_id = Some("positioner-sim".into());
                if !matches!(state, RunState::Completed) {
                    r.message = Some(format!("run ended {state:?} (generated)"));
                }
            })
            .expect("store a run");
    }
}
