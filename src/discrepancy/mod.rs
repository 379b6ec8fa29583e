//! The discrepancy workflow: loads a dataset of measured runs, fits the
//! project's base model, and names, fits and checks the missing effect.
//!
//! Every kind (positioner, force; powder later) turns its runs into one
//! [`Problem`]: observations `y`, the base model's columns and each
//! candidate effect's columns, all linear in their parameters, so a base
//! fit, a candidate fit and a joint fit are the same least-squares problem
//! with different columns. The generic loop in [`analyse`] then runs: base
//! fit on the training runs → noise gate → candidates ranked by how much of
//! the residual their signature explains (ΔBIC) → joint fit with the
//! parameters already in the model → margin over the runner-up and
//! confusable pairs → held-out gap with a block-bootstrap interval → accept
//! greedily, or stop with `ambiguous` or `none`. Thresholds are the
//! constants below; docs/discrepancy.md explains them.

pub mod force;
pub mod positioner;
pub mod powder;
pub mod report;
pub mod synth;

use std::path::{Path, PathBuf};

use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Deserialize;

use crate::positioner::files::{FileError, err};

/// ΔBIC an effect must gain over the model without it. 10 is "very strong"
/// evidence on the Kass–Raftery scale (a likelihood ratio above e⁵ ≈ 150).
pub const MIN_DELTA_BIC: f64 = 10.0;

/// ΔBIC by which the best candidate must beat the runner-up when both
/// explain the same residual (the joint fit gains less than
/// [`MIN_DELTA_BIC`] over the best alone); closer is `ambiguous`.
pub const RUNNER_UP_MARGIN: f64 = 10.0;

/// Held-out RMS reduction an accepted effect must reach (issue 8: "clearly",
/// ≥ 30 %). With white noise σ and an effect of RMS e, the reduction is
/// 1 − σ/√(σ² + e²): 30 % needs e ≳ σ, so an effect must be at least as
/// large as the noise on data it was not fitted to.
pub const MIN_HELDOUT_REDUCTION: f64 = 0.30;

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

/// What kind of data a dataset holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// Blade positioner sweeps (`SWEEP.csv`).
    Positioner,
    /// Weight-calibration sessions (`CAL.csv`).
    Force,
    /// Powder observations (needs the DEM; not supported yet).
    Powder,
}

impl Kind {
    /// The name used in dataset.json and report.json.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Positioner => "positioner",
            Kind::Force => "force",
            Kind::Powder => "powder",
        }
    }
}

#[derive(Deserialize)]
struct DatasetFile {
    kind: Kind,
    runs: Vec<RunEntry>,
    /// Size of the DEM runs of a powder dataset.
    #[serde(default)]
    dem: Option<powder::DemBudget>,
}

#[derive(Deserialize)]
struct RunEntry {
    file: String,
    #[serde(default)]
    protocol: String,
}

/// One run of a dataset.
#[derive(Debug, Clone)]
pub struct Run {
    /// The file, resolved against the dataset directory.
    pub path: PathBuf,
    /// The file as dataset.json names it.
    pub name: String,
    /// Free text: how the run was measured.
    pub protocol: String,
}

/// A loaded dataset description (the run files are read by the kind).
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The kind.
    pub kind: Kind,
    /// The runs, in time order.
    pub runs: Vec<Run>,
    /// Size of the DEM runs (powder datasets).
    pub dem: powder::DemBudget,
}

/// 1-based line and column of the first `needle` in `text` (1, 1 if absent).
fn locate(text: &str, needle: &str) -> (u64, u64) {
    let Some(at) = text.find(needle) else {
        return (1, 1);
    };
    let before = &text[..at];
    let line = before.matches('\n').count() as u64 + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) as u64 + 1;
    (line, col)
}

fn json_err(file: &Path, line: u64, col: u64, message: impl Into<String>) -> FileError {
    err(file, line, &format!("col {col}"), message)
}

