//! `recoater dem`: runs the DEM spreading and angle-of-repose scenarios of
//! `dem` from the command line and writes their results.
//!
//! Every flag defaults to the calibrated medium powder (15–45 µm, γ = γ0,
//! μ = 0.5, μ_r = 0.1) at CI scale. Errors carry the exit code: 2 for a bad
//! parameter (nothing is written), 1 when the output cannot be written.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use dem::{
    FunnelReport, FunnelSettings, PowderSettings, Progress, RecoatReport, RecoatResult,
    RecoatSettings, ReposeReport, ReposeSettings, run_funnel, run_recoat, run_repose,
};

use super::study::{SweepArgs, TaskArgs};
use super::{Failure, bad, other};

/// The DEM subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum DemCmd {
    /// Spread one layer and measure it: writes `metrics.json` and
    /// `forces.csv` in `--out`.
    Recoat(RecoatArgs),
    /// Angle of repose of a lifted column: writes `metrics.json` and the
    /// heap silhouette `profile.csv` in `--out`.
    Repose(ReposeArgs),
    /// Angle of repose as the thesis measured it: a funnel raised over a
    /// square platform while the heap builds up; writes `metrics.json` and
    /// the side view's silhouette `profile.csv` in `--out`.
    Funnel(FunnelArgs),
    /// The surface energy that makes the DEM's angles of repose match
    /// measured ones: fitted to finished funnel (or repose) studies that
    /// sweep `surface_energy`; writes `calibration.json` and
    /// `calibration.svg` in `--out` (docs/dem.md).
    Calibrate(CalibrateArgs),
    /// Writes a scenario as a run of another DEM code (LIGGGHTS): its
    /// input deck, wall meshes, starting particles and `scenario.json` in
    /// `--out`; run it there with `liggghts -in in.recoater -screen
    /// screen.txt` (docs/dem.md).
    Export(ExportArgs),
    /// Reads a finished run of another DEM code (LIGGGHTS) back: measures
    /// its last dump (and a spreading run's blade force log) with the
    /// embedded run's code and writes `metrics.json` and `profile.csv` (a
    /// heap) or `forces.csv` (a spreading run) into the run's directory.
    Import(ImportArgs),
    /// One scenario on the embedded DEM and on LIGGGHTS, several seeds
    /// each, from the same starting particles: the metrics side by side
    /// with their seed scatter and a verdict; writes `crosscheck.json`,
    /// `crosscheck.csv`, `crosscheck.svg` and each LIGGGHTS run in `--out`.
    Crosscheck(CrosscheckArgs),
    /// A parameter study: every point of a study file (docs/studies.md),
    /// on this machine or on a Slurm cluster, into `--out`.
    Sweep(SweepArgs),
    /// One task of a study (what the executors run; not for people).
    #[command(hide = true)]
    SweepTask(TaskArgs),
}

/// Flags of `recoater dem calibrate`.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// Finished study directories (`recoater dem sweep … --out DIR`) of
    /// the funnel or repose scenario that sweep `surface_energy`, or
    /// single runs' directories (`recoater dem funnel … --out DIR`); runs
    /// of the same powder, surface energy and rolling resistance are
    /// pooled.
    #[arg(required = true)]
    pub studies: Vec<PathBuf>,
    /// Measured angles: CSV `powder,angle_deg,sd_deg,n[,simulated_as,gamma_factor]`
    /// (config/repose-thesis.csv holds the thesis's).
    #[arg(long)]
    pub measured: PathBuf,
    /// What is compared: `angle_deg` (a line through each flank),
    /// `steepest_deg` (the flanks' steepest slope, as the thesis measured
    /// its heaps; funnel studies only) or `base_angle_deg` (the fixed-base
    /// angle).
    #[arg(long, default_value = "angle_deg", value_parser = ["angle_deg", "steepest_deg", "base_angle_deg"])]
    pub metric: String,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

/// Flags of `recoater dem export`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// The code to write for.
    #[arg(long, value_parser = ["liggghts"])]
    pub engine: String,
    /// The scenario, with the same flags as its own command.
    #[command(subcommand)]
    pub scenario: ExportScenario,
}

/// The scenarios `recoater dem export` writes.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum ExportScenario {
    /// The lifted-column angle of repose (`recoater dem repose`).
    Repose(ReposeArgs),
    /// Spreading one layer (`recoater dem recoat`).
    Recoat(RecoatArgs),
}

