//! Fitting the DEM's non-linear response: a candidate alone by a profile
//! over its grid (interpolated in the logarithm of the parameter), both
//! together over the joint grid, each with the interval where χ² rises by
//! 1 as its uncertainty.

use super::grid::{JOINT_GAMMA, JOINT_ROLLING};

/// Linear interpolation of `ys` over `xs` (ascending) at `x`, in ln x for
/// positive abscissae (the grids are geometric).
pub(super) fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let t = |v: f64| v.max(1e-9).ln();
    let k = xs.partition_point(|&v| v < x).clamp(1, xs.len() - 1);
    let (x0, x1) = (t(xs[k - 1]), t(xs[k]));
    let w = ((t(x) - x0) / (x1 - x0)).clamp(0.0, 1.0);
    ys[k - 1] + w * (ys[k] - ys[k - 1])
}

/// A candidate fitted alone by its profile.
#[derive(Debug, Clone, Copy)]
pub struct Profile {
    /// Best value of the parameter.
    pub value: f64,
    /// Half the width of its Δχ² = 1 interval.
    pub stderr: f64,
    /// Whether the best value is at an end of the grid: the data want a
    /// value the DEM was not run at, so the fit is not trusted.
    pub at_edge: bool,
}

/// Fits `y ≈ response(x)` (weighted rows in `rows`) over the grid `xs`
/// (with 0 in front: the base) on a fine geometric grid between the grid's
/// ends.
pub(super) fn profile(xs: &[f64], resp: &[Vec<f64>], y: &[f64], rows: &[usize]) -> Profile {
    let chi2 = |x: f64| -> f64 {
        rows.iter()
            .map(|&i| {
                let r = y[i] - interp(xs, &resp[i], x);
                r * r
            })
            .sum()
    };
    let (lo, hi) = (xs[1], xs[xs.len() - 1]);
    let n = 400;
    let grid: Vec<f64> = (0..=n)
        .map(|k| lo * (hi / lo).powf(k as f64 / n as f64))
        .collect();
    // A grid value where the DEM gave no measure is never the best.
    let vals: Vec<f64> = grid
        .iter()
        .map(|&x| chi2(x))
        .map(|v| if v.is_nan() { f64::INFINITY } else { v })
        .collect();
    let (kbest, &best) = vals
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .expect("grid");
    let inside: Vec<f64> = grid
        .iter()
        .zip(&vals)
        .filter(|(_, v)| **v <= best + 1.0)
        .map(|(x, _)| *x)
        .collect();
    let (a, b) = (inside[0], inside[inside.len() - 1]);
    // Widened by the residual scale when the best fit leaves more than the
    // noise (reduced χ² above 1).
    let dof = rows.len().saturating_sub(1).max(1) as f64;
    let widen = (best / dof).max(1.0).sqrt();
    Profile {
        value: grid[kbest],
        stderr: (0.5 * (b - a) * widen).max(1e-6 * grid[kbest]),
        at_edge: kbest == 0 || kbest == n,
    }
}

/// Bilinear interpolation of a joint-grid table (γ major, μ_r minor) in
/// (ln γ, ln μ_r), clamped to the grid.
pub(super) fn interp2(table: &[f64], gamma: f64, rolling: f64) -> f64 {
    let locate = |xs: &[f64], x: f64| {
        let k = xs.partition_point(|&v| v < x).clamp(1, xs.len() - 1);
        let w = ((x.ln() - xs[k - 1].ln()) / (xs[k].ln() - xs[k - 1].ln())).clamp(0.0, 1.0);
        (k, w)
    };
    let (a, wa) = locate(&JOINT_GAMMA, gamma);
    let (b, wb) = locate(&JOINT_ROLLING, rolling);
    let at = |i: usize, j: usize| table[i * JOINT_ROLLING.len() + j];
    (1.0 - wa) * ((1.0 - wb) * at(a - 1, b - 1) + wb * at(a - 1, b))
        + wa * ((1.0 - wb) * at(a, b - 1) + wb * at(a, b))
}

