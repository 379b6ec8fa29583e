//! Force calibration of the four strain bridges.
//!
//! Each flexure's bridges respond to a load according to where along the
//! blade it sits (p = −1 over the left flexure … +1 over the right), to
//! first order linearly in p (thesis Tables 4.3 and 4.4). So every bridge
//! signal is linear in Fz, Fx, Fz·p and Fx·p:
//!
//! ```text
//! u = A · [Fz, Fx, Fz·p, Fx·p]ᵀ        (A: 4 × 4, µV/N)
//! ```
//!
//! and with calibration weights at three or more positions a second-order
//! term in p is fitted as well (columns Fz·p², Fx·p²): the tables are not
//! quite linear in p (left shear bridge 31.1, 10.2, −6.4 µV/N), and the
//! curvature is what limits a 4 × 4 model. Cross-talk (a normal load seen
//! by a shear bridge) is just more non-zero entries of A. Calibration fits
//! A by least squares from loads of known weight at known positions.
//! Measuring finds the p at which the four signals are best explained by
//! some (Fz, Fx) — for fixed p that is a 4 × 2 linear least-squares
//! problem — by a scan over p refined by golden-section search. Pure code;
//! [`eval`] measures the accuracy on the simulated bridges.

pub mod eval;
pub mod files;

use nalgebra::{DMatrix, DVector, Matrix4};
use serde::{Deserialize, Serialize};

/// Standard gravity, m/s².
pub const G: f64 = 9.80665;

/// One calibration reading: a known load and the four zeroed bridge
/// signals (normal left, normal right, shear left, shear right), µV.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalPoint {
    /// Normal load along the calibration direction, N.
    pub fz_n: f64,
    /// Shear load along the calibration direction, N.
    pub fx_n: f64,
    /// Load position, −1 … +1.
    pub position: f64,
    /// Bridge signals, µV.
    pub uv: [f64; 4],
}

/// Per-flexure and combined transfer functions at one position, the
/// quantities of thesis Tables 4.3/4.4, µV/N.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThesisTf {
    /// `normal` or `shear`.
    pub axis: String,
    /// Load position.
    pub position: f64,
    /// Left-flexure bridge.
    pub left_uv_per_n: f64,
    /// Right-flexure bridge.
    pub right_uv_per_n: f64,
    /// Sum of both.
    pub combined_uv_per_n: f64,
}

/// Fit statistics of one bridge's row of A.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RowStats {
    /// Coefficients (Fz, Fx, Fz·p, Fx·p[, Fz·p², Fx·p²]), µV/N.
    pub coeffs: Vec<f64>,
    /// Their standard errors, µV/N.
    pub std_errors: Vec<f64>,
    /// Coefficient of determination.
    pub r2: f64,
    /// Residual RMS, µV.
    pub rms_uv: f64,
    /// Largest residual, µV.
    pub max_uv: f64,
    /// Residual RMS as % of the bridge's full-scale signal in the data.
    pub rms_pct_fs: f64,
}

/// A fitted calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Content identifier of the matrix.
    pub id: String,
    /// When it was fitted (RFC 3339).
    pub created_at: String,
    /// The files it came from.
    pub sources: Vec<String>,
    /// A, row-major, bridges × (Fz, Fx, Fz·p, Fx·p[, Fz·p², Fx·p²]).
    pub matrix: Vec<Vec<f64>>,
    /// Statistics per bridge.
    pub rows: Vec<RowStats>,
    /// Condition number of the first-order 4 × 4 part of A.
    pub condition: f64,
    /// Leave-one-position-out validation: RMS force error, N, and RMS
    /// position error, for each position left out.
    pub loo: Vec<LooResult>,
    /// The thesis quantities from the same data.
    pub thesis: Vec<ThesisTf>,
    /// Loads below this are not placed (position left empty), N.
    pub min_placed_n: f64,
}

