//! The embedded DEM and LIGGGHTS 3.8 on the same settled bed, in one run.
//!
//! The bed is the one of the LIGGGHTS deck `in.bench` (the reference deck
//! beside the project, `../shared/reference/liggghts/in.bench`, or the file
//! `PEER_DECK` names): 5,688 monodisperse 30 µm spheres of Ti-6Al-4V
//! (4430 kg/m³) poured into a 0.6 × 0.6 mm box periodic in x and y onto a
//! floor at z = 0, Hertz normal law with E = 5 MPa, ν = 0.3, restitution
//! 0.5, friction 0.5, rolling resistance 0.1, cohesion, time step
//! 2 × 10⁻⁷ s, skin 3 µm; 90,000 steps to settle, then timed runs of 5,000
//! steps. (The deck's random insertion fits its 5,688 spheres into 0.75 mm
//! of height; this model's, with its own attempt count, into 0.85 mm.)
//!
//! How each setting maps onto this model:
//! - Hertz: E* = E / (2 (1 − ν²)) for two equal materials; the damper is
//!   this model's velocity-independent one for e = 0.5 (LIGGGHTS' Hertz
//!   damper has the same δ^{1/4} form).
//! - Tangential stiffness over normal: 8 G* / (2 E*) = 2 (1 − ν) / (2 − ν)
//!   (Mindlin, as LIGGGHTS' `tangential history`).
//! - Rolling resistance: this model's rolling spring with history and a
//!   torque limit μ_r R* F_c; LIGGGHTS' `epsd2` is a rolling spring with
//!   the same limit, without a damper.
//! - Cohesion: LIGGGHTS' SJKR puts k_c times the overlap area 2πR*δ on a
//!   contact; this model's DMT law puts 4πγR*. They are equal at
//!   δ = 2γ / k_c; with k_c = 1000 J/m³ the choice γ = 0.75 γ0 makes them
//!   equal at δ = 1.5 × 10⁻⁷ m, 1 % of the radius. For a speed comparison
//!   the laws need only the same work per contact, which they have.
//!
//! LIGGGHTS runs as a subprocess (`liggghts`, Debian package `liggghts`;
//! `mpirun -np 2 liggghts` for two cores) on the deck with two more timed
//! runs appended; its rate is 5,000 × atoms over the "Loop time" of each
//! timed run. The deck gets `processors * * 1`, so that two ranks split
//! the bed side by side (by default they split the tall box along z and
//! one rank holds the whole bed). Without `liggghts` on the PATH its rows
//! are left out.
//!
//! Then the scaling: the settled bed tiled along x to 10⁴, 10⁵ and 10⁶
//! particles, with the heap memory per particle.
//!
//! Run: `cargo bench -p recoater-dem --bench peer` (`PEER_MAX_TILES=18`
//! stops at 10⁵).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use dem::contact::{ContactModel, NormalLaw};
use dem::geometry::Wall;
use dem::neighbors::Domain;
use dem::psd::Lognormal;
use dem::{ContactParams, SimConfig, Simulation};
use rand::SeedableRng;

const L: f64 = 600e-6;
const RADIUS: f64 = 15e-6;
const DENSITY: f64 = 4430.0;
const YOUNG_PA: f64 = 5e6;
const POISSON: f64 = 0.3;
const DT: f64 = 2e-7;
const SKIN: f64 = 3e-6;
const PARTICLES: usize = 5688;
const TIMED_STEPS: u64 = 5000;

fn model() -> ContactModel {
    let p = ContactParams {
        law: NormalLaw::Hertz,
        restitution: 0.5,
        friction: 0.5,
        rolling_friction: 0.1,
        wall_friction: 0.5,
        wall_rolling_friction: 0.1,
        surface_energy_ratio: 0.75,
        wall_surface_energy_ratio: 0.75,
        tangential_stiffness_ratio: 2.0 * (1.0 - POISSON) / (2.0 - POISSON),
        ..ContactParams::default()
    };
    let mass = DENSITY * 4.0 / 3.0 * std::f64::consts::PI * RADIUS.powi(3);
    let mut m = ContactModel::new(&p, RADIUS, mass);
    m.stiffness = YOUNG_PA / (2.0 * (1.0 - POISSON * POISSON));
    m
}

