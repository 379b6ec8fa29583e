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
    ParamError, Progress, RecoatParams, RecoatResult, ReposeParams, ReposeResult, SizeSpec,
    StageTimes, run_recoat, run_repose,
};
use serde::Serialize;

/// A command failure: exit code and message.
#[derive(Debug)]
pub struct Failure {
    /// Process exit code.
    pub code: u8,
    /// What went wrong.
    pub message: String,
}

pub(crate) fn bad(message: impl Into<String>) -> Failure {
    Failure {
        code: 2,
        message: message.into(),
    }
}

impl From<ParamError> for Failure {
    fn from(e: ParamError) -> Self {
        bad(e.0)
    }
}

/// The DEM subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum DemCmd {
    /// Spread one layer and measure it: writes `metrics.json` and
    /// `forces.csv` in `--out`.
    Recoat(RecoatArgs),
    /// Angle of repose of a lifted column: writes `metrics.json` and the
    /// heap silhouette `profile.csv` in `--out`.
    Repose(ReposeArgs),
    /// A parameter study: every point of a study file (docs/studies.md),
    /// on this machine or on a Slurm cluster, into `--out`.
    Sweep(crate::study::SweepArgs),
    /// One task of a study (what the executors run; not for people).
    #[command(hide = true)]
    SweepTask(crate::study::TaskArgs),
}