/// Both candidates fitted together over the joint grid.
#[derive(Debug, Clone, Copy)]
pub(super) struct JointProfile {
    pub(super) gamma: f64,
    pub(super) rolling: f64,
    /// Half widths of the Δχ² = 1 region along each axis.
    pub(super) stderr: (f64, f64),
    pub(super) at_edge: bool,
}

/// Fits `y ≈ joint response(γ, μ_r)` on `rows` over a fine geometric grid
/// inside the joint grid's box, as [`profile`] does for one parameter.
pub(super) fn joint_profile(resp: &[Vec<f64>], y: &[f64], rows: &[usize]) -> JointProfile {
    let n = 60;
    let axis = |xs: &[f64]| -> Vec<f64> {
        let (lo, hi) = (xs[0], xs[xs.len() - 1]);
        (0..=n)
            .map(|k| lo * (hi / lo).powf(k as f64 / n as f64))
            .collect()
    };
    let (gs, rs) = (axis(&JOINT_GAMMA), axis(&JOINT_ROLLING));
    let mut cells = Vec::with_capacity(gs.len() * rs.len());
    for (a, &g) in gs.iter().enumerate() {
        for (b, &r) in rs.iter().enumerate() {
            let chi2: f64 = rows
                .iter()
                .map(|&i| (y[i] - interp2(&resp[i], g, r)).powi(2))
                .sum();
            cells.push((a, b, if chi2.is_nan() { f64::INFINITY } else { chi2 }));
        }
    }
    let &(ab, bb, best) = cells
        .iter()
        .min_by(|x, y| x.2.total_cmp(&y.2))
        .expect("grid");
    let inside = cells.iter().filter(|c| c.2 <= best + 1.0);
    let (mut a0, mut a1, mut b0, mut b1) = (ab, ab, bb, bb);
    for c in inside {
        a0 = a0.min(c.0);
        a1 = a1.max(c.0);
        b0 = b0.min(c.1);
        b1 = b1.max(c.1);
    }
    let dof = rows.len().saturating_sub(2).max(1) as f64;
    let widen = (best / dof).max(1.0).sqrt();
    JointProfile {
        gamma: gs[ab],
        rolling: rs[bb],
        stderr: (
            (0.5 * (gs[a1] - gs[a0]) * widen).max(1e-6 * gs[ab]),
            (0.5 * (rs[b1] - rs[b0]) * widen).max(1e-6 * rs[bb]),
        ),
        at_edge: ab == 0 || ab == n || bb == 0 || bb == n,
    }
}

/// One observation's DEM predictions (mean, variance of measured − mean)
/// at the base, along both grids and on the joint grid, and its noise.
pub(super) struct Raw {
    pub(super) value: f64,
    pub(super) base: (f64, f64),
    pub(super) g: Vec<(f64, f64)>,
    pub(super) r: Vec<(f64, f64)>,
    pub(super) j: Vec<(f64, f64)>,
    pub(super) noise: f64,
    /// Largest variance of the model's mean: the replicates' own
    /// variance over the seeds where the metric is replicated (a
    /// realisation's spread is part of what the replicates scatter by,
    /// so the model's mean of n realisations cannot vary by more than
    /// that over n, while a spread estimated from two seeds at each of
    /// several grid values, and the largest of them taken, easily
    /// does); unbounded otherwise.
    pub(super) cap: f64,
    /// Replicates of the condition and metric (1 without replicates).
    pub(super) reps: f64,
}

/// Observations and the DEM's responses (along the cohesion grid, the
/// rolling grid and the joint grid) in units of each observation's noise.
pub(super) struct Scaled {
    pub(super) y: Vec<f64>,
    pub(super) g: Vec<Vec<f64>>,
    pub(super) r: Vec<Vec<f64>>,
    pub(super) j: Vec<Vec<f64>>,
}

