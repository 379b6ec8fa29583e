//! `recoater dem calibrate`: the surface energy that makes the DEM's angles
//! of repose match measured ones (thesis 5.5.3, where γ0 was found by
//! matching funnel simulations to the measured angles of three powders).
//!
//! Inputs: finished studies of the `funnel` (or `repose`) scenario that
//! sweep `surface_energy` — optionally also `rolling` and `powder` — and a
//! CSV of measured angles (`powder,angle_deg,sd_deg,n`, and optionally
//! `simulated_as,gamma_factor`). A measured powder is compared with the
//! DEM's `simulated_as` powder (itself by default) at γ/γ0 = k ·
//! `gamma_factor`: the thesis's Bond-number equivalents (Table 5.3) put
//! the coarse powder at a quarter and the fine one at four times the
//! medium powder's surface energy, so one scale k = γ/γ0 is fitted for
//! all of them.
//!
//! The DEM's mean angle and its standard error are interpolated between
//! the simulated surface energies, linearly in ln γ; k minimises
//! χ²(k) = Σ (A − Â(k·f))² / (σ²/n + s.e.(k·f)²) over the range every
//! powder's simulations cover; the 95 % interval is where χ² stays within
//! 3.84 of its minimum, and, when χ²/dof > 1, also with that rise scaled
//! by χ²/dof (the data disagree with the model beyond their errors: the
//! honest interval is wider). With several `rolling` values each is
//! fitted on its own and the best kept.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;
use statrs::distribution::{ChiSquared, ContinuousCDF};

use crate::fsutil::{WriteError, write_atomic};
use crate::study::{self, Study, StudyError, TaskResult};

/// The thesis's surface energy scale, mJ/m² (γ0).
pub const GAMMA0_MJ_M2: f64 = 0.1;

/// Δχ² of a 95 % interval on one parameter.
const DCHI2_95: f64 = 3.841_458_820_694_124;

/// One measured powder.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Measured {
    /// Sieve range as measured (`45-106`).
    pub powder: String,
    /// Mean angle of repose, degrees.
    pub angle_deg: f64,
    /// Standard deviation of one test, degrees.
    pub sd_deg: f64,
    /// Tests.
    pub n: u32,
    /// Sieve range the DEM ran for it.
    pub simulated_as: String,
    /// Its surface energy relative to the fitted one.
    pub gamma_factor: f64,
}

impl Measured {
    /// Standard error of the measured mean, degrees.
    pub fn se_deg(&self) -> f64 {
        self.sd_deg / f64::from(self.n).sqrt()
    }
}

/// What stops a calibration; nothing is written.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// The measured file cannot be read.
    #[error("{}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A bad line or field in the measured file.
    #[error("{}: line {line}: {message}", path.display())]
    Measured {
        /// The file.
        path: PathBuf,
        /// Line number (1: the header).
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The study directory cannot be used.
    #[error(transparent)]
    Study(#[from] StudyError),
    /// The study does not measure what is fitted.
    #[error("{dir}: {message}")]
    Simulated {
        /// The study directory.
        dir: String,
        /// What is missing.
        message: String,
    },
    /// The plot could not be drawn.
    #[error("calibration plot: {0}")]
    Plot(String),
    /// An output could not be written.
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// Reads the measured angles: CSV with a header naming at least
/// `powder,angle_deg,sd_deg,n` (also `simulated_as`, `gamma_factor`);
/// lines starting with `#` are comments.
///
/// # Errors
/// [`CalibrateError::Read`] or [`CalibrateError::Measured`] naming the
/// line and field.
pub fn read_measured(path: &Path) -> Result<Vec<Measured>, CalibrateError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibrateError::Read {
        path: path.into(),
        source,
    })?;
    let bad = |line: usize, message: String| CalibrateError::Measured {
        path: path.into(),
        line,
        message,
    };
    let mut rows = csv::ReaderBuilder::new()
        .comment(Some(b'#'))
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    let header = rows.headers().map_err(|e| bad(1, e.to_string()))?.clone();
    let known = [
        "powder",
        "angle_deg",
        "sd_deg",
        "n",
        "simulated_as",
        "gamma_factor",
    ];
    if let Some(h) = header.iter().find(|h| !known.contains(h)) {
        return Err(bad(
            1,
            format!("unknown column {h:?} (known: {})", known.join(", ")),
        ));
    }
    let col = |name: &str| header.iter().position(|h| h == name);
    let [powder, angle, sd, n] = ["powder", "angle_deg", "sd_deg", "n"].map(col);
    let (Some(powder), Some(angle), Some(sd), Some(n)) = (powder, angle, sd, n) else {
        return Err(bad(
            1,
            "the header needs powder, angle_deg, sd_deg and n".into(),
        ));
    };
    let (sim, factor) = (col("simulated_as"), col("gamma_factor"));
    let mut out: Vec<Measured> = Vec::new();
    for rec in rows.records() {
        let rec = rec.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line() as usize);
            bad(line, e.to_string())
        })?;
        let line = rec.position().map_or(0, |p| p.line() as usize);
        let field = |i: usize| rec.get(i).unwrap_or("");
        let number = |i: usize, name: &str, ok: fn(f64) -> bool, want: &str| {
            let text = field(i);
            match text.parse::<f64>() {
                Ok(v) if v.is_finite() && ok(v) => Ok(v),
                _ => Err(bad(line, format!("{name} {text:?}: must be {want}"))),
            }
        };
        let p = field(powder).to_string();
        dem::SizeSpec::parse_sieve(&p).map_err(|e| bad(line, format!("powder: {e}")))?;
        let m = Measured {
            angle_deg: number(angle, "angle_deg", |v| v > 0.0 && v < 90.0, "in (0, 90)")?,
            sd_deg: number(sd, "sd_deg", |v| v > 0.0, "> 0")?,
            n: {
                let text = field(n);
                match text.parse::<u32>() {
                    Ok(k) if k >= 1 => k,
                    _ => return Err(bad(line, format!("n {text:?}: must be a count ≥ 1"))),
                }
            },
            simulated_as: match sim.map(field).filter(|s| !s.is_empty()) {
                Some(s) => {
                    dem::SizeSpec::parse_sieve(s)
                        .map_err(|e| bad(line, format!("simulated_as: {e}")))?;
                    powder_key(s)
                }
                None => powder_key(&p),
            },
            gamma_factor: match factor.filter(|&i| !field(i).is_empty()) {
                Some(i) => number(i, "gamma_factor", |v| v > 0.0, "> 0")?,
                None => 1.0,
            },
            powder: p,
        };
        if out.iter().any(|o| o.powder == m.powder) {
            return Err(bad(line, format!("powder {} given twice", m.powder)));
        }
        out.push(m);
    }
    if out.is_empty() {
        return Err(bad(1, "no measured powder".into()));
    }
    Ok(out)
}

