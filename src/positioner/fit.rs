//! Identification of the hysteresis model and the thesis baselines from
//! measured sweeps: non-negative least squares on the hysteron states that
//! the model itself computes along the voltage history.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::model::{PreisachSide, hysterons};

/// One side's samples in time order: (t_s, daq_v, height_um).
pub type SideSamples = [(f64, f64, f64)];

/// How well a model reproduces the data it was fitted to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Samples used.
    pub samples: usize,
    /// Root-mean-square error, µm.
    pub rms_um: f64,
    /// Largest absolute error, µm.
    pub max_um: f64,
}

/// The thesis baselines of one side.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Baselines {
    /// One transfer function through the origin over all samples, µm/V (DAQ).
    pub single_um_per_v: f64,
    /// Transfer function of the rising branch, µm/V (DAQ), used after a
    /// reset to 0 V.
    pub rise_um_per_v: f64,
}

/// Grid cells per axis used by [`fit_side`] unless told otherwise.
pub const DEFAULT_GRID: usize = 16;

/// Creep time constant of the logarithmic creep term, s.
pub const CREEP_TAU_S: f64 = 0.1;

/// Non-negative least squares on the normal equations `G x = h` by cyclic
/// coordinate descent (G symmetric positive definite).
fn nnls(g: &DMatrix<f64>, h: &DVector<f64>) -> DVector<f64> {
    let n = h.len();
    let mut x = DVector::<f64>::zeros(n);
    // grad = G x − h
    let mut grad: DVector<f64> = -h.clone();
    for _sweep in 0..5000 {
        let mut max_step = 0.0f64;
        for j in 0..n {
            let gjj = g[(j, j)];
            if gjj <= 0.0 {
                continue;
            }
            let new = (x[j] - grad[j] / gjj).max(0.0);
            let d = new - x[j];
            if d != 0.0 {
                x[j] = new;
                for i in 0..n {
                    grad[i] += g[(i, j)] * d;
                }
                max_step = max_step.max(d.abs() * gjj.sqrt());
            }
        }
        if max_step < 1e-9 {
            break;
        }
    }
    x
}

/// Fits one side's hysteresis model on a `k`-cell grid to samples that
/// start from the wiped state (0 V, every hysteron off). The returned model
/// carries the memory state at the end of the samples.
pub fn fit_side(samples: &SideSamples, k: usize) -> (PreisachSide, FitReport) {
    let n = hysterons(k) + 1;
    let mut g = DMatrix::<f64>::zeros(n, n);
    let mut h = DVector::<f64>::zeros(n);
    let mut state = vec![0.0; hysterons(k)];
    let mut v_prev = 0.0;
    let mut row = vec![0.0; n];
    for &(_, v, y) in samples {
        PreisachSide::step_state(k, &mut state, v_prev, v);
        v_prev = v;
        row[0] = v;
        row[1..].copy_from_slice(&state);
        // Only the non-zero features contribute to the outer product.
        let nz: Vec<usize> = (0..n).filter(|&i| row[i] != 0.0).collect();
        for &i in &nz {
            h[i] += row[i] * y;
            for &j in &nz {
                g[(i, j)] += row[i] * row[j];
            }
        }
    }
    // A light ridge keeps hysterons the data never moved at zero weight
    // and the system well conditioned.
    let ridge = 1e-6 * (g.trace() / n as f64).max(1e-12);
    for i in 0..n {
        g[(i, i)] += ridge;
    }
    let x = nnls(&g, &h);
    let mut model = PreisachSide::new(k, x[0], x.as_slice()[1..].to_vec());
    // Replay the history to leave the model in its final state, collecting
    // residuals and the creep feature on the way.
    let mut resid = Vec::with_capacity(samples.len());
    let mut creep_feat = Vec::with_capacity(samples.len());
    let (mut t_step, mut dy_step, mut y_prev) = (samples.first().map_or(0.0, |s| s.0), 0.0, 0.0);
    let mut v_last = f64::NAN;
    for &(t, v, y) in samples {
        let yh = model.apply(v);
        if v != v_last {
            t_step = t;
            dy_step = yh - y_prev;
            v_last = v;
        }
        y_prev = yh;
        resid.push(y - yh);
        creep_feat.push(dy_step * (1.0 + (t - t_step).max(0.0) / CREEP_TAU_S).log10());
    }
    let cc: f64 = creep_feat.iter().map(|c| c * c).sum();
    if cc > 0.0 {
        let rc: f64 = resid.iter().zip(&creep_feat).map(|(r, c)| r * c).sum();
        model.creep_per_decade = (rc / cc).max(0.0);
    }
    let errs: Vec<f64> = resid
        .iter()
        .zip(&creep_feat)
        .map(|(r, c)| r - model.creep_per_decade * c)
        .collect();
    (model, report(&errs))
}

