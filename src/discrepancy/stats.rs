//! The statistics behind the loop: least squares with standard errors and
//! BIC, the noise gate (a permutation test of the residuals' smoothness, or
//! a χ² test when the noise is known) and the block bootstrap of the
//! held-out gap.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand::rngs::StdRng;
use statrs::distribution::{ChiSquared, ContinuousCDF};

use super::problem::Problem;

/// Shuffles of the noise gate's permutation test.
pub const GATE_SHUFFLES: usize = 999;

/// The noise gate passes structure to the candidates when the residuals'
/// smoothness has a permutation p-value at most this. 1 % keeps the gate
/// from inventing structure in 99 % of pure-noise datasets; the candidates'
/// own ΔBIC and held-out tests then bring false discoveries far below the
/// 5 % the issue allows.
pub const GATE_P: f64 = 0.01;

/// Block-bootstrap resamples of the held-out gap.
pub const BOOTSTRAP: usize = 400;

/// A least-squares fit.
#[derive(Debug, Clone)]
pub struct Fit {
    /// Coefficients, in column order.
    pub beta: Vec<f64>,
    /// Standard errors.
    pub stderr: Vec<f64>,
    /// Residual sum of squares on the rows fitted.
    pub rss: f64,
    /// Rows fitted.
    pub n: usize,
}

impl Fit {
    /// Bayesian information criterion with Gaussian errors of unknown
    /// variance: n·ln(RSS/n) + p·ln n.
    pub fn bic(&self) -> f64 {
        let n = self.n as f64;
        n * (self.rss.max(1e-300) / n).ln() + self.beta.len() as f64 * n.ln()
    }
}

/// Least squares of `y` on `cols` over `rows`, with standard errors
/// s²(XᵀX)⁻¹, by the singular value decomposition of the design matrix
/// (nalgebra) with its columns scaled to unit length. `None` when the
/// columns are collinear on those rows: a zero column, or a scaled
/// (XᵀX)⁻¹ with a diagonal entry above 10¹⁰ (a condition number of X
/// beyond 10⁵).
pub fn lstsq(cols: &[&[f64]], y: &[f64], rows: &[usize]) -> Option<Fit> {
    let p = cols.len();
    if p == 0 {
        return Some(Fit {
            beta: Vec::new(),
            stderr: Vec::new(),
            rss: rows.iter().map(|&i| y[i] * y[i]).sum(),
            n: rows.len(),
        });
    }
    if rows.len() < p {
        return None;
    }
    let d: Vec<f64> = cols
        .iter()
        .map(|c| rows.iter().map(|&i| c[i] * c[i]).sum::<f64>().sqrt())
        .collect();
    if d.iter().any(|&x| x <= 0.0 || !x.is_finite()) {
        return None;
    }
    let x = DMatrix::from_fn(rows.len(), p, |r, a| cols[a][rows[r]] / d[a]);
    let yv = DVector::from_iterator(rows.len(), rows.iter().map(|&i| y[i]));
    let svd = x.svd(true, true);
    let (u, vt) = (svd.u.as_ref()?, svd.v_t.as_ref()?);
    let sv = &svd.singular_values;
    // (XᵀX)⁻¹ = V Σ⁻² Vᵀ of the scaled columns.
    let inv = DMatrix::from_fn(p, p, |a, b| {
        (0..p)
            .map(|k| vt[(k, a)] * vt[(k, b)] / (sv[k] * sv[k]))
            .sum::<f64>()
    });
    if inv.iter().any(|x| !x.is_finite()) || inv.diagonal().max() > 1e10 {
        return None;
    }
    // β = V Σ⁻¹ Uᵀ y, then undo the scaling.
    let uty = u.transpose() * &yv;
    let beta: Vec<f64> = (0..p)
        .map(|a| (0..p).map(|k| vt[(k, a)] * uty[k] / sv[k]).sum::<f64>() / d[a])
        .collect();
    let rss: f64 = rows
        .iter()
        .map(|&i| {
            let yh: f64 = (0..p).map(|a| beta[a] * cols[a][i]).sum();
            (y[i] - yh).powi(2)
        })
        .sum();
    let dof = (rows.len() as f64 - p as f64).max(1.0);
    let s2 = rss / dof;
    Some(Fit {
        stderr: (0..p)
            .map(|a| (s2 * inv[(a, a)]).max(0.0).sqrt() / d[a])
            .collect(),
        beta,
        rss,
        n: rows.len(),
    })
}

pub(super) fn predict(cols: &[&[f64]], beta: &[f64], i: usize) -> f64 {
    cols.iter().zip(beta).map(|(c, b)| c[i] * b).sum()
}

pub(super) fn rms_of(r: &[f64], rows: &[usize]) -> f64 {
    (rows.iter().map(|&i| r[i] * r[i]).sum::<f64>() / rows.len().max(1) as f64).sqrt()
}