/// The DEM's angle at one surface energy: mean and standard error over
/// the seeds that gave one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SimPoint {
    /// γ/γ0.
    pub gamma_ratio: f64,
    /// Mean angle, degrees.
    pub mean_deg: f64,
    /// Its standard error, degrees (0 with one seed).
    pub se_deg: f64,
    /// Seeds with an angle.
    pub n: usize,
    /// Seeds left out: the heap did not complete, or no angle.
    pub left_out: usize,
}

/// The DEM's angles of one simulated powder at one rolling resistance,
/// by surface energy (γ > 0, ascending).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Curve {
    /// Sieve range simulated.
    pub powder: String,
    /// Rolling resistance μ_r.
    pub rolling: f64,
    /// The points.
    pub points: Vec<SimPoint>,
}

impl Curve {
    /// Mean and variance of the mean at `g`, linear in ln γ between the
    /// simulated values; `None` outside them.
    pub fn at(&self, g: f64) -> Option<(f64, f64)> {
        let pts = &self.points;
        let (first, last) = (pts.first()?, pts.last()?);
        if !(g >= first.gamma_ratio && g <= last.gamma_ratio) {
            return None;
        }
        let k = pts
            .windows(2)
            .position(|w| g <= w[1].gamma_ratio)
            .unwrap_or(0);
        if pts.len() == 1 {
            return Some((first.mean_deg, first.se_deg.powi(2)));
        }
        let (a, b) = (&pts[k], &pts[k + 1]);
        let t = (g.ln() - a.gamma_ratio.ln()) / (b.gamma_ratio.ln() - a.gamma_ratio.ln());
        let lerp = |x: f64, y: f64| x + t * (y - x);
        Some((
            lerp(a.mean_deg, b.mean_deg),
            lerp(a.se_deg.powi(2), b.se_deg.powi(2)),
        ))
    }
}

/// Angles by (powder, γ/γ0, μ_r): those measured, and how many runs were
/// left out.
type Runs = BTreeMap<(String, u64, u64), (f64, f64, Vec<f64>, usize)>;

/// The DEM's side of the comparison, read from finished studies and from
/// single runs' directories (`recoater dem funnel … --out DIR`, which hold
/// a `metrics.json`); runs of the same powder, surface energy and rolling
/// resistance are pooled wherever they come from.
///
/// # Errors
/// [`CalibrateError::Study`] when a directory is neither a study's nor a
/// run's; [`CalibrateError::Simulated`] when a study does not sweep the
/// surface energy, a study or run lacks the metric, or none has a
/// finished run.
pub fn read_curves(dirs: &[PathBuf], metric: &str) -> Result<Vec<Curve>, CalibrateError> {
    let mut seen = std::collections::BTreeSet::new();
    for dir in dirs {
        let real = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.clone());
        if !seen.insert(real) {
            return Err(CalibrateError::Simulated {
                dir: dir.display().to_string(),
                message: "study given twice (its runs would count twice)".into(),
            });
        }
    }
    let mut groups = Runs::new();
    for dir in dirs {
        if !dir.join("study.toml").exists() && dir.join("metrics.json").is_file() {
            read_run(dir, metric, &mut groups)?;
        } else {
            read_runs(dir, metric, &mut groups)?;
        }
    }
    let mut curves: Vec<Curve> = Vec::new();
    summarise(groups, &mut curves);
    if curves.is_empty() {
        return Err(CalibrateError::Simulated {
            dir: dirs
                .iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            message: format!("no finished task with a {metric} at a surface energy > 0"),
        });
    }
    Ok(curves)
}