/// Reads `DIR/dataset.json` and checks that every run file exists.
///
/// # Errors
/// [`FileError`] naming dataset.json (line and column) or the run file: a
/// missing or unparsable dataset.json, an unknown kind, `powder` (not
/// supported yet), no runs, fewer than two runs (one must be held out), a
/// missing run file.
pub fn load_dataset(dir: &Path) -> Result<Dataset, FileError> {
    let file = dir.join("dataset.json");
    let text = std::fs::read_to_string(&file)
        .map_err(|e| err(&file, 0, "-", format!("cannot read: {e}")))?;
    let d: DatasetFile = serde_json::from_str(&text).map_err(|e| {
        json_err(
            &file,
            e.line() as u64,
            e.column() as u64,
            format!("not a dataset: {e}"),
        )
    })?;
    if d.kind == Kind::Powder && d.runs.len() != 1 {
        let (l, c) = locate(&text, "\"runs\"");
        return Err(json_err(
            &file,
            l,
            c,
            format!(
                "{} run(s): a powder dataset has one file, observations.csv (its conditions are held out, not its files)",
                d.runs.len()
            ),
        ));
    }
    if let Some(b) = &d.dem
        && !(b.scale.is_finite() && b.scale > 0.0 && b.scale <= 4.0 && (1..=16).contains(&b.seeds))
    {
        let (l, c) = locate(&text, "\"dem\"");
        return Err(json_err(
            &file,
            l,
            c,
            "dem: `scale` must be in (0, 4] and `seeds` in 1..=16",
        ));
    }
    if d.kind != Kind::Powder && d.runs.len() < 2 {
        let (l, c) = locate(&text, "\"runs\"");
        return Err(json_err(
            &file,
            l,
            c,
            format!(
                "{} run(s): need at least 2, since whole runs are held out to judge the fit",
                d.runs.len()
            ),
        ));
    }
    let mut runs = Vec::with_capacity(d.runs.len());
    for r in d.runs {
        let path = dir.join(&r.file);
        if !path.is_file() {
            let (l, c) = locate(&text, &format!("\"{}\"", r.file));
            return Err(json_err(
                &file,
                l,
                c,
                format!("run file {} does not exist", path.display()),
            ));
        }
        runs.push(Run {
            path,
            name: r.file,
            protocol: r.protocol,
        });
    }
    Ok(Dataset {
        kind: d.kind,
        runs,
        dem: d.dem.unwrap_or_default(),
    })
}

/// A parameter of an effect: one column of the design.
#[derive(Debug, Clone)]
pub struct ParamSpec {
    /// Name in report.json.
    pub name: &'static str,
    /// Physical range of the value; a fit outside it rejects the effect.
    pub range: (f64, f64),
}

/// The base model or a candidate effect: named columns, linear in their
/// parameters.
#[derive(Debug, Clone)]
pub struct Effect {
    /// Name (`hysteresis`, `zero_drift`, … or `base`).
    pub name: &'static str,
    /// The residual signature it looks for, for the report.
    pub signature: &'static str,
    /// Parameters, one per column.
    pub params: Vec<ParamSpec>,
    /// Columns: `columns[k][i]` multiplies parameter k at observation i.
    pub columns: Vec<Vec<f64>>,
}

/// Two effects that the data may not tell apart, and what would.
#[derive(Debug, Clone)]
pub struct Confusion {
    /// One effect.
    pub a: &'static str,
    /// The other.
    pub b: &'static str,
    /// Whether the training runs hold the measurement that separates them.
    pub discriminated: bool,
    /// That measurement, for the report.
    pub measurement: &'static str,
}

/// A candidate's form once another effect is in the model: for effects
/// that do not add (the DEM's response to cohesion and rolling resistance
/// together is not the sum of each alone), the columns that take the model
/// from `given` alone to both, fitted jointly.
#[derive(Debug, Clone)]
pub struct Conditional {
    /// The effect already in the model.
    pub given: &'static str,
    /// The candidate, with the columns it has when `given` is in the model.
    pub effect: Effect,
    /// Physical parameters of the joint fit (effect, parameter, value,
    /// standard error), reported for both effects when both are accepted.
    pub physical: Vec<(&'static str, &'static str, f64, f64)>,
}

/// A kind's data as a linear problem.
#[derive(Debug, Clone)]
pub struct Problem {
    /// Kind.
    pub kind: Kind,
    /// Gap metric name (`rms_um`, `rms_uv`).
    pub metric: &'static str,
    /// Unit of `y`.
    pub unit: &'static str,
    /// Run names.
    pub runs: Vec<String>,
    /// Observations.
    pub y: Vec<f64>,
    /// Run index of every observation.
    pub run_of: Vec<usize>,
    /// Region label of every observation (`left side, falling`, …).
    pub region_of: Vec<String>,
    /// Sequences in which a missing effect makes the residual smooth (time
    /// order within a side, load order within a position): the noise gate
    /// compares neighbours within a sequence.
    pub sequences: Vec<Vec<usize>>,
    /// The base model.
    pub base: Effect,
    /// Candidate effects.
    pub candidates: Vec<Effect>,
    /// Pairs that only some measurements separate.
    pub confusions: Vec<Confusion>,
    /// Abscissa of every observation for the plot.
    pub plot_x: Vec<f64>,
    /// Plot axis labels (x, y).
    pub plot_labels: (&'static str, &'static str),
    /// Each observation's noise when it is known (powder: measurement and
    /// DEM spread; `y` and the columns are then in units of it, and the
    /// noise gate is a χ² test), None when the gate estimates it.
    pub noise_sigma: Option<Vec<f64>>,
    /// Groups of replicate observations (one measured condition each).
    /// With a known noise the χ² gate then tests each group's mean
    /// residual: the scatter of replicates about their own mean is noise
    /// whatever the model, and counting it only dilutes a shift of the
    /// mean. Empty: every observation on its own.
    pub replicates: Vec<Vec<usize>>,
    /// Observations in physical units for the plot, when `y` is scaled:
    /// then every run is drawn, one column each.
    pub display: Option<PlotUnits>,
    /// Physical parameters reported for effects that enter the fit as a
    /// scaled response: (effect, parameter, value, standard error).
    pub physical_params: Vec<(&'static str, &'static str, f64, f64)>,
    /// Candidates whose columns change once another effect is accepted.
    pub conditional: Vec<Conditional>,
}

