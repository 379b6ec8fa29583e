//! Collision response benchmark through the real device task: recoats on
//! the simulated machine (real time) into a part standing proud of the bed
//! 20 mm from home, each ending `collision`. For every run, the latency from
//! the first trace sample over a limit (the device task's own check,
//! replayed on the trace) to the moment the simulated axis went into
//! feedhold, in device time.
//!
//! Run: `cargo bench --bench collision` (`-- --quick` for 20 + 10 runs).
//!
//! Two sets of runs: the default configuration (the headline numbers), then
//! with raw recording on, whose block times split each latency into the
//! wait for the crossing sample's block to complete and what follows.
//! Throughout, a probe thread sleeps 1 ms at a time and records how late it
//! wakes: a run that is slow while the probe was late too met a machine
//! that did not run its threads on time.

#[path = "../tests/common/collision_latency.rs"]
mod collision_latency;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use collision_latency::{CollisionRig, RunLatency, quantile};
use recoater::acquisition::CollisionCause as Cause;

/// Where the part stands, mm from home: before the powder (40 mm), so the
/// only force on the blade is the part's.
const OBSTACLE_X_MM: f64 = 20.0;

fn stats_ms(v: &[f64]) -> String {
    format!(
        "median {:.2} ms, p99 {:.2} ms, max {:.2} ms, min {:.2} ms",
        quantile(v, 0.5) * 1e3,
        quantile(v, 0.99) * 1e3,
        quantile(v, 1.0) * 1e3,
        quantile(v, 0.0) * 1e3,
    )
}

/// Wake-ups of the probe thread: `(device time of the wake-up, how late
/// it was)`, s.
type Wakes = Vec<(f64, f64)>;

async fn measure(runs: usize, raw: bool) -> (Vec<RunLatency>, Wakes) {
    let rig = CollisionRig::start(OBSTACLE_X_MM, 1.0, raw);
    let clock = rig.machine.clock();
    let stop = Arc::new(AtomicBool::new(false));
    let probe = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || {
            let mut wakes = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                let t0 = clock.now_s();
                std::thread::sleep(Duration::from_millis(1));
                let t1 = clock.now_s();
                wakes.push((t1, t1 - t0 - 1e-3));
            }
            wakes
        })
    };
    let mut out = Vec::with_capacity(runs);
    while out.len() < runs {
        match rig.run_once().await {
            Ok(r) => out.push(r),
            Err(e) => panic!("run {} of {runs}: {e}", out.len() + 1),
        }
    }
    stop.store(true, Ordering::Relaxed);
    (out, probe.join().expect("probe"))
}

/// The latest probe wake-up whose delay overlaps `[from, to]`, s.
fn probe_delay_in(wakes: &Wakes, from: f64, to: f64) -> f64 {
    let k = wakes.partition_point(|w| w.0 < from);
    wakes[k..]
        .iter()
        .take_while(|w| w.0 - w.1 <= to)
        .map(|w| w.1)
        .fold(0.0, f64::max)
}

fn report(name: &str, runs: &[RunLatency], wakes: &Wakes) {
    let lat: Vec<f64> = runs.iter().map(RunLatency::latency_s).collect();
    let count = |c: Cause| runs.iter().filter(|r| r.cause == c).count();
    println!(
        "{name}: {} runs, crossing sample to feedhold: {}",
        runs.len(),
        stats_ms(&lat)
    );
    println!(
        "  limit crossed first: |F| rise rate {}, |Fx| {}, |Fz| {}",
        count(Cause::Rate),
        count(Cause::Fx),
        count(Cause::Fz)
    );
    let over: Vec<&RunLatency> = runs.iter().filter(|r| r.latency_s() > 5e-3).collect();
    println!("  runs above 5 ms: {}", over.len());
    let wait: Vec<f64> = runs.iter().map(|r| r.runqueue_wait_s).collect();
    let pressure: Vec<f64> = runs.iter().filter_map(|r| r.cpu_pressure_s).collect();
    println!(
        "  per run, this process's threads waiting for a CPU: median {:.1} ms, max {:.1} ms; machine-wide CPU stall (PSI some): median {:.0} ms",
        quantile(&wait, 0.5) * 1e3,
        quantile(&wait, 1.0) * 1e3,
        if pressure.is_empty() {
            f64::NAN
        } else {
            quantile(&pressure, 0.5) * 1e3
        },
    );
    let late: Vec<f64> = wakes.iter().map(|w| w.1).collect();
    println!(
        "  probe thread (1 ms sleeps, {} wake-ups): late by median {:.2} ms, p99 {:.2} ms, p99.9 {:.2} ms, max {:.1} ms; {} wake-ups more than 5 ms late",
        late.len(),
        quantile(&late, 0.5) * 1e3,
        quantile(&late, 0.99) * 1e3,
        quantile(&late, 0.999) * 1e3,
        quantile(&late, 1.0) * 1e3,
        late.iter().filter(|&&l| l > 5e-3).count()
    );
    for r in over {
        println!(
            "    run {}: {:.2} ms; probe late by up to {:.1} ms meanwhile; threads waiting for a CPU {:.1} ms, machine-wide stall {:.0} ms during the run",
            r.id,
            r.latency_s() * 1e3,
            probe_delay_in(wakes, r.crossing_s, r.feedhold_s) * 1e3,
            r.runqueue_wait_s * 1e3,
            r.cpu_pressure_s.unwrap_or(f64::NAN) * 1e3
        );
    }
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let (headline_runs, split_runs) = if quick { (20, 10) } else { (120, 50) };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    rt.block_on(async {
        println!(
            "obstacle at {OBSTACLE_X_MM} mm, pass at 50 mm/s, time scale 1, default collision limits\n"
        );
        let (headline, wakes) = measure(headline_runs, false).await;
        report("default configuration (raw recording off)", &headline, &wakes);

        let (split, wakes) = measure(split_runs, true).await;
        report("raw recording on", &split, &wakes);
        // Crossing sample's centre → end of its block (0.51 ms or 1.51 ms:
        // the rest of its 50-sample group, plus the block's second group if
        // it was the first), and block end → feedhold (timer wake-up,
        // sample generation, conditioning, the check, the feedhold call).
        let to_end: Vec<f64> = split
            .iter()
            .filter_map(|r| r.block_end_s.map(|e| e - r.crossing_s))
            .collect();
        let after: Vec<f64> = split
            .iter()
            .filter_map(|r| r.block_end_s.map(|e| r.feedhold_s - e))
            .collect();
        let first_group = to_end.iter().filter(|&&d| d > 1e-3).count();
        println!(
            "  crossing sample centre -> end of its block: {} ({first_group} of {} in the block's first group)",
            stats_ms(&to_end),
            to_end.len()
        );
        println!("  end of block -> feedhold: {}", stats_ms(&after));
    });
}