/// Powder and contact flags shared by both scenarios.
#[derive(Debug, Clone, clap::Args)]
pub struct PowderArgs {
    /// Sieve range `MIN-MAX` in µm: the thesis's `0-25` (fine, mean
    /// 14 µm), `15-45` (medium, mean 34 µm), `45-106` (coarse, mean 72 µm),
    /// or any other (mean: the middle of the range).
    #[arg(long, default_value = "15-45")]
    pub powder: String,
    /// Particle–particle and particle–wall surface energy over γ0 = 0.1 mJ/m².
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub surface_energy: f64,
    /// Rolling resistance coefficient μ_r (particles and walls).
    #[arg(long, default_value_t = 0.1, allow_negative_numbers = true)]
    pub rolling: f64,
    /// Coulomb friction coefficient μ (particles and walls).
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    pub friction: f64,
    /// Periodic width across the blade, µm (at least 3 d_max; default 4
    /// d_max for recoat, 3 d_max for repose). Sets the particle count.
    #[arg(long, allow_negative_numbers = true)]
    pub width_um: Option<f64>,
    /// Seed of sizes and positions.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Worker threads (0: one per core); results do not depend on it.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

/// Flags of `recoater dem recoat`.
#[derive(Debug, Clone, clap::Args)]
pub struct RecoatArgs {
    /// Layer thickness: build plate below the supply floor, µm.
    #[arg(long, default_value_t = 90.0, allow_negative_numbers = true)]
    pub layer_um: f64,
    /// Blade tip above the build plate, µm (default: the layer thickness).
    #[arg(long, allow_negative_numbers = true)]
    pub gap_um: Option<f64>,
    /// Blade velocity, mm/s.
    #[arg(long, default_value_t = 50.0, allow_negative_numbers = true)]
    pub velocity_mm_s: f64,
    /// Length of the build plate measured, mm. Sets the particle count
    /// with `--width-um` (defaults: about 1,500 particles, 20 s).
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    pub length_mm: f64,
    /// Friction coefficient of the build plate and supply floor, which
    /// stand for a rough plate or the previous layer (docs/dem.md).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub plate_friction: f64,
    /// Rolling resistance coefficient of the build plate and supply floor.
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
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
    #[arg(long, default_value_t = 8.0, allow_negative_numbers = true)]
    pub relax_ms: f64,
    /// Powder, contact and output flags.
    #[command(flatten)]
    pub common: PowderArgs,
}

/// Parses `--powder`: a sieve range, the thesis's three by name.
///
/// # Errors
/// Exit code 2 naming `--powder`.
pub fn parse_powder(s: &str) -> Result<SizeSpec, Failure> {
    SizeSpec::parse_sieve(s).map_err(|e| bad(format!("--powder {e}")))
}

fn check(flag: &str, v: f64, ok: bool, want: &str) -> Result<(), Failure> {
    if v.is_finite() && ok {
        Ok(())
    } else {
        Err(bad(format!("--{flag} {v}: must be {want}")))
    }
}

fn common_checks(c: &PowderArgs) -> Result<SizeSpec, Failure> {
    let powder = parse_powder(&c.powder)?;
    check(
        "surface-energy",
        c.surface_energy,
        c.surface_energy >= 0.0,
        "≥ 0",
    )?;
    check("rolling", c.rolling, c.rolling >= 0.0, "≥ 0")?;
    check("friction", c.friction, c.friction >= 0.0, "≥ 0")?;
    let d_max = powder.fit().d_max_um;
    if let Some(w) = c.width_um {
        check(
            "width-um",
            w,
            w >= 3.0 * d_max,
            &format!("at least 3 d_max = {:.0} µm", 3.0 * d_max),
        )?;
    }
    Ok(powder)
}

impl RecoatArgs {
    /// The scenario parameters, checked.
    ///
    /// # Errors
    /// Exit code 2 naming the first bad flag.
    pub fn params(&self) -> Result<RecoatParams, Failure> {
        let c = &self.common;
        let powder = common_checks(c)?;
        let psd = powder.fit();
        check("layer-um", self.layer_um, self.layer_um > 0.0, "> 0")?;
        check(
            "velocity-mm-s",
            self.velocity_mm_s,
            self.velocity_mm_s > 0.0,
            "> 0",
        )?;
        check("length-mm", self.length_mm, self.length_mm > 0.0, "> 0")?;
        check(
            "plate-friction",
            self.plate_friction,
            self.plate_friction >= 0.0,
            "≥ 0",
        )?;
        check(
            "plate-rolling",
            self.plate_rolling,
            self.plate_rolling >= 0.0,
            "≥ 0",
        )?;
        let gap = self.gap_um.unwrap_or(self.layer_um);
        let flag = if self.gap_um.is_some() {
            "gap-um"
        } else {
            "layer-um"
        };
        check(
            flag,
            gap,
            gap >= psd.d_min_um,
            &format!(
                "at least the smallest particle, d_min = {:.1} µm",
                psd.d_min_um
            ),
        )?;
        let mut p = RecoatParams {
            powder,
            layer_um: self.layer_um,
            gap_um: self.gap_um,
            velocity_mm_s: self.velocity_mm_s,
            window_mm: self.length_mm,
            width_um: c.width_um.unwrap_or(4.0 * psd.d_max_um),
            plate_friction: self.plate_friction,
            plate_rolling_friction: self.plate_rolling,
            seed: c.seed,
            ..RecoatParams::default()
        };
        set_contact(&mut p.contact, c);
        p.numerics.threads = c.threads;
        p.validate()?;
        Ok(p)
    }
}

impl ReposeArgs {
    /// The scenario parameters, checked.
    ///
    /// # Errors
    /// Exit code 2 naming the first bad flag.
    pub fn params(&self) -> Result<ReposeParams, Failure> {
        let c = &self.common;
        let powder = common_checks(c)?;
        let psd = powder.fit();
        let d = ReposeParams::default();
        // The defaults are set for the medium powder; other powders scale
        // the geometry with their largest particle.
        let scale = psd.d_max_um / SizeSpec::MEDIUM.fit().d_max_um;
        let platform_um = self.platform_um.unwrap_or(d.platform_um * scale);
        let column_height_um = self.column_height_um.unwrap_or(d.column_height_um * scale);
        check("platform-um", platform_um, platform_um > 0.0, "> 0")?;
        check(
            "column-height-um",
            column_height_um,
            column_height_um > 0.0,
            "> 0",
        )?;
        check("relax-ms", self.relax_ms, self.relax_ms > 0.0, "> 0")?;
        let mut p = ReposeParams {
            powder,
            platform_um,
            column_height_um,
            relax_ms: self.relax_ms,
            width_um: c.width_um.unwrap_or(d.width_um * scale),
            column_width_um: (d.column_width_um * scale).min(0.5 * platform_um),
            seed: c.seed,
            ..d
        };
        set_contact(&mut p.contact, c);
        p.numerics.threads = c.threads;
        p.validate()?;
        Ok(p)
    }
}

fn set_contact(contact: &mut dem::ContactParams, c: &PowderArgs) {
    contact.surface_energy_ratio = c.surface_energy;
    contact.wall_surface_energy_ratio = c.surface_energy;
    contact.rolling_friction = c.rolling;
    contact.wall_rolling_friction = c.rolling;
    contact.friction = c.friction;
    contact.wall_friction = c.friction;
}

/// What `dem recoat` writes to `metrics.json`.
#[derive(Debug, Serialize)]
struct RecoatReport<'a> {
    packing_fraction_mean: f64,
    packing_fraction_std: f64,
    roughness_um: f64,
    fx_mean_n_per_m: f64,
    fx_rms_n_per_m: f64,
    fz_mean_n_per_m: f64,
    fz_rms_n_per_m: f64,
    particles: usize,
    steps: u64,
    wall_time_s: f64,
    stage_times: StageTimes,
    packing_bins: &'a [f64],
    params: &'a RecoatParams,
}