/// The noise gate's statistic: mean squared difference of neighbours
/// within the sequences over twice the mean square (≈ 1 for white noise,
/// small when the residual is smooth).
fn smoothness(r: &[f64], seqs: &[Vec<usize>], keep: &dyn Fn(usize) -> bool) -> f64 {
    let (mut dd, mut nd, mut ss, mut ns) = (0.0, 0usize, 0.0, 0usize);
    for s in seqs {
        let s: Vec<usize> = s.iter().copied().filter(|&i| keep(i)).collect();
        for w in s.windows(2) {
            dd += (r[w[1]] - r[w[0]]).powi(2);
            nd += 1;
        }
        for &i in &s {
            ss += r[i] * r[i];
            ns += 1;
        }
    }
    if nd == 0 || ss == 0.0 {
        return 1.0;
    }
    (dd / nd as f64) / (2.0 * ss / ns as f64)
}

/// Outcome of the noise gate.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Gate {
    /// Noise estimated from neighbour differences (model-free), unit of y.
    pub noise: f64,
    /// Residual RMS of the model tested.
    pub rms: f64,
    /// Smoothness statistic (≈ 1 for white noise).
    pub smoothness: f64,
    /// Permutation p-value of that smoothness.
    pub p_value: f64,
    /// Whether the residual has structure the noise does not explain.
    pub structure: bool,
}

/// Permutation test of the residual's smoothness on the training rows: the
/// residuals are shuffled over the sequences' slots, which keeps their
/// distribution and destroys any order.
pub(super) fn gate(r: &[f64], p: &Problem, train: &[bool], rng: &mut StdRng) -> Gate {
    if p.noise_sigma.is_some() {
        return chi2_gate(r, train, &p.replicates);
    }
    let keep = |i: usize| train[i];
    let s_obs = smoothness(r, &p.sequences, &keep);
    let slots: Vec<usize> = p
        .sequences
        .iter()
        .flatten()
        .copied()
        .filter(|&i| train[i])
        .collect();
    let mut shuffled = r.to_vec();
    let mut vals: Vec<f64> = slots.iter().map(|&i| r[i]).collect();
    let mut below = 0usize;
    for _ in 0..GATE_SHUFFLES {
        for k in (1..vals.len()).rev() {
            let j = rng.random_range(0..=k);
            vals.swap(k, j);
        }
        for (&i, &v) in slots.iter().zip(&vals) {
            shuffled[i] = v;
        }
        if smoothness(&shuffled, &p.sequences, &keep) <= s_obs {
            below += 1;
        }
    }
    let p_value = (below + 1) as f64 / (GATE_SHUFFLES + 1) as f64;
    let rows: Vec<usize> = slots.clone();
    let rms = rms_of(r, &rows);
    Gate {
        noise: rms * s_obs.sqrt(),
        rms,
        smoothness: s_obs,
        p_value,
        structure: p_value <= GATE_P,
    }
}

/// The noise gate when every residual is in units of its known noise:
/// structure when Σr² on the training rows exceeds the 99th percentile of
/// χ² with that many degrees of freedom. With groups of
/// replicates each training group counts once, as n·(mean residual)², one
/// degree of freedom.
fn chi2_gate(r: &[f64], train: &[bool], groups: &[Vec<usize>]) -> Gate {
    let rows: Vec<usize> = (0..r.len()).filter(|&i| train[i]).collect();
    let (k, chi2) = if groups.is_empty() {
        (rows.len(), rows.iter().map(|&i| r[i] * r[i]).sum::<f64>())
    } else {
        let terms: Vec<f64> = groups
            .iter()
            .map(|g| g.iter().copied().filter(|&i| train[i]).collect::<Vec<_>>())
            .filter(|g| !g.is_empty())
            .map(|g| g.iter().map(|&i| r[i]).sum::<f64>().powi(2) / g.len() as f64)
            .collect();
        (terms.len(), terms.iter().sum())
    };
    let k = k.max(1) as f64;
    let q99 = chi2_quantile(k, 0.99);
    let p_value = chi2_sf(k, chi2);
    Gate {
        noise: 1.0,
        rms: rms_of(r, &rows),
        smoothness: chi2 / k,
        p_value,
        structure: chi2 > q99,
    }
}

/// Quantile of χ² with `k` degrees of freedom at probability `p` (0.99
/// for the 99th percentile), from statrs.
pub(super) fn chi2_quantile(k: f64, p: f64) -> f64 {
    ChiSquared::new(k).map_or(f64::NAN, |d| d.inverse_cdf(p))
}

/// Upper tail P(χ²_k > x), from statrs.
pub(super) fn chi2_sf(k: f64, x: f64) -> f64 {
    ChiSquared::new(k).map_or(f64::NAN, |d| d.sf(x))
}

