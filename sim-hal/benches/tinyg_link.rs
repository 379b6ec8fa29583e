//! Link benchmarks of the TinyG driver against the emulator on a
//! pseudo-terminal, in real time (time scale 1):
//!
//! - abort latency: from the call to `feedhold()` to the `!` byte read on
//!   the board's side of the line, over 1000 trials;
//! - streaming: 1000 short moves at 115200 baud; the share of the line's
//!   byte rate used, and how long the planner sat empty.
//!
//! Run: `cargo bench -p recoater-sim-hal --bench tinyg_link`

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use hal::stepper::{AxisLimits, Stepper};
use hal::tinyg::{TinyG, TinygSettings};
use sim_hal::tinyg_emu::EmulatorConfig;
use sim_hal::{MachineSpec, SimMachine, SimParams};

const LIMITS: AxisLimits = AxisLimits {
    min_mm: 0.0,
    max_mm: 320.0,
    max_feed_mm_s: 150.0,
};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let _guard = rt.enter();
    rt.block_on(setup_and_run(&rt));
}

async fn setup_and_run(rt: &tokio::runtime::Runtime) {
    let spec = MachineSpec {
        sample_rate: hal::bridge::SampleRate::from_divisor(1).unwrap(),
        ..MachineSpec::default()
    };
    let machine = SimMachine::new(spec, SimParams::default());
    let dir = tempfile::tempdir().unwrap();
    let emu = machine
        .tinyg_emulator(EmulatorConfig::new(dir.path().join("tinyg")))
        .unwrap();
    let mut driver = TinyG::start(TinygSettings::new(emu.path(), LIMITS), machine.clock());
    driver.wait_connected(Duration::from_secs(5)).await.unwrap();
    driver.home().await.unwrap();
    driver
        .wait_until_idle(&machine.clock(), Duration::from_millis(5))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;

    // Abort latency, timed from a plain thread so that the waiting loop
    // does not occupy one of the runtime's workers.
    let handle = rt.handle().clone();
    let stats = emu.stats();
    let lat_ms = std::thread::scope(|sc| {
        sc.spawn(|| {
            let mut lat_ms = Vec::with_capacity(1000);
            let mut written_ms = Vec::with_capacity(1000);
            for _ in 0..1000 {
                let t0 = Instant::now();
                handle.block_on(driver.feedhold()).unwrap();
                let written = loop {
                    if let Some(w) = driver.last_feedhold_written().filter(|w| *w >= t0) {
                        break w;
                    }
                    // Sleep rather than spin: a spinning waiter would take one of
                    // the two cores from the runtime it is measuring.
                    std::thread::sleep(Duration::from_micros(20));
                    assert!(
                        t0.elapsed() < Duration::from_secs(1),
                        "feedhold never written"
                    );
                };
                written_ms.push((written - t0).as_secs_f64() * 1e3);
                let seen = loop {
                    let s = *stats.last_feedhold_read.lock().unwrap();
                    if let Some(s) = s.filter(|s| *s >= t0) {
                        break s;
                    }
                    // Sleep rather than spin: a spinning waiter would take one of
                    // the two cores from the runtime it is measuring.
                    std::thread::sleep(Duration::from_micros(20));
                    assert!(
                        t0.elapsed() < Duration::from_secs(1),
                        "feedhold never arrived"
                    );
                };
                lat_ms.push((seen - t0).as_secs_f64() * 1e3);
                handle.block_on(driver.resume()).unwrap();
                std::thread::sleep(Duration::from_millis(2));
            }
            (written_ms, lat_ms)
        })
        .join()
        .unwrap()
    });
    let (mut written_ms, mut lat_ms) = lat_ms;
    written_ms.sort_by(f64::total_cmp);
    println!(
        "abort latency to `!` written on the port, {} trials: median {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        written_ms.len(),
        percentile(&written_ms, 0.5),
        percentile(&written_ms, 0.99),
        written_ms[written_ms.len() - 1]
    );
    lat_ms.sort_by(f64::total_cmp);
    println!(
        "abort latency to `!` read by the board (pty transit included), {} trials: median {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        lat_ms.len(),
        percentile(&lat_ms, 0.5),
        percentile(&lat_ms, 0.99),
        lat_ms[lat_ms.len() - 1]
    );

    // Streaming. A 24-byte move line takes 2.08 ms on the wire at 115200
    // baud. Moves of 1.2 µm last 2.19 ms (triangular profile at 1000 mm/s²),
    // just longer than their line: the line is nearly the bottleneck and
    // the planner should never run dry. Moves of 0.3 µm (1.1 ms) are
    // faster than the line: it is the bottleneck and the planner must
    // starve; what matters there is how busy the driver keeps the line.
    stream(&mut driver, &emu, &machine, 0.0012, 1.0).await;
    stream(&mut driver, &emu, &machine, 0.0003, 5.0).await;
}

async fn stream(
    driver: &mut TinyG,
    emu: &sim_hal::tinyg_emu::TinygEmulator,
    machine: &SimMachine,
    step_mm: f64,
    x0: f64,
) {
    let stats = emu.stats();
    let clock = machine.clock();
    // Position at the start, then count from the first accepted move on.
    driver.submit_move(x0, 150.0).await.unwrap().await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut accepted = Vec::with_capacity(1000);
    let first = driver.submit_move(x0 + step_mm, 150.0).await.unwrap();
    first.await.unwrap();
    let bytes0 = stats.bytes_in.load(Ordering::Relaxed);
    let starved0 = stats.starved_us.load(Ordering::Relaxed);
    let moves0 = stats.moves.load(Ordering::Relaxed);
    let idle0 = stats.line_idle_us.load(Ordering::Relaxed);
    let full0 = stats.planner_full_us.load(Ordering::Relaxed);
    let t0 = clock.now_s();
    let mut x = x0;
    for i in 2..=1000 {
        x = x0 + step_mm * f64::from(i);
        accepted.push(driver.submit_move(x, 150.0).await.unwrap());
    }
    for a in accepted {
        a.await.unwrap();
    }
    let t_sent = clock.now_s();
    let st = driver
        .wait_until_idle(&clock, Duration::from_millis(2))
        .await
        .unwrap();
    let bytes = stats.bytes_in.load(Ordering::Relaxed) - bytes0;
    let line_rate = 115_200.0 / 10.0;
    let used = bytes as f64 / ((t_sent - t0) * line_rate);
    let starved_ms = (stats.starved_us.load(Ordering::Relaxed) - starved0) as f64 / 1e3;
    println!(
        "streaming 1000 moves of {:.1} µm: {} bytes in {:.3} s = {:.1} % of the 115200-baud byte rate; \
         planner empty for {:.1} ms in all; {} moves executed; dropped bytes {}; final x {:.4} (commanded {:.4})",
        step_mm * 1e3,
        bytes,
        t_sent - t0,
        100.0 * used,
        starved_ms,
        stats.moves.load(Ordering::Relaxed) - moves0 + 1,
        stats.dropped_bytes.load(Ordering::Relaxed),
        st.position_mm,
        x
    );
    println!(
        "  line idle with nothing sent {:.1} ms; a complete line waiting for planner room {:.1} ms",
        (stats.line_idle_us.load(Ordering::Relaxed) - idle0) as f64 / 1e3,
        (stats.planner_full_us.load(Ordering::Relaxed) - full0) as f64 / 1e3
    );
}