/// What `dem repose` writes to `metrics.json`.
#[derive(Debug, Serialize)]
struct ReposeReport<'a> {
    angle_deg: f64,
    left_deg: f64,
    right_deg: f64,
    base_angle_deg: f64,
    height_um: f64,
    particles: usize,
    particles_on_platform: usize,
    steps: u64,
    wall_time_s: f64,
    params: &'a ReposeParams,
}

/// Writes `bytes` to `path` atomically; exit code 1 when it cannot.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Failure> {
    crate::fsutil::write_atomic(path, bytes).map_err(|e| Failure {
        code: 1,
        message: e.to_string(),
    })
}

pub(crate) fn create_dir(dir: &Path) -> Result<(), Failure> {
    std::fs::create_dir_all(dir).map_err(|e| Failure {
        code: 1,
        message: format!("{}: {e}", dir.display()),
    })
}

/// The blade force series as `t_s,x_mm,fx_n_per_m,fz_n_per_m`.
pub fn forces_csv(r: &RecoatResult) -> Vec<u8> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["t_s", "x_mm", "fx_n_per_m", "fz_n_per_m"])
        .expect("in memory");
    for f in &r.series {
        w.serialize((f.t_s, f.x_mm, f.fx_n_per_m, f.fz_n_per_m))
            .expect("in memory");
    }
    w.into_inner().expect("in memory")
}

/// A progress line on stderr, only when it is a terminal, and only after
/// the run has taken a couple of seconds.
struct ProgressLine {
    start: Instant,
    last: Instant,
    shown: bool,
    tty: bool,
}

impl ProgressLine {
    fn new() -> Self {
        let now = Instant::now();
        Self {
            start: now,
            last: now,
            shown: false,
            tty: std::io::stderr().is_terminal(),
        }
    }

    fn update(&mut self, p: Progress) {
        let elapsed = self.start.elapsed();
        if !self.tty
            || elapsed < Duration::from_secs(2)
            || self.last.elapsed() < Duration::from_millis(200)
        {
            return;
        }
        self.last = Instant::now();
        self.shown = true;
        let eta = if p.fraction > 0.0 {
            elapsed.as_secs_f64() * (1.0 - p.fraction) / p.fraction
        } else {
            0.0
        };
        eprint!(
            "\r{:>5.1} % {:?}: {} steps, {} particles, {:.0} s left   ",
            100.0 * p.fraction,
            p.phase,
            p.steps,
            p.particles,
            eta
        );
    }

    fn finish(self) {
        if self.shown {
            eprintln!();
        }
    }
}

fn recoat_report(r: &RecoatResult) -> RecoatReport<'_> {
    let m = &r.metrics;
    RecoatReport {
        packing_fraction_mean: m.packing_fraction_mean,
        packing_fraction_std: m.packing_fraction_std,
        roughness_um: m.roughness_um,
        fx_mean_n_per_m: m.fx_mean_n_per_m,
        fx_rms_n_per_m: m.fx_rms_n_per_m,
        fz_mean_n_per_m: m.fz_mean_n_per_m,
        fz_rms_n_per_m: m.fz_rms_n_per_m,
        particles: m.particles,
        steps: m.steps,
        wall_time_s: m.wall_time_s,
        stage_times: m.stage_times,
        packing_bins: &r.packing_bins,
        params: &r.params,
    }
}

