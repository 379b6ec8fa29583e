//! Cost of the layer monitor per layer: trace binning and the judgement
//! (`LayerFeatures::from_rows` + `PrintMonitor::analyse`) on layers made
//! from the simulated machine's laws (tests/common/monitor_synth.rs), 100
//! mm/s over the 310 mm travel (2,850 trace rows a layer), at the harness's
//! three noise levels, clean and with a contact.
//!
//! Run: `cargo bench --bench monitor` (`-- --quick` for 60 layers a case).

#[path = "../tests/common/monitor_synth.rs"]
mod monitor_synth;

use std::sync::Arc;
use std::time::Instant;

use monitor_synth::Print;
use recoater::monitor::{LayerFeatures, MonitorSettings, PrintMonitor};
use sim_hal::defects::{Bump, LayerDefects};

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let layers = if quick { 60 } else { 600 };
    let settings = Arc::new(MonitorSettings::default());
    println!("case | layers | rows per layer | bin + judge, median ms | p99 ms");
    println!("---|---|---|---|---");
    for noise in [0.0005, 0.002, 0.005] {
        for contact in [false, true] {
            let mut p = Print::draw(1);
            p.noise_n = noise;
            p.velocity_mm_s = 100.0;
            let mut monitor = PrintMonitor::new(settings.clone());
            let mut times = Vec::new();
            let mut rows_n = 0;
            for l in 0..layers {
                let mut d = LayerDefects {
                    layer: l,
                    ..LayerDefects::default()
                };
                if contact && l >= 5 {
                    d.bumps.push(Bump {
                        x_mm: 180.0,
                        y: 0.3,
                        length_mm: 4.0,
                        height_um: p.layer_um + 1.0,
                    });
                }
                let rows = p.layer(&d);
                rows_n = rows.len();
                let t = Instant::now();
                let f = LayerFeatures::from_rows(&rows, &settings);
                let _ = monitor.analyse(l, f);
                if l >= settings.learn_layers {
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            times.sort_by(f64::total_cmp);
            println!(
                "noise {:.1} mN{} | {} | {rows_n} | {:.3} | {:.3}",
                noise * 1e3,
                if contact { ", contact" } else { "" },
                times.len(),
                times[times.len() / 2],
                times[times.len() * 99 / 100],
            );
        }
    }
}
