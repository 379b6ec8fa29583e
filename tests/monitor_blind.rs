//! The layer monitor against defects it never sees: a harness draws each
//! print's powder, noise, velocity and defects (class, place, magnitude)
//! from a seed, makes every layer's force trace with the simulated
//! machine's own powder and contact laws (`sim_hal::powder`,
//! `sim_hal::defects`), and scores the monitor's verdicts against the
//! truth. Prints the confusion table of docs/monitor.md:
//!
//! ```sh
//! cargo test --release --test monitor_blind -- --nocapture
//! ```
//!
//! (`MONITOR_DEBUG=1` also lists every layer whose verdict differs from
//! what was injected.)
//!
//! The trace rows are what the daemon records (1 kS/s after decimation):
//! shear and normal force of the powder and of each defect, the load
//! position of their sum (the force-weighted position, as the
//! load-position calibration reports it), and white noise per row at the
//! print's noise level. The powder's own layer-to-layer variation is the
//! simulated bed's: a dose scattered by 2 % and avalanches that do not
//! repeat between layers.

#[path = "common/monitor_synth.rs"]
mod monitor_synth;

use std::collections::BTreeMap;
use std::sync::Arc;

use monitor_synth::Print;
use rand::Rng;
use recoater::monitor::{LayerFeatures, LayerReport, MonitorSettings, PrintMonitor, Verdict};
use sim_hal::defects::{Bump, LayerDefects};

/// Layers per print; the first `learn_layers` (5) teach the monitor.
const LAYERS: u32 = 30;
/// The collision monitor's normal-force limit (config/default.toml), N.
const COLLISION_FZ_N: f64 = 1.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Truth {
    Ok,
    ShortFeed,
    Contact,
    GrowingContact,
    Debris,
    Hopping,
    DragDrift,
}

impl Truth {
    fn verdict(self) -> Verdict {
        match self {
            Truth::Ok => Verdict::Ok,
            Truth::ShortFeed => Verdict::ShortFeed,
            Truth::Contact => Verdict::Contact,
            Truth::GrowingContact => Verdict::GrowingContact,
            Truth::Debris => Verdict::Debris,
            Truth::Hopping => Verdict::Hopping,
            Truth::DragDrift => Verdict::DragDrift,
        }
    }
}

/// One print's layers: what was injected, what the monitor said.
struct Outcome {
    truth: Vec<Truth>,
    reports: Vec<LayerReport>,
    /// Injected contacts: layer, centre x, y, peak Fx over the drag noise.
    placed: Vec<(u32, f64, f64)>,
    /// Warping: first layer the collision limit would trip.
    collision_layer: Option<u32>,
    /// Short feeds: layer, true run-out x.
    run_out: Vec<(u32, f64)>,
}