impl ExportScenario {
    /// The output directory flag.
    fn out(&self) -> &Path {
        match self {
            ExportScenario::Repose(r) => &r.common.out,
            ExportScenario::Recoat(r) => &r.common.out,
        }
    }

    /// The scenario, checked.
    fn scenario(&self) -> Result<crate::crosscheck::Scenario, Failure> {
        use crate::crosscheck::Scenario;
        Ok(match self {
            ExportScenario::Repose(r) => Scenario::Repose(r.settings().params().map_err(bad)?),
            ExportScenario::Recoat(r) => Scenario::Recoat(r.settings().params().map_err(bad)?),
        })
    }
}

/// Flags of `recoater dem crosscheck`.
#[derive(Debug, Clone, clap::Args)]
pub struct CrosscheckArgs {
    /// The other code.
    #[arg(long, value_parser = ["liggghts"])]
    pub engine: String,
    /// Seeds per code, from `--seed` on (2 to 64).
    #[arg(long, default_value_t = 4)]
    pub seeds: u32,
    /// MPI ranks for LIGGGHTS (1: no mpirun).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub ranks: u32,
    /// The scenario, with the same flags as its own command.
    #[command(subcommand)]
    pub scenario: ExportScenario,
}

/// Flags of `recoater dem import`.
#[derive(Debug, Clone, clap::Args)]
pub struct ImportArgs {
    /// The code that ran.
    #[arg(long, value_parser = ["liggghts"])]
    pub engine: String,
    /// The run's directory (`recoater dem export … --out DIR`, after the
    /// run).
    pub dir: PathBuf,
}

/// Powder and contact flags shared by both scenarios.
#[derive(Debug, Clone, clap::Args)]
pub struct PowderArgs {
    /// Sieve range `MIN-MAX` in µm: the thesis's `0-25` (fine, mean
    /// 14 µm), `15-45` (medium, mean 34 µm), `45-106` (coarse, mean 72 µm),
    /// any other (its mean the middle of the range), or `MIN-MAX/MEAN`
    /// with the mean given.
    #[arg(long, default_value = PowderSettings::DEFAULT_POWDER)]
    pub powder: String,
    /// Particle–particle and particle–wall surface energy over γ0 = 0.1 mJ/m².
    #[arg(long, default_value_t = PowderSettings::DEFAULT.surface_energy, allow_negative_numbers = true)]
    pub surface_energy: f64,
    /// Particle–wall surface energy over γ0 (blade, plates, funnel,
    /// platform), when it differs from `--surface-energy`.
    #[arg(long, allow_negative_numbers = true)]
    pub wall_surface_energy: Option<f64>,
    /// Range of the adhesive tail (the force falls linearly from the
    /// pull-off force at contact to zero at this gap), as a fraction of the
    /// median particle radius [default: 0.03].
    #[arg(long, allow_negative_numbers = true)]
    pub adhesion_range: Option<f64>,
    /// Rolling resistance coefficient μ_r (particles and walls).
    #[arg(long, default_value_t = PowderSettings::DEFAULT.rolling, allow_negative_numbers = true)]
    pub rolling: f64,
    /// Coulomb friction coefficient μ (particles and walls).
    #[arg(long, default_value_t = PowderSettings::DEFAULT.friction, allow_negative_numbers = true)]
    pub friction: f64,
    /// Periodic width across the blade, µm (at least 3 d_max; default 4
    /// d_max for recoat, 3 d_max for repose). Sets the particle count.
    #[arg(long, allow_negative_numbers = true)]
    pub width_um: Option<f64>,
    /// Seed of sizes and positions.
    #[arg(long, default_value_t = PowderSettings::DEFAULT.seed)]
    pub seed: u64,
    /// Worker threads (0: one per core); results do not depend on it.
    #[arg(long, default_value_t = PowderSettings::DEFAULT.threads)]
    pub threads: usize,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

/// Flags of `recoater dem recoat`.
#[derive(Debug, Clone, clap::Args)]
pub struct RecoatArgs {
    /// Layer thickness: build plate below the supply floor, µm.
    #[arg(long, default_value_t = RecoatSettings::DEFAULT.layer_um, allow_negative_numbers = true)]
    pub layer_um: f64,
    /// Blade tip above the build plate, µm (default: the layer thickness).
    #[arg(long, allow_negative_numbers = true)]
    pub gap_um: Option<f64>,
    /// Blade velocity, mm/s.
    #[arg(long, default_value_t = RecoatSettings::DEFAULT.velocity_mm_s, allow_negative_numbers = true)]
    pub velocity_mm_s: f64,
    /// Length of the build plate measured, mm. Sets the particle count
    /// with `--width-um` (defaults: about 1,500 particles, 20 s).
    #[arg(long, default_value_t = RecoatSettings::DEFAULT.length_mm, allow_negative_numbers = true)]
    pub length_mm: f64,
    /// Friction coefficient of the build plate and supply floor, which
    /// stand for a rough plate or the previous layer (docs/dem.md).
    #[arg(long, default_value_t = RecoatSettings::DEFAULT.plate_friction, allow_negative_numbers = true)]
    pub plate_friction: f64,
    /// Rolling resistance coefficient of the build plate and supply floor.
    #[arg(long, default_value_t = RecoatSettings::DEFAULT.plate_rolling, allow_negative_numbers = true)]
    pub plate_rolling: f64,
    /// Powder, contact and output flags.
    #[command(flatten)]
    pub common: PowderArgs,
}

/// Flags of `recoater dem repose`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReposeArgs {
    /// Platform length along x, µm (default 600 µm for the medium powder,
    /// scaled with d_max for the others).
    #[arg(long, allow_negative_numbers = true)]
    pub platform_um: Option<f64>,
    /// Column height, µm: with the widths it sets the particle count
    /// (default 1100 µm for the medium powder, scaled with d_max).
    #[arg(long, allow_negative_numbers = true)]
    pub column_height_um: Option<f64>,
    /// Longest settling time after the column has cleared the powder, ms
    /// (settling ends earlier once the heap is at rest).
    #[arg(long, default_value_t = ReposeSettings::DEFAULT.relax_ms, allow_negative_numbers = true)]
    pub relax_ms: f64,
    /// Powder, contact and output flags.
    #[command(flatten)]
    pub common: PowderArgs,
}