/// One leave-one-position-out validation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LooResult {
    /// The position left out of the fit.
    pub position: f64,
    /// RMS error of Fx and Fz there, N.
    pub force_rms_n: f64,
    /// RMS position error there (loads above `min_placed_n`).
    pub position_rms: f64,
}

/// Why a calibration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalError {
    /// Too few readings or positions.
    #[error("calibration data is insufficient: {0}")]
    Insufficient(String),
    /// The data does not determine A.
    #[error("calibration is singular or badly conditioned (condition number {0:.3e}): {1}")]
    Singular(f64, String),
}

/// Recovered load.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Load {
    /// Shear force, N (calibration direction).
    pub fx_n: f64,
    /// Normal force, N (calibration direction).
    pub fz_n: f64,
    /// Load position, if the load is large enough to place.
    pub position: Option<f64>,
}

/// Bridges × terms, µV/N.
type Matrix = Vec<Vec<f64>>;

fn features(p: &CalPoint, terms: usize) -> Vec<f64> {
    let q = p.position;
    let all = [
        p.fz_n,
        p.fx_n,
        p.fz_n * q,
        p.fx_n * q,
        p.fz_n * q * q,
        p.fx_n * q * q,
    ];
    all[..terms].to_vec()
}

/// Least squares of one bridge: coefficients, their standard errors, and
/// residuals.
fn fit_rows(points: &[CalPoint], terms: usize) -> Result<(Matrix, Vec<RowStats>, f64), CalError> {
    let n = points.len();
    if n < 2 * terms {
        return Err(CalError::Insufficient(format!(
            "{n} loaded readings; at least {} needed",
            2 * terms
        )));
    }
    let feats: Vec<Vec<f64>> = points.iter().map(|p| features(p, terms)).collect();
    let x = DMatrix::from_fn(n, terms, |i, j| feats[i][j]);
    let svd = x.clone().svd(true, true);
    let sv = &svd.singular_values;
    let smax = sv.max();
    let smin = sv.min();
    let design_cond = if smin > 0.0 {
        smax / smin
    } else {
        f64::INFINITY
    };
    if design_cond > 1e6 {
        return Err(CalError::Singular(
            design_cond,
            "the loads do not separate Fz, Fx and their position moments: use both axes at ≥ 2 positions (3 to validate)".into(),
        ));
    }
    let xtx_inv = (x.transpose() * &x).try_inverse().ok_or_else(|| {
        CalError::Singular(f64::INFINITY, "normal equations not invertible".into())
    })?;
    let mut a: Matrix = vec![vec![0.0; terms]; 4];
    let mut stats = Vec::with_capacity(4);
    for (k, a_row) in a.iter_mut().enumerate() {
        let y = DVector::from_fn(n, |i, _| points[i].uv[k]);
        let beta = svd
            .solve(&y, 1e-12)
            .map_err(|e| CalError::Singular(design_cond, e.to_string()))?;
        let resid = &y - &x * &beta;
        let sse: f64 = resid.iter().map(|r| r * r).sum();
        let dof = (n as f64 - terms as f64).max(1.0);
        let sigma2 = sse / dof;
        let mean = y.mean();
        let sst: f64 = y.iter().map(|v| (v - mean).powi(2)).sum();
        let fs = y.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-12);
        let rms = (sse / n as f64).sqrt();
        let mut coeffs = vec![0.0; terms];
        let mut se = vec![0.0; terms];
        for j in 0..terms {
            coeffs[j] = beta[j];
            se[j] = (sigma2 * xtx_inv[(j, j)]).max(0.0).sqrt();
            a_row[j] = beta[j];
        }
        stats.push(RowStats {
            coeffs,
            std_errors: se,
            r2: if sst > 0.0 { 1.0 - sse / sst } else { 1.0 },
            rms_uv: rms,
            max_uv: resid.iter().fold(0.0f64, |m, r| m.max(r.abs())),
            rms_pct_fs: 100.0 * rms / fs,
        });
    }
    let cond = condition(&Matrix4::from_fn(|i, j| a[i][j]));
    if !cond.is_finite() || cond > 1e4 {
        return Err(CalError::Singular(
            cond,
            "the bridge matrix cannot be inverted reliably".into(),
        ));
    }
    Ok((a, stats, cond))
}

