//! `recoater dem crosscheck`: one scenario on the embedded DEM and on
//! LIGGGHTS, several seeds each, the metrics side by side with their seed
//! scatter and a verdict (docs/dem.md, "Running a scenario in LIGGGHTS").
//!
//! Both codes start each seed from the same particles (the export hands
//! LIGGGHTS the embedded run's column fill) and are measured by the same
//! code ([`dem::repose::measure_heap`]); what differs is the contact
//! law's implementation and the mapping the export states
//! ([`crate::liggghts`]). Two means agree when they differ by at most
//! twice their combined standard error (about 95 % for normal scatter).

use std::path::{Path, PathBuf};
use std::process::Command;

use std::collections::BTreeMap;

use dem::{RecoatParams, ReposeParams, run_recoat, run_repose};
use serde::Serialize;

use crate::liggghts::{self, Imported, LiggghtsError};

/// What went wrong.
#[derive(Debug, thiserror::Error)]
pub enum CrosscheckError {
    /// A bad setting (nothing was run).
    #[error("{0}")]
    Setting(String),
    /// LIGGGHTS could not be started or failed.
    #[error("{0}")]
    Engine(String),
    /// An output file could not be written.
    #[error("{0}")]
    Write(String),
}

/// How to run LIGGGHTS: the program (`RECOATER_LIGGGHTS`, default
/// `liggghts`) and, for more than one rank, `mpirun` (`RECOATER_MPIRUN`).
#[derive(Debug, Clone)]
pub struct Engine {
    /// MPI ranks (1: no mpirun).
    pub ranks: u32,
}

impl Engine {
    /// Runs the deck in `dir`, its screen output to `dir/screen.txt`.
    ///
    /// # Errors
    /// [`CrosscheckError::Engine`] naming the program and how it failed.
    pub fn run(&self, dir: &Path) -> Result<(), CrosscheckError> {
        let liggghts = std::env::var("RECOATER_LIGGGHTS").unwrap_or_else(|_| "liggghts".into());
        let mut cmd = if self.ranks <= 1 {
            Command::new(&liggghts)
        } else {
            let mpirun = std::env::var("RECOATER_MPIRUN").unwrap_or_else(|_| "mpirun".into());
            let mut c = Command::new(mpirun);
            c.arg("-np").arg(self.ranks.to_string()).arg(&liggghts);
            c
        };
        // Open MPI refuses to start as root without these (CI runs as root).
        cmd.env("OMPI_ALLOW_RUN_AS_ROOT", "1")
            .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
            .args([
                "-in",
                liggghts::DECK,
                "-echo",
                "none",
                "-screen",
                "screen.txt",
            ])
            .current_dir(dir)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped());
        let out = cmd.output().map_err(|e| {
            CrosscheckError::Engine(format!(
                "cannot start {liggghts:?} ({e}): install LIGGGHTS (Debian package `liggghts`) or set RECOATER_LIGGGHTS"
            ))
        })?;
        if !out.status.success() {
            let screen = std::fs::read_to_string(dir.join("screen.txt")).unwrap_or_default();
            let why = screen
                .lines()
                .rev()
                .find(|l| l.contains("ERROR"))
                .map(str::to_string)
                .unwrap_or_else(|| String::from_utf8_lossy(&out.stderr).trim().to_string());
            return Err(CrosscheckError::Engine(format!(
                "LIGGGHTS failed in {} ({}): {why}",
                dir.display(),
                out.status
            )));
        }
        Ok(())
    }
}

/// A scenario both codes run.
#[derive(Debug, Clone, Copy)]
pub enum Scenario {
    /// The lifted-column angle of repose.
    Repose(ReposeParams),
    /// Spreading one layer.
    Recoat(RecoatParams),
}