/// Flags of `recoater dem funnel`.
#[derive(Debug, Clone, clap::Args)]
pub struct FunnelArgs {
    /// Side of the square platform, µm (the thesis measured on 10, 5 and
    /// 2.5 mm).
    #[arg(long, default_value_t = FunnelSettings::DEFAULT.platform_um, allow_negative_numbers = true)]
    pub platform_um: f64,
    /// Funnel outlet diameter (slot width on a slab), µm.
    #[arg(long, default_value_t = FunnelSettings::DEFAULT.outlet_um, allow_negative_numbers = true)]
    pub outlet_um: f64,
    /// The full square platform in 3-D under a conical funnel; without
    /// it, a slab of the platform `--width-um` deep (default 6 d_max),
    /// periodic across, under a slot funnel.
    #[arg(long)]
    pub square: bool,
    /// Speed at which the funnel is raised, mm/s.
    #[arg(long, default_value_t = FunnelSettings::DEFAULT.lift_velocity_mm_s, allow_negative_numbers = true)]
    pub lift_velocity_mm_s: f64,
    /// Longest settling time after the funnel is taken away, ms; it ends
    /// earlier once nothing moves faster than 2 mm/s (a 2.5 mm heap of the
    /// coarse powder takes about 90 ms), and `settled` says whether it did.
    #[arg(long, default_value_t = FunnelSettings::DEFAULT.relax_ms, allow_negative_numbers = true)]
    pub relax_ms: f64,
    /// Powder, contact and output flags.
    #[command(flatten)]
    pub common: PowderArgs,
}

impl FunnelArgs {
    /// The scenario's settings, as given.
    pub fn settings(&self) -> FunnelSettings {
        FunnelSettings {
            platform_um: self.platform_um,
            outlet_um: self.outlet_um,
            square: self.square,
            lift_velocity_mm_s: self.lift_velocity_mm_s,
            relax_ms: self.relax_ms,
            common: self.common.settings(),
        }
    }
}

impl PowderArgs {
    fn settings(&self) -> PowderSettings {
        PowderSettings {
            powder: self.powder.clone(),
            surface_energy: self.surface_energy,
            wall_surface_energy: self.wall_surface_energy,
            adhesion_range: self.adhesion_range,
            rolling: self.rolling,
            friction: self.friction,
            width_um: self.width_um,
            seed: self.seed,
            threads: self.threads,
        }
    }
}