/// RMS and max of errors.
pub fn report(errs: &[f64]) -> FitReport {
    let n = errs.len().max(1) as f64;
    FitReport {
        samples: errs.len(),
        rms_um: (errs.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
        max_um: errs.iter().fold(0.0f64, |m, e| m.max(e.abs())),
    }
}

/// Fits the thesis baselines of one side.
pub fn fit_baselines(samples: &SideSamples) -> Baselines {
    let through_origin = |pairs: &mut dyn Iterator<Item = (f64, f64)>| {
        let (mut vy, mut vv) = (0.0, 0.0);
        for (v, y) in pairs {
            vy += v * y;
            vv += v * v;
        }
        if vv > 0.0 { vy / vv } else { 0.0 }
    };
    let single = through_origin(&mut samples.iter().map(|s| (s.1, s.2)));
    let rise = through_origin(
        &mut samples
            .windows(2)
            .filter(|w| w[1].1 > w[0].1)
            .map(|w| (w[1].1, w[1].2)),
    );
    Baselines {
        single_um_per_v: single,
        rise_um_per_v: if rise > 0.0 { rise } else { single },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model recovers itself: data generated by a known model on the
    /// same grid is fitted to within rounding.
    #[test]
    fn a_model_is_recovered_from_its_own_output() {
        let k = 8;
        let weights: Vec<f64> = (0..hysterons(k))
            .map(|i| 0.1 + 0.05 * (i % 5) as f64)
            .collect();
        let mut truth = PreisachSide::new(k, 5.0, weights);
        let mut samples = Vec::new();
        let mut t = 0.0;
        for &(a, b) in &[
            (0.0, 10.0),
            (10.0, 2.0),
            (2.0, 8.0),
            (8.0, 4.0),
            (4.0, 9.0),
            (9.0, 0.0),
        ] {
            for s in 0..=100 {
                let v = a + (b - a) * s as f64 / 100.0;
                t += 0.01;
                samples.push((t, v, truth.apply(v)));
            }
        }
        let (m, rep) = fit_side(&samples, k);
        assert!(rep.rms_um < 1e-3, "{rep:?}");
        // The reversible slope and the diagonal hysterons are
        // interchangeable, so compare behaviour, not parameters: a path
        // not in the data is predicted alike.
        let mut m = m;
        assert_eq!(m.input_v, 0.0);
        for v in [7.0, 3.0, 5.5, 1.0, 9.5, 6.0] {
            let (a, b) = (m.apply(v), truth.apply(v));
            assert!((a - b).abs() < 0.01, "at {v} V: {a} vs {b}");
        }
    }

    #[test]
    fn baselines_of_a_linear_plant_are_its_slope() {
        let samples: Vec<_> = (0..=100)
            .map(|i| {
                let v = f64::from(i) / 10.0;
                (f64::from(i), v, 6.5 * v)
            })
            .collect();
        let b = fit_baselines(&samples);
        assert!((b.single_um_per_v - 6.5).abs() < 1e-12);
        assert!((b.rise_um_per_v - 6.5).abs() < 1e-12);
    }
}
