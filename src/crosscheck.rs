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

use dem::{ReposeParams, run_repose};
use serde::Serialize;

use crate::liggghts::{self, LiggghtsError};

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

/// One seed's numbers from one code.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct HeapNumbers {
    /// Angle of repose (a line through each flank), degrees.
    pub angle_deg: f64,
    /// Fixed-base angle, degrees.
    pub base_angle_deg: f64,
    /// Heap height, µm.
    pub height_um: f64,
    /// Particles left on the platform.
    pub particles_on_platform: usize,
    /// Wall time, s.
    pub wall_time_s: f64,
}

/// One seed on both codes.
#[derive(Debug, Clone, Serialize)]
pub struct SeedRow {
    /// The seed.
    pub seed: u64,
    /// The embedded DEM's heap.
    pub embedded: HeapNumbers,
    /// LIGGGHTS' heap.
    pub liggghts: HeapNumbers,
}

/// One metric compared.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// The metric.
    pub metric: String,
    /// Embedded DEM: mean and standard error over the seeds.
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
    /// The scenario (`repose`).
    pub scenario: String,
    /// Its parameters (the first seed's).
    pub params: ReposeParams,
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

/// Compares the codes on the lifted-column repose scenario for `seeds`
/// seeds from `p.seed` on, writing each LIGGGHTS run under
/// `out/liggghts/seed-N/` and `crosscheck.json`, `crosscheck.csv` and
/// `crosscheck.svg` in `out`. `progress` hears of each finished seed.
///
/// # Errors
/// [`CrosscheckError::Setting`] before anything runs for fewer than two
/// seeds or parameters that do not validate; the others as they come.
pub fn repose(
    p: &ReposeParams,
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
    p.validate().map_err(|e| CrosscheckError::Setting(e.0))?;
    let mut rows = Vec::new();
    for k in 0..u64::from(seeds) {
        let q = ReposeParams {
            seed: p.seed + k,
            ..*p
        };
        let e = run_repose(&q, |_| {}).map_err(|e| CrosscheckError::Setting(e.0))?;
        let dir = out.join("liggghts").join(format!("seed-{}", q.seed));
        liggghts::export_repose(&q, &dir).map_err(|e| match e {
            LiggghtsError::Write(m) => CrosscheckError::Write(m),
            other => CrosscheckError::Setting(other.to_string()),
        })?;
        engine.run(&dir)?;
        let l = liggghts::import(&dir).map_err(|e| CrosscheckError::Engine(e.to_string()))?;
        let row = SeedRow {
            seed: q.seed,
            embedded: HeapNumbers {
                angle_deg: e.angle_deg,
                base_angle_deg: e.base_angle_deg,
                height_um: e.height_um,
                particles_on_platform: e.particles_on_platform,
                wall_time_s: e.wall_time_s,
            },
            liggghts: HeapNumbers {
                angle_deg: l.angle_deg,
                base_angle_deg: l.base_angle_deg,
                height_um: l.height_um,
                particles_on_platform: l.particles_on_platform,
                wall_time_s: l.wall_time_s,
            },
        };
        progress(&row);
        rows.push(row);
    }
    type Pick = fn(&HeapNumbers) -> f64;
    let picks: [(&str, Pick); 4] = [
        ("angle_deg", |h| h.angle_deg),
        ("base_angle_deg", |h| h.base_angle_deg),
        ("height_um", |h| h.height_um),
        ("particles_on_platform", |h| h.particles_on_platform as f64),
    ];
    let metrics: Vec<Comparison> = picks
        .iter()
        .map(|(name, pick)| {
            let a: Vec<f64> = rows.iter().map(|r| pick(&r.embedded)).collect();
            let b: Vec<f64> = rows.iter().map(|r| pick(&r.liggghts)).collect();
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
        scenario: "repose".into(),
        params: *p,
        ranks: engine.ranks,
        seeds: rows,
        metrics,
        verdict: verdict.into(),
    };
    write(&c, out)?;
    Ok(c)
}

fn write(c: &Crosscheck, out: &Path) -> Result<(), CrosscheckError> {
    let put = |name: &str, bytes: &[u8]| {
        crate::fsutil::write_atomic(&out.join(name), bytes)
            .map_err(|e| CrosscheckError::Write(e.to_string()))
    };
    put(
        "crosscheck.json",
        &serde_json::to_vec_pretty(c).expect("reports serialize"),
    )?;
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "seed",
        "code",
        "angle_deg",
        "base_angle_deg",
        "height_um",
        "particles_on_platform",
        "wall_time_s",
    ])
    .expect("in memory");
    for r in &c.seeds {
        for (code, h) in [("embedded", &r.embedded), ("liggghts", &r.liggghts)] {
            w.write_record([
                r.seed.to_string(),
                code.to_string(),
                format!("{:.3}", h.angle_deg),
                format!("{:.3}", h.base_angle_deg),
                format!("{:.2}", h.height_um),
                h.particles_on_platform.to_string(),
                format!("{:.2}", h.wall_time_s),
            ])
            .expect("in memory");
        }
    }
    put("crosscheck.csv", &w.into_inner().expect("in memory"))?;
    put("crosscheck.svg", plot(c)?.as_bytes())
}

