//! Acquisition pipeline benchmark: the pass loop of the device task
//! (conditioner: decimation, tare, force model; the collision check; carriage
//! position; fan-out to the recorder thread writing a real trace file and to
//! live subscribers), fed three ways:
//!
//! 1. throughput: pre-made blocks as fast as the pipeline takes them, until
//!    the recorder has synced the file;
//! 2. CPU at the real rate: the simulated bridges in real time for 30 s
//!    (and the device task itself during a recoat pass);
//! 3. a 10-minute acquisition on the simulated machine at 10× real time,
//!    counting every loss.
//!
//! Run: `cargo bench --bench acquisition`; `-- --quick` for short runs;
//! `-- throughput`, `-- cpu` or `-- long` for one part only.

#[path = "../tests/common/collision_latency.rs"]
mod collision_latency;

use std::sync::Arc;
use std::time::{Duration, Instant};

use hal::bridge::{BRIDGES, BridgeBlock, BridgeInput, Tare};
use hal::platform::Platform;
use hal::stepper::Stepper;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use recoater::acquisition::{
    Conditioner, Fanout, LiveHub, Pass, Recorder, RecordingReport, RecordingSpec, Sidecar,
};
use recoater::config::Config;
use recoater::force::eval::{CAL_POSITIONS, SimSession};
use recoater::force::{Calibration, ForceModel};
use recoater::recoat::RecoatParams;
use sim_hal::SimMachine;
use sim_hal::flexure::FlexureResponse;

use collision_latency::{quantile, runqueue_wait_s};

/// Raw samples per block and rate of the simulated bridges.
const BLOCK_SAMPLES: usize = 100;
const DT_S: f64 = 2e-5;
/// Kernel clock ticks per second of `/proc/self/stat` (USER_HZ, 100 on
/// x86_64 Linux).
const CLK_TCK: f64 = 100.0;

/// CPU time of this process (all threads, user + system), s.
fn process_cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").expect("/proc/self/stat");
    // Fields after the command name (which may hold spaces): state is
    // field 3, utime 14, stime 15.
    let rest = &stat[stat.rfind(')').expect("comm") + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    let ticks = |i: usize| f[i - 3].parse::<f64>().expect("ticks");
    (ticks(14) + ticks(15)) / CLK_TCK
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

/// The device task's pass pipeline ([`Pass`]) without the axis commands:
/// every block is conditioned, checked, given its carriage position by
/// interpolation between axis reads, and handed to the fan-out.
struct Pipeline {
    pass: Pass,
    /// Blocks in which a sample crossed a collision limit.
    trips: u64,
}

/// Where a pipeline delivers.
struct Outputs<'a> {
    /// Directory of the trace (and raw file).
    dir: &'a std::path::Path,
    /// Whether raw blocks are recorded too.
    raw: bool,
    /// Recorder queue length, messages.
    recorder_queue: usize,
    /// The live subscribers.
    live: Arc<LiveHub>,
}

impl Pipeline {
    /// Starts the recorder (inside a tokio runtime) for a pass that starts
    /// at device time `t_rec0` with the carriage at `x0_mm`.
    fn start(
        config: &Config,
        model: Arc<ForceModel>,
        tare: Tare,
        (t_rec0, x0_mm): (f64, f64),
        out: Outputs,
    ) -> Self {
        let Outputs {
            dir,
            raw,
            recorder_queue,
            live,
        } = out;
        let spec = RecordingSpec {
            trace: dir.join("trace.csv"),
            sidecar: dir.join("trace.json"),
            raw: raw.then(|| dir.join("raw.bin")),
            flush_interval: Duration::from_secs_f64(config.recording.flush_interval_s),
            queue: recorder_queue,
        };
        let sidecar = Sidecar {
            columns: recoater::trace::HEADER
                .split(',')
                .map(String::from)
                .collect(),
            run_id: 1,
            calibration_id: model.id(),
            positioner_model_id: "bench".into(),
            sample_rate_hz: 1.0 / DT_S,
            decimation: config.bridges.decimation,
            tare_uv: tare.offsets_uv,
            t0_device_s: t_rec0,
            raw_file: raw.then(|| "raw.bin".into()),
        };
        let recorder = Recorder::start(spec, &sidecar).expect("recorder starts");
        let conditioner = Conditioner::new(config.bridges.decimation, tare, model);
        let fanout = Fanout::new(recorder, live);
        Self {
            pass: Pass::new(conditioner, &config.collision, fanout, t_rec0, x0_mm),
            trips: 0,
        }
    }