/// Residuals and responses in units of each observation's noise `sig`.
fn scaled(raw: &[Raw], sig: &[f64]) -> Scaled {
    let unit = |i: usize, t: &[(f64, f64)]| -> Vec<f64> {
        t.iter().map(|m| (m.0 - raw[i].base.0) / sig[i]).collect()
    };
    let y: Vec<f64> = (0..raw.len())
        .map(|i| (raw[i].value - raw[i].base.0) / sig[i])
        .collect();
    let g: Vec<Vec<f64>> = (0..raw.len()).map(|i| unit(i, &raw[i].g)).collect();
    let r: Vec<Vec<f64>> = (0..raw.len()).map(|i| unit(i, &raw[i].r)).collect();
    let j: Vec<Vec<f64>> = (0..raw.len()).map(|i| unit(i, &raw[i].j)).collect();
    Scaled { y, g, r, j }
}

/// Both candidates fitted alone and together against each observation's
/// final noise, with their uncertainties.
pub(super) struct Fitted {
    /// Observations and responses in units of `sigma`.
    pub(super) scaled: Scaled,
    /// Each observation's noise: measurement and the DEM's spread.
    pub(super) sigma: Vec<f64>,
    /// `cohesion` alone.
    pub(super) cohesion: Profile,
    /// `rolling_resistance` alone.
    pub(super) rolling: Profile,
    /// Both together.
    pub(super) joint: JointProfile,
    /// Uncertainties of the three fits, counting the model's error once
    /// per condition.
    pub(super) stderr: (f64, f64, (f64, f64)),
}

/// Fits the candidates on the training rows `train`, over the grids
/// `gammas` and `rollings` (each with the base, 0, in front).
pub(super) fn fit_all(raw: &[Raw], gammas: &[f64], rollings: &[f64], train: &[usize]) -> Fitted {
    // First pass: the measurement's noise and the DEM's realisation spread
    // at the base.
    let sigma0: Vec<f64> = raw
        .iter()
        .map(|r| (r.noise.powi(2) + r.base.1.min(r.cap)).sqrt())
        .collect();
    let s0 = scaled(raw, &sigma0);
    let (pc, pr, pj) = (
        profile(gammas, &s0.g, &s0.y, train),
        profile(rollings, &s0.r, &s0.y, train),
        joint_profile(&s0.j, &s0.y, train),
    );
    // Second pass: a cohesive or rolling heap scatters more from seed to
    // seed than a free-flowing one, so the spread is the largest of the
    // base's and of each candidate's at its fitted value; every model is
    // then judged against the same noise.
    let spread: Vec<f64> = raw
        .iter()
        .map(|r| {
            let var = |t: &[(f64, f64)]| t.iter().map(|m| m.1).collect::<Vec<f64>>();
            let spread = r
                .base
                .1
                .max(interp(gammas, &var(&r.g), pc.value))
                .max(interp(rollings, &var(&r.r), pr.value))
                .max(interp2(&var(&r.j), pj.gamma, pj.rolling));
            let spread = if spread.is_finite() { spread } else { r.base.1 };
            spread.min(r.cap)
        })
        .collect();
    let sigma: Vec<f64> = raw
        .iter()
        .zip(&spread)
        .map(|(r, v)| (r.noise.powi(2) + v).sqrt())
        .collect();
    let s = scaled(raw, &sigma);
    let pc = profile(gammas, &s.g, &s.y, train);
    let pr = profile(rollings, &s.r, &s.y, train);
    let pj = joint_profile(&s.j, &s.y, train);
    // The parameters' uncertainties: the model's error is one per
    // condition, shared by its replicates, so each replicate carries it n
    // times over (the condition's mean then has the variance s²/n + v);
    // the fits above count it once per replicate, which keeps their power
    // to tell the candidates apart but would make the intervals too narrow.
    let sigma_u: Vec<f64> = raw
        .iter()
        .zip(&spread)
        .map(|(r, v)| (r.noise.powi(2) + r.reps * v).sqrt())
        .collect();
    let su = scaled(raw, &sigma_u);
    let stderr_c = profile(gammas, &su.g, &su.y, train).stderr;
    let stderr_r = profile(rollings, &su.r, &su.y, train).stderr;
    let stderr_j = joint_profile(&su.j, &su.y, train).stderr;
    Fitted {
        scaled: s,
        sigma,
        cohesion: pc,
        rolling: pr,
        joint: pj,
        stderr: (stderr_c, stderr_r, stderr_j),
    }
}