fn condition(a: &Matrix4<f64>) -> f64 {
    let sv = a.svd(false, false).singular_values;
    let (mx, mn) = (sv.max(), sv.min());
    if mn > 0.0 { mx / mn } else { f64::INFINITY }
}

/// Sensitivities of the four bridges to (Fz, Fx) at one load position,
/// µV/N.
type Columns = [[f64; 2]; 4];

/// The columns of A(p) for Fz and Fx.
fn matrix_columns(a: &[Vec<f64>], p: f64) -> Columns {
    let terms = a[0].len();
    let mut b = [[0.0; 2]; 4];
    for (k, row) in a.iter().enumerate() {
        b[k][0] = row[0] + row[2] * p + if terms > 4 { row[4] * p * p } else { 0.0 };
        b[k][1] = row[1] + row[3] * p + if terms > 4 { row[5] * p * p } else { 0.0 };
    }
    b
}

/// Best (Fz, Fx) for fixed sensitivities and the squared residual.
fn solve_at(b: &Columns, uv: &[f64; 4]) -> (f64, f64, f64) {
    let (mut g00, mut g01, mut g11, mut h0, mut h1) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for k in 0..4 {
        g00 += b[k][0] * b[k][0];
        g01 += b[k][0] * b[k][1];
        g11 += b[k][1] * b[k][1];
        h0 += b[k][0] * uv[k];
        h1 += b[k][1] * uv[k];
    }
    let det = g00 * g11 - g01 * g01;
    if det.abs() < 1e-300 {
        return (0.0, 0.0, f64::INFINITY);
    }
    let fz = (g11 * h0 - g01 * h1) / det;
    let fx = (g00 * h1 - g01 * h0) / det;
    let r: f64 = (0..4)
        .map(|k| (uv[k] - b[k][0] * fz - b[k][1] * fx).powi(2))
        .sum();
    (fz, fx, r)
}

/// The load whose position and forces explain `uv` best under the
/// sensitivities `columns(p)`.
fn invert_with(columns: impl Fn(f64) -> Columns, uv: [f64; 4], min_placed_n: f64) -> Load {
    let cost = |p: f64| solve_at(&columns(p), &uv).2;
    let (lo, hi, steps) = (-1.2f64, 1.2f64, 48);
    let mut best = lo;
    for i in 0..=steps {
        let p = lo + (hi - lo) * f64::from(i) / f64::from(steps);
        if cost(p) < cost(best) {
            best = p;
        }
    }
    let h = (hi - lo) / f64::from(steps);
    let (mut x0, mut x1) = ((best - h).max(lo), (best + h).min(hi));
    let gr = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..40 {
        let c = x1 - gr * (x1 - x0);
        let d = x0 + gr * (x1 - x0);
        if cost(c) < cost(d) {
            x1 = d;
        } else {
            x0 = c;
        }
    }
    let p = 0.5 * (x0 + x1);
    let (fz, fx, _) = solve_at(&columns(p), &uv);
    let big = (fz * fz + fx * fx).sqrt() >= min_placed_n;
    if big {
        Load {
            fx_n: fx,
            fz_n: fz,
            position: Some(p),
        }
    } else {
        // Too small to place: the forces at the blade centre.
        let (fz, fx, _) = solve_at(&columns(0.0), &uv);
        Load {
            fx_n: fx,
            fz_n: fz,
            position: None,
        }
    }
}

fn invert(a: &[Vec<f64>], uv: [f64; 4], min_placed_n: f64) -> Load {
    invert_with(|p| matrix_columns(a, p), uv, min_placed_n)
}