    /// One block and the axis read `(t_s, x_mm)` that followed it.
    fn push(&mut self, block: &BridgeBlock, read: (f64, f64)) {
        if self.pass.push(block).is_some() {
            self.trips += 1;
        }
        self.pass.axis(read.0, read.1, false);
        assert!(!self.pass.recorder_failed(), "the recorder stopped");
    }

    /// Flushes everything and waits for the recorder; returns its report and
    /// the samples dropped for live subscribers.
    async fn finish(mut self) -> (RecordingReport, u64, Stats) {
        self.pass.cut(None);
        let r = self.pass.finish().await.expect("trace written");
        let stats = Stats {
            blocks: r.blocks,
            lost_samples: r.bridge_lost_samples,
            trips: self.trips,
            rows: r.summary.samples,
        };
        (r.recording, r.live_lost_samples, stats)
    }
}

/// What the pass loop saw.
#[derive(Debug, Clone, Copy)]
struct Stats {
    blocks: u64,
    lost_samples: u64,
    trips: u64,
    rows: u64,
}

fn combined_model(config: &Config) -> ForceModel {
    ForceModel::Combined {
        normal_uv_per_n: config.calibration.normal_uv_per_n,
        shear_uv_per_n: config.calibration.shear_uv_per_n,
    }
}

/// A matrix calibration fitted to a simulated thesis-style session (the
/// same as `tests/force_accuracy.rs`).
fn matrix_model() -> ForceModel {
    let points = SimSession::new(7).calibration(&CAL_POSITIONS);
    let cal = Calibration::fit(&points, vec!["simulated session".into()]).expect("fits");
    ForceModel::Matrix(Box::new(cal))
}

/// Two seconds of bridge blocks: a slowly varying combined load (|F| up
/// to 0.8 N, moving along the blade) through the simulated flexures, with
/// offsets and 0.3 µV rms noise. The load repeats every 2 s, so the pool
/// can be replayed.
fn synthetic_pool(offsets_uv: [f64; BRIDGES]) -> Vec<BridgeBlock> {
    use std::f64::consts::TAU;
    let flexure = FlexureResponse::default();
    let noise = Normal::new(0.0, 0.3).expect("noise");
    let mut rng = StdRng::seed_from_u64(3);
    (0..1000)
        .map(|b| BridgeBlock {
            seq: b as u64,
            t0_s: b as f64 * BLOCK_SAMPLES as f64 * DT_S,
            dt_s: DT_S,
            lost_samples: 0,
            samples_uv: (0..BLOCK_SAMPLES)
                .map(|i| {
                    let t = (b * BLOCK_SAMPLES + i) as f64 * DT_S;
                    let fx = 0.4 + 0.2 * (TAU * 3.0 * t).sin();
                    let fz = 0.3 + 0.1 * (TAU * 5.0 * t).sin();
                    let p = 0.6 * (TAU * 0.5 * t).sin();
                    let mut uv = flexure.bridges_uv(fx, fz, p);
                    for (k, u) in uv.iter_mut().enumerate() {
                        *u += offsets_uv[k] + noise.sample(&mut rng);
                    }
                    uv
                })
                .collect(),
        })
        .collect()
}

struct ThroughputRun {
    /// Raw samples (one bridge reading each) per wall second, until the
    /// recorder finished.
    wall_rate: f64,
    /// CPU time of the whole process, s.
    cpu_s: f64,
    /// Raw samples pushed.
    samples: f64,
    /// Share of the wall time the producer needed to push every block.
    producer_share: f64,
    report: RecordingReport,
    stats: Stats,
}

