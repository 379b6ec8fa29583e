//! DEM throughput in a settled bed with the full model (friction and
//! rolling springs with history, DMT adhesion with its tail): particle-steps
//! per second for 10³, 10⁴ and 10⁵ particles on one and two threads, with
//! the split between force, neighbour and integration time. Prints a
//! markdown table.
//!
//! The bed: 1000 medium-powder particles (γ = γ0) poured into a box
//! periodic in x and y and settled, then tiled along x for the larger
//! counts (so every size is the same settled bed).
//!
//! Run: `cargo bench -p recoater-dem --bench dem`

use std::time::Instant;

use dem::geometry::Wall;
use dem::neighbors::Domain;
use dem::scenario::{self, Numerics};
use dem::{ContactParams, Simulation, SizeSpec, StageTimes};
use rand::SeedableRng;

const LX: f64 = 360e-6;
const LY: f64 = 180e-6;

fn domain(tiles: usize, h: f64) -> Domain {
    Domain {
        lo: [0.0, 0.0, -50e-6],
        hi: [LX * tiles as f64, LY, h],
        periodic: [true, true, false],
    }
}

fn new_sim(tiles: usize, threads: usize) -> Simulation {
    let psd = SizeSpec::MEDIUM.fit();
    let numerics = Numerics {
        threads,
        ..Numerics::default()
    };
    let mut sim = scenario::powder_simulation(
        &ContactParams::default(),
        &numerics,
        &psd,
        4430.0,
        domain(tiles, 1.2e-3),
    );
    sim.add_wall(Wall::floor(0.0));
    sim
}

/// The settled 1000-particle bed: positions and radii.
fn settled_bed() -> Vec<([f64; 3], f64)> {
    let psd = SizeSpec::MEDIUM.fit();
    let mut sim = new_sim(1, 0);
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let v = psd.mean_volume_um3() * 1e-18 * 1000.0;
    let h = v / (0.3 * LX * LY);
    scenario::fill_box(&mut sim, &mut rng, &psd, [0.0, 0.0, 0.0], [LX, LY, h], v);
    let t0 = Instant::now();
    let mut steps = 0;
    loop {
        sim.run(500);
        steps += 500;
        if (steps > 4000 && sim.max_speed_m_s() < 2e-3) || steps > 60_000 {
            break;
        }
    }
    eprintln!(
        "settled {} particles in {steps} steps ({:.1} s), max speed {:.2e} m/s",
        sim.len(),
        t0.elapsed().as_secs_f64(),
        sim.max_speed_m_s()
    );
    sim.positions()
        .iter()
        .copied()
        .zip(sim.radii().iter().copied())
        .collect()
}

struct Run {
    rate: f64,
    times: StageTimes,
    pairs_per_particle: f64,
}

fn measure(bed: &[([f64; 3], f64)], tiles: usize, threads: usize, steps: u64) -> Run {
    let mut sim = new_sim(tiles, threads);
    for t in 0..tiles {
        for (p, r) in bed {
            sim.add_particle([p[0] + LX * t as f64, p[1], p[2]], *r);
        }
    }
    // Load the springs and reach a steady neighbour-list cadence.
    sim.run(300);
    let before = sim.stage_times();
    let t0 = Instant::now();
    sim.run(steps);
    let wall = t0.elapsed().as_secs_f64();
    let after = sim.stage_times();
    Run {
        rate: (sim.len() as f64 * steps as f64) / wall,
        times: StageTimes {
            force_s: after.force_s - before.force_s,
            neighbor_s: after.neighbor_s - before.neighbor_s,
            integrate_s: after.integrate_s - before.integrate_s,
        },
        pairs_per_particle: sim.neighbor_pairs() as f64 / sim.len() as f64,
    }
}

fn median_run(bed: &[([f64; 3], f64)], tiles: usize, threads: usize, steps: u64) -> Run {
    let mut runs: Vec<Run> = (0..3)
        .map(|_| measure(bed, tiles, threads, steps))
        .collect();
    runs.sort_by(|a, b| a.rate.total_cmp(&b.rate));
    runs.swap_remove(1)
}

fn main() {
    let bed = settled_bed();
    let n0 = bed.len();
    println!(
        "| N | threads | particle-steps/s | force | neighbour | integrate | listed pairs / particle | speed-up |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for (tiles, steps) in [(1usize, 4000u64), (10, 1000), (100, 100)] {
        let one = median_run(&bed, tiles, 1, steps);
        let two = median_run(&bed, tiles, 2, steps);
        for (threads, r) in [(1, &one), (2, &two)] {
            let t = r.times;
            let total = t.force_s + t.neighbor_s + t.integrate_s;
            println!(
                "| {} | {threads} | {:.2e} | {:.0} % | {:.0} % | {:.0} % | {:.1} | {} |",
                n0 * tiles,
                r.rate,
                100.0 * t.force_s / total,
                100.0 * t.neighbor_s / total,
                100.0 * t.integrate_s / total,
                r.pairs_per_particle,
                if threads == 2 {
                    format!("{:.2}×", two.rate / one.rate)
                } else {
                    "—".into()
                }
            );
        }
    }
}