fn repose_report(r: &ReposeResult) -> ReposeReport<'_> {
    ReposeReport {
        angle_deg: r.angle_deg,
        left_deg: r.left_deg,
        right_deg: r.right_deg,
        base_angle_deg: r.base_angle_deg,
        height_um: r.height_um,
        particles: r.particles,
        particles_on_platform: r.particles_on_platform,
        steps: r.steps,
        wall_time_s: r.wall_time_s,
        params: &r.params,
    }
}

/// Runs a recoat or repose scenario without output files or progress line
/// and returns its scalar metrics by name (what `metrics.json` holds
/// beside the parameters, the packing profile and the stage times): the
/// unit of a parameter study.
///
/// # Errors
/// [`Failure`]: 2 for bad parameters, 1 when the scenario fails.
pub fn scenario_metrics(
    cmd: &DemCmd,
) -> Result<serde_json::Map<String, serde_json::Value>, Failure> {
    let value = match cmd {
        DemCmd::Recoat(a) => {
            serde_json::to_value(recoat_report(&run_recoat(&a.params()?, |_| {})?))
        }
        DemCmd::Repose(a) => {
            serde_json::to_value(repose_report(&run_repose(&a.params()?, |_| {})?))
        }
        DemCmd::Sweep(_) | DemCmd::SweepTask(_) => {
            return Err(bad("a study runs recoat or repose scenarios only"));
        }
    }
    .expect("reports serialize");
    let serde_json::Value::Object(mut map) = value else {
        unreachable!("reports are objects")
    };
    for k in ["params", "packing_bins", "stage_times"] {
        map.remove(k);
    }
    Ok(map)
}

/// Runs `recoater dem …`; returns the summary line to print.
///
/// # Errors
/// [`Failure`]: 2 for bad parameters (before anything is written), 1 for
/// output errors.
pub fn run(cmd: &DemCmd) -> Result<String, Failure> {
    match cmd {
        DemCmd::Sweep(a) => crate::study::sweep(a),
        DemCmd::SweepTask(a) => crate::study::task(a),
        DemCmd::Recoat(a) => {
            let p = a.params()?;
            let mut line = ProgressLine::new();
            let r = run_recoat(&p, |pr| line.update(pr))?;
            line.finish();
            let m = &r.metrics;
            let report = recoat_report(&r);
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
            let p = a.params()?;
            let mut line = ProgressLine::new();
            let r = run_repose(&p, |pr| line.update(pr))?;
            line.finish();
            let report = repose_report(&r);
            let out = &a.common.out;
            create_dir(out)?;
            let json = serde_json::to_vec_pretty(&report).expect("reports serialize");
            write_atomic(&out.join("metrics.json"), &json)?;
            write_atomic(&out.join("profile.csv"), &profile_csv(&r))?;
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
    }
}

/// The heap's silhouette, `x_um,height_um`, one row per column of the
/// height map across the platform.
fn profile_csv(r: &ReposeResult) -> Vec<u8> {
    let mut out = String::from("x_um,height_um\n");
    for (x, h) in &r.profile {
        out.push_str(&format!("{x:.2},{h:.2}\n"));
    }
    out.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sieve_ranges_parse_and_nonsense_is_refused() {
        assert_eq!(parse_powder("15-45").unwrap(), SizeSpec::MEDIUM);
        assert_eq!(parse_powder("0-25").unwrap(), SizeSpec::FINE);
        assert_eq!(parse_powder("coarse").unwrap(), SizeSpec::COARSE);
        // Any other range: its midpoint as the mean.
        assert_eq!(
            parse_powder("10-20").unwrap(),
            SizeSpec::Sieve {
                min_um: 10.0,
                max_um: 20.0,
                mean_um: 15.0
            }
        );
        for bad in ["20-10", "fine-ish"] {
            let e = parse_powder(bad).unwrap_err();
            assert_eq!(e.code, 2);
            assert!(
                e.message.contains("--powder") && e.message.contains(bad),
                "{}",
                e.message
            );
        }
    }
}