fn distinct_positions(points: &[CalPoint]) -> Vec<f64> {
    let mut ps: Vec<f64> = points
        .iter()
        .map(|p| (p.position * 1e6).round() / 1e6)
        .collect();
    ps.sort_by(f64::total_cmp);
    ps.dedup();
    ps
}

/// The thesis quantities: for each axis and position, the slope (through
/// the origin) of each flexure's bridge and of their sum against the load.
pub fn thesis_tfs(points: &[CalPoint]) -> Vec<ThesisTf> {
    let mut out = Vec::new();
    for (axis, bridges) in [("normal", (0, 1)), ("shear", (2, 3))] {
        for p in distinct_positions(points) {
            let sel: Vec<&CalPoint> = points
                .iter()
                .filter(|c| (c.position - p).abs() < 1e-6)
                .filter(|c| {
                    if axis == "normal" {
                        c.fz_n != 0.0 && c.fx_n == 0.0
                    } else {
                        c.fx_n != 0.0 && c.fz_n == 0.0
                    }
                })
                .collect();
            if sel.is_empty() {
                continue;
            }
            let f = |c: &CalPoint| if axis == "normal" { c.fz_n } else { c.fx_n };
            let slope = |k: usize| {
                let (fy, ff): (f64, f64) = sel.iter().fold((0.0, 0.0), |(a, b), c| {
                    (a + f(c) * c.uv[k], b + f(c) * f(c))
                });
                fy / ff
            };
            let (l, r) = (slope(bridges.0), slope(bridges.1));
            out.push(ThesisTf {
                axis: axis.to_string(),
                position: p,
                left_uv_per_n: l,
                right_uv_per_n: r,
                combined_uv_per_n: l + r,
            });
        }
    }
    out
}

impl Calibration {
    /// Fits a calibration to loaded readings (unloaded ones are ignored).
    ///
    /// # Errors
    /// [`CalError`] for too little, singular or badly conditioned data.
    pub fn fit(points: &[CalPoint], sources: Vec<String>) -> Result<Self, CalError> {
        let loaded: Vec<CalPoint> = points
            .iter()
            .copied()
            .filter(|p| p.fz_n != 0.0 || p.fx_n != 0.0)
            .collect();
        let positions = distinct_positions(&loaded);
        if positions.len() < 2 {
            return Err(CalError::Singular(
                f64::INFINITY,
                format!(
                    "all weights at {} position(s); the position moments need at least two (three to validate)",
                    positions.len()
                ),
            ));
        }
        let terms = if positions.len() >= 3 { 6 } else { 4 };
        let (a, rows, condition) = fit_rows(&loaded, terms)?;
        let full_scale = loaded
            .iter()
            .map(|p| p.fz_n.abs().max(p.fx_n.abs()))
            .fold(0.0f64, f64::max);
        let min_placed_n = (0.02 * full_scale).max(0.01);
        let mut loo = Vec::new();
        if positions.len() >= 3 {
            for &p in &positions {
                let (train, test): (Vec<CalPoint>, Vec<CalPoint>) =
                    loaded.iter().partition(|c| (c.position - p).abs() > 1e-6);
                // Two positions left: first order only.
                let Ok((a_t, _, _)) = fit_rows(&train, 4) else {
                    continue;
                };
                let (mut fe, mut pe, mut np) = (0.0, 0.0, 0usize);
                for c in &test {
                    let l = invert(&a_t, c.uv, min_placed_n);
                    fe += (l.fx_n - c.fx_n).powi(2) + (l.fz_n - c.fz_n).powi(2);
                    if let Some(lp) = l.position {
                        pe += (lp - c.position).powi(2);
                        np += 1;
                    }
                }
                loo.push(LooResult {
                    position: p,
                    force_rms_n: (fe / (2 * test.len().max(1)) as f64).sqrt(),
                    position_rms: (pe / np.max(1) as f64).sqrt(),
                });
            }
        }
        let matrix = a;
        let id = {
            use std::hash::{Hash, Hasher};
            let mut h = std::collections::hash_map::DefaultHasher::new();
            for v in matrix.iter().flatten() {
                v.to_bits().hash(&mut h);
            }
            format!("cal-{:016x}", h.finish())
        };
        Ok(Self {
            id,
            created_at: crate::runs::now_rfc3339(),
            sources,
            matrix,
            rows,
            condition,
            loo,
            thesis: thesis_tfs(&loaded),
            min_placed_n,
        })
    }