impl Scenario {
    /// The metrics compared, in order.
    pub fn metrics(&self) -> &'static [&'static str] {
        match self {
            Scenario::Repose(_) => &[
                "angle_deg",
                "base_angle_deg",
                "height_um",
                "particles_on_platform",
            ],
            Scenario::Recoat(_) => &[
                "packing_fraction_mean",
                "roughness_um",
                "fx_mean_n_per_m",
                "fz_mean_n_per_m",
            ],
        }
    }

    fn name(&self) -> &'static str {
        match self {
            Scenario::Repose(_) => "repose",
            Scenario::Recoat(_) => "recoat",
        }
    }

    fn seed(&self) -> u64 {
        match self {
            Scenario::Repose(p) => p.seed,
            Scenario::Recoat(p) => p.seed,
        }
    }

    fn with_seed(&self, seed: u64) -> Self {
        match self {
            Scenario::Repose(p) => Scenario::Repose(ReposeParams { seed, ..*p }),
            Scenario::Recoat(p) => Scenario::Recoat(RecoatParams { seed, ..*p }),
        }
    }

    fn validate(&self) -> Result<(), CrosscheckError> {
        match self {
            Scenario::Repose(p) => p.validate(),
            Scenario::Recoat(p) => p.validate(),
        }
        .map_err(|e| CrosscheckError::Setting(e.0))
    }

    /// The embedded run: the metrics and its wall time.
    fn run_embedded(&self) -> Result<(Vec<f64>, f64), CrosscheckError> {
        let bad = |e: dem::ParamError| CrosscheckError::Setting(e.0);
        Ok(match self {
            Scenario::Repose(p) => {
                let r = run_repose(p, |_| {}).map_err(bad)?;
                (
                    vec![
                        r.angle_deg,
                        r.base_angle_deg,
                        r.height_um,
                        r.particles_on_platform as f64,
                    ],
                    r.wall_time_s,
                )
            }
            Scenario::Recoat(p) => {
                let m = run_recoat(p, |_| {}).map_err(bad)?.metrics;
                (
                    vec![
                        m.packing_fraction_mean,
                        m.roughness_um,
                        m.fx_mean_n_per_m,
                        m.fz_mean_n_per_m,
                    ],
                    m.wall_time_s,
                )
            }
        })
    }

    fn export(&self, dir: &Path) -> Result<(), LiggghtsError> {
        match self {
            Scenario::Repose(p) => liggghts::export_repose(p, dir),
            Scenario::Recoat(p) => liggghts::export_recoat(p, dir),
        }
        .map(|_| ())
    }
}

/// LIGGGHTS' numbers for the metrics of its scenario, and its wall time.
fn imported_values(m: &Imported) -> (Vec<f64>, f64) {
    match m {
        Imported::Repose(h) => (
            vec![
                h.angle_deg,
                h.base_angle_deg,
                h.height_um,
                h.particles_on_platform as f64,
            ],
            h.wall_time_s,
        ),
        Imported::Recoat(l) => (
            vec![
                l.packing_fraction_mean,
                l.roughness_um,
                l.fx_mean_n_per_m,
                l.fz_mean_n_per_m,
            ],
            l.wall_time_s,
        ),
    }
}

/// One seed on both codes: each metric by name.
#[derive(Debug, Clone, Serialize)]
pub struct SeedRow {
    /// The seed.
    pub seed: u64,
    /// The embedded DEM's metrics.
    pub embedded: BTreeMap<String, f64>,
    /// LIGGGHTS' metrics.
    pub liggghts: BTreeMap<String, f64>,
    /// The embedded run's wall time, s.
    pub embedded_wall_time_s: f64,
    /// The time LIGGGHTS spent in its runs, s.
    pub liggghts_wall_time_s: f64,
}

/// One metric compared.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// The metric.
    pub metric: String,
    /// Embedded DEM: mean over the seeds.
    pub embedded_mean: f64,
    /// Its standard error.
    pub embedded_se: f64,
    /// LIGGGHTS: mean.
    pub liggghts_mean: f64,
    /// Its standard error.
    pub liggghts_se: f64,
    /// LIGGGHTS minus embedded.
    pub difference: f64,
    /// √(se₁² + se₂²).
    pub combined_se: f64,
    /// `agree` (|difference| ≤ 2 combined s.e.) or `disagree`.
    pub verdict: String,
}

/// `crosscheck.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Crosscheck {
    /// The scenario (`repose`, `recoat`).
    pub scenario: String,
    /// The first seed.
    pub first_seed: u64,
    /// MPI ranks LIGGGHTS ran on.
    pub ranks: u32,
    /// Each seed.
    pub seeds: Vec<SeedRow>,
    /// Each metric.
    pub metrics: Vec<Comparison>,
    /// `agree` if every metric does, else `disagree`.
    pub verdict: String,
}