async fn throughput_once(
    config: &Config,
    model: &Arc<ForceModel>,
    pool: &mut [BridgeBlock],
    offsets_uv: [f64; BRIDGES],
    blocks: usize,
    raw: bool,
) -> ThroughputRun {
    let dir = tempfile::tempdir().expect("tempdir");
    let live = Arc::new(LiveHub::new(config.recording.live_queue_batches));
    // Room for every message of the run: the time measured is the time to
    // get everything written, not how much a full queue drops.
    let queue = blocks + blocks / 5 + 16;
    let block_s = BLOCK_SAMPLES as f64 * DT_S;
    let cpu0 = process_cpu_s();
    let t0 = Instant::now();
    let mut p = Pipeline::start(
        config,
        Arc::clone(model),
        Tare { offsets_uv },
        (0.0, 0.0),
        Outputs {
            dir: dir.path(),
            raw,
            recorder_queue: queue,
            live,
        },
    );
    for i in 0..blocks {
        let b = &mut pool[i % pool.len()];
        b.seq = i as u64;
        b.t0_s = i as f64 * block_s;
        let t_end = b.t_end_s();
        // A carriage at 100 mm/s, read at the end of every block.
        p.push(b, (t_end, 100.0 * t_end));
    }
    let produced = t0.elapsed().as_secs_f64();
    let (report, _, stats) = p.finish().await;
    let wall = t0.elapsed().as_secs_f64();
    let cpu = process_cpu_s() - cpu0;
    let samples = (blocks * BLOCK_SAMPLES * BRIDGES) as f64;
    ThroughputRun {
        wall_rate: samples / wall,
        cpu_s: cpu,
        samples,
        producer_share: produced / wall,
        report,
        stats,
    }
}

async fn throughput(quick: bool) {
    let config = Config::default();
    let offsets = config.sim.offsets_uv;
    let mut pool = synthetic_pool(offsets);
    let (frames, reps) = if quick {
        (1_000_000, 3)
    } else {
        (5_000_000, 5)
    };
    let blocks = frames / BLOCK_SAMPLES;
    println!(
        "## Throughput: {} raw samples per repetition ({frames} four-bridge frames, {blocks} blocks), {reps} repetitions\n",
        frames * BRIDGES
    );
    println!(
        "| Force model | Raw recording | Samples/s (wall, until the recorder finished): median (min) | Samples per CPU-second, all repetitions | Producer share of the wall time | Trace rows | Recorder losses |"
    );
    println!("|---|---|---|---|---|---|---|");
    let models = [
        (
            "combined transfer functions",
            Arc::new(combined_model(&config)),
        ),
        ("matrix calibration (4 × 6)", Arc::new(matrix_model())),
    ];
    for (name, model) in &models {
        for raw in [false, true] {
            let mut runs = Vec::new();
            for _ in 0..reps {
                runs.push(throughput_once(&config, model, &mut pool, offsets, blocks, raw).await);
            }
            let r = &runs[0];
            let lost: u64 = runs
                .iter()
                .map(|r| r.report.lost_rows + r.report.lost_raw_blocks)
                .sum();
            assert!(
                runs.iter().all(|r| r.stats.trips == 0),
                "no collision trips"
            );
            assert!(runs.iter().all(|r| r.report.rows == r.stats.rows));
            println!(
                "| {name} | {} | {:.2} M (min {:.2} M) | {:.2} M | {:.0} % | {} | {lost} |",
                if raw { "on" } else { "off" },
                median(&runs.iter().map(|r| r.wall_rate).collect::<Vec<_>>()) / 1e6,
                runs.iter()
                    .map(|r| r.wall_rate)
                    .fold(f64::INFINITY, f64::min)
                    / 1e6,
                runs.iter().map(|r| r.samples).sum::<f64>()
                    / runs.iter().map(|r| r.cpu_s).sum::<f64>()
                    / 1e6,
                100.0 * median(&runs.iter().map(|r| r.producer_share).collect::<Vec<_>>()),
                r.report.rows,
            );
        }
    }
    println!();
}

/// The simulated machine set up for a long acquisition: homed, a layer
/// prepared, and a slow move along the travel under way.
async fn moving_machine(config: &Config, velocity_mm_s: f64) -> SimMachine {
    let m = SimMachine::new(config.machine_spec(), config.sim.clone());
    let clock = m.clock();
    let mut axis = m.stepper();
    axis.home().await.expect("home");
    axis.wait_until_idle(&clock, Duration::from_millis(20))
        .await
        .expect("homed");
    m.platform().prepare_layer(50.0).await.expect("layer");
    axis.move_to(310.0, velocity_mm_s).await.expect("move");
    m
}