    /// Recovers the load from four zeroed bridge signals, µV.
    pub fn apply(&self, uv: [f64; 4]) -> Load {
        invert(&self.matrix, uv, self.min_placed_n)
    }
}

/// How the daemon turns tared bridge signals into forces.
#[derive(Debug, Clone)]
pub enum ForceModel {
    /// The thesis's combined transfer functions (µV/N: normal per N of
    /// downward load, shear per N of shear load).
    Combined {
        /// Sum of the normal bridges.
        normal_uv_per_n: f64,
        /// Sum of the shear bridges.
        shear_uv_per_n: f64,
    },
    /// A fitted calibration.
    Matrix(Box<Calibration>),
}

/// The configured calibration file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    /// It cannot be read.
    #[error("calibration file {}: {source}", path.display())]
    Read {
        /// The file.
        path: std::path::PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// It is not a calibration.
    #[error("calibration file {}: {source}", path.display())]
    Parse {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong with it.
        source: serde_json::Error,
    },
}

impl ForceModel {
    /// The configured model: the calibration file if one is named, else the
    /// combined transfer functions.
    ///
    /// # Errors
    /// [`CalibrationFileError`] naming the file if it cannot be read or
    /// parsed.
    pub fn from_config(c: &crate::config::CalibrationConfig) -> Result<Self, CalibrationFileError> {
        match &c.file {
            None => Ok(ForceModel::Combined {
                normal_uv_per_n: c.normal_uv_per_n,
                shear_uv_per_n: c.shear_uv_per_n,
            }),
            Some(f) => {
                let text =
                    std::fs::read_to_string(f).map_err(|source| CalibrationFileError::Read {
                        path: f.clone(),
                        source,
                    })?;
                let cal: Calibration =
                    serde_json::from_str(&text).map_err(|source| CalibrationFileError::Parse {
                        path: f.clone(),
                        source,
                    })?;
                Ok(ForceModel::Matrix(Box::new(cal)))
            }
        }
    }

    /// The id recorded with every run.
    pub fn id(&self) -> String {
        match self {
            ForceModel::Combined {
                normal_uv_per_n,
                shear_uv_per_n,
            } => format!("combined({normal_uv_per_n},{shear_uv_per_n})"),
            ForceModel::Matrix(c) => c.id.clone(),
        }
    }

    /// (Fx against the travel, Fz pushing the blade up, N; load position)
    /// from tared signals. The combined transfer functions cannot place a
    /// load: their position is always `None`.
    pub fn load(&self, uv: &[f64; 4]) -> (f64, f64, Option<f64>) {
        match self {
            ForceModel::Combined { .. } => {
                let (fx, fz) = self.forces(uv);
                (fx, fz, None)
            }
            ForceModel::Matrix(c) => {
                let l = c.apply(*uv);
                (l.fx_n, -l.fz_n, l.position)
            }
        }
    }