fn run_print(kind: Truth, seed: u64, settings: &Arc<MonitorSettings>) -> Outcome {
    let mut p = Print::draw(seed);
    let sigma = p.drag_noise(settings);
    let s = settings.clone();
    let mut defects: Vec<LayerDefects> = (0..LAYERS)
        .map(|layer| LayerDefects {
            layer,
            ..LayerDefects::default()
        })
        .collect();
    let mut truth = vec![Truth::Ok; LAYERS as usize];
    let mut placed = Vec::new();
    let mut run_out = Vec::new();
    let mut collision_layer = None;
    let first = s.learn_layers + 1;
    // Three injection layers, at least three apart.
    let picks: Vec<u32> = {
        let a = p.rng.random_range(first..first + 4);
        let b = a + p.rng.random_range(4..8);
        let c = b + p.rng.random_range(4..8);
        vec![a, b, c]
    };
    let x_span = (s.build_start_mm + 5.0, s.build_end_mm - 15.0);
    match kind {
        Truth::Ok => {}
        Truth::ShortFeed => {
            for &l in &picks {
                let uncovered = p.rng.random_range(5.0..60.0);
                let len = s.build_end_mm - s.build_start_mm;
                defects[l as usize].dose_factor = Some(1.0 - uncovered / len);
                run_out.push((l, s.build_end_mm - uncovered));
                truth[l as usize] = Truth::ShortFeed;
            }
        }
        Truth::Contact | Truth::Debris => {
            for &l in &picks {
                let k = p.rng.random_range(3.0..10.0);
                let length = if kind == Truth::Contact {
                    p.rng.random_range(2.0..8.0)
                } else {
                    p.rng.random_range(1.0..3.0)
                };
                let bump = Bump {
                    x_mm: p.rng.random_range(x_span.0..x_span.1),
                    y: p.rng.random_range(-0.8..0.8),
                    length_mm: length,
                    height_um: p.height_for_fx(k * sigma),
                };
                // A part standing proud for three layers; debris once.
                let lasts = if kind == Truth::Contact { 3 } else { 1 };
                for d in 0..lasts {
                    let at = (l + d) as usize;
                    if at < LAYERS as usize {
                        defects[at].bumps.push(bump);
                        truth[at] = kind;
                        placed.push((l + d, bump.x_mm + length / 2.0, bump.y));
                    }
                }
            }
        }
        Truth::GrowingContact => {
            // A part warping up through the surface: its top crosses the
            // blade's gap at a random layer and rises 1–5 µm per layer.
            let rise = p.rng.random_range(1.0..5.0);
            let l0 = p.rng.random_range(first..first + 6);
            let length = p.rng.random_range(2.0..8.0);
            let x = p.rng.random_range(x_span.0..x_span.1);
            let y = p.rng.random_range(-0.8..0.8);
            let phase = p.rng.random_range(0.0..1.0);
            for l in 0..LAYERS {
                let above = rise * (f64::from(l) - f64::from(l0) + phase);
                if above <= 0.0 {
                    continue;
                }
                let fz = p.bed.dig_stiffness_n_per_um * above;
                if fz >= COLLISION_FZ_N {
                    collision_layer.get_or_insert(l);
                    break;
                }
                defects[l as usize].bumps.push(Bump {
                    x_mm: x,
                    y,
                    length_mm: length,
                    height_um: p.layer_um + above,
                });
                truth[l as usize] = if l == l0 {
                    Truth::Contact
                } else {
                    Truth::GrowingContact
                };
                placed.push((l, x + length / 2.0, y));
            }
        }
        Truth::Hopping => {
            for &l in &picks {
                let f = p.rng.random_range(30.0..200.0);
                let k = p.rng.random_range(3.0..8.0);
                let amplitude_n = k * sigma;
                defects[l as usize].hop = Some((f, amplitude_n / p.bed.compaction_n_per_um));
                truth[l as usize] = Truth::Hopping;
            }
        }
        Truth::DragDrift => {
            let from = picks[1];
            let factor = if p.rng.random_bool(0.5) {
                p.rng.random_range(1.25..1.6)
            } else {
                p.rng.random_range(0.55..0.8)
            };
            for l in from..LAYERS {
                defects[l as usize].drag_scale = factor;
                truth[l as usize] = Truth::DragDrift;
            }
        }
    }
    let mut monitor = PrintMonitor::new(settings.clone());
    let mut reports: Vec<LayerReport> = Vec::new();
    let last = collision_layer.unwrap_or(LAYERS);
    for l in 0..last {
        let rows = p.layer(&defects[l as usize]);
        let f = LayerFeatures::from_rows(&rows, settings);
        let (r, revised) = monitor.analyse(l, f);
        if let Some(rev) = revised {
            let i = reports.iter().position(|x| x.layer == rev.layer).unwrap();
            reports[i] = rev;
        }
        reports.push(r);
    }
    truth.truncate(last as usize);
    Outcome {
        truth,
        reports,
        placed,
        collision_layer,
        run_out,
    }
}