struct RealRate {
    /// Process CPU per wall time in each window, % of one core.
    cpu_pct: Vec<f64>,
    /// How long after its end each block was read, device s.
    lags_s: Vec<f64>,
    /// When the latest one ended, device s after the start of recording.
    max_lag_at_s: f64,
    /// Wall time to start the recorder (trace file, sidecar with fsync), s.
    recorder_start_s: f64,
    /// The longest wall interval between checkpoints every 50 blocks, s,
    /// and how long this process's threads waited for a CPU in it, s.
    longest_interval: (f64, f64),
    stats: Stats,
    report: Option<RecordingReport>,
    live_lost: u64,
    live_rows: u64,
    live_lost_announced: u64,
}

/// Reads the simulated bridges for `windows` × `window_s` device seconds
/// (after a 0.2 s tare), through the pipeline (or, with `pipeline` false,
/// only reading blocks and the axis, the simulation's own cost), with one
/// live subscriber that reads everything.
async fn real_rate(config: &Config, window_s: f64, windows: usize, pipeline: bool) -> RealRate {
    let total_s = window_s * windows as f64;
    let m = moving_machine(config, (300.0 / total_s).min(50.0)).await;
    let clock = m.clock();
    let mut axis = m.stepper();
    let mut bridges = m.bridges();
    bridges.start().await.expect("bridges");
    let mut tare_blocks = Vec::new();
    while tare_blocks.len() * BLOCK_SAMPLES < 10_000 {
        tare_blocks.push(bridges.read_block().await.expect("block"));
    }
    let tare = Tare::measure(&tare_blocks).expect("tare");
    let dir = tempfile::tempdir().expect("tempdir");
    let live = Arc::new(LiveHub::new(config.recording.live_queue_batches));
    let mut sub = live.subscribe();
    let reader = tokio::spawn(async move {
        let (mut rows, mut lost) = (0u64, 0u64);
        while let Some(b) = sub.recv().await {
            rows += b.rows.len() as u64;
            lost += b.lost_before;
        }
        (rows, lost)
    });
    let first = axis.status().await.expect("status");
    let t_rec0 = first.at.as_secs_f64();
    let started = Instant::now();
    let mut p = pipeline.then(|| {
        Pipeline::start(
            config,
            Arc::new(combined_model(config)),
            tare,
            (t_rec0, first.position_mm),
            Outputs {
                dir: dir.path(),
                raw: config.recording.raw,
                recorder_queue: config.recording.recorder_queue_batches,
                live: Arc::clone(&live),
            },
        )
    });
    let recorder_start_s = started.elapsed().as_secs_f64();
    let mut blocks = 0u64;
    let mut lost = 0u64;
    let mut checkpoint = (Instant::now(), runqueue_wait_s());
    let mut longest_interval = (0.0f64, 0.0f64);
    let mut lags_s = Vec::new();
    let (mut max_lag_s, mut max_lag_at_s) = (f64::NEG_INFINITY, 0.0);
    let mut cpu_pct = Vec::new();
    let (mut cpu_mark, mut wall_mark) = (process_cpu_s(), Instant::now());
    let mut next_window = t_rec0 + window_s;
    while cpu_pct.len() < windows {
        let block = bridges.read_block().await.expect("block");
        let lag = clock.now_s() - block.t_end_s();
        if lag > max_lag_s {
            (max_lag_s, max_lag_at_s) = (lag, block.t_end_s() - t_rec0);
        }
        lags_s.push(lag);
        let read = axis.status().await.expect("status");
        blocks += 1;
        lost += block.lost_samples;
        if blocks % 50 == 0 {
            let now = (Instant::now(), runqueue_wait_s());
            let interval = (now.0 - checkpoint.0).as_secs_f64();
            if interval > longest_interval.0 {
                longest_interval = (interval, now.1 - checkpoint.1);
            }
            checkpoint = now;
        }
        if let Some(p) = p.as_mut() {
            p.push(&block, (read.at.as_secs_f64(), read.position_mm));
        }
        if block.t_end_s() >= next_window {
            let (cpu, wall) = (process_cpu_s(), Instant::now());
            cpu_pct.push(100.0 * (cpu - cpu_mark) / (wall - wall_mark).as_secs_f64());
            (cpu_mark, wall_mark) = (cpu, wall);
            next_window += window_s;
        }
    }
    let (report, live_lost, stats) = match p {
        Some(p) => {
            let (r, l, s) = p.finish().await;
            (Some(r), l, s)
        }
        None => (
            None,
            0,
            Stats {
                blocks,
                lost_samples: lost,
                trips: 0,
                rows: 0,
            },
        ),
    };
    drop(live);
    let (live_rows, live_lost_announced) = reader.await.expect("reader");
    RealRate {
        cpu_pct,
        lags_s,
        max_lag_at_s,
        recorder_start_s,
        longest_interval,
        stats,
        report,
        live_lost,
        live_rows,
        live_lost_announced,
    }
}