fn new_sim(tiles: usize, threads: usize) -> Simulation {
    let mut sim = Simulation::new(
        SimConfig {
            domain: Domain {
                lo: [0.0, 0.0, -50e-6],
                hi: [L * tiles as f64, L, 1e-3],
                periodic: [true, true, false],
            },
            gravity_m_s2: [0.0, 0.0, -9.81],
            contact: model(),
            dt_s: DT,
            skin_m: SKIN,
            threads,
        },
        DENSITY,
    );
    sim.add_wall(Wall::floor(0.0));
    sim
}

/// The deck's bed poured and settled for the deck's 90,000 steps.
fn settled_bed() -> Vec<[f64; 3]> {
    let mut sim = new_sim(1, 0);
    let mut rng = rand::rngs::StdRng::seed_from_u64(15_485_863);
    let d_um = 2e6 * RADIUS;
    let mono = Lognormal {
        mu_ln_um: d_um.ln(),
        sigma: 0.0,
        d_min_um: d_um,
        d_max_um: d_um,
    };
    // Half a sphere short of the count, so that exactly that many are drawn.
    let v = (PARTICLES as f64 - 0.5) * 4.0 / 3.0 * std::f64::consts::PI * RADIUS.powi(3);
    let placed = dem::scenario::fill_box(&mut sim, &mut rng, &mono, [0.0; 3], [L, L, 850e-6], v);
    let t0 = Instant::now();
    sim.run(90_000);
    eprintln!(
        "settled {placed} particles in 90000 steps ({:.0} s), max speed {:.2e} m/s",
        t0.elapsed().as_secs_f64(),
        sim.max_speed_m_s()
    );
    sim.positions().to_vec()
}

struct Ours {
    rate: f64,
    pairs_per_particle: f64,
    memory_bytes: usize,
    rss_bytes: Option<usize>,
}

fn measure(bed: &[[f64; 3]], tiles: usize, threads: usize, steps: u64) -> Ours {
    let mut sim = new_sim(tiles, threads);
    for t in 0..tiles {
        for p in bed {
            sim.add_particle([p[0] + L * t as f64, p[1], p[2]], RADIUS);
        }
    }
    // Load the spring histories before timing.
    sim.run(300);
    let t0 = Instant::now();
    sim.run(steps);
    let wall = t0.elapsed().as_secs_f64();
    Ours {
        rate: sim.len() as f64 * steps as f64 / wall,
        pairs_per_particle: sim.neighbor_pairs() as f64 / sim.len() as f64,
        memory_bytes: sim.memory_bytes(),
        rss_bytes: rss_bytes(),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Resident set size of this process, bytes (Linux).
fn rss_bytes() -> Option<usize> {
    let s = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: usize = s.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}

fn deck() -> Option<String> {
    let path = std::env::var_os("PEER_DECK")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../../shared/reference/liggghts/in.bench")
        });
    match std::fs::read_to_string(&path) {
        Ok(s) => Some(s),
        Err(e) => {
            eprintln!("no LIGGGHTS deck at {}: {e}", path.display());
            None
        }
    }
}