/// Each seed's two angles for both codes, with each code's mean ± s.e.
fn plot(c: &Crosscheck) -> Result<String, CrosscheckError> {
    use plotters::prelude::*;
    crate::plot::register_font().map_err(|e| CrosscheckError::Write(e.to_string()))?;
    let mut svg = String::new();
    let all = c.seeds.iter().flat_map(|r| {
        [
            r.embedded.angle_deg,
            r.embedded.base_angle_deg,
            r.liggghts.angle_deg,
            r.liggghts.base_angle_deg,
        ]
    });
    let (lo, hi) = all.fold((90.0f64, 0.0f64), |a, y| (a.0.min(y), a.1.max(y)));
    {
        let root = SVGBackend::with_string(&mut svg, (820, 520)).into_drawing_area();
        let draw = || -> Result<(), Box<dyn std::error::Error>> {
            root.fill(&WHITE)?;
            let mut chart = ChartBuilder::on(&root)
                .caption(
                    format!(
                        "Embedded DEM and LIGGGHTS, same columns, {} seeds: {}",
                        c.seeds.len(),
                        c.verdict
                    ),
                    ("sans-serif", 18),
                )
                .margin(14)
                .x_label_area_size(44)
                .y_label_area_size(56)
                .build_cartesian_2d(-0.5f64..3.5f64, (lo - 5.0).max(0.0)..(hi + 5.0).min(90.0))?;
            chart
                .configure_mesh()
                .x_labels(4)
                .x_label_formatter(&|x| {
                    match x.round() as i64 {
                        0 => "flank line, embedded",
                        1 => "flank line, LIGGGHTS",
                        2 => "fixed-base, embedded",
                        3 => "fixed-base, LIGGGHTS",
                        _ => "",
                    }
                    .to_string()
                })
                .y_desc("angle, °")
                .draw()?;
            let colours = [RGBColor(31, 95, 191), RGBColor(209, 73, 91)];
            for (slot, (metric, code)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                let value = |r: &SeedRow| {
                    let h = if code == 0 { &r.embedded } else { &r.liggghts };
                    if metric == 0 {
                        h.angle_deg
                    } else {
                        h.base_angle_deg
                    }
                };
                let colour = colours[code];
                let n = c.seeds.len() as f64;
                chart.draw_series(c.seeds.iter().enumerate().map(|(k, r)| {
                    let dx = 0.25 * (k as f64 / (n - 1.0).max(1.0) - 0.5);
                    Circle::new((slot as f64 + dx, value(r)), 4, colour.filled())
                }))?;
                let v: Vec<f64> = c.seeds.iter().map(value).collect();
                let (m, se) = mean_se(&v);
                chart.draw_series(std::iter::once(ErrorBar::new_vertical(
                    slot as f64 + 0.3,
                    m - se,
                    m,
                    m + se,
                    colour.stroke_width(2),
                    10,
                )))?;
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
