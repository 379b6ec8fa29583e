//! A guard against gross slow-downs of the DEM step, far below what
//! `benches/dem.rs` measures (6–9 × 10⁶ particle-steps/s per core on the
//! idle development machine, about 4 × 10⁶ on a loaded one,
//! docs/PERFORMANCE.md): only a regression by an order of magnitude or
//! more fails it.

use std::time::Instant;

use dem::geometry::Wall;
use dem::neighbors::Domain;
use dem::scenario::{self, Numerics};
use dem::{ContactParams, SizeSpec};
use rand::SeedableRng;

#[test]
fn a_thousand_cohesive_particles_step_at_more_than_2e5_particle_steps_per_second() {
    let psd = SizeSpec::MEDIUM.fit();
    let (lx, ly) = (360e-6, 180e-6);
    let domain = Domain {
        lo: [0.0, 0.0, -50e-6],
        hi: [lx, ly, 1.2e-3],
        periodic: [true, true, false],
    };
    let numerics = Numerics {
        threads: 1,
        ..Numerics::default()
    };
    // The full model: friction and rolling springs, adhesion at γ0.
    let mut sim =
        scenario::powder_simulation(&ContactParams::default(), &numerics, &psd, 4430.0, domain);
    sim.add_wall(Wall::floor(0.0));
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let v = psd.mean_volume_um3() * 1e-18 * 1000.0;
    let h = v / (0.3 * lx * ly);
    let n = scenario::fill_box(&mut sim, &mut rng, &psd, [0.0; 3], [lx, ly, h], v);
    assert!(n > 900, "{n} placed");
    sim.run(500);
    let t0 = Instant::now();
    let steps = 3000;
    sim.run(steps);
    let rate = n as f64 * steps as f64 / t0.elapsed().as_secs_f64();
    eprintln!("{rate:.3e} particle-steps/s");
    // 20 times below the benchmark on a loaded core: room for a slow CI
    // runner and a debug-ish build, none for an accidental O(N²).
    assert!(rate > 2e5, "{rate:.3e} particle-steps/s");
}
