//! Identification and evaluation of the positioner on the simulated plant:
//! the sweep a machine runs to identify the model, and the held-out target
//! benchmark that compares the hysteresis model with the thesis baselines.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use serde::Serialize;
use sim_hal::hysteresis::PreisachPlant;

use super::files::SweepRow;
use super::fit::{self, FitReport};
use super::{PositionerModel, SideVolts};

/// Voltage steps of the identification sweep, V.
pub const SWEEP_STEP_V: f64 = 0.05;
/// Time per sweep step, s.
pub const SWEEP_DT_S: f64 = 0.05;

/// The identification sequence: the major loop, then nested loops of
/// shrinking amplitude from both ends (the reversal points a first-order
/// reversal analysis needs), then random reversals to fill the interior.
/// Returned as voltages at [`SWEEP_STEP_V`] steps.
pub fn identification_sequence(seed: u64) -> Vec<f64> {
    let mut reversals = vec![10.0, 0.0];
    for k in 1..=9 {
        let d = f64::from(k);
        reversals.push(10.0 - d);
        reversals.push(d.min(10.0 - d));
    }
    for k in 1..=9 {
        let d = f64::from(k);
        reversals.push(10.0);
        reversals.push(10.0 - d);
        reversals.push(0.0);
        reversals.push(d);
    }
    let mut rng = StdRng::seed_from_u64(seed);
    for _ in 0..60 {
        reversals.push((rng.random::<f64>() * 10.0 / SWEEP_STEP_V).round() * SWEEP_STEP_V);
    }
    reversals.push(0.0);
    let mut out = vec![0.0];
    let mut v: f64 = 0.0;
    for r in reversals {
        while (r - v).abs() > 1e-9 {
            v += (r - v).clamp(-SWEEP_STEP_V, SWEEP_STEP_V);
            v = (v / SWEEP_STEP_V).round() * SWEEP_STEP_V;
            out.push(v);
        }
    }
    out
}

/// A simulated laser profilometer on both ends of the blade mount.
pub struct SimBench {
    /// Left plant.
    pub left: PreisachPlant,
    /// Right plant.
    pub right: PreisachPlant,
    /// Sensor noise, µm rms.
    pub noise_um: f64,
    /// Plant time, s.
    pub t_s: f64,
    rng: StdRng,
}

impl SimBench {
    /// The default simulated HAMR blade: strokes 63.8/72.5 µm, loop 10 %
    /// of the stroke wide, 1 %/decade creep, 0.15 µm sensor noise.
    pub fn new(seed: u64) -> Self {
        let p = sim_hal::SimParams::default();
        let plant = |stroke| {
            PreisachPlant::new(stroke, p.hysteresis_width_fraction, 10.0, p.preisach_grid)
                .with_creep(p.creep_per_decade)
        };
        Self {
            left: plant(63.8),
            right: plant(72.5),
            noise_um: 0.15,
            t_s: 0.0,
            rng: StdRng::seed_from_u64(seed),
        }
    }

    /// Applies voltages, waits `dt_s`, and measures both ends.
    pub fn step(&mut self, v: SideVolts, dt_s: f64) -> (f64, f64) {
        self.left.apply_at(v.left_v, self.t_s);
        self.right.apply_at(v.right_v, self.t_s);
        self.t_s += dt_s;
        let n = Normal::new(0.0, self.noise_um).expect("finite noise");
        (
            self.left.displacement_at(self.t_s) + n.sample(&mut self.rng),
            self.right.displacement_at(self.t_s) + n.sample(&mut self.rng),
        )
    }

    /// Runs a sweep with the same voltage on both sides.
    pub fn sweep(&mut self, volts: &[f64]) -> Vec<SweepRow> {
        volts
            .iter()
            .map(|&v| {
                let (l, r) = self.step(
                    SideVolts {
                        left_v: v,
                        right_v: v,
                    },
                    SWEEP_DT_S,
                );
                SweepRow {
                    t_s: self.t_s,
                    left_v: v,
                    right_v: v,
                    left_um: l,
                    right_um: r,
                }
            })
            .collect()
    }
}