/// The 95 % interval of the held-out RMS reduction from `before` to
/// `after` on `rows`, by a block bootstrap.
pub(super) fn block_bootstrap(
    before: &[f64],
    after: &[f64],
    rows: &[usize],
    rng: &mut StdRng,
) -> (f64, f64) {
    let n = rows.len();
    if n == 0 {
        return (0.0, 0.0);
    }
    // Blocks of √n keep the residuals' serial correlation inside a block.
    let len = ((n as f64).sqrt().ceil() as usize).clamp(1, n);
    let mut red = Vec::with_capacity(BOOTSTRAP);
    for _ in 0..BOOTSTRAP {
        let (mut sb, mut sa, mut m) = (0.0, 0.0, 0);
        while m < n {
            let start = rng.random_range(0..=n - len);
            for &i in &rows[start..start + len] {
                sb += before[i] * before[i];
                sa += after[i] * after[i];
            }
            m += len;
        }
        red.push(1.0 - (sa / sb.max(1e-300)).sqrt());
    }
    red.sort_by(f64::total_cmp);
    let q = |f: f64| red[((f * (BOOTSTRAP - 1) as f64).round() as usize).min(BOOTSTRAP - 1)];
    (q(0.025), q(0.975))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_chi2_gate_counts_a_group_of_replicates_by_its_mean() {
        // Two groups of four with unit scatter about their means, the
        // second's mean shifted by 1.6. Row by row Σr² = 4 + 2·(2.6² +
        // 0.6²) = 18.24 on 8 rows, under the 99th percentile of χ²_8
        // (20.09); by group means 0 + 4·1.6² = 10.24 on 2, above that of
        // χ²_2 (9.21).
        let r = [1.0, -1.0, 1.0, -1.0, 2.6, 0.6, 2.6, 0.6];
        let train = [true; 8];
        let groups = vec![vec![0, 1, 2, 3], vec![4, 5, 6, 7]];
        let rows = chi2_gate(&r, &train, &[]);
        let grouped = chi2_gate(&r, &train, &groups);
        assert!(!rows.structure, "{rows:?}");
        assert!(grouped.structure, "{grouped:?}");
        assert!((grouped.smoothness - 10.24 / 2.0).abs() < 1e-9);
        // Held-out rows do not count.
        let mut part = train;
        part[4..].fill(false);
        assert!(chi2_gate(&r, &part, &groups).smoothness.abs() < 1e-12);
    }

    #[test]
    fn lstsq_recovers_a_line_with_its_standard_error() {
        let x: Vec<f64> = (0..100).map(f64::from).collect();
        let one = vec![1.0; 100];
        let y: Vec<f64> = x
            .iter()
            .enumerate()
            .map(|(i, x)| 2.0 + 0.5 * x + if i % 2 == 0 { 0.1 } else { -0.1 })
            .collect();
        let rows: Vec<usize> = (0..100).collect();
        let f = lstsq(&[&one, &x], &y, &rows).unwrap();
        assert!((f.beta[1] - 0.5).abs() < 1e-3, "{:?}", f.beta);
        assert!(f.stderr[1] > 0.0 && f.stderr[1] < 1e-2);
        assert!(lstsq(&[&x, &x], &y, &rows).is_none(), "collinear");
    }

    #[test]
    fn chi2_quantiles_and_tails_match_the_published_tables() {
        // Upper percentage points of χ² (NIST/SEMATECH e-Handbook of
        // Statistical Methods, 1.3.6.7.4; Abramowitz & Stegun Table 26.8),
        // to the tables' three decimals.
        for (k, p, q) in [
            (1.0, 0.95, 3.841),
            (1.0, 0.99, 6.635),
            (2.0, 0.99, 9.210),
            (5.0, 0.95, 11.070),
            (8.0, 0.99, 20.090),
            (10.0, 0.99, 23.209),
            (30.0, 0.95, 43.773),
            (100.0, 0.99, 135.807),
        ] {
            let got = chi2_quantile(k, p);
            assert!((got - q).abs() < 1.5e-3, "χ²({k}) at {p}: {got} vs {q}");
            assert!(
                (chi2_sf(k, q) - (1.0 - p)).abs() < 1e-4,
                "tail of χ²({k}) at {q}"
            );
        }
        // χ²_2's tail is exp(−x/2) exactly.
        assert!((chi2_sf(2.0, 3.0) - (-1.5f64).exp()).abs() < 1e-12);
    }

    #[test]
    fn lstsq_matches_the_closed_form_of_a_two_column_fit() {
        // y = a + b x on five points: b = Sxy/Sxx, se(b) = s/√Sxx.
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        let y = [2.1, 3.9, 6.2, 7.8, 10.1];
        let one = [1.0; 5];
        let rows: Vec<usize> = (0..5).collect();
        let f = lstsq(&[&one, &x], &y, &rows).unwrap();
        let (mx, my) = (3.0, 30.1 / 5.0);
        let sxx: f64 = x.iter().map(|v| (v - mx).powi(2)).sum();
        let sxy: f64 = x.iter().zip(&y).map(|(a, b)| (a - mx) * (b - my)).sum();
        let b = sxy / sxx;
        let a = my - b * mx;
        let rss: f64 = x.iter().zip(&y).map(|(u, v)| (v - a - b * u).powi(2)).sum();
        assert!((f.beta[1] - b).abs() < 1e-12 && (f.beta[0] - a).abs() < 1e-12);
        assert!((f.rss - rss).abs() < 1e-12);
        assert!((f.stderr[1] - (rss / 3.0 / sxx).sqrt()).abs() < 1e-12);
    }
}