impl Problem {
    /// Candidate `name` as it enters a model that already holds the
    /// effects `present`.
    fn candidate(&self, name: &str, present: &[&str]) -> &Effect {
        self.conditional
            .iter()
            .find(|c| c.effect.name == name && present.contains(&c.given))
            .map(|c| &c.effect)
            .or_else(|| self.candidates.iter().find(|c| c.name == name))
            .expect("a candidate of the problem")
    }
}

/// How scaled observations read in physical units: observation i is
/// `offset[i] + scale[i] · y[i]`, and so is a model's prediction.
#[derive(Debug, Clone)]
pub struct PlotUnits {
    /// Value at y = 0 (the base model's prediction).
    pub offset: Vec<f64>,
    /// Physical units per unit of y.
    pub scale: Vec<f64>,
    /// Axis label of the physical value.
    pub label: &'static str,
}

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
/// s²(XᵀX)⁻¹. `None` when the columns are collinear on those rows.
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
    let mut g = DMatrix::<f64>::zeros(p, p);
    let mut h = DVector::<f64>::zeros(p);
    for &i in rows {
        for a in 0..p {
            let xa = cols[a][i];
            if xa == 0.0 {
                continue;
            }
            h[a] += xa * y[i];
            for b in a..p {
                g[(a, b)] += xa * cols[b][i];
            }
        }
    }
    for a in 0..p {
        for b in 0..a {
            g[(a, b)] = g[(b, a)];
        }
    }
    // Scale to unit diagonal so the conditioning check means something.
    let d: Vec<f64> = (0..p).map(|a| g[(a, a)].sqrt()).collect();
    if d.iter().any(|&x| x <= 0.0 || !x.is_finite()) {
        return None;
    }
    let gs = DMatrix::from_fn(p, p, |a, b| g[(a, b)] / (d[a] * d[b]));
    let inv = gs.try_inverse()?;
    if inv.iter().any(|x| !x.is_finite()) || inv.diagonal().max() > 1e10 {
        return None;
    }
    let inv = DMatrix::from_fn(p, p, |a, b| inv[(a, b)] / (d[a] * d[b]));
    let beta = &inv * &h;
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
        stderr: (0..p).map(|a| (s2 * inv[(a, a)]).max(0.0).sqrt()).collect(),
        beta: beta.iter().copied().collect(),
        rss,
        n: rows.len(),
    })
}

fn predict(cols: &[&[f64]], beta: &[f64], i: usize) -> f64 {
    cols.iter().zip(beta).map(|(c, b)| c[i] * b).sum()
}

fn rms_of(r: &[f64], rows: &[usize]) -> f64 {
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
fn gate(r: &[f64], p: &Problem, train: &[bool], rng: &mut StdRng) -> Gate {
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
/// χ² with that many degrees of freedom (Wilson–Hilferty). With groups of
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
    let q99 = chi2_quantile(k, 2.326);
    // Upper tail of χ²_k at chi2, by the same approximation.
    let z = ((chi2 / k).cbrt() - (1.0 - 2.0 / (9.0 * k))) / (2.0 / (9.0 * k)).sqrt();
    let p_value = 0.5 * erfc(z / std::f64::consts::SQRT_2);
    Gate {
        noise: 1.0,
        rms: rms_of(r, &rows),
        smoothness: chi2 / k,
        p_value,
        structure: chi2 > q99,
    }
}

/// Quantile of χ² with `k` degrees of freedom at the standard normal
/// quantile `z` (Wilson–Hilferty): 2.326 for the 99th percentile, 1.645
/// for the 95th.
fn chi2_quantile(k: f64, z: f64) -> f64 {
    k * (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3)
}

/// Complementary error function (Abramowitz–Stegun 7.1.26, |error| <
/// 1.5e-7), enough for a gate's p-value.
fn erfc(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let e = poly * (-x * x).exp();
    if x >= 0.0 { e } else { 2.0 - e }
}

/// A parameter's fitted value.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Estimate {
    /// Value.
    pub value: f64,
    /// Standard error.
    pub stderr: f64,
}