#[test]
fn the_monitor_finds_what_was_injected_blind() {
    let settings = Arc::new(MonitorSettings::default());
    let kinds = [
        (Truth::Ok, 40u64),
        (Truth::ShortFeed, 25),
        (Truth::Contact, 25),
        (Truth::GrowingContact, 30),
        (Truth::Debris, 25),
        (Truth::Hopping, 25),
        (Truth::DragDrift, 15),
    ];
    let mut confusion: BTreeMap<(Truth, Verdict), u32> = BTreeMap::new();
    let mut false_alarms = 0u32;
    let mut clean_layers = 0u32;
    let (mut sf_found, mut sf_all, mut sf_x_err) = (0u32, 0u32, Vec::new());
    let (mut ct_found, mut ct_all) = (0u32, 0u32);
    let (mut loc_ok, mut loc_all, mut x_err_max, mut y_err_max) = (0u32, 0u32, 0.0f64, 0.0f64);
    let (mut warp_ok, mut warp_all) = (0u32, 0u32);
    let mut cost = Vec::new();
    for (kind, prints) in kinds {
        for i in 0..prints {
            let seed = 1000 * (kind as u64 + 1) + i;
            let o = run_print(kind, seed, &settings);
            let learn = settings.learn_layers as usize;
            for (l, (t, r)) in o.truth.iter().zip(&o.reports).enumerate() {
                cost.push(r.cost_ms);
                if l < learn {
                    continue;
                }
                *confusion.entry((*t, r.verdict)).or_default() += 1;
                if std::env::var("MONITOR_DEBUG").is_ok() && t.verdict() != r.verdict {
                    let p = Print::draw(seed);
                    eprintln!(
                        "{kind:?} seed {seed} layer {l}: truth {t:?} got {:?} noise {} v {:.0} layer {} repose {}: {} sf {:?} ev {:?}",
                        r.verdict,
                        p.noise_n,
                        p.velocity_mm_s,
                        p.layer_um,
                        p.bed.repose_deg,
                        r.describe(),
                        r.short_feed,
                        r.events
                            .iter()
                            .map(|e| (e.sigma, e.length_mm))
                            .collect::<Vec<_>>()
                    );
                }
                if *t == Truth::Ok {
                    clean_layers += 1;
                    if r.verdict != Verdict::Ok {
                        false_alarms += 1;
                    }
                }
                if *t == Truth::ShortFeed {
                    sf_all += 1;
                    if let Some(sf) = r.short_feed {
                        sf_found += 1;
                        let x_true = o.run_out.iter().find(|(k, _)| *k as usize == l).unwrap().1;
                        sf_x_err.push((sf.x_mm - x_true).abs());
                    }
                }
            }
            for &(l, x, y) in &o.placed {
                let Some(r) = o.reports.get(l as usize) else {
                    continue;
                };
                if (l as usize) < learn {
                    continue;
                }
                ct_all += 1;
                let near = r
                    .events
                    .iter()
                    .min_by(|a, b| (a.x_mm - x).abs().total_cmp(&(b.x_mm - x).abs()));
                if let Some(e) = near.filter(|e| (e.x_mm - x).abs() < 10.0) {
                    ct_found += 1;
                    loc_all += 1;
                    let dx = (e.x_mm - x).abs();
                    let dy = e.y.map_or(2.0, |ey| (ey - y).abs());
                    x_err_max = x_err_max.max(dx);
                    y_err_max = y_err_max.max(dy);
                    if dx <= 2.0 && dy <= 0.2 {
                        loc_ok += 1;
                    }
                }
            }
            if kind == Truth::GrowingContact {
                if let Some(lc) = o.collision_layer {
                    warp_all += 1;
                    let flagged = o
                        .reports
                        .iter()
                        .find(|r| r.verdict == Verdict::GrowingContact)
                        .map(|r| r.layer);
                    if flagged.is_some_and(|f| f + 2 <= lc) {
                        warp_ok += 1;
                    }
                }
            }
        }
    }
    let truths = [
        Truth::Ok,
        Truth::ShortFeed,
        Truth::Contact,
        Truth::GrowingContact,
        Truth::Debris,
        Truth::Hopping,
        Truth::DragDrift,
    ];
    println!("\nConfusion (rows: injected; columns: the monitor's verdict), judged layers only:");
    print!("| injected |");
    for v in Verdict::SEVERITY.iter().rev() {
        print!(" {} |", v.name());
    }
    println!();
    println!("|---|{}", "---|".repeat(7));
    for t in truths {
        print!("| {} |", t.verdict().name());
        for v in Verdict::SEVERITY.iter().rev() {
            print!(" {} |", confusion.get(&(t, *v)).copied().unwrap_or(0));
        }
        println!();
    }
    cost.sort_by(f64::total_cmp);
    sf_x_err.sort_by(f64::total_cmp);
    let sf_x_err = (
        sf_x_err[sf_x_err.len() / 2],
        sf_x_err[sf_x_err.len() * 9 / 10],
    );
    println!(
        "short feeds found {sf_found}/{sf_all}, run-out x error median {:.1} mm, 90 % ≤ {:.1} mm; contacts and debris found {ct_found}/{ct_all}; \
         located within 2 mm and 10 % of the blade {loc_ok}/{loc_all} (largest errors {x_err_max:.2} mm, {y_err_max:.3}); \
         growing contact ≥ 2 layers before the collision limit {warp_ok}/{warp_all}; \
         false alarms {false_alarms}/{clean_layers} clean layers; analysis median {:.2} ms per layer",
        sf_x_err.0,
        sf_x_err.1,
        cost[cost.len() / 2]
    );
    assert!(
        sf_found as f64 >= 0.95 * sf_all as f64,
        "short feeds {sf_found}/{sf_all}"
    );
    assert!(
        sf_x_err.1 <= 6.0,
        "run-out located to {:.1} mm (90 %)",
        sf_x_err.1
    );
    assert!(
        ct_found as f64 >= 0.95 * ct_all as f64,
        "contacts {ct_found}/{ct_all}"
    );
    assert!(
        loc_ok as f64 >= 0.95 * loc_all as f64,
        "located {loc_ok}/{loc_all}"
    );
    assert!(
        warp_ok as f64 >= 0.9 * warp_all as f64,
        "warping {warp_ok}/{warp_all}"
    );
    assert!(
        warp_all >= 20,
        "most warping prints reach the limit: {warp_all}"
    );
    assert!(clean_layers >= 1000, "{clean_layers} clean layers");
    assert!(
        false_alarms as f64 <= clean_layers as f64 / 1000.0,
        "false alarms {false_alarms}/{clean_layers}"
    );
}