impl RecoatArgs {
    /// The scenario's settings, as given.
    pub fn settings(&self) -> RecoatSettings {
        RecoatSettings {
            layer_um: self.layer_um,
            gap_um: self.gap_um,
            velocity_mm_s: self.velocity_mm_s,
            length_mm: self.length_mm,
            plate_friction: self.plate_friction,
            plate_rolling: self.plate_rolling,
            common: self.common.settings(),
        }
    }
}

impl ReposeArgs {
    /// The scenario's settings, as given.
    pub fn settings(&self) -> ReposeSettings {
        ReposeSettings {
            platform_um: self.platform_um,
            column_height_um: self.column_height_um,
            relax_ms: self.relax_ms,
            common: self.common.settings(),
        }
    }
}

/// Writes `bytes` to `path` atomically; exit code 1 when it cannot.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Failure> {
    crate::fsutil::write_atomic(path, bytes).map_err(other)
}

fn create_dir(dir: &Path) -> Result<(), Failure> {
    std::fs::create_dir_all(dir).map_err(|e| other(format!("{}: {e}", dir.display())))
}

/// The blade force series as `t_s,x_mm,fx_n_per_m,fz_n_per_m`.
pub fn forces_csv(r: &RecoatResult) -> Vec<u8> {
    series_csv(&r.series)
}

/// A blade force series as `t_s,x_mm,fx_n_per_m,fz_n_per_m`.
fn series_csv(series: &[dem::ForceSample]) -> Vec<u8> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["t_s", "x_mm", "fx_n_per_m", "fz_n_per_m"])
        .expect("in memory");
    for f in series {
        w.serialize((f.t_s, f.x_mm, f.fx_n_per_m, f.fz_n_per_m))
            .expect("in memory");
    }
    w.into_inner().expect("in memory")
}

/// Progress on stderr once the run has taken a couple of seconds: on a
/// terminal one line rewritten in place five times a second; into a file
/// or a pipe (a long run under `nohup`, a batch job's log) a line of its
/// own every [`LOG_EVERY`], so a log says how far a run of hours has come.
struct ProgressLine {
    start: Instant,
    last: Option<Instant>,
    tty: bool,
}

/// Interval between progress lines when stderr is not a terminal.
const LOG_EVERY: Duration = Duration::from_secs(30);

/// Whether a progress line is due `elapsed` into the run, `since` after
/// the last one (None: none yet).
fn line_due(tty: bool, elapsed: Duration, since: Option<Duration>) -> bool {
    let (first, every) = if tty {
        (Duration::from_secs(2), Duration::from_millis(200))
    } else {
        (LOG_EVERY, LOG_EVERY)
    };
    match since {
        None => elapsed >= first,
        Some(d) => d >= every,
    }
}

impl ProgressLine {
    fn new() -> Self {
        Self {
            start: Instant::now(),
            last: None,
            tty: std::io::stderr().is_terminal(),
        }
    }

    fn update(&mut self, p: Progress) {
        let elapsed = self.start.elapsed();
        if !line_due(self.tty, elapsed, self.last.map(|t| t.elapsed())) {
            return;
        }
        self.last = Some(Instant::now());
        let eta = if p.fraction > 0.0 {
            elapsed.as_secs_f64() * (1.0 - p.fraction) / p.fraction
        } else {
            0.0
        };
        let line = format!(
            "{:>5.1} % {:?}: {} steps, {} particles, {:.0} s elapsed, {:.0} s left",
            100.0 * p.fraction,
            p.phase,
            p.steps,
            p.particles,
            elapsed.as_secs_f64(),
            eta
        );
        if self.tty {
            eprint!("\r{line}   ");
        } else {
            eprintln!("{line}");
        }
    }

    fn finish(self) {
        if self.tty && self.last.is_some() {
            eprintln!();
        }
    }
}

