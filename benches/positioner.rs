//! Positioner benchmark on the simulated plant: accuracy of the hysteresis
//! model against the thesis baselines on held-out targets, identification
//! time for a 10,000-row sweep, and planning throughput.
//!
//! Run: `cargo bench --bench positioner`

use std::time::Instant;

use recoater::positioner::eval::{self, MethodResult};
use recoater::positioner::fit;

fn row(name: &str, m: &MethodResult) {
    println!(
        "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
        m.left.rms_um, m.left.max_um, m.right.rms_um, m.right.max_um, m.tilt_rms_um, m.max_tilt_um
    );
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let targets = eval::random_targets(500, 2026);
    let (model, c) = eval::compare(&targets, 2026);
    println!(
        "{} held-out level targets, 3–60 µm, read 50 ms after each move:\n",
        targets.len()
    );
    println!(
        "| Method | left RMS µm | left max µm | right RMS µm | right max µm | tilt RMS µm | tilt max µm |"
    );
    println!("|---|---|---|---|---|---|---|");
    row("hysteresis model (no resets)", &c.hysteresis);
    row("one transfer function", &c.single_tf);
    row("reset to 0 V + rising transfer function", &c.reset_rise_tf);
    println!(
        "\nfit on the identification sweep: left RMS {:.3} µm, right RMS {:.3} µm",
        model.fit_left.rms_um, model.fit_right.rms_um
    );

    // Identification of a 10,000-row sweep (both sides).
    let mut seq = eval::identification_sequence(1);
    while seq.len() < 10_000 {
        seq.extend(eval::identification_sequence(seq.len() as u64));
    }
    seq.truncate(10_000);
    let mut bench = eval::SimBench::new(1);
    let sweep = bench.sweep(&seq);
    let times: Vec<f64> = (0..5)
        .map(|_| {
            let t0 = Instant::now();
            let m = eval::fit_model(&sweep, fit::DEFAULT_GRID);
            std::hint::black_box(&m);
            t0.elapsed().as_secs_f64()
        })
        .collect();
    println!(
        "identification of a {}-row sweep (both sides): median {:.3} s of 5",
        sweep.len(),
        median(times)
    );

    // Planning throughput: level targets from the model's state.
    let many = eval::random_targets(200_000, 3);
    let rates: Vec<f64> = (0..3)
        .map(|_| {
            let mut m = model.clone();
            let t0 = Instant::now();
            for &t in &many {
                std::hint::black_box(m.plan(t, t).unwrap());
            }
            many.len() as f64 / t0.elapsed().as_secs_f64()
        })
        .collect();
    println!(
        "planning: median {:.0} targets/s of 3 runs of {}",
        median(rates),
        many.len()
    );
}