/// Fits a two-sided model to sweeps that start from the wiped state.
pub fn fit_model(rows: &[SweepRow], k: usize) -> PositionerModel {
    let left: Vec<_> = rows.iter().map(|r| (r.t_s, r.left_v, r.left_um)).collect();
    let right: Vec<_> = rows
        .iter()
        .map(|r| (r.t_s, r.right_v, r.right_um))
        .collect();
    let (lm, lr) = fit::fit_side(&left, k);
    let (rm, rr) = fit::fit_side(&right, k);
    PositionerModel::new(
        (lm, lr, fit::fit_baselines(&left)),
        (rm, rr, fit::fit_baselines(&right)),
    )
}

/// Errors of one method on the held-out targets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MethodResult {
    /// Left side.
    pub left: FitReport,
    /// Right side.
    pub right: FitReport,
    /// RMS of the measured tilt (right − left; the targets are level), µm.
    pub tilt_rms_um: f64,
    /// Largest measured |right − left|, µm.
    pub max_tilt_um: f64,
}

/// The benchmark's result for every method.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Comparison {
    /// The hysteresis model, no resets.
    pub hysteresis: MethodResult,
    /// One linear transfer function per side, no resets.
    pub single_tf: MethodResult,
    /// Reset to 0 V before every target, then the rising-branch transfer
    /// function.
    pub reset_rise_tf: MethodResult,
}

fn result(errs: &[(f64, f64)]) -> MethodResult {
    let l: Vec<f64> = errs.iter().map(|e| e.0).collect();
    let r: Vec<f64> = errs.iter().map(|e| e.1).collect();
    MethodResult {
        left: fit::report(&l),
        right: fit::report(&r),
        tilt_rms_um: (errs.iter().map(|e| (e.1 - e.0).powi(2)).sum::<f64>()
            / errs.len().max(1) as f64)
            .sqrt(),
        max_tilt_um: errs.iter().fold(0.0f64, |m, e| m.max((e.1 - e.0).abs())),
    }
}

/// Held-out level targets, uniformly random in 3–60 µm (so with reversals
/// and minor loops of every size).
pub fn random_targets(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n).map(|_| 3.0 + 57.0 * rng.random::<f64>()).collect()
}

/// Identifies a model on one simulated blade and then drives the same
/// blade to every target with each method, reading right after each move
/// (50 ms).
pub fn compare(targets: &[f64], seed: u64) -> (PositionerModel, Comparison) {
    let mut bench = SimBench::new(seed);
    let sweep = bench.sweep(&identification_sequence(seed));
    let model = fit_model(&sweep, fit::DEFAULT_GRID);
    let read_s = 0.05;
    // The three methods run one after the other on the same plant, each
    // starting from a wipe-out.
    let wipe = |b: &mut SimBench| {
        for v in [0.0, 10.0, 0.0] {
            b.step(
                SideVolts {
                    left_v: v,
                    right_v: v,
                },
                0.5,
            );
        }
    };
    let mut m = model.clone();
    wipe(&mut bench);
    m.wipe();
    let mut errs = Vec::with_capacity(targets.len());
    for &t in targets {
        let v = m.plan(t, t).expect("targets within the stroke");
        let (l, r) = bench.step(v, read_s);
        errs.push((l - t, r - t));
    }
    let hysteresis = result(&errs);

    wipe(&mut bench);
    let (bl, br) = (model.baseline_left, model.baseline_right);
    let clamp = |v: f64| v.clamp(0.0, 10.0);
    errs.clear();
    for &t in targets {
        let v = SideVolts {
            left_v: clamp(t / bl.single_um_per_v),
            right_v: clamp(t / br.single_um_per_v),
        };
        let (l, r) = bench.step(v, read_s);
        errs.push((l - t, r - t));
    }
    let single_tf = result(&errs);

    wipe(&mut bench);
    errs.clear();
    for &t in targets {
        bench.step(
            SideVolts {
                left_v: 0.0,
                right_v: 0.0,
            },
            0.2,
        );
        let v = SideVolts {
            left_v: clamp(t / bl.rise_um_per_v),
            right_v: clamp(t / br.rise_um_per_v),
        };
        let (l, r) = bench.step(v, read_s);
        errs.push((l - t, r - t));
    }
    let reset_rise_tf = result(&errs);
    (
        model,
        Comparison {
            hysteresis,
            single_tf,
            reset_rise_tf,
        },
    )
}
