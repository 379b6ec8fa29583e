//! The DEM's results do not depend on the number of worker threads: a
//! lattice of 4,096 cohesive particles pressed slightly into each other
//! and numbered in random order, set moving in random directions, released,
//! gives the same positions, velocities and spins bit for bit on one, two
//! and three threads — with the particles renumbered along the cells at
//! each rebuild (the default) and without (then most pair forces cross
//! chunk boundaries, from many chunks at once).
//!
//! And renumbering changes only the rounding: the same run with and
//! without it ends within rounding of each other.

use dem::geometry::Wall;
use dem::neighbors::Domain;
use dem::scenario::{self, Numerics};
use dem::system::PARALLEL_MIN_PARTICLES;
use dem::{ContactParams, SizeSpec};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

type State = (Vec<[f64; 3]>, Vec<[f64; 3]>, Vec<[f64; 3]>, u64);

const CELLS: [usize; 3] = [16, 4, 64];
/// Lattice spacing, m: about the medium powder's median size.
const SPACING: f64 = 34e-6;

fn run(threads: usize, renumber: bool) -> State {
    run_as(threads, renumber, false)
}

/// The run, as one `Simulation::run` of all its steps or (`stepwise`) as
/// one `Simulation::step` call per step.
fn run_as(threads: usize, renumber: bool, stepwise: bool) -> State {
    let psd = SizeSpec::MEDIUM.fit();
    let domain = Domain {
        lo: [0.0, 0.0, -50e-6],
        hi: [
            CELLS[0] as f64 * SPACING,
            CELLS[1] as f64 * SPACING,
            2.0 * CELLS[2] as f64 * SPACING,
        ],
        periodic: [true, true, false],
    };
    let numerics = Numerics {
        threads,
        ..Numerics::default()
    };
    // The full model: friction and rolling springs with history, adhesion.
    let mut sim =
        scenario::powder_simulation(&ContactParams::default(), &numerics, &psd, 4430.0, domain);
    sim.add_wall(Wall::floor(0.0));
    sim.set_renumbering(renumber);
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut sites: Vec<[usize; 3]> = (0..CELLS[0])
        .flat_map(|i| (0..CELLS[1]).flat_map(move |j| (0..CELLS[2]).map(move |k| [i, j, k])))
        .collect();
    sites.shuffle(&mut rng);
    for c in sites {
        // Diameters 0.995–1.005 of the spacing: most neighbours overlap.
        let r = 0.5 * SPACING * rng.random_range(0.995..1.005);
        let p = [
            (c[0] as f64 + 0.5) * SPACING,
            (c[1] as f64 + 0.5) * SPACING,
            (c[2] as f64 + 0.5) * SPACING,
        ];
        let i = sim.add_particle(p, r);
        // Stirred: a few cm/s in random directions.
        let v: [f64; 3] = std::array::from_fn(|_| rng.random_range(-0.05..0.05));
        sim.set_velocity(i, v);
    }
    assert!(sim.len() >= PARALLEL_MIN_PARTICLES);
    if stepwise {
        for _ in 0..1500 {
            sim.step();
        }
    } else {
        sim.run(1500);
    }
    (
        sim.positions().to_vec(),
        sim.velocities().to_vec(),
        sim.angular_velocities().to_vec(),
        sim.neighbor_builds(),
    )
}

/// Bit for bit the same positions, velocities and spins.
fn same(a: &[[f64; 3]], b: &[[f64; 3]]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()))
}

fn same_on_any_number_of_threads(renumber: bool) {
    let one = run(1, renumber);
    assert!(
        one.3 >= 2,
        "the run rebuilt its neighbour list {} times",
        one.3
    );
    // Spins come only from tangential forces: contacts did work.
    assert!(one.2.iter().any(|w| w.iter().any(|c| c.abs() > 1.0)));
    for threads in [2, 3] {
        let other = run(threads, renumber);
        assert!(
            same(&one.0, &other.0),
            "positions differ on {threads} threads"
        );
        assert!(
            same(&one.1, &other.1),
            "velocities differ on {threads} threads"
        );
        assert!(same(&one.2, &other.2), "spins differ on {threads} threads");
    }
}

#[test]
fn results_are_the_same_bit_for_bit_on_any_number_of_threads() {
    same_on_any_number_of_threads(true);
}

#[test]
fn without_renumbering_too() {
    same_on_any_number_of_threads(false);
}

#[test]
fn renumbering_changes_only_the_rounding() {
    // Pairs swap order when renumbered: their tangential spring history
    // must change sign, their rolling history not. With either rule broken
    // the two runs part by more than 0.1 µm within these steps (measured
    // 0.13 and 0.14 µm); with both kept
    // they differ by summation order only, grown by the flow's chaos over
    // 1,500 steps: measured below 1e-15 m of position (a millionth of the
    // 0.34 µm the particles move), checked below 1e-12 m.
    let a = run(1, true);
    let b = run(1, false);
    assert!(a.3 >= 2, "rebuilt {} times", a.3);
    let worst =
        a.0.iter()
            .zip(&b.0)
            .flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs()))
            .fold(0.0f64, f64::max);
    let spin =
        a.2.iter()
            .zip(&b.2)
            .flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs()))
            .fold(0.0f64, f64::max);
    eprintln!("largest difference: position {worst:.3e} m, spin {spin:.3e} rad/s");
    assert!(worst < 1e-12, "positions part by {worst:.3e} m");
}

#[test]
fn one_run_is_the_same_as_its_steps_one_by_one() {
    // Within a `run` each step's second half kick and the forces that
    // crossed chunks are left to the next step's first pass; `step` alone
    // ends with them. The two must give the same numbers bit for bit, on
    // two threads, with rebuilds and renumbering along the way.
    let whole = run_as(2, true, false);
    let steps = run_as(2, true, true);
    assert!(whole.3 >= 2, "rebuilt {} times", whole.3);
    assert!(same(&whole.0, &steps.0), "positions differ");
    assert!(same(&whole.1, &steps.1), "velocities differ");
    assert!(same(&whole.2, &steps.2), "spins differ");
}