/// LIGGGHTS on `procs` MPI ranks: the rate of each timed run.
fn liggghts(deck: &str, procs: usize) -> Option<Vec<f64>> {
    let dir = std::env::temp_dir().join(format!("recoater-peer-{}-{procs}", std::process::id()));
    std::fs::create_dir_all(&dir).ok()?;
    // Two ranks split the box along its longest axis by default, z, which
    // leaves the whole settled bed to one of them: split it side by side.
    let mut text = String::new();
    for line in deck.lines() {
        text.push_str(line);
        text.push('\n');
        if line.trim_start().starts_with("units") {
            text.push_str("processors * * 1\n");
        }
    }
    text.push_str(&format!("\nrun {TIMED_STEPS}\nrun {TIMED_STEPS}\n"));
    std::fs::write(dir.join("in.bench"), text).ok()?;
    let mut cmd = if procs == 1 {
        Command::new("liggghts")
    } else {
        let mut c = Command::new("mpirun");
        c.args(["--allow-run-as-root", "--oversubscribe", "-np"])
            .arg(procs.to_string())
            .arg("liggghts");
        c
    };
    let out = cmd
        .args(["-in", "in.bench", "-echo", "none", "-log", "none"])
        .current_dir(&dir)
        .output();
    let _ = std::fs::remove_dir_all(&dir);
    let out = match out {
        Ok(o) if o.status.success() => o,
        Ok(o) => {
            eprintln!("liggghts on {procs} failed: {}", o.status);
            return None;
        }
        Err(e) => {
            eprintln!("no liggghts: {e}");
            return None;
        }
    };
    // "Loop time of 5.72764 on 1 procs for 5000 steps with 5688 atoms"
    let rates: Vec<f64> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let w: Vec<&str> = l.split_whitespace().collect();
            if !l.starts_with("Loop time of") || w.len() < 12 {
                return None;
            }
            let secs: f64 = w[3].parse().ok()?;
            let steps: f64 = w[8].parse().ok()?;
            let atoms: f64 = w[11].parse().ok()?;
            (steps == TIMED_STEPS as f64).then_some(atoms * steps / secs)
        })
        .collect();
    (!rates.is_empty()).then_some(rates)
}

fn main() {
    let deck = deck();
    // LIGGGHTS first and last, the embedded model between, so a change in
    // the machine's load shows as a difference between the LIGGGHTS runs.
    let lig1_a = deck.as_deref().and_then(|d| liggghts(d, 1));
    let bed = settled_bed();
    let one = median(
        (0..3)
            .map(|_| measure(&bed, 1, 1, TIMED_STEPS).rate)
            .collect(),
    );
    let two = median(
        (0..3)
            .map(|_| measure(&bed, 1, 2, TIMED_STEPS).rate)
            .collect(),
    );
    let lig2 = deck.as_deref().and_then(|d| liggghts(d, 2));
    let lig1_b = deck.as_deref().and_then(|d| liggghts(d, 1));
    println!("| code | cores | particle-steps/s (median of 3) | per core | speed-up |");
    println!("|---|---|---|---|---|");
    println!("| recoater-dem | 1 | {one:.3e} | {one:.3e} | — |");
    println!(
        "| recoater-dem | 2 | {two:.3e} | {:.3e} | {:.2}× |",
        two / 2.0,
        two / one
    );
    if let (Some(a), Some(b)) = (&lig1_a, &lig1_b) {
        let all: Vec<f64> = a.iter().chain(b).copied().collect();
        let l1 = median(all.clone());
        println!(
            "| LIGGGHTS 3.8 | 1 | {l1:.3e} (runs: {}) | {l1:.3e} | — |",
            all.iter()
                .map(|r| format!("{r:.2e}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        if let Some(l2) = &lig2 {
            let l2 = median(l2.clone());
            println!(
                "| LIGGGHTS 3.8 | 2 | {l2:.3e} | {:.3e} | {:.2}× |",
                l2 / 2.0,
                l2 / l1
            );
        }
        println!();
        println!("Per core, recoater-dem / LIGGGHTS: {:.2}×", one / l1);
    }
    println!();
    println!(
        "| N | threads | particle-steps/s | listed pairs / particle | heap bytes / particle | RSS growth / particle |"
    );
    println!("|---|---|---|---|---|---|");
    let max_tiles: usize = std::env::var("PEER_MAX_TILES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(176);
    for (tiles, steps) in [(1usize, 2000u64), (2, 1000), (18, 100), (176, 20)] {
        if tiles > max_tiles {
            break;
        }
        for threads in [1, 2] {
            let before = rss_bytes();
            let r = measure(&bed, tiles, threads, steps);
            let grown = match (before, r.rss_bytes) {
                (Some(a), Some(b)) if b > a => {
                    format!("{:.0}", (b - a) as f64 / (bed.len() * tiles) as f64)
                }
                _ => "—".into(),
            };
            println!(
                "| {} | {threads} | {:.3e} | {:.2} | {:.0} | {grown} |",
                bed.len() * tiles,
                r.rate,
                r.pairs_per_particle,
                r.memory_bytes as f64 / (bed.len() * tiles) as f64
            );
        }
    }
}