/// Adds the finished runs of the study in `dir` to `groups`.
fn read_runs(dir: &Path, metric: &str, groups: &mut Runs) -> Result<(), CalibrateError> {
    let study = Study::load(&dir.join("study.toml"))?;
    let missing = |message: String| CalibrateError::Simulated {
        dir: dir.display().to_string(),
        message,
    };
    if !matches!(
        study.scenario,
        dem::ScenarioKind::Funnel | dem::ScenarioKind::Repose
    ) {
        return Err(missing(format!(
            "a {} study measures no angle of repose (funnel or repose needed)",
            study.scenario.name()
        )));
    }
    if !study.metrics.iter().any(|m| m == metric) {
        return Err(missing(format!(
            "the study keeps no {metric} (its metrics: {})",
            study.metrics.join(", ")
        )));
    }
    if !study.sweep.contains_key("surface_energy") {
        return Err(missing(
            "the study does not sweep surface_energy, so there is nothing to fit".into(),
        ));
    }
    let tasks = study.tasks().map_err(StudyError::Tasks)?;
    let progress = study::progress(dir, &tasks, &study.hash());
    let defaults = dem::PowderSettings::default();
    let value = |r: &TaskResult, key: &str| -> Option<toml::Value> {
        r.params.get(key).or_else(|| study.fixed.get(key)).cloned()
    };
    let number = |v: Option<toml::Value>, default: f64| match v {
        Some(toml::Value::Float(x)) => x,
        Some(toml::Value::Integer(i)) => i as f64,
        Some(other) => other.to_string().parse().unwrap_or(f64::NAN),
        None => default,
    };
    for r in &progress.done {
        let powder = powder_key(&match value(r, "powder") {
            Some(toml::Value::String(s)) => s,
            Some(other) => other.to_string(),
            None => defaults.powder.clone(),
        });
        let gamma = number(value(r, "surface_energy"), defaults.surface_energy);
        let rolling = number(value(r, "rolling"), defaults.rolling);
        if gamma.is_nan() || gamma <= 0.0 {
            continue;
        }
        let e = groups
            .entry((powder, gamma.to_bits(), rolling.to_bits()))
            .or_insert((gamma, rolling, Vec::new(), 0));
        let complete = r.metrics.get("complete").is_none_or(|&c| c > 0.5);
        match r.metrics.get(metric) {
            Some(&a) if complete && a.is_finite() => e.2.push(a),
            _ => e.3 += 1,
        }
    }
    Ok(())
}

/// One name for one sieve range, so that `coarse` in a study, `45-106`
/// in the measured file and a run's `45–106 µm` sieve pool together.
fn powder_key(name: &str) -> String {
    match dem::SizeSpec::parse_sieve(name) {
        Ok(dem::SizeSpec::Sieve {
            min_um,
            max_um,
            mean_um,
        }) => sieve_key(min_um, max_um, mean_um),
        _ => name.trim().to_string(),
    }
}

/// `MIN-MAX`, or `MIN-MAX/MEAN` when the mean is not the one `MIN-MAX`
/// alone stands for, so that a range with another mean pools apart.
fn sieve_key(min_um: f64, max_um: f64, mean_um: f64) -> String {
    let range = format!("{min_um}-{max_um}");
    match dem::SizeSpec::parse_sieve(&range) {
        Ok(dem::SizeSpec::Sieve { mean_um: m, .. }) if m == mean_um => range,
        _ => format!("{range}/{mean_um}"),
    }
}