/// Runs `recoater dem …`; returns the summary line to print.
///
/// # Errors
/// [`Failure`]: 2 for bad parameters (before anything is written), 1 for
/// output errors.
pub fn run(cmd: &DemCmd) -> Result<String, Failure> {
    match cmd {
        DemCmd::Sweep(a) => super::study::sweep(a),
        DemCmd::SweepTask(a) => super::study::task(a),
        DemCmd::Calibrate(a) => {
            use crate::repose_fit::CalibrateError as E;
            crate::repose_fit::calibrate(&a.studies, &a.measured, &a.metric, &a.out)
                .map(|(_, line)| line)
                .map_err(|e| match e {
                    E::Write(_) | E::Plot(_) => other(e),
                    _ => bad(e),
                })
        }
        DemCmd::Export(a) => {
            use crate::crosscheck::Scenario;
            use crate::liggghts::LiggghtsError as E;
            let out = a.scenario.out();
            let x = match a.scenario.scenario()? {
                Scenario::Repose(p) => crate::liggghts::export_repose(&p, out),
                Scenario::Recoat(p) => crate::liggghts::export_recoat(&p, out),
            }
            .map_err(|e| match e {
                E::Unsupported(_) | E::Input { .. } => bad(e),
                E::Write(_) => other(e),
            })?;
            Ok(format!(
                "wrote {} in {}: {} size classes, time step {:.3e} s, {} steps; run it with `liggghts -in {} -screen screen.txt` there, then `recoater dem import --engine liggghts {}`",
                x.files.join(", "),
                out.display(),
                x.record.classes.len(),
                x.record.dt_s,
                x.record.steps,
                crate::liggghts::DECK,
                out.display()
            ))
        }
        DemCmd::Crosscheck(a) => {
            use crate::crosscheck::CrosscheckError as E;
            let fail = |e: E| match e {
                E::Setting(_) => bad(e),
                E::Engine(_) | E::Write(_) => other(e),
            };
            let scenario = a.scenario.scenario()?;
            if !(2..=64).contains(&a.seeds) {
                return Err(bad(format!(
                    "--seeds {}: must be 2 to 64 (a scatter needs two)",
                    a.seeds
                )));
            }
            let out = crate::crosscheck::prepare(a.scenario.out()).map_err(fail)?;
            let engine = crate::crosscheck::Engine { ranks: a.ranks };
            let c = crate::crosscheck::run(&scenario, a.seeds, &engine, &out, |row| {
                let show = |m: &std::collections::BTreeMap<String, f64>| {
                    scenario
                        .metrics()
                        .iter()
                        .map(|n| format!("{n} {:.4}", m[*n]))
                        .collect::<Vec<_>>()
                        .join(", ")
                };
                eprintln!(
                    "seed {}: embedded {} ({:.1} s); LIGGGHTS {} ({:.1} s)",
                    row.seed,
                    show(&row.embedded),
                    row.embedded_wall_time_s,
                    show(&row.liggghts),
                    row.liggghts_wall_time_s
                );
            })
            .map_err(fail)?;
            Ok(c.metrics
                .iter()
                .map(|m| {
                    format!(
                        "{}: embedded {:.4} ± {:.4}, LIGGGHTS {:.4} ± {:.4}, {}",
                        m.metric,
                        m.embedded_mean,
                        m.embedded_se,
                        m.liggghts_mean,
                        m.liggghts_se,
                        m.verdict
                    )
                })
                .chain(std::iter::once(format!("verdict: {}", c.verdict)))
                .collect::<Vec<_>>()
                .join("\n"))
        }
        DemCmd::Import(a) => match crate::liggghts::import(&a.dir).map_err(bad)? {
            crate::liggghts::Imported::Repose(m) => {
                let json = serde_json::to_vec_pretty(&m).expect("reports serialize");
                write_atomic(&a.dir.join("metrics.json"), &json)?;
                write_atomic(&a.dir.join("profile.csv"), &profile_csv(&m.profile))?;
                Ok(format!(
                    "LIGGGHTS: angle of repose {:.1}° ({:.1}°, {:.1}°), fixed-base {:.1}°, {} of {} particles on the platform",
                    m.angle_deg,
                    m.left_deg,
                    m.right_deg,
                    m.base_angle_deg,
                    m.particles_on_platform,
                    m.particles
                ))
            }
            crate::liggghts::Imported::Recoat(m) => {
                let json = serde_json::to_vec_pretty(&m).expect("reports serialize");
                write_atomic(&a.dir.join("metrics.json"), &json)?;
                write_atomic(&a.dir.join("forces.csv"), &series_csv(&m.series))?;
                Ok(format!(
                    "LIGGGHTS: packing fraction {:.3} ± {:.3}, roughness {:.1} µm, Fx {:.3} N/m (RMS {:.3}), Fz {:.3} N/m; {} particles",
                    m.packing_fraction_mean,
                    m.packing_fraction_std,
                    m.roughness_um,
                    m.fx_mean_n_per_m,
                    m.fx_rms_n_per_m,
                    m.fz_mean_n_per_m,
                    m.particles
                ))
            }
        },
        DemCmd::Recoat(a) => {
            let p = a.settings().params().map_err(bad)?;
            let mut line = ProgressLine::new();
            let r = run_recoat(&p, |pr| line.update(pr)).map_err(|e| bad(e.0))?;
            line.finish();
            let m = &r.metrics;
            let report = RecoatReport::from(&r);
            let out = &a.common.out;
            create_dir(out)?;
            write_atomic(&out.join("forces.csv"), &forces_csv(&r))?;
            let json = serde_json::to_vec_pretty(&report).expect("reports serialize");
            write_atomic(&out.join("metrics.json"), &json)?;
            Ok(format!(
                "packing fraction {:.3} ± {:.3}, roughness {:.1} µm, Fx {:.3} N/m (RMS {:.3}), Fz {:.3} N/m; {} particles, {} steps, {:.1} s",
                m.packing_fraction_mean,
                m.packing_fraction_std,
                m.roughness_um,
                m.fx_mean_n_per_m,
                m.fx_rms_n_per_m,
                m.fz_mean_n_per_m,
                m.particles,
                m.steps,
                m.wall_time_s
            ))
        }
        DemCmd::Repose(a) => {
            let p = a.settings().params().map_err(bad)?;
            let mut line = ProgressLine::new();
            let r = run_repose(&p, |pr| line.update(pr)).map_err(|e| bad(e.0))?;
            line.finish();
            let report = ReposeReport::from(&r);
            let out = &a.common.out;
            create_dir(out)?;
            let json = serde_json::to_vec_pretty(&report).expect("reports serialize");
            write_atomic(&out.join("metrics.json"), &json)?;
            write_atomic(&out.join("profile.csv"), &profile_csv(&r.profile))?;
            Ok(format!(
                "angle of repose {:.1}° ({:.1}°, {:.1}°), fixed-base {:.1}°, {} of {} particles on the platform, {:.1} s",
                r.angle_deg,
                r.left_deg,
                r.right_deg,
                r.base_angle_deg,
                r.particles_on_platform,
                r.particles,
                r.wall_time_s
            ))
        }
        DemCmd::Funnel(a) => {
            let p = a.settings().params().map_err(bad)?;
            let mut line = ProgressLine::new();
            let r = run_funnel(&p, |pr| line.update(pr)).map_err(|e| bad(e.0))?;
            line.finish();
            let out = &a.common.out;
            create_dir(out)?;
            let json =
                serde_json::to_vec_pretty(&FunnelReport::from(&r)).expect("reports serialize");
            write_atomic(&out.join("metrics.json"), &json)?;
            write_atomic(&out.join("profile.csv"), &profile_csv(&r.profile))?;
            Ok(format!(
                "angle of repose {:.1}° ({}), steepest slope {:.1}°, fixed-base {:.1}°, {}, {}, {} of {} particles on the platform, {:.1} s",
                r.angle_deg,
                flank_summary(&r.flanks_deg),
                r.steepest_deg,
                r.base_angle_deg,
                if r.complete {
                    "powder ran off every side"
                } else {
                    "INCOMPLETE: the heap never reached the platform's edges"
                },
                if r.settled {
                    format!("at rest after {:.1} ms", r.relaxed_ms)
                } else {
                    format!(
                        "STILL MOVING after {:.1} ms (raise --relax-ms)",
                        r.relaxed_ms
                    )
                },
                r.particles_on_platform,
                r.particles,
                r.wall_time_s
            ))
        }
    }
}