    /// (Fx against the travel, Fz pushing the blade up), N, from tared
    /// signals.
    pub fn forces(&self, uv: &[f64; 4]) -> (f64, f64) {
        match self {
            ForceModel::Combined {
                normal_uv_per_n,
                shear_uv_per_n,
            } => (
                (uv[2] + uv[3]) / shear_uv_per_n,
                -(uv[0] + uv[1]) / normal_uv_per_n,
            ),
            ForceModel::Matrix(c) => {
                // Calibration loads press down; the trace reports the push up.
                let l = c.apply(*uv);
                (l.fx_n, -l.fz_n)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim_hal::flexure::FlexureResponse;

    /// Calibration readings like the thesis procedure: normal weights 1–50 g
    /// and shear weights 50–150 g at the left flexure, the centre and the
    /// right flexure, through the flexure responses of Tables 4.3/4.4.
    fn thesis_data(positions: &[f64]) -> Vec<CalPoint> {
        let r = FlexureResponse::default();
        let mut out = Vec::new();
        for &p in positions {
            for g in [1.0, 2.0, 5.0, 10.0, 20.0, 50.0] {
                let f = g * 1e-3 * G;
                // The sim's convention is fz positive up: a weight is −f.
                out.push(CalPoint {
                    fz_n: f,
                    fx_n: 0.0,
                    position: p,
                    uv: r.bridges_uv(0.0, -f, p),
                });
            }
            for g in [50.0, 70.0, 90.0, 110.0, 130.0, 150.0] {
                let f = g * 1e-3 * G;
                out.push(CalPoint {
                    fz_n: 0.0,
                    fx_n: f,
                    position: p,
                    uv: r.bridges_uv(f, 0.0, p),
                });
            }
        }
        out
    }

    #[test]
    fn the_thesis_combined_transfer_functions_are_reproduced() {
        // Tables 4.3/4.4: combined normal −32.8/−32.5/−32.9 µV/N and shear
        // 20.4/19.5/22.7 µV/N at left/mid/right; within 1 %.
        let cal = Calibration::fit(&thesis_data(&[-1.0, 0.0, 1.0]), vec![]).unwrap();
        let want = [
            ("normal", -1.0, -32.8),
            ("normal", 0.0, -32.5),
            ("normal", 1.0, -32.9),
            ("shear", -1.0, 20.4),
            ("shear", 0.0, 19.5),
            ("shear", 1.0, 22.7),
        ];
        for (axis, p, v) in want {
            let t = cal
                .thesis
                .iter()
                .find(|t| t.axis == axis && t.position == p)
                .unwrap();
            assert!(
                (t.combined_uv_per_n - v).abs() <= 0.01 * v.abs(),
                "{t:?} vs {v}"
            );
        }
    }

    #[test]
    fn the_matrix_recovers_combined_loads_at_unseen_positions() {
        let cal = Calibration::fit(&thesis_data(&[-1.0, 0.0, 1.0]), vec![]).unwrap();
        let r = FlexureResponse::default();
        // The simulated sensitivities are quadratic in position and the
        // cross-talk a fixed share of them, which is exactly the 4 × 6
        // model: without noise the loads and positions come back to
        // rounding and the golden-section search's resolution, between the
        // calibration points as well as at them. The thesis's combined
        // transfer function cannot tell the two loads apart at all when
        // both act.
        for (fx, fz, p) in [
            (0.8, 0.5, 0.5),
            (0.3, 1.2, -0.4),
            (-0.6, 0.9, 0.85),
            (1.5, 0.0, 0.25),
            (0.0, 1.0, -0.75),
        ] {
            let l = cal.apply(r.bridges_uv(fx, -fz, p));
            assert!(
                (l.fx_n - fx).abs() < 1e-8 && (l.fz_n - fz).abs() < 1e-8,
                "{l:?}"
            );
            assert!((l.position.unwrap() - p).abs() < 1e-8, "{l:?}");
        }
        assert_eq!(cal.loo.len(), 3);
    }

    #[test]
    fn weights_at_one_position_are_refused() {
        let e = Calibration::fit(&thesis_data(&[0.0]), vec![]).unwrap_err();
        assert!(matches!(e, CalError::Singular(..)), "{e}");
        assert!(
            e.to_string().contains("one position") || e.to_string().contains("1 position"),
            "{e}"
        );
    }
}
