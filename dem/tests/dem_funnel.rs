//! The thesis's angle-of-repose experiment (5.5.2) at the smallest scale
//! that still reads its numbers: the funnel over the 2.5 mm platform, the
//! coarse powder's own size distribution (45–106 µm, mean 72 µm) in a slab
//! 3 d_max deep, seeds 1 and 2, the funnel raised at 20 mm/s. About
//! 3,000–4,700 particles and 25–45 s per heap on one core.
//!
//! A slab reads steeper than the full square platform in 3-D (docs/dem.md,
//! "The slab against the 3-D heap"), so the slab heaps guard the trend and
//! the thesis's angles on the slab's own terms, and one 3-D heap (about
//! 14,000 particles, 5 minutes on one core) guards the comparison that
//! matters: the coarse powder's 3-D heap against the thesis's 33°.
//!
//! The coarse powder stands for the thesis's three powders by its granular
//! Bond number Bo = 6γ/(ρ g d²) (docs/dem.md, "What a Bond-number
//! equivalent does and does not keep"): at γ0 it is itself (Bo 2.7), at
//! 4 γ0 it has the medium powder's Bond number (10.8 against 12.0). The
//! full-size numbers with four seeds each are in docs/dem.md ("The funnel
//! in CI").

use dem::{FunnelResult, FunnelSettings, PowderSettings, run_funnel};

/// One slab heap of the coarse powder at `surface_energy` × γ0.
fn heap(surface_energy: f64, seed: u64) -> FunnelResult {
    run(surface_energy, seed, false)
}

/// One heap of the coarse powder at `surface_energy` × γ0, on a slab
/// 3 d_max deep or (`square`) the full platform in 3-D.
fn run(surface_energy: f64, seed: u64, square: bool) -> FunnelResult {
    let s = FunnelSettings {
        lift_velocity_mm_s: 20.0,
        square,
        common: PowderSettings {
            powder: "45-106".into(),
            surface_energy,
            width_um: (!square).then_some(318.0),
            seed,
            // The 3-D heap is the long one: two threads (the results do
            // not depend on the thread count).
            threads: if square { 2 } else { 1 },
            ..PowderSettings::DEFAULT
        },
        ..FunnelSettings::DEFAULT
    };
    let r = run_funnel(&s.params().expect("valid settings"), |_| {}).expect("runs");
    eprintln!(
        "γ/γ0 {surface_energy}, seed {seed}: flank line {:.1}°, steepest {:.1}° (at {:.2?} of the half-platform), fixed-base {:.1}°, {} of {} particles on the platform, complete {}, settled {} after {:.1} ms, {:.0} s",
        r.angle_deg,
        r.steepest_deg,
        r.steepest_at,
        r.base_angle_deg,
        r.particles_on_platform,
        r.particles,
        r.complete,
        r.settled,
        r.relaxed_ms,
        r.wall_time_s
    );
    r
}

/// The mean of `f` over the heaps.
fn mean(runs: &[FunnelResult], f: impl Fn(&FunnelResult) -> f64) -> f64 {
    runs.iter().map(f).sum::<f64>() / runs.len() as f64
}

#[test]
fn coarse_powder_heaps_read_the_thesis_angles_and_steepen_with_cohesion() {
    // Two heaps at a time (CI has two cores).
    let runs: Vec<(f64, FunnelResult)> = [1.0, 4.0]
        .into_iter()
        .flat_map(|g| {
            let both = std::thread::scope(|s| {
                let h: Vec<_> = [1, 2].map(|seed| s.spawn(move || heap(g, seed))).into();
                h.into_iter()
                    .map(|h| h.join().expect("heap"))
                    .collect::<Vec<_>>()
            });
            both.into_iter().map(move |r| (g, r))
        })
        .collect();
    for (g, r) in &runs {
        assert!(
            r.complete && r.settled,
            "γ/γ0 {g}: every heap reaches both edges and comes to rest"
        );
    }
    let at = |g: f64| -> Vec<FunnelResult> {
        runs.iter()
            .filter(|(x, _)| *x == g)
            .map(|(_, r)| r.clone())
            .collect()
    };
    let (coarse, medium) = (at(1.0), at(4.0));
    let flank = |v: &[FunnelResult]| mean(v, |r| r.angle_deg);
    let base = |v: &[FunnelResult]| mean(v, |r| r.base_angle_deg);

    // The thesis's measured angles with the tolerance of ±5°: the
    // coarse powder 33° (16 tests, σ 1.6°), the medium powder 43°
    // (σ 2.2°). Measured with four seeds: flank line 33.2 ± 1.9° and
    // 40.0 ± 5.4°; seeds 1 and 2 read 35.0° and 43.2°.
    assert!(
        (flank(&coarse) - 33.0).abs() <= 5.0,
        "coarse powder's flank line {:.1}° against the thesis's 33 ± 5°",
        flank(&coarse)
    );
    assert!(
        (flank(&medium) - 43.0).abs() <= 5.0,
        "the medium powder's Bond number: flank line {:.1}° against the thesis's 43 ± 5°",
        flank(&medium)
    );
    // The trend, on the measure that is steady between seeds (σ 0.6–0.9°
    // over four seeds): the fixed-base angle 38.6 ± 0.9° at γ0 and
    // 48.3 ± 0.6° at 4 γ0 over four seeds (37.3° and 48.4° for seeds 1
    // and 2); the thesis's angles rise by 10° from the coarse to the
    // medium powder. At least 5° is asserted.
    assert!(
        base(&medium) > base(&coarse) + 5.0,
        "fixed-base angle {:.1}° at 4 γ0 against {:.1}° at γ0",
        base(&medium),
        base(&coarse)
    );
}

#[test]
fn coarse_powder_3d_heap_meets_the_thesis_angle() {
    // The thesis's measure of its heaps is the steepest slope of each
    // side (5.5.2): 33 ± 1.6° over 16 tests for the coarse powder. Four
    // seeds in 3-D read 35.1 ± 1.0° (steepest) and 31.9 ± 0.3°
    // (fixed-base); seed 1 reads 37.8° and 32.7°. Asserted: both within
    // ±5° of 33°, and the heap complete and at rest.
    let r = run(1.0, 1, true);
    assert!(r.complete && r.settled, "complete and at rest");
    assert_eq!(r.flanks_deg.len(), 4, "two side views, two flanks each");
    for (name, a) in [
        ("steepest slope", r.steepest_deg),
        ("fixed-base angle", r.base_angle_deg),
    ] {
        assert!(
            (a - 33.0).abs() <= 5.0,
            "3-D heap's {name} {a:.1}° against the thesis's 33 ± 5°"
        );
    }
    // That measure reads the heap's foot, where it rounds over the
    // platform's edge (docs/dem.md, "Where the steepest slope sits"): seed
    // 1's four windows are centred at 0.53, 0.81, 0.74 and 0.79 of the
    // half-platform from the centre (mean 0.72; a window against the
    // edge band is centred at up to 0.85, one under the outlet at 0.4 or
    // less). Asserted: all inside the platform and their mean beyond 0.6.
    assert_eq!(r.steepest_at.len(), 4, "one position per flank");
    assert!(
        r.steepest_at.iter().all(|&a| a > 0.0 && a < 0.9),
        "steepest windows at {:?}",
        r.steepest_at
    );
    let at = r.steepest_at.iter().sum::<f64>() / 4.0;
    assert!(
        at > 0.6,
        "steepest windows at {:?}, mean {at:.2}: not at the heap's foot",
        r.steepest_at
    );
}
