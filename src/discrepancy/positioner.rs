//! The positioner kind: sweeps (`SWEEP.csv`) against the base model — one
//! linear transfer function shared by both sides — and the candidate
//! effects `hysteresis`, `creep` and `side_asymmetry`.
//!
//! Each run is taken to start from the wiped state (0 V after a wipe-out),
//! as `recoater positioner fit` assumes. Observations are the left heights
//! then the right heights of every run.

use super::{Confusion, Effect, Kind, ParamSpec, Problem, Run};
use crate::positioner::files::{FileError, SweepRow, read_sweep};
use crate::positioner::fit::CREEP_TAU_S;
use crate::positioner::model::{PreisachSide, hysterons, tri};

/// Preisach grid of the hysteresis candidate (the grid of
/// `recoater positioner fit`).
pub const GRID: usize = crate::positioner::fit::DEFAULT_GRID;

/// A hold must last this long after a step for the data to separate creep
/// from hysteresis: creep is logarithmic in time with τ = 0.1 s, so 2 s
/// holds span 1.3 decades of it, while hysteresis changes nothing at
/// constant voltage.
pub const MIN_HOLD_S: f64 = 2.0;

/// The hysteresis candidate's column along a voltage history from the
/// wiped state: the mean state of the off-diagonal hysterons of the
/// project's Preisach model (`positioner::model`) with equal weights — 0 at
/// 0 V, 1 at 10 V, higher on a falling branch than on a rising one at the
/// same voltage. Its coefficient is the hysteretic share of the stroke, µm.
pub fn hysteresis_feature(volts: &[f64]) -> Vec<f64> {
    let k = GRID;
    let mut state = vec![0.0; hysterons(k)];
    let off: Vec<usize> = (0..k)
        .flat_map(|i| (0..i).map(move |j| tri(i, j)))
        .collect();
    let mut v_prev = 0.0;
    volts
        .iter()
        .map(|&v| {
            PreisachSide::step_state(k, &mut state, v_prev, v);
            v_prev = v;
            off.iter().map(|&i| state[i]).sum::<f64>() / off.len() as f64
        })
        .collect()
}

/// The creep candidate's column: every voltage step Δvₖ at tₖ keeps
/// creeping as Δvₖ · log10(1 + (t − tₖ)/τ) (the creep law of
/// `positioner::fit`, superposed over all steps). Its coefficient is µm per
/// DAQ volt per decade.
pub fn creep_feature(t_s: &[f64], volts: &[f64]) -> Vec<f64> {
    let mut steps: Vec<(f64, f64)> = Vec::new();
    let mut v_prev = 0.0;
    t_s.iter()
        .zip(volts)
        .map(|(&t, &v)| {
            if v != v_prev {
                steps.push((t, v - v_prev));
                v_prev = v;
            }
            steps
                .iter()
                .map(|&(tk, dv)| dv * (1.0 + (t - tk) / CREEP_TAU_S).log10())
                .sum()
        })
        .collect()
}

/// Whether a side's history holds the voltage constant for at least
/// [`MIN_HOLD_S`] after a change.
pub fn has_hold(rows: &[SweepRow]) -> bool {
    let mut start = None::<(f64, f64)>;
    for r in rows {
        match start {
            Some((t0, v)) if r.left_v == v => {
                if r.t_s - t0 >= MIN_HOLD_S {
                    return true;
                }
            }
            _ => start = Some((r.t_s, r.left_v)),
        }
    }
    false
}

fn region(v: f64, v_prev: f64) -> &'static str {
    if v > v_prev {
        "rising"
    } else if v < v_prev {
        "falling"
    } else {
        "holds"
    }
}