/// Adds the run in `dir` (a `metrics.json` written by `recoater dem
/// funnel` or `repose`, with the parameters it ran) to `groups`.
fn read_run(dir: &Path, metric: &str, groups: &mut Runs) -> Result<(), CalibrateError> {
    let bad = |message: String| CalibrateError::Simulated {
        dir: dir.display().to_string(),
        message,
    };
    let path = dir.join("metrics.json");
    let text = std::fs::read_to_string(&path).map_err(|source| CalibrateError::Read {
        path: path.clone(),
        source,
    })?;
    let run: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| bad(format!("metrics.json is not a run's metrics: {e}")))?;
    let params = &run["params"];
    let powder: dem::SizeSpec = serde_json::from_value(params["powder"].clone())
        .map_err(|e| bad(format!("metrics.json: params.powder: {e}")))?;
    let dem::SizeSpec::Sieve {
        min_um,
        max_um,
        mean_um,
    } = powder
    else {
        return Err(bad(
            "metrics.json: the run's powder is not a sieve range, which the measured file names"
                .into(),
        ));
    };
    let contact = |key: &str| params["contact"][key].as_f64();
    let (Some(gamma), Some(rolling)) =
        (contact("surface_energy_ratio"), contact("rolling_friction"))
    else {
        return Err(bad(
            "metrics.json: params.contact lacks surface_energy_ratio or rolling_friction (not a funnel or repose run)".into(),
        ));
    };
    let Some(value) = run.get(metric) else {
        return Err(bad(format!(
            "metrics.json has no {metric} (not a funnel or repose run, or a repose run asked for a funnel metric)"
        )));
    };
    if !(gamma.is_finite() && gamma > 0.0) {
        return Ok(());
    }
    let e = groups
        .entry((
            sieve_key(min_um, max_um, mean_um),
            gamma.to_bits(),
            rolling.to_bits(),
        ))
        .or_insert((gamma, rolling, Vec::new(), 0));
    let complete = run.get("complete").and_then(serde_json::Value::as_bool) != Some(false);
    match value.as_f64() {
        Some(a) if complete && a.is_finite() => e.2.push(a),
        _ => e.3 += 1,
    }
    Ok(())
}

/// Summaries of the pooled runs, one curve per powder and μ_r.
fn summarise(groups: Runs, curves: &mut Vec<Curve>) {
    for ((powder, _, _), (gamma, rolling, angles, left_out)) in groups {
        let n = angles.len();
        if n == 0 {
            continue;
        }
        let mean = angles.iter().sum::<f64>() / n as f64;
        let se = if n > 1 {
            (angles.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / (n - 1) as f64 / n as f64)
                .sqrt()
        } else {
            0.0
        };
        let p = SimPoint {
            gamma_ratio: gamma,
            mean_deg: mean,
            se_deg: se,
            n,
            left_out,
        };
        match curves
            .iter_mut()
            .find(|c| c.powder == powder && c.rolling == rolling)
        {
            Some(c) => c.points.push(p),
            None => curves.push(Curve {
                powder,
                rolling,
                points: vec![p],
            }),
        }
    }
    for c in curves {
        c.points
            .sort_by(|a, b| a.gamma_ratio.total_cmp(&b.gamma_ratio));
    }
}

/// One powder's comparison at the fitted surface energy.
#[derive(Debug, Clone, Serialize)]
pub struct Residual {
    /// Sieve range measured.
    pub powder: String,
    /// Measured mean, degrees.
    pub measured_deg: f64,
    /// Its standard error, degrees.
    pub measured_se_deg: f64,
    /// Sieve range simulated for it, and at what γ/γ0.
    pub simulated_as: String,
    /// γ/γ0 of its simulation at the fit.
    pub gamma_ratio: f64,
    /// The DEM's angle there, degrees.
    pub predicted_deg: f64,
    /// Its standard error, degrees.
    pub predicted_se_deg: f64,
    /// Measured − predicted, degrees.
    pub residual_deg: f64,
    /// The residual over its combined standard error.
    pub pull: f64,
}

/// The fit at one rolling resistance.
#[derive(Debug, Clone, Serialize)]
pub struct Fit {
    /// Rolling resistance μ_r of the simulations used.
    pub rolling: f64,
    /// Fitted γ/γ0 (of a powder with `gamma_factor` 1).
    pub gamma_ratio: f64,
    /// The same as a surface energy, mJ/m².
    pub gamma_mj_m2: f64,
    /// 95 % interval of γ/γ0 (Δχ² = 3.84).
    pub ci95: (f64, f64),
    /// 95 % interval with Δχ² scaled by χ²/dof when that exceeds 1.
    pub ci95_scaled: (f64, f64),
    /// Whether an interval reaches the end of the simulated range.
    pub interval_open: bool,
    /// γ/γ0 range every powder's simulations cover.
    pub range: (f64, f64),
    /// χ² at the fit.
    pub chi2: f64,
    /// Degrees of freedom (powders − 1).
    pub dof: usize,
    /// Probability of a χ² at least this large if one γ explains every
    /// powder (None without a degree of freedom).
    pub p_value: Option<f64>,
    /// Per powder.
    pub residuals: Vec<Residual>,
}