/// A heap's silhouette, `x_um,height_um`, one row per column of the
/// height map across the platform.
fn profile_csv(profile: &[(f64, f64)]) -> Vec<u8> {
    let mut out = String::from("x_um,height_um\n");
    for (x, h) in profile {
        out.push_str(&format!("{x:.2},{h:.2}\n"));
    }
    out.into_bytes()
}

/// The flank lines of a funnel heap for the summary line: each angle, or
/// `none` for a side with no flank below 85 % of the peak (a cohesive
/// block whose top reaches a platform edge), in which case the mean is
/// the other side's alone, often the plateau, and the line says so.
fn flank_summary(flanks: &[f64]) -> String {
    let list = flanks
        .iter()
        .map(|a| {
            if a.is_finite() {
                format!("{a:.1}°")
            } else {
                "none".to_string()
            }
        })
        .collect::<Vec<_>>()
        .join(", ");
    if flanks.iter().all(|a| a.is_finite()) {
        format!("flanks {list}")
    } else {
        format!(
            "flanks {list}; NOT A CONE: a side has no flank below 85 % of the peak, so the line is the other side's alone; compare the fixed-base angle"
        )
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_heap_without_a_second_flank_is_named_not_a_cone() {
        assert_eq!(flank_summary(&[28.34, 34.06]), "flanks 28.3°, 34.1°");
        let s = flank_summary(&[1.2, f64::NAN]);
        assert!(s.starts_with("flanks 1.2°, none; NOT A CONE"), "{s}");
    }

    use super::*;
    use clap::{CommandFactory, Parser};
    use dem::{ScenarioKind, Settings, SizeSpec};

    #[derive(Parser)]
    #[command(no_binary_name = true)]
    struct Cli {
        #[command(subcommand)]
        cmd: DemCmd,
    }

    fn recoat(args: &[&str]) -> RecoatArgs {
        let mut argv = vec!["recoat", "--out", "-"];
        argv.extend_from_slice(args);
        match Cli::try_parse_from(argv).unwrap().cmd {
            DemCmd::Recoat(a) => a,
            _ => unreachable!(),
        }
    }

    #[test]
    fn progress_goes_to_a_terminal_often_and_to_a_log_every_30_s() {
        let s = Duration::from_secs;
        let ms = Duration::from_millis;
        // A terminal: from 2 s on, at most five times a second.
        assert!(!line_due(true, ms(1500), None));
        assert!(line_due(true, s(2), None));
        assert!(!line_due(true, s(10), Some(ms(100))));
        assert!(line_due(true, s(10), Some(ms(200))));
        // A log: the first line after 30 s, then every 30 s, not more.
        assert!(!line_due(false, s(29), None));
        assert!(line_due(false, s(30), None));
        assert!(!line_due(false, s(100), Some(s(29))));
        assert!(line_due(false, s(100), Some(s(30))));
    }

    #[test]
    fn sieve_ranges_parse_and_nonsense_is_refused() {
        let powder = |p: &str| {
            recoat(&["--powder", p])
                .settings()
                .params()
                .map(|p| p.powder)
        };
        assert_eq!(powder("15-45").unwrap(), SizeSpec::MEDIUM);
        assert_eq!(powder("0-25").unwrap(), SizeSpec::FINE);
        assert_eq!(powder("coarse").unwrap(), SizeSpec::COARSE);
        // Any other range: its midpoint as the mean.
        assert_eq!(
            powder("10-20").unwrap(),
            SizeSpec::Sieve {
                min_um: 10.0,
                max_um: 20.0,
                mean_um: 15.0
            }
        );
        // Or the mean given: the medium powder scaled to the coarse mean.
        assert_eq!(
            powder("31.76-95.29/72").unwrap(),
            SizeSpec::Sieve {
                min_um: 31.76,
                max_um: 95.29,
                mean_um: 72.0
            }
        );
        for bad in ["20-10", "fine-ish", "15-45/45"] {
            let e = powder(bad).unwrap_err().to_string();
            assert!(e.contains("--powder") && e.contains(bad), "{e}");
        }
    }

    #[test]
    fn the_flag_defaults_are_the_settings_defaults() {
        assert_eq!(recoat(&[]).settings(), RecoatSettings::default());
        let DemCmd::Repose(r) = Cli::try_parse_from(["repose", "--out", "-"]).unwrap().cmd else {
            unreachable!()
        };
        assert_eq!(r.settings(), ReposeSettings::default());
    }

    /// A study sets the scenario's flags by name: both must know the same
    /// names.
    #[test]
    fn a_study_names_the_same_settings_as_the_flags() {
        let cmd = Cli::command();
        for kind in [
            ScenarioKind::Recoat,
            ScenarioKind::Repose,
            ScenarioKind::Funnel,
        ] {
            let sub = cmd.find_subcommand(kind.name()).unwrap();
            let mut flags: Vec<&str> = sub
                .get_arguments()
                .filter_map(|a| a.get_long())
                .filter(|l| *l != "out" && *l != "help")
                .collect();
            flags.sort_unstable();
            let mut names = Settings::names(kind);
            names.sort_unstable();
            assert_eq!(flags, names, "{}", kind.name());
        }
    }
}