/// Builds the positioner problem.
///
/// # Errors
/// [`FileError`] for a malformed sweep.
pub fn problem(runs: &[Run]) -> Result<Problem, FileError> {
    let mut sweeps = Vec::with_capacity(runs.len());
    for r in runs {
        sweeps.push(read_sweep(&r.path)?);
    }
    let held = super::heldout_runs(runs.len());
    let holds = sweeps
        .iter()
        .enumerate()
        .any(|(i, s)| !held.contains(&i) && has_hold(s));
    let mut y = Vec::new();
    let mut run_of = Vec::new();
    let mut region_of = Vec::new();
    let mut sequences = Vec::new();
    let (mut gain, mut right, mut hyst, mut creep) = (vec![], vec![], vec![], vec![]);
    for (ri, rows) in sweeps.iter().enumerate() {
        let t: Vec<f64> = rows.iter().map(|r| r.t_s).collect();
        for side in [0, 1] {
            let v: Vec<f64> = rows
                .iter()
                .map(|r| if side == 0 { r.left_v } else { r.right_v })
                .collect();
            let start = y.len();
            let mut v_prev = 0.0;
            for (k, r) in rows.iter().enumerate() {
                y.push(if side == 0 { r.left_um } else { r.right_um });
                run_of.push(ri);
                let name = if side == 0 { "left" } else { "right" };
                region_of.push(format!("{name} side, {}", region(v[k], v_prev)));
                v_prev = v[k];
                gain.push(v[k]);
                right.push(if side == 1 { v[k] } else { 0.0 });
            }
            hyst.extend(hysteresis_feature(&v));
            creep.extend(creep_feature(&t, &v));
            sequences.push((start..y.len()).collect());
        }
    }
    let plot_x = gain.clone();
    Ok(Problem {
        kind: Kind::Positioner,
        metric: "rms_um",
        unit: "µm",
        runs: runs.iter().map(|r| r.name.clone()).collect(),
        y,
        run_of,
        region_of,
        sequences,
        base: Effect {
            name: "base",
            signature: "one linear transfer function shared by both sides",
            params: vec![ParamSpec {
                name: "gain_um_per_v",
                range: (0.0, 20.0),
            }],
            columns: vec![gain],
        },
        candidates: vec![
            Effect {
                name: "hysteresis",
                signature: "up-minus-down residual at equal voltage: falling branches above rising ones",
                // At most the whole stroke (≈ 70 µm; 150 µm allows for a
                // longer lever).
                params: vec![ParamSpec {
                    name: "preisach_um",
                    range: (0.0, 150.0),
                }],
                columns: vec![hyst],
            },
            Effect {
                name: "creep",
                signature: "residual growing with log time after a step, visible in holds",
                // Piezo stacks creep 1–2 % per decade; 20 % of a 7 µm/V
                // gain per decade is far beyond any stack.
                params: vec![ParamSpec {
                    name: "creep_um_per_v_decade",
                    range: (0.0, 1.5),
                }],
                columns: vec![creep],
            },
            Effect {
                name: "side_asymmetry",
                signature: "residual proportional to voltage with opposite signs on the two sides",
                // The thesis's sides differ by 14 %; half the gain is the
                // most a lever could differ and still be one design.
                params: vec![ParamSpec {
                    name: "right_minus_left_um_per_v",
                    range: (-5.0, 5.0),
                }],
                columns: vec![right],
            },
        ],
        confusions: vec![Confusion {
            a: "hysteresis",
            b: "creep",
            discriminated: holds,
            measurement: "holds at constant voltage of at least 2 s after rising and after falling steps (creep keeps drifting during a hold, hysteresis does not)",
        }],
        plot_x,
        plot_labels: ("DAQ voltage, V", "blade height, µm"),
        noise_sigma: None,
        replicates: Vec::new(),
        display: None,
        physical_params: Vec::new(),
        conditional: Vec::new(),
        assumptions: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hysteresis_feature_is_higher_falling_than_rising() {
        let mut v: Vec<f64> = (0..=200).map(|i| f64::from(i) * 0.05).collect();
        v.extend((0..200).rev().map(|i| f64::from(i) * 0.05));
        let h = hysteresis_feature(&v);
        assert!(h[0].abs() < 1e-12 && (h[200] - 1.0).abs() < 1e-12);
        // 5 V rising is index 100, falling index 300.
        assert!(h[300] - h[100] > 0.2, "{} vs {}", h[300], h[100]);
    }

    #[test]
    fn creep_feature_grows_by_one_decade_per_decade() {
        let t = [0.0, 0.9, 9.9];
        let v = [1.0, 1.0, 1.0];
        let c = creep_feature(&t, &v);
        assert!((c[1] - 1.0).abs() < 1e-12 && (c[2] - 2.0).abs() < 1e-12);
    }
}