/// χ² of the measured powders against their `curves` at scale `k`, with the
/// residuals; `None` where a powder falls outside its curve.
fn chi2_at(m: &[Measured], curves: &[&Curve], k: f64) -> Option<(f64, Vec<Residual>)> {
    let mut chi2 = 0.0;
    let mut res = Vec::with_capacity(m.len());
    for (p, c) in m.iter().zip(curves) {
        let g = k * p.gamma_factor;
        let (pred, var) = c.at(g)?;
        let se = (p.se_deg().powi(2) + var).sqrt();
        let r = p.angle_deg - pred;
        chi2 += (r / se).powi(2);
        res.push(Residual {
            powder: p.powder.clone(),
            measured_deg: p.angle_deg,
            measured_se_deg: p.se_deg(),
            simulated_as: c.powder.clone(),
            gamma_ratio: g,
            predicted_deg: pred,
            predicted_se_deg: var.sqrt(),
            residual_deg: r,
            pull: r / se,
        });
    }
    Some((chi2, res))
}

/// Steps of the scan over ln k.
const SCAN: usize = 4000;

/// Fits k to the measured powders with the curves at one rolling
/// resistance; `None` when some powder has no curve or no k lies inside
/// every powder's simulated range.
pub fn fit(m: &[Measured], curves: &[Curve], rolling: f64) -> Option<Fit> {
    let mine: Vec<&Curve> = m
        .iter()
        .map(|p| {
            curves
                .iter()
                .find(|c| c.powder == p.simulated_as && c.rolling == rolling)
        })
        .collect::<Option<_>>()?;
    let lo = m
        .iter()
        .zip(&mine)
        .map(|(p, c)| c.points[0].gamma_ratio / p.gamma_factor)
        .fold(0.0f64, f64::max);
    let hi = m
        .iter()
        .zip(&mine)
        .map(|(p, c)| c.points.last().expect("a point").gamma_ratio / p.gamma_factor)
        .fold(f64::INFINITY, f64::min);
    if lo.is_nan() || hi.is_nan() || lo > hi || mine.iter().any(|c| c.points.len() < 2) {
        return None;
    }
    let ks: Vec<f64> = (0..=SCAN)
        .map(|i| (lo.ln() + (hi.ln() - lo.ln()) * i as f64 / SCAN as f64).exp())
        .map(|k: f64| k.clamp(lo, hi))
        .collect();
    let chi: Vec<f64> = ks
        .iter()
        .map(|&k| chi2_at(m, &mine, k).map_or(f64::INFINITY, |c| c.0))
        .collect();
    let best = (0..chi.len()).min_by(|&a, &b| chi[a].total_cmp(&chi[b]))?;
    let (chi2, residuals) = chi2_at(m, &mine, ks[best])?;
    let dof = m.len() - 1;
    let interval = |rise: f64| {
        let within = |i: usize| chi[i] <= chi2 + rise;
        let mut a = best;
        while a > 0 && within(a - 1) {
            a -= 1;
        }
        let mut b = best;
        while b + 1 < chi.len() && within(b + 1) {
            b += 1;
        }
        ((ks[a], ks[b]), a == 0 || b + 1 == chi.len())
    };
    let (ci95, open) = interval(DCHI2_95);
    let birge = if dof > 0 {
        (chi2 / dof as f64).max(1.0)
    } else {
        1.0
    };
    let (ci95_scaled, open_scaled) = interval(DCHI2_95 * birge);
    Some(Fit {
        rolling,
        gamma_ratio: ks[best],
        gamma_mj_m2: ks[best] * GAMMA0_MJ_M2,
        ci95,
        ci95_scaled,
        interval_open: open || open_scaled,
        range: (lo, hi),
        chi2,
        dof,
        p_value: (dof > 0).then(|| ChiSquared::new(dof as f64).expect("dof > 0").sf(chi2)),
        residuals,
    })
}

/// Everything `recoater dem calibrate` writes to `calibration.json`.
#[derive(Debug, Serialize)]
pub struct Calibration {
    /// The metric fitted (`angle_deg`: a line through each flank;
    /// `steepest_deg`: the flanks' steepest slope, as the thesis measured;
    /// `base_angle_deg`: the fixed-base angle).
    pub metric: String,
    /// The measured powders.
    pub measured: Vec<Measured>,
    /// The DEM's curves used.
    pub simulated: Vec<Curve>,
    /// The best fit (least χ² over the rolling resistances simulated).
    pub best: Fit,
    /// The fit at each rolling resistance simulated.
    pub fits: Vec<Fit>,
    /// One sentence on whether one surface energy explains every powder.
    pub verdict: String,
}