fn mean_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, (var / n).sqrt())
}

/// Compares the codes on `scenario` for `seeds` seeds from its own seed
/// on, writing each LIGGGHTS run under `out/liggghts/seed-N/` and
/// `crosscheck.json`, `crosscheck.csv` and `crosscheck.svg` in `out`.
/// `progress` hears of each finished seed.
///
/// # Errors
/// [`CrosscheckError::Setting`] before anything runs for fewer than two
/// seeds or parameters that do not validate; the others as they come.
pub fn run(
    scenario: &Scenario,
    seeds: u32,
    engine: &Engine,
    out: &Path,
    mut progress: impl FnMut(&SeedRow),
) -> Result<Crosscheck, CrosscheckError> {
    if !(2..=64).contains(&seeds) {
        return Err(CrosscheckError::Setting(format!(
            "--seeds {seeds}: must be 2 to 64 (a scatter needs two)"
        )));
    }
    scenario.validate()?;
    let names = scenario.metrics();
    let mut rows = Vec::new();
    for k in 0..u64::from(seeds) {
        let q = scenario.with_seed(scenario.seed() + k);
        let (e, e_wall) = q.run_embedded()?;
        let dir = out.join("liggghts").join(format!("seed-{}", q.seed()));
        q.export(&dir).map_err(|e| match e {
            LiggghtsError::Write(m) => CrosscheckError::Write(m),
            other => CrosscheckError::Setting(other.to_string()),
        })?;
        engine.run(&dir)?;
        let imported =
            liggghts::import(&dir).map_err(|e| CrosscheckError::Engine(e.to_string()))?;
        let (l, l_wall) = imported_values(&imported);
        let named = |v: &[f64]| -> BTreeMap<String, f64> {
            names
                .iter()
                .zip(v)
                .map(|(n, x)| ((*n).to_string(), *x))
                .collect()
        };
        let row = SeedRow {
            seed: q.seed(),
            embedded: named(&e),
            liggghts: named(&l),
            embedded_wall_time_s: e_wall,
            liggghts_wall_time_s: l_wall,
        };
        progress(&row);
        rows.push(row);
    }
    let metrics: Vec<Comparison> = names
        .iter()
        .map(|name| {
            let a: Vec<f64> = rows.iter().map(|r| r.embedded[*name]).collect();
            let b: Vec<f64> = rows.iter().map(|r| r.liggghts[*name]).collect();
            let ((ma, sa), (mb, sb)) = (mean_se(&a), mean_se(&b));
            let combined = (sa * sa + sb * sb).sqrt();
            Comparison {
                metric: (*name).to_string(),
                embedded_mean: ma,
                embedded_se: sa,
                liggghts_mean: mb,
                liggghts_se: sb,
                difference: mb - ma,
                combined_se: combined,
                verdict: if (mb - ma).abs() <= 2.0 * combined {
                    "agree".into()
                } else {
                    "disagree".into()
                },
            }
        })
        .collect();
    let verdict = if metrics.iter().all(|m| m.verdict == "agree") {
        "agree"
    } else {
        "disagree"
    };
    let c = Crosscheck {
        scenario: scenario.name().into(),
        first_seed: scenario.seed(),
        ranks: engine.ranks,
        seeds: rows,
        metrics,
        verdict: verdict.into(),
    };
    write(&c, names, out)?;
    Ok(c)
}

fn write(c: &Crosscheck, names: &[&str], out: &Path) -> Result<(), CrosscheckError> {
    let put = |name: &str, bytes: &[u8]| {
        crate::fsutil::write_atomic(&out.join(name), bytes)
            .map_err(|e| CrosscheckError::Write(e.to_string()))
    };
    put(
        "crosscheck.json",
        &serde_json::to_vec_pretty(c).expect("reports serialize"),
    )?;
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut header = vec!["seed".to_string(), "code".to_string()];
    header.extend(names.iter().map(|n| (*n).to_string()));
    header.push("wall_time_s".into());
    w.write_record(&header).expect("in memory");
    for r in &c.seeds {
        for (code, m, wall) in [
            ("embedded", &r.embedded, r.embedded_wall_time_s),
            ("liggghts", &r.liggghts, r.liggghts_wall_time_s),
        ] {
            let mut rec = vec![r.seed.to_string(), code.to_string()];
            rec.extend(names.iter().map(|n| format!("{:.6}", m[*n])));
            rec.push(format!("{wall:.2}"));
            w.write_record(&rec).expect("in memory");
        }
    }
    put("crosscheck.csv", &w.into_inner().expect("in memory"))?;
    put("crosscheck.svg", plot(c, names)?.as_bytes())
}