/// Process CPU while the device task runs a recoat pass at `velocity_mm_s`
/// (31 s at 10 mm/s), sampled every `window_s` wall seconds of the pass.
async fn device_pass_cpu(config: &Config, velocity_mm_s: f64, window_s: f64) -> Vec<f64> {
    use recoater::machine::{self, Devices, Phase};
    let m = SimMachine::new(config.machine_spec(), config.sim.clone());
    let dir = tempfile::tempdir().expect("tempdir");
    let runs = Arc::new(recoater::runs::RunStore::open(dir.path()).expect("store"));
    let blade = recoater::blade::Blade::load(config, dir.path()).expect("blade");
    let devices = Devices {
        stepper: m.stepper(),
        piezo: m.piezo(),
        bridges: m.bridges(),
        platform: m.platform(),
        gauge: None,
        clock: m.clock(),
    };
    let (handle, _join) = machine::spawn(devices, Arc::new(config.clone()), runs, blade);
    let mut sub = handle.subscribe();
    let reader = tokio::spawn(async move { while sub.recv().await.is_some() {} });
    handle
        .recoat(RecoatParams {
            velocity_mm_s,
            layer_um: 50.0,
            travel_mm: 310.0,
            blade_height_um: 30.0,
        })
        .await
        .expect("recoat");
    let mut w = handle.watch();
    w.wait_for(|s| s.phase == Some(Phase::Pass))
        .await
        .expect("pass");
    let mut out = Vec::new();
    let (mut cpu_mark, mut wall_mark) = (process_cpu_s(), Instant::now());
    loop {
        tokio::time::sleep(Duration::from_secs_f64(window_s)).await;
        if handle.status().phase != Some(Phase::Pass) {
            break;
        }
        let (cpu, wall) = (process_cpu_s(), Instant::now());
        out.push(100.0 * (cpu - cpu_mark) / (wall - wall_mark).as_secs_f64());
        (cpu_mark, wall_mark) = (cpu, wall);
    }
    handle.shutdown().await;
    drop(handle);
    reader.abort();
    out
}

fn pct_row(name: &str, v: &[f64]) {
    let list: Vec<String> = v.iter().map(|x| format!("{x:.2}")).collect();
    println!("| {name} | {:.2} % | {} |", median(v), list.join(", "));
}

async fn cpu(quick: bool) {
    let config = Config::default();
    let (window_s, rounds) = if quick { (2.0, 3) } else { (10.0, 3) };
    println!(
        "## CPU at the real rate (time scale 1): {rounds} rounds of {window_s} s with the simulation only, then {window_s} s with the pipeline; process user + system time over wall time\n"
    );
    println!("| What runs | Median, % of one core | Each window |");
    println!("|---|---|---|");
    let (mut sim, mut full, mut diff) = (Vec::new(), Vec::new(), Vec::new());
    let mut last = None;
    for _ in 0..rounds {
        let s = real_rate(&config, window_s, 1, false).await;
        let f = real_rate(&config, window_s, 1, true).await;
        sim.push(s.cpu_pct[0]);
        full.push(f.cpu_pct[0]);
        diff.push(f.cpu_pct[0] - s.cpu_pct[0]);
        last = Some(f);
    }
    pct_row(
        "simulated bridges and axis reads only (the simulation's cost)",
        &sim,
    );
    pct_row(
        "the same + the pipeline (trace recorder, one live subscriber)",
        &full,
    );
    pct_row("the pipeline alone (difference within each round)", &diff);
    let velocity = if quick { 50.0 } else { 10.0 };
    let dev = device_pass_cpu(&config, velocity, window_s).await;
    pct_row(
        &format!(
            "the device task during a recoat pass at {velocity} mm/s (one live subscriber; simulation included)"
        ),
        &dev,
    );
    let full = last.expect("one round");
    println!(
        "\nlast pipeline window: {} blocks, {} rows, {} lost samples, recorder lost {:?}, live lost {}; recorder start {:.1} ms; blocks read after their end: first {:.1} ms, then median {:.2} ms, max {:.1} ms\n",
        full.stats.blocks,
        full.stats.rows,
        full.stats.lost_samples,
        full.report.map(|r| r.lost_rows),
        full.live_lost,
        full.recorder_start_s * 1e3,
        full.lags_s[0] * 1e3,
        quantile(&full.lags_s[1..], 0.5) * 1e3,
        quantile(&full.lags_s[1..], 1.0) * 1e3,
    );
}