/// Runs the calibration and writes `calibration.json` and
/// `calibration.svg` into `out`; returns a summary line.
///
/// # Errors
/// A [`CalibrateError`]; nothing is written then.
pub fn calibrate(
    studies: &[PathBuf],
    measured: &Path,
    metric: &str,
    out: &Path,
) -> Result<(Calibration, String), CalibrateError> {
    let m = read_measured(measured)?;
    let curves = read_curves(studies, metric)?;
    let dirs = studies
        .iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let simulated = |p: &Measured| curves.iter().any(|c| c.powder == p.simulated_as);
    if let Some(p) = m.iter().find(|p| !simulated(p)) {
        return Err(CalibrateError::Simulated {
            dir: dirs.clone(),
            message: format!(
                "no simulation of {} (for the measured {}); simulated: {}",
                p.simulated_as,
                p.powder,
                curves
                    .iter()
                    .map(|c| c.powder.as_str())
                    .collect::<std::collections::BTreeSet<_>>()
                    .into_iter()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        });
    }
    let mut rollings: Vec<f64> = curves.iter().map(|c| c.rolling).collect();
    rollings.sort_by(f64::total_cmp);
    rollings.dedup();
    let fits: Vec<Fit> = rollings
        .iter()
        .filter_map(|&r| fit(&m, &curves, r))
        .collect();
    let Some(best) = fits
        .iter()
        .min_by(|a, b| a.chi2.total_cmp(&b.chi2))
        .cloned()
    else {
        return Err(CalibrateError::Simulated {
            dir: dirs.clone(),
            message: format!(
                "no surface energy lies inside the simulated range of every powder at one rolling resistance (each needs two or more simulated surface energies > 0 around the fit); the scale γ/γ0 each powder's runs allow: {}",
                coverage(&m, &curves)
            ),
        });
    };
    let verdict = verdict(&best);
    let c = Calibration {
        metric: metric.into(),
        measured: m,
        simulated: curves,
        best,
        fits,
        verdict,
    };
    let svg = plot(&c)?;
    let json = serde_json::to_vec_pretty(&c).expect("serializes");
    // An output directory that cannot be made is a write failure (exit 1),
    // not bad input.
    std::fs::create_dir_all(out).map_err(|source| WriteError {
        path: out.to_path_buf(),
        source,
    })?;
    write_atomic(&out.join("calibration.svg"), svg.as_bytes())?;
    write_atomic(&out.join("calibration.json"), &json)?;
    let b = &c.best;
    let line = format!(
        "γ/γ0 = {:.3} (95 %: {:.3} … {:.3}{}), γ = {:.4} mJ/m² at μ_r {}; χ² {:.1} on {} dof{}; {}",
        b.gamma_ratio,
        b.ci95.0,
        b.ci95.1,
        if b.ci95_scaled != b.ci95 {
            format!(
                ", scaled by χ²/dof: {:.3} … {:.3}",
                b.ci95_scaled.0, b.ci95_scaled.1
            )
        } else {
            String::new()
        },
        b.gamma_mj_m2,
        b.rolling,
        b.chi2,
        b.dof,
        b.p_value
            .map(|p| format!(" (p {p:.2e})"))
            .unwrap_or_default(),
        c.verdict
    );
    Ok((c, line))
}

/// For an error: the range of the fitted γ/γ0 each measured powder's
/// simulations cover, at each rolling resistance.
fn coverage(m: &[Measured], curves: &[Curve]) -> String {
    curves
        .iter()
        .flat_map(|c| {
            m.iter()
                .filter(move |p| p.simulated_as == c.powder)
                .map(move |p| {
                    let (lo, hi) = (
                        c.points[0].gamma_ratio / p.gamma_factor,
                        c.points[c.points.len() - 1].gamma_ratio / p.gamma_factor,
                    );
                    if c.points.len() < 2 {
                        format!("{} (μ_r {}): one surface energy only", p.powder, c.rolling)
                    } else {
                        format!("{} (μ_r {}): {lo:.3} … {hi:.3}", p.powder, c.rolling)
                    }
                })
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Whether one surface energy explains every powder, and if not, which
/// powder's residual says most.
fn verdict(f: &Fit) -> String {
    let worst = f
        .residuals
        .iter()
        .max_by(|a, b| a.pull.abs().total_cmp(&b.pull.abs()));
    match (f.p_value, worst) {
        (Some(p), Some(w)) if p < 0.05 => format!(
            "one surface energy does not explain every powder (p {p:.2e}); the largest residual is {} at {:+.1}° (measured − DEM, {:+.1} σ){}",
            w.powder,
            w.residual_deg,
            w.pull,
            if f.interval_open {
                "; the fit reaches the end of the simulated range"
            } else {
                ""
            }
        ),
        (Some(p), _) => {
            format!("one surface energy explains every powder within the errors (p {p:.2})")
        }
        (None, _) => "one powder: the fit matches it exactly and tests nothing".into(),
    }
}

/// The calibration plot: each simulated powder's angle against γ/γ0 (mean
/// ± s.e.), and each measured powder at the γ/γ0 the fit puts it
/// (measured mean ± one test's σ).
fn plot(c: &Calibration) -> Result<String, CalibrateError> {
    use plotters::prelude::*;
    crate::plot::register_font().map_err(|e| CalibrateError::Plot(e.to_string()))?;
    let mut svg = String::new();
    let shown: Vec<&Curve> = c
        .simulated
        .iter()
        .filter(|k| k.rolling == c.best.rolling)
        .collect();
    let xs = shown
        .iter()
        .flat_map(|k| k.points.iter().map(|p| p.gamma_ratio));
    let (x0, x1) = xs.fold((f64::INFINITY, 0.0f64), |a, x| (a.0.min(x), a.1.max(x)));
    let ys = shown
        .iter()
        .flat_map(|k| k.points.iter().map(|p| p.mean_deg))
        .chain(c.measured.iter().map(|m| m.angle_deg));
    let (y0, y1) = ys.fold((90.0f64, 0.0f64), |a, y| (a.0.min(y), a.1.max(y)));
    {
        let root = SVGBackend::with_string(&mut svg, (900, 560)).into_drawing_area();
        let draw = || -> Result<(), Box<dyn std::error::Error>> {
            root.fill(&WHITE)?;
            let mut chart = ChartBuilder::on(&root)
                .caption(
                    format!(
                        "{}: γ/γ0 = {:.3} (95 %: {:.3} … {:.3}), χ² {:.1} on {} dof",
                        c.metric,
                        c.best.gamma_ratio,
                        c.best.ci95_scaled.0,
                        c.best.ci95_scaled.1,
                        c.best.chi2,
                        c.best.dof
                    ),
                    ("sans-serif", 18),
                )
                .margin(14)
                .x_label_area_size(44)
                .y_label_area_size(60)
                .build_cartesian_2d(
                    ((x0 / 1.3)..(x1 * 1.3)).log_scale(),
                    (y0 - 8.0).max(0.0)..(y1 + 8.0).min(90.0),
                )?;
            chart
                .configure_mesh()
                .x_desc("γ/γ0 of the simulated powder")
                .y_desc("angle of repose, °")
                // Log-axis ticks carry binary rounding (0.30000000000000004).
                .x_label_formatter(&|x| format!("{}", (x * 1e6).round() / 1e6))
                .draw()?;
            let palette = [
                RGBColor(31, 95, 191),
                RGBColor(209, 73, 91),
                RGBColor(46, 125, 50),
                RGBColor(178, 106, 0),
            ];
            for (k, curve) in shown.iter().enumerate() {
                let color = palette[k % palette.len()];
                chart
                    .draw_series(LineSeries::new(
                        curve.points.iter().map(|p| (p.gamma_ratio, p.mean_deg)),
                        color.stroke_width(2),
                    ))?
                    .label(format!(
                        "DEM {} (μ_r {}), mean ± s.e.",
                        curve.powder, curve.rolling
                    ))
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2))
                    });
                chart.draw_series(curve.points.iter().map(|p| {
                    ErrorBar::new_vertical(
                        p.gamma_ratio,
                        p.mean_deg - p.se_deg,
                        p.mean_deg,
                        p.mean_deg + p.se_deg,
                        color.filled(),
                        6,
                    )
                }))?;
            }
            let black = RGBColor(20, 20, 20);
            chart
                .draw_series(c.best.residuals.iter().zip(&c.measured).map(|(r, m)| {
                    ErrorBar::new_vertical(
                        r.gamma_ratio,
                        m.angle_deg - m.sd_deg,
                        m.angle_deg,
                        m.angle_deg + m.sd_deg,
                        black.stroke_width(2),
                        10,
                    )
                }))?
                .label("measured, mean ± σ, at the fitted γ")
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, black.filled()));
            chart.draw_series(c.best.residuals.iter().map(|r| {
                Text::new(
                    format!("{} µm", r.powder),
                    (r.gamma_ratio * 1.05, r.measured_deg + 1.0),
                    ("sans-serif", 14),
                )
            }))?;
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .border_style(BLACK)
                .background_style(WHITE)
                .draw()?;
            root.present()?;
            Ok(())
        };
        draw().map_err(|e| CalibrateError::Plot(e.to_string()))?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(powder: &str, pts: &[(f64, f64, f64)]) -> Curve {
        Curve {
            powder: powder.into(),
            rolling: 0.1,
            points: pts
                .iter()
                .map(|&(g, m, se)| SimPoint {
                    gamma_ratio: g,
                    mean_deg: m,
                    se_deg: se,
                    n: 4,
                    left_out: 0,
                })
                .collect(),
        }
    }

    fn measured(powder: &str, angle: f64, factor: f64) -> Measured {
        Measured {
            powder: powder.into(),
            angle_deg: angle,
            sd_deg: 2.0,
            n: 16,
            simulated_as: "15-45".into(),
            gamma_factor: factor,
        }
    }

    #[test]
    fn a_sieve_range_pools_by_its_limits_and_mean() {
        assert_eq!(powder_key("coarse"), "45-106");
        assert_eq!(powder_key("45-106"), sieve_key(45.0, 106.0, 72.0));
        assert_eq!(powder_key("20-40"), sieve_key(20.0, 40.0, 30.0));
        // Another mean is another powder.
        assert_eq!(powder_key("45-106/80"), "45-106/80");
        assert_eq!(sieve_key(20.0, 40.0, 25.0), "20-40/25");
    }

    #[test]
    fn interpolation_is_linear_in_the_log_of_the_surface_energy() {
        let c = curve(
            "15-45",
            &[(0.25, 30.0, 1.0), (1.0, 40.0, 2.0), (4.0, 60.0, 1.0)],
        );
        // ln 0.5 is half-way between ln 0.25 and ln 1.
        let (m, v) = c.at(0.5).unwrap();
        assert!((m - 35.0).abs() < 1e-12, "{m}");
        assert!((v - 2.5).abs() < 1e-12, "{v}");
        assert_eq!(c.at(1.0).unwrap().0, 40.0);
        assert!((c.at(2.0).unwrap().0 - 50.0).abs() < 1e-12);
        assert!(c.at(0.2).is_none() && c.at(4.1).is_none());
    }

    /// Angles that lie on the curve at k = 1.6 for every powder: the fit
    /// finds 1.6 with χ² ≈ 0, and its interval is where the χ² of the
    /// three terms, each (ΔA / σ_A)², rises by 3.84.
    #[test]
    fn a_consistent_set_is_fitted_exactly_with_its_interval() {
        // A = 40 + 10 log2 γ: slope 10° per doubling.
        let pts: Vec<(f64, f64, f64)> = [0.0625, 0.25, 1.0, 4.0, 16.0]
            .iter()
            .map(|&g: &f64| (g, 40.0 + 10.0 * g.log2(), 0.0))
            .collect();
        let c = vec![curve("15-45", &pts)];
        let k: f64 = 1.6;
        let a = |f: f64| 40.0 + 10.0 * (k * f).log2();
        let m = vec![
            measured("45-106", a(0.25), 0.25),
            measured("15-45", a(1.0), 1.0),
            measured("0-25", a(4.0), 4.0),
        ];
        let f = fit(&m, &c, 0.1).unwrap();
        assert!((f.gamma_ratio / k - 1.0).abs() < 2e-3, "{}", f.gamma_ratio);
        assert!(f.chi2 < 1e-4, "{}", f.chi2);
        assert_eq!(f.dof, 2);
        assert!(f.p_value.unwrap() > 0.99);
        // Each term: (10 log2(k'/k) / σ_A)², σ_A = 2/4 = 0.5°; three
        // terms: Δχ² = 3 · 400 (log2 k'/k)² = 3.84 → log2(k'/k) = ±0.0566.
        let half = (3.841_458_820_694_124f64 / 1200.0).sqrt();
        let want = (k * 2f64.powf(-half), k * 2f64.powf(half));
        assert!(
            (f.ci95.0 / want.0 - 1.0).abs() < 3e-3,
            "{:?} {want:?}",
            f.ci95
        );
        assert!(
            (f.ci95.1 / want.1 - 1.0).abs() < 3e-3,
            "{:?} {want:?}",
            f.ci95
        );
        assert_eq!(f.ci95_scaled, f.ci95);
        assert!(!f.interval_open);
    }

    /// Angles one surface energy cannot explain: a large χ², a small
    /// p-value, the scaled interval wider than the plain one, and the
    /// verdict naming the powder furthest off.
    #[test]
    fn an_inconsistent_set_is_called_so() {
        let pts: Vec<(f64, f64, f64)> = [0.0625, 0.25, 1.0, 4.0, 16.0]
            .iter()
            .map(|&g: &f64| (g, 40.0 + 10.0 * g.log2(), 0.5))
            .collect();
        let c = vec![curve("15-45", &pts)];
        let m = vec![
            measured("45-106", 20.0, 0.25),
            measured("15-45", 40.0, 1.0),
            measured("0-25", 75.0, 4.0),
        ];
        let f = fit(&m, &c, 0.1).unwrap();
        assert!(f.chi2 > 50.0 && f.p_value.unwrap() < 1e-6, "{f:?}");
        assert!(f.ci95_scaled.0 < f.ci95.0 && f.ci95_scaled.1 > f.ci95.1);
        let v = verdict(&f);
        assert!(v.contains("does not explain"), "{v}");
        assert!(v.contains("0-25") || v.contains("45-106"), "{v}");
    }

    #[test]
    fn no_fit_outside_what_was_simulated() {
        let c = vec![curve("15-45", &[(0.5, 30.0, 1.0), (2.0, 40.0, 1.0)])];
        // The coarse powder at a quarter and the fine at four times: no k
        // puts both inside 0.5 … 2.
        let m = vec![measured("45-106", 33.0, 0.25), measured("0-25", 63.0, 4.0)];
        assert!(fit(&m, &c, 0.1).is_none());
        // Another rolling resistance was not simulated.
        assert!(fit(&m[..1], &c, 0.2).is_none());
    }
}