/// Each metric of each seed on both codes, over the embedded mean (so
/// that metrics of any unit share an axis), with each code's mean ± s.e.
fn plot(c: &Crosscheck, names: &[&str]) -> Result<String, CrosscheckError> {
    use plotters::prelude::*;
    crate::plot::register_font().map_err(|e| CrosscheckError::Write(e.to_string()))?;
    let scale: Vec<f64> = c
        .metrics
        .iter()
        .map(|m| {
            if m.embedded_mean.abs() > 0.0 {
                m.embedded_mean.abs()
            } else {
                1.0
            }
        })
        .collect();
    let value = |r: &SeedRow, code: usize, k: usize| {
        let m = if code == 0 { &r.embedded } else { &r.liggghts };
        m[names[k]] / scale[k]
    };
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for r in &c.seeds {
        for k in 0..names.len() {
            for code in 0..2 {
                let v = value(r, code, k);
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    let pad = 0.1 * (hi - lo).max(0.1);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 520)).into_drawing_area();
        let draw = || -> Result<(), Box<dyn std::error::Error>> {
            root.fill(&WHITE)?;
            let mut chart = ChartBuilder::on(&root)
                .caption(
                    format!(
                        "{}: embedded DEM (blue) and LIGGGHTS (red), same start, {} seeds: {}",
                        c.scenario,
                        c.seeds.len(),
                        c.verdict
                    ),
                    ("sans-serif", 17),
                )
                .margin(14)
                .x_label_area_size(44)
                .y_label_area_size(56)
                .build_cartesian_2d(-0.5f64..(names.len() as f64 - 0.5), (lo - pad)..(hi + pad))?;
            chart
                .configure_mesh()
                .x_labels(names.len())
                .x_label_formatter(&|x| {
                    let k = x.round();
                    if (x - k).abs() < 1e-6 && k >= 0.0 && (k as usize) < names.len() {
                        names[k as usize].to_string()
                    } else {
                        String::new()
                    }
                })
                .y_desc("value / embedded mean")
                .draw()?;
            let colours = [RGBColor(31, 95, 191), RGBColor(209, 73, 91)];
            let n = c.seeds.len() as f64;
            for k in 0..names.len() {
                for (code, &colour) in colours.iter().enumerate() {
                    let base = k as f64 + if code == 0 { -0.2 } else { 0.1 };
                    chart.draw_series(c.seeds.iter().enumerate().map(|(i, r)| {
                        let dx = 0.12 * (i as f64 / (n - 1.0).max(1.0));
                        Circle::new((base + dx, value(r, code, k)), 4, colour.filled())
                    }))?;
                    let v: Vec<f64> = c.seeds.iter().map(|r| value(r, code, k)).collect();
                    let (m, se) = mean_se(&v);
                    chart.draw_series(std::iter::once(ErrorBar::new_vertical(
                        base + 0.16,
                        m - se,
                        m,
                        m + se,
                        colour.stroke_width(2),
                        10,
                    )))?;
                }
            }
            root.present()?;
            Ok(())
        };
        draw().map_err(|e| CrosscheckError::Write(format!("plot: {e}")))?;
    }
    Ok(svg)
}

/// Where a crosscheck writes, checked before anything runs: the
/// directory is created, and must not already hold a crosscheck.
///
/// # Errors
/// [`CrosscheckError::Setting`] if `out` holds one;
/// [`CrosscheckError::Write`] if it cannot be created.
pub fn prepare(out: &Path) -> Result<PathBuf, CrosscheckError> {
    if out.join("crosscheck.json").exists() {
        return Err(CrosscheckError::Setting(format!(
            "{} already holds a crosscheck (crosscheck.json); choose another --out",
            out.display()
        )));
    }
    std::fs::create_dir_all(out)
        .map_err(|e| CrosscheckError::Write(format!("{}: {e}", out.display())))?;
    Ok(out.to_path_buf())
}