async fn long(quick: bool) {
    let mut config = Config::default();
    config.sim.time_scale = 10.0;
    let (window_s, windows) = if quick { (20.0, 3) } else { (60.0, 10) };
    let device_s = window_s * windows as f64;
    println!(
        "## Long acquisition: {device_s} device-seconds at time scale {} ({} s wall), recorder queue {} batches, live queue {} batches, simulated bridge buffer {} device-s\n",
        config.sim.time_scale,
        device_s / config.sim.time_scale,
        config.recording.recorder_queue_batches,
        config.recording.live_queue_batches,
        config.sim.buffer_s,
    );
    let r = real_rate(&config, window_s, windows, true).await;
    let rep = r.report.expect("recorded");
    println!("| Measure | Result |");
    println!("|---|---|");
    println!("| Blocks read | {} |", r.stats.blocks);
    println!(
        "| Raw samples (four bridges each) | {} |",
        r.stats.blocks * (BLOCK_SAMPLES * BRIDGES) as u64
    );
    println!(
        "| Lost samples (`BridgeBlock::lost_samples`) | {} |",
        r.stats.lost_samples
    );
    println!("| Trace rows written | {} |", rep.rows);
    println!(
        "| Recorder losses (`RecordingReport::lost_rows`) | {} |",
        rep.lost_rows
    );
    println!(
        "| Live losses (hub count; announced to the subscriber) | {} ; {} |",
        r.live_lost, r.live_lost_announced
    );
    println!("| Rows the live subscriber received | {} |", r.live_rows);
    println!(
        "| Block read after its end, device time: median, p99, p99.9, max | {:.1}, {:.1}, {:.1}, {:.1} ms (the latest ended {:.1} s into the run) |",
        quantile(&r.lags_s, 0.5) * 1e3,
        quantile(&r.lags_s, 0.99) * 1e3,
        quantile(&r.lags_s, 0.999) * 1e3,
        quantile(&r.lags_s, 1.0) * 1e3,
        r.max_lag_at_s,
    );
    println!(
        "| Recorder start (trace file, sidecar written with fsync), wall time; first block read after its end | {:.1} ms; {:.1} ms device |",
        r.recorder_start_s * 1e3,
        r.lags_s[0] * 1e3
    );
    println!(
        "| Longest wall interval between checkpoints (every 50 blocks, 10 ms of wall time); this process's threads waiting for a CPU in it | {:.1} ms; {:.1} ms |",
        r.longest_interval.0 * 1e3,
        r.longest_interval.1 * 1e3
    );
    println!(
        "| Process CPU (median of {} windows) | {:.1} % of one core |",
        windows,
        median(&r.cpu_pct)
    );
    println!();
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    let parts: Vec<&str> = args
        .iter()
        .map(String::as_str)
        .filter(|a| ["throughput", "cpu", "long"].contains(a))
        .collect();
    let run = |p: &str| parts.is_empty() || parts.contains(&p);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    let parts = (run("throughput"), run("cpu"), run("long"));
    // On a runtime worker, as the device task is, not on the main thread.
    rt.block_on(rt.spawn(async move {
        if parts.0 {
            throughput(quick).await;
        }
        if parts.1 {
            cpu(quick).await;
        }
        if parts.2 {
            long(quick).await;
        }
    }))
    .expect("benchmark task");
}