/// One candidate's evaluation at one step.
#[derive(Debug, Clone)]
pub struct Scored {
    /// Effect name.
    pub effect: &'static str,
    /// BIC gain over the current model (positive = better).
    pub delta_bic: f64,
    /// Whether all its parameters are in their physical range.
    pub physical: bool,
    /// Its parameters in the joint fit.
    pub params: Vec<(&'static str, Estimate)>,
}

/// An effect the workflow added.
#[derive(Debug, Clone)]
pub struct Accepted {
    /// Effect name.
    pub effect: &'static str,
    /// Parameters from the final joint fit.
    pub params: Vec<(&'static str, Estimate)>,
    /// BIC gain when it was added.
    pub delta_bic: f64,
    /// Held-out RMS before and after adding it.
    pub heldout_before: f64,
    /// See `heldout_before`.
    pub heldout_after: f64,
    /// 95 % block-bootstrap interval of the held-out reduction (fraction).
    pub reduction_ci95: (f64, f64),
}

/// The verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// At least one effect added, nothing left unresolved.
    Accepted,
    /// Two effects explain the residual alike.
    Ambiguous,
    /// No effect beyond the noise.
    None,
}

/// What [`analyse`] found.
#[derive(Debug, Clone)]
pub struct Analysis {
    /// Verdict.
    pub verdict: Verdict,
    /// Effects added, in order.
    pub accepted: Vec<Accepted>,
    /// The runner-up of the last decision.
    pub runner_up: Option<(&'static str, f64)>,
    /// Effects the data cannot tell apart.
    pub ambiguous_between: Vec<&'static str>,
    /// Measurement that would separate them.
    pub discriminating_measurement: Option<&'static str>,
    /// Why the loop stopped, for the report.
    pub stop_reason: String,
    /// Base parameters from the final fit.
    pub base_params: Vec<(&'static str, Estimate)>,
    /// Candidate scores at every step.
    pub steps: Vec<Vec<Scored>>,
    /// The noise gate at every step.
    pub gates: Vec<Gate>,
    /// Gap RMS: train before, train after, held-out before, held-out after.
    pub gap: [f64; 4],
    /// Overall held-out reduction interval (95 %, block bootstrap).
    pub gap_reduction_ci95: (f64, f64),
    /// Where the base model disagrees most: (run, region, RMS residual).
    pub where_: Vec<(String, String, f64)>,
    /// Residual of the base and of the final model, every observation.
    pub resid_before: Vec<f64>,
    /// See `resid_before`.
    pub resid_after: Vec<f64>,
    /// Held-out run indices.
    pub heldout_runs: Vec<usize>,
}

/// The runs held out: the last third (at least one), since runs are in time
/// order and a model must predict what comes later.
pub fn heldout_runs(n: usize) -> Vec<usize> {
    let k = (n / 3).max(1);
    (n - k..n).collect()
}

fn block_bootstrap(before: &[f64], after: &[f64], rows: &[usize], rng: &mut StdRng) -> (f64, f64) {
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

struct Model<'a> {
    effects: Vec<&'a Effect>,
}

impl<'a> Model<'a> {
    fn cols(&self) -> Vec<&'a [f64]> {
        self.effects
            .iter()
            .flat_map(|e| e.columns.iter().map(Vec::as_slice))
            .collect()
    }

    fn fit(&self, p: &Problem, train: &[usize]) -> Option<Fit> {
        lstsq(&self.cols(), &p.y, train)
    }

    fn resid(&self, p: &Problem, f: &Fit) -> Vec<f64> {
        let cols = self.cols();
        (0..p.y.len())
            .map(|i| p.y[i] - predict(&cols, &f.beta, i))
            .collect()
    }

    /// Parameters of effect `e` (by position in the model) from fit `f`.
    fn params_of(&self, idx: usize, f: &Fit) -> Vec<(&'static str, Estimate)> {
        let off: usize = self.effects[..idx].iter().map(|e| e.params.len()).sum();
        self.effects[idx]
            .params
            .iter()
            .enumerate()
            .map(|(k, ps)| {
                (
                    ps.name,
                    Estimate {
                        value: f.beta[off + k],
                        stderr: f.stderr[off + k],
                    },
                )
            })
            .collect()
    }

    fn physical(&self, idx: usize, f: &Fit) -> bool {
        self.params_of(idx, f)
            .iter()
            .zip(&self.effects[idx].params)
            .all(|((_, e), ps)| e.value >= ps.range.0 && e.value <= ps.range.1)
    }
}

/// Runs the workflow on `p`. `seed` drives the permutation test and the
/// bootstrap, so a report is reproducible.
///
/// # Errors
/// A message when the base model cannot be fitted to the training runs.
pub fn analyse(p: &Problem, seed: u64) -> Result<Analysis, String> {
    let mut rng = StdRng::seed_from_u64(seed);
    let held = heldout_runs(p.runs.len());
    let is_train: Vec<bool> = p.run_of.iter().map(|r| !held.contains(r)).collect();
    let train: Vec<usize> = (0..p.y.len()).filter(|&i| is_train[i]).collect();
    let test: Vec<usize> = (0..p.y.len()).filter(|&i| !is_train[i]).collect();
    let mut model = Model {
        effects: vec![&p.base],
    };
    let base_fit = model
        .fit(p, &train)
        .ok_or("the base model cannot be fitted: the training runs do not determine it")?;
    let resid_before = model.resid(p, &base_fit);
    let mut fit = base_fit;
    let mut resid = resid_before.clone();
    let mut accepted_names: Vec<&'static str> = Vec::new();
    let mut accepted: Vec<Accepted> = Vec::new();
    let mut steps = Vec::new();
    let mut gates = Vec::new();
    let mut runner_up = None;
    let mut ambiguous_between = Vec::new();
    let mut discriminating_measurement = None;
    let stop_reason;
    loop {
        let g = gate(&resid, p, &is_train, &mut rng);
        let structure = g.structure;
        gates.push(g);
        if !structure {
            stop_reason = "the residuals are within the noise and show no structure".into();
            break;
        }
        let bic_now = fit.bic();
        let mut scored: Vec<(Scored, Fit)> = p
            .candidates
            .iter()
            .filter(|c| !accepted_names.contains(&c.name))
            .map(|c| p.candidate(c.name, &accepted_names))
            .filter_map(|c| {
                let mut m = Model {
                    effects: model.effects.clone(),
                };
                m.effects.push(c);
                let f = m.fit(p, &train)?;
                let idx = m.effects.len() - 1;
                Some((
                    Scored {
                        effect: c.name,
                        delta_bic: bic_now - f.bic(),
                        physical: m.physical(idx, &f),
                        params: m.params_of(idx, &f),
                    },
                    f,
                ))
            })
            .collect();
        scored.sort_by(|a, b| b.0.delta_bic.total_cmp(&a.0.delta_bic));
        steps.push(scored.iter().map(|s| s.0.clone()).collect::<Vec<_>>());
        let viable: Vec<&(Scored, Fit)> = scored
            .iter()
            .filter(|s| s.0.physical && s.0.delta_bic > MIN_DELTA_BIC)
            .collect();
        runner_up = scored
            .iter()
            .filter(|s| s.0.physical)
            .nth(1)
            .map(|s| (s.0.effect, s.0.delta_bic));
        let Some((best, best_fit)) = viable.first().map(|s| (&s.0, &s.1)) else {
            stop_reason = format!(
                "no candidate effect gains ΔBIC > {MIN_DELTA_BIC} with parameters in their physical range"
            );
            break;
        };
        let best_effect = p.candidate(best.effect, &accepted_names);
        let with_best: Vec<&str> = accepted_names
            .iter()
            .copied()
            .chain(std::iter::once(best.effect))
            .collect();
        // Confusable pairs without the measurement that separates them.
        if let Some(c) = p.confusions.iter().find(|c| {
            !c.discriminated
                && (c.a == best.effect || c.b == best.effect)
                && viable
                    .iter()
                    .any(|s| s.0.effect != best.effect && (s.0.effect == c.a || s.0.effect == c.b))
        }) {
            ambiguous_between = vec![c.a, c.b];
            discriminating_measurement = Some(c.measurement);
            let other = if c.a == best.effect { c.b } else { c.a };
            runner_up = scored
                .iter()
                .find(|s| s.0.effect == other)
                .map(|s| (s.0.effect, s.0.delta_bic));
            stop_reason = format!(
                "`{}` and `{}` both explain the residual and the data lack the measurement that separates them",
                c.a, c.b
            );
            break;
        }
        // A close runner-up explaining the same residual.
        if let Some(&second) = viable.get(1)
            && best.delta_bic - second.0.delta_bic < RUNNER_UP_MARGIN
        {
            let other = p.candidate(second.0.effect, &with_best);
            let mut m = Model {
                effects: model.effects.clone(),
            };
            m.effects.push(best_effect);
            m.effects.push(other);
            let redundant = m
                .fit(p, &train)
                .is_none_or(|f| best_fit.bic() - f.bic() < MIN_DELTA_BIC);
            if redundant {
                ambiguous_between = vec![best.effect, second.0.effect];
                stop_reason = format!(
                    "`{}` and `{}` explain the same residual within ΔBIC {RUNNER_UP_MARGIN}",
                    best.effect, second.0.effect
                );
                break;
            }
        }
        // Held-out gap.
        let mut m = Model {
            effects: model.effects.clone(),
        };
        m.effects.push(best_effect);
        let r_new = m.resid(p, best_fit);
        let before = rms_of(&resid, &test);
        let after = rms_of(&r_new, &test);
        let reduction = 1.0 - after / before.max(1e-300);
        let ci = block_bootstrap(&resid, &r_new, &test, &mut rng);
        if reduction >= MIN_HELDOUT_REDUCTION && ci.0 > 0.0 {
            accepted_names.push(best.effect);
            accepted.push(Accepted {
                effect: best.effect,
                params: Vec::new(),
                delta_bic: best.delta_bic,
                heldout_before: before,
                heldout_after: after,
                reduction_ci95: ci,
            });
            model = m;
            fit = best_fit.clone();
            resid = r_new;
            continue;
        }
        // Two effects of similar size: each alone leaves the other's
        // residual, so neither cuts the held-out gap by 30 %. Try the best
        // together with the next viable candidate that adds evidence of
        // its own.
        let mut pair = None;
        for s in viable.iter().skip(1) {
            let other = p.candidate(s.0.effect, &with_best);
            let mut m2 = Model {
                effects: m.effects.clone(),
            };
            m2.effects.push(other);
            let Some(f2) = m2.fit(p, &train) else {
                continue;
            };
            let gain = best_fit.bic() - f2.bic();
            let n = m2.effects.len();
            if gain <= MIN_DELTA_BIC || !m2.physical(n - 1, &f2) || !m2.physical(n - 2, &f2) {
                continue;
            }
            let r2 = m2.resid(p, &f2);
            let after2 = rms_of(&r2, &test);
            let red2 = 1.0 - after2 / before.max(1e-300);
            let ci2 = block_bootstrap(&resid, &r2, &test, &mut rng);
            if red2 >= MIN_HELDOUT_REDUCTION && ci2.0 > 0.0 {
                pair = Some((other.name, gain, m2, f2, r2, after2, ci2));
                break;
            }
        }
        if let Some((other, gain, m2, f2, r2, after2, ci2)) = pair {
            for (name, d) in [(best.effect, best.delta_bic), (other, gain)] {
                accepted_names.push(name);
                accepted.push(Accepted {
                    effect: name,
                    params: Vec::new(),
                    delta_bic: d,
                    heldout_before: before,
                    heldout_after: after2,
                    reduction_ci95: ci2,
                });
            }
            model = m2;
            fit = f2;
            resid = r2;
            continue;
        }
        stop_reason = format!(
            "`{}` gains ΔBIC {:.1} on the training runs but reduces the held-out gap by {:.0} % (95 % interval {:.0} … {:.0} %); {:.0} % and an interval above 0 are needed",
            best.effect,
            best.delta_bic,
            100.0 * reduction,
            100.0 * ci.0,
            100.0 * ci.1,
            100.0 * MIN_HELDOUT_REDUCTION
        );
        break;
    }
    // A joint fit's physical parameters replace each effect's alone.
    let joint = p
        .conditional
        .iter()
        .find(|c| accepted_names.contains(&c.given) && accepted_names.contains(&c.effect.name));
    for (k, a) in accepted.iter_mut().enumerate() {
        a.params = model.params_of(k + 1, &fit);
        let physical: Vec<(&'static str, Estimate)> = joint
            .map_or(&p.physical_params, |c| &c.physical)
            .iter()
            .filter(|q| q.0 == a.effect)
            .map(|q| {
                (
                    q.1,
                    Estimate {
                        value: q.2,
                        stderr: q.3,
                    },
                )
            })
            .collect();
        if !physical.is_empty() {
            a.params = physical;
        }
    }
    let verdict = if !ambiguous_between.is_empty() {
        Verdict::Ambiguous
    } else if accepted.is_empty() {
        Verdict::None
    } else {
        Verdict::Accepted
    };
    let gap = [
        rms_of(&resid_before, &train),
        rms_of(&resid, &train),
        rms_of(&resid_before, &test),
        rms_of(&resid, &test),
    ];
    let gap_reduction_ci95 = block_bootstrap(&resid_before, &resid, &test, &mut rng);
    Ok(Analysis {
        verdict,
        runner_up,
        ambiguous_between,
        discriminating_measurement,
        stop_reason,
        base_params: model.params_of(0, &fit),
        steps,
        gates,
        gap,
        gap_reduction_ci95,
        where_: where_disagrees(p, &resid_before),
        accepted,
        resid_before,
        resid_after: resid,
        heldout_runs: held,
    })
}

/// The (run, region) cells with the largest base residual RMS, worst
/// first, at most six.
fn where_disagrees(p: &Problem, r: &[f64]) -> Vec<(String, String, f64)> {
    let mut cells: Vec<((usize, String), (f64, usize))> = Vec::new();
    for ((&run, region), ri) in p.run_of.iter().zip(&p.region_of).zip(r) {
        let key = (run, region.clone());
        match cells.iter_mut().find(|c| c.0 == key) {
            Some(c) => {
                c.1.0 += ri * ri;
                c.1.1 += 1;
            }
            None => cells.push((key, (ri * ri, 1))),
        }
    }
    let mut out: Vec<(String, String, f64)> = cells
        .into_iter()
        .map(|((run, region), (ss, n))| (p.runs[run].clone(), region, (ss / n as f64).sqrt()))
        .collect();
    out.sort_by(|a, b| b.2.total_cmp(&a.2));
    out.truncate(6);
    out
}

/// Builds the problem of a dataset.
///
/// # Errors
/// [`FileError`] for a malformed run file.
pub fn problem(d: &Dataset) -> Result<Problem, FileError> {
    match d.kind {
        Kind::Positioner => positioner::problem(&d.runs),
        Kind::Force => force::problem(&d.runs),
        Kind::Powder => powder::problem(&d.runs, &d.dem),
    }
}

/// A command failure: exit code and message.
#[derive(Debug)]
pub struct Failure {
    /// 2 for a bad dataset, 1 otherwise.
    pub code: u8,
    /// Message.
    pub message: String,
}

/// `recoater discrepancy DATASET_DIR --out REPORT_DIR [--seed N]`.
///
/// # Errors
/// Exit code 2 for a bad dataset (message with file, line and column), 1
/// for anything else (an unfittable base model, no font, I/O).
pub fn run_cmd(dataset: &Path, out: &Path, seed: u64) -> Result<String, Failure> {
    let bad = |e: FileError| Failure {
        code: 2,
        message: e.to_string(),
    };
    let other = |m: String| Failure {
        code: 1,
        message: m,
    };
    let d = load_dataset(dataset).map_err(bad)?;
    let p = problem(&d).map_err(bad)?;
    let a = analyse(&p, seed).map_err(other)?;
    std::fs::create_dir_all(out).map_err(|e| other(format!("{}: {e}", out.display())))?;
    report::write(&d, &p, &a, out).map_err(other)?;
    Ok(format!(
        "{}: verdict {}{}; report in {}",
        d.kind.name(),
        match a.verdict {
            Verdict::Accepted => "accepted",
            Verdict::Ambiguous => "ambiguous",
            Verdict::None => "none",
        },
        if a.accepted.is_empty() {
            String::new()
        } else {
            format!(
                " ({})",
                a.accepted
                    .iter()
                    .map(|x| x.effect)
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        },
        out.display()
    ))
}

/// A run file name the daemon accepts from a request: letters, digits,
/// `.`, `_`, `-`, not starting with `.` — so a run can only name a file
/// inside its own dataset directory.
fn safe_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

/// Runs the workflow on a dataset sent inline —
/// `{"kind": …, "runs": [{"file": …, "protocol": …, "content": "CSV text"}]}`
/// — for `POST /api/v1/discrepancy` and `recoater ctl discrepancy`: the
/// dataset is written to `root/<id>/data`, the report to
/// `root/<id>/report`, and report.json is returned with `id` and
/// `report_dir` added.
///
/// # Errors
/// Code 2 for a bad dataset (file, line and column in the message), 1 for
/// anything else.
pub fn run_inline(
    root: &Path,
    dataset: &serde_json::Value,
    seed: u64,
) -> Result<serde_json::Value, Failure> {
    let bad = |m: String| Failure {
        code: 2,
        message: m,
    };
    let other = |m: String| Failure {
        code: 1,
        message: m,
    };
    let runs = dataset["runs"]
        .as_array()
        .ok_or_else(|| bad("dataset: `runs` must be a list".into()))?;
    let id = format!(
        "{}-{}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis()),
        std::process::id()
    );
    let dir = root.join(&id);
    let data = dir.join("data");
    std::fs::create_dir_all(&data).map_err(|e| other(format!("{}: {e}", data.display())))?;
    let mut listed = Vec::new();
    for (k, r) in runs.iter().enumerate() {
        let name = r["file"].as_str().unwrap_or("");
        if !safe_name(name) {
            return Err(bad(format!(
                "dataset: runs[{k}].file {name:?} must be a plain file name (letters, digits, `.`, `_`, `-`)"
            )));
        }
        let content = r["content"].as_str().ok_or_else(|| {
            bad(format!(
                "dataset: runs[{k}].content must be the file's text"
            ))
        })?;
        std::fs::write(data.join(name), content).map_err(|e| other(format!("{name}: {e}")))?;
        listed.push(
            serde_json::json!({"file": name, "protocol": r["protocol"].as_str().unwrap_or("")}),
        );
    }
    let d = serde_json::json!({"kind": dataset["kind"], "runs": listed});
    let text = serde_json::to_string_pretty(&d).map_err(|e| other(e.to_string()))?;
    std::fs::write(data.join("dataset.json"), text).map_err(|e| other(e.to_string()))?;
    let out = dir.join("report");
    run_cmd(&data, &out, seed)?;
    let text =
        std::fs::read_to_string(out.join("report.json")).map_err(|e| other(e.to_string()))?;
    let mut v: serde_json::Value = serde_json::from_str(&text).map_err(|e| other(e.to_string()))?;
    v["id"] = serde_json::json!(id);
    v["report_dir"] = serde_json::json!(out.display().to_string());
    Ok(v)
}

/// Reads a dataset directory into the inline form of [`run_inline`].
///
/// # Errors
/// Code 2 naming dataset.json or a run file that cannot be read.
pub fn read_inline(dir: &Path) -> Result<serde_json::Value, Failure> {
    let bad = |e: FileError| Failure {
        code: 2,
        message: e.to_string(),
    };
    let d = load_dataset(dir).map_err(bad)?;
    let runs: Vec<serde_json::Value> = d
        .runs
        .iter()
        .map(|r| {
            let content = std::fs::read_to_string(&r.path)
                .map_err(|e| bad(err(&r.path, 0, "-", format!("cannot read: {e}"))))?;
            Ok(serde_json::json!({"file": r.name, "protocol": r.protocol, "content": content}))
        })
        .collect::<Result<_, Failure>>()?;
    Ok(serde_json::json!({"kind": d.kind.name(), "runs": runs}))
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
    fn locate_gives_line_and_column() {
        assert_eq!(
            locate("{\n  \"kind\": \"powder\"\n}", "\"powder\""),
            (2, 11)
        );
    }
}

/// Why stored runs cannot become a dataset.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RunsError {
    /// No run has this id.
    #[error("no run {0}")]
    NotFound(u64),
    /// The runs cannot be compared by the workflow; the message says why.
    #[error("{0}")]
    Unusable(String),
}

/// The inline dataset of [`run_inline`] from stored runs of the history:
/// identification sweeps (kind `identification`, measured with a height
/// gauge) make a `positioner` dataset; weight-calibration sessions (kind
/// `calibration`) and sequences with labelled readings (kind `sequence`)
/// make a `force` dataset. Runs go in the order given (the workflow holds
/// out the later ones). Files named in a run's result are read relative to
/// `data_dir` unless they exist as given.
///
/// # Errors
/// [`RunsError::NotFound`] for an unknown id; [`RunsError::Unusable`]
/// naming the run for one without data files, for a mix of kinds, for a
/// repeated id or an empty list.
pub fn dataset_from_runs(
    store: &crate::runs::RunStore,
    ids: &[u64],
) -> Result<serde_json::Value, RunsError> {
    let bad = |m: String| RunsError::Unusable(m);
    if ids.is_empty() {
        return Err(bad("runs: give at least one run id".into()));
    }
    let mut kind: Option<(Kind, u64)> = None;
    let mut runs = Vec::new();
    for (k, &id) in ids.iter().enumerate() {
        if ids[..k].contains(&id) {
            return Err(bad(format!("runs: run {id} is listed twice")));
        }
        let rec = store.get(id).ok_or(RunsError::NotFound(id))?;
        let result = rec.result.clone().unwrap_or(serde_json::Value::Null);
        let (this, file) = match rec.kind.as_str() {
            "identification" => {
                // A model is fitted only when the sweep has gauge heights.
                if result["model_file"].as_str().is_none() {
                    return Err(bad(format!(
                        "run {id}: the identification sweep has no gauge heights (it ran without a height gauge, or did not finish), so it cannot be compared with the model"
                    )));
                }
                (Kind::Positioner, result["sweep_file"].as_str())
            }
            "calibration" | "sequence" => (Kind::Force, result["readings_file"].as_str()),
            other => {
                return Err(bad(format!(
                    "run {id}: a {other} run holds no positioner sweep or calibration readings; use identification, calibration or sequence runs"
                )));
            }
        };
        let Some(file) = file else {
            return Err(bad(format!(
                "run {id}: its {} run has no data file (no readings were taken)",
                rec.kind
            )));
        };
        match kind {
            Some((k0, first)) if k0 != this => {
                return Err(bad(format!(
                    "runs: run {id} holds {} data but run {first} holds {} data; one dataset has one kind",
                    this.name(),
                    k0.name()
                )));
            }
            None => kind = Some((this, id)),
            _ => {}
        }
        let as_given = PathBuf::from(file);
        let path = if as_given.exists() {
            as_given
        } else {
            store.data_dir().join(file)
        };
        let content = std::fs::read_to_string(&path)
            .map_err(|e| bad(format!("run {id}: {}: {e}", path.display())))?;
        runs.push(serde_json::json!({
            "file": format!("run-{id}.csv"),
            "protocol": format!(
                "run {id} ({}, {})",
                rec.kind,
                rec.started_at.as_deref().unwrap_or(&rec.created_at)
            ),
            "content": content,
        }));
    }
    let kind = kind.expect("at least one run").0;
    Ok(serde_json::json!({"kind": kind.name(), "runs": runs}))
}
