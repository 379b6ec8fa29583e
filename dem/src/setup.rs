//! The scenarios as people set them up — the settings of `recoater dem
//! recoat|repose|funnel` and of a parameter study's points — checked into one
//! [`Scenario`] that runs, and the report of what it measured.
//!
//! Settings are named as the command line names them (`layer-um`), and
//! every error names the setting that way, so a study's failing point says
//! the same as the command would.

use serde::{Deserialize, Serialize};

use crate::funnel::{Bed, FunnelParams, FunnelReport, FunnelResult, run_funnel};
use crate::recoat::{RecoatParams, RecoatResult, run_recoat};
use crate::repose::{ReposeParams, ReposeResult, run_repose};
use crate::scenario::{ParamError, Progress};
use crate::system::StageTimes;
use crate::{ContactParams, SizeSpec};

/// Which scenario: what a study file's `scenario` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScenarioKind {
    /// Spreading one layer (`recoater dem recoat`).
    Recoat,
    /// Angle of repose of a lifted column (`recoater dem repose`).
    Repose,
    /// Angle of repose from the thesis's funnel (`recoater dem funnel`).
    Funnel,
}

impl ScenarioKind {
    /// Its name on the command line and in study files.
    pub fn name(self) -> &'static str {
        match self {
            ScenarioKind::Recoat => "recoat",
            ScenarioKind::Repose => "repose",
            ScenarioKind::Funnel => "funnel",
        }
    }

    /// The scalar metrics its report holds (besides the wall time).
    pub fn metrics(self) -> &'static [&'static str] {
        match self {
            ScenarioKind::Recoat => &[
                "packing_fraction_mean",
                "packing_fraction_std",
                "roughness_um",
                "fx_mean_n_per_m",
                "fx_rms_n_per_m",
                "fz_mean_n_per_m",
                "fz_rms_n_per_m",
                "particles",
                "steps",
            ],
            ScenarioKind::Repose => &[
                "angle_deg",
                "left_deg",
                "right_deg",
                "base_angle_deg",
                "height_um",
                "particles",
                "particles_on_platform",
                "steps",
            ],
            ScenarioKind::Funnel => &[
                "angle_deg",
                "base_angle_deg",
                "steepest_deg",
                "height_um",
                "complete",
                "settled",
                "relaxed_ms",
                "particles",
                "particles_on_platform",
                "steps",
                "simulated_s",
            ],
        }
    }
}

/// Powder and contact settings both scenarios share. The defaults are the
/// calibrated medium powder (15–45 µm, γ = γ0, μ = 0.5, μ_r = 0.1).
#[derive(Debug, Clone, PartialEq)]
pub struct PowderSettings {
    /// Sieve range `MIN-MAX` or `MIN-MAX/MEAN` in µm, or `fine`, `medium`,
    /// `coarse` (see [`crate::SizeSpec::parse_sieve`]).
    pub powder: String,
    /// Surface energy over γ0 (particles; walls too unless
    /// `wall_surface_energy` is given).
    pub surface_energy: f64,
    /// Particle–wall surface energy over γ0 (blade, plates, funnel,
    /// platform), when it differs from the particles' (None: the same).
    pub wall_surface_energy: Option<f64>,
    /// Range of the adhesive tail, as a fraction of the median particle
    /// radius (None: the contact model's default, 0.03).
    pub adhesion_range: Option<f64>,
    /// Rolling resistance coefficient μ_r (particles and walls).
    pub rolling: f64,
    /// Coulomb friction coefficient μ (particles and walls).
    pub friction: f64,
    /// Periodic width across the blade, µm (None: the scenario's default).
    pub width_um: Option<f64>,
    /// Seed of sizes and positions.
    pub seed: u64,
    /// Worker threads (0: one per core).
    pub threads: usize,
}

impl PowderSettings {
    /// The defaults, usable in constant context (the command line's flag
    /// defaults are these).
    pub const DEFAULT: Self = Self {
        powder: String::new(),
        surface_energy: 1.0,
        wall_surface_energy: None,
        adhesion_range: None,
        rolling: 0.1,
        friction: 0.5,
        width_um: None,
        seed: 1,
        threads: 0,
    };

    /// The default sieve range.
    pub const DEFAULT_POWDER: &'static str = "15-45";
}

impl Default for PowderSettings {
    fn default() -> Self {
        Self {
            powder: Self::DEFAULT_POWDER.into(),
            ..Self::DEFAULT
        }
    }
}

/// Settings of a spreading run.
#[derive(Debug, Clone, PartialEq)]
pub struct RecoatSettings {
    /// Layer thickness: build plate below the supply floor, µm.
    pub layer_um: f64,
    /// Blade tip above the build plate, µm (None: the layer thickness).
    pub gap_um: Option<f64>,
    /// Blade velocity, mm/s.
    pub velocity_mm_s: f64,
    /// Length of the build plate measured, mm.
    pub length_mm: f64,
    /// Friction coefficient of the build plate and supply floor.
    pub plate_friction: f64,
    /// Rolling resistance coefficient of the build plate and supply floor.
    pub plate_rolling: f64,
    /// Powder and contact.
    pub common: PowderSettings,
}

impl RecoatSettings {
    /// The defaults of everything but the powder (see [`Default`]).
    pub const DEFAULT: Self = Self {
        layer_um: 90.0,
        gap_um: None,
        velocity_mm_s: 50.0,
        length_mm: 0.5,
        plate_friction: 1.0,
        plate_rolling: 0.5,
        common: PowderSettings::DEFAULT,
    };
}

impl Default for RecoatSettings {
    fn default() -> Self {
        let mut s = Self::DEFAULT;
        s.common = PowderSettings::default();
        s
    }
}

/// Settings of an angle-of-repose run.
#[derive(Debug, Clone, PartialEq)]
pub struct ReposeSettings {
    /// Platform length along x, µm (None: 600 µm scaled with d_max).
    pub platform_um: Option<f64>,
    /// Column height, µm (None: 1100 µm scaled with d_max).
    pub column_height_um: Option<f64>,
    /// Longest settling time after the column has cleared the powder, ms.
    pub relax_ms: f64,
    /// Powder and contact.
    pub common: PowderSettings,
}

impl ReposeSettings {
    /// The defaults of everything but the powder (see [`Default`]).
    pub const DEFAULT: Self = Self {
        platform_um: None,
        column_height_um: None,
        relax_ms: 8.0,
        common: PowderSettings::DEFAULT,
    };
}

impl Default for ReposeSettings {
    fn default() -> Self {
        let mut s = Self::DEFAULT;
        s.common = PowderSettings::default();
        s
    }
}

/// Settings of a funnel angle-of-repose run (`recoater dem funnel`).
#[derive(Debug, Clone, PartialEq)]
pub struct FunnelSettings {
    /// Side of the square platform, µm.
    pub platform_um: f64,
    /// Outlet diameter (slot width on a slab), µm.
    pub outlet_um: f64,
    /// The full square platform in 3-D rather than a periodic slab of it
    /// (the slab's depth is the powder's `width_um`, 6 d_max by default).
    pub square: bool,
    /// Speed at which the funnel is raised, mm/s.
    pub lift_velocity_mm_s: f64,
    /// Longest settling time after the funnel is taken away, ms.
    pub relax_ms: f64,
    /// Powder and contact.
    pub common: PowderSettings,
}

impl FunnelSettings {
    /// The defaults of everything but the powder: the thesis's funnel on
    /// its smallest platform.
    pub const DEFAULT: Self = Self {
        platform_um: 2500.0,
        outlet_um: 1000.0,
        square: false,
        lift_velocity_mm_s: 10.0,
        relax_ms: 200.0,
        common: PowderSettings::DEFAULT,
    };

    /// The run's parameters, checked.
    ///
    /// # Errors
    /// A [`SettingError`] naming the first bad setting.
    pub fn params(&self) -> Result<FunnelParams, SettingError> {
        let c = &self.common;
        let powder = c.checked_powder()?;
        let d_max = powder.fit().d_max_um;
        for (flag, v) in [
            ("platform-um", self.platform_um),
            ("outlet-um", self.outlet_um),
            ("lift-velocity-mm-s", self.lift_velocity_mm_s),
            ("relax-ms", self.relax_ms),
        ] {
            check(flag, v, v > 0.0, "> 0")?;
        }
        check(
            "outlet-um",
            self.outlet_um,
            self.outlet_um >= 4.0 * d_max,
            &format!("at least 4 d_max = {:.0} µm", 4.0 * d_max),
        )?;
        check(
            "platform-um",
            self.platform_um,
            self.platform_um >= self.outlet_um,
            &format!("at least the outlet, {} µm", self.outlet_um),
        )?;
        let bed = if self.square {
            Bed::Square
        } else {
            Bed::Slab {
                depth_um: c.width_um.unwrap_or(6.0 * d_max),
            }
        };
        let mut p = FunnelParams {
            powder,
            platform_um: self.platform_um,
            outlet_um: self.outlet_um,
            bed,
            lift_velocity_mm_s: self.lift_velocity_mm_s,
            relax_ms: self.relax_ms,
            seed: c.seed,
            ..FunnelParams::default()
        };
        c.set_contact(&mut p.contact);
        p.numerics.threads = c.threads;
        p.validate()?;
        Ok(p)
    }
}

impl Default for FunnelSettings {
    fn default() -> Self {
        let mut s = Self::DEFAULT;
        s.common = PowderSettings::default();
        s
    }
}

/// A setting that cannot be used, named as on the command line.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SettingError {
    /// The sieve range is not one.
    #[error("--powder {0}")]
    Powder(#[from] crate::psd::SieveError),
    /// A number out of its range (or not finite).
    #[error("--{flag} {value}: must be {want}")]
    OutOfRange {
        /// The setting (`layer-um`).
        flag: &'static str,
        /// Its value.
        value: f64,
        /// What it must be (`> 0`).
        want: String,
    },
    /// The parameters built from the settings do not validate (shown
    /// without the `invalid DEM parameter` prefix: the setting is named).
    #[error("{}", .0.0)]
    Param(#[from] ParamError),
}

fn check(flag: &'static str, value: f64, ok: bool, want: &str) -> Result<(), SettingError> {
    if value.is_finite() && ok {
        Ok(())
    } else {
        Err(SettingError::OutOfRange {
            flag,
            value,
            want: want.into(),
        })
    }
}

impl PowderSettings {
    fn checked_powder(&self) -> Result<SizeSpec, SettingError> {
        let powder = SizeSpec::parse_sieve(&self.powder)?;
        check(
            "surface-energy",
            self.surface_energy,
            self.surface_energy >= 0.0,
            "≥ 0",
        )?;
        if let Some(w) = self.wall_surface_energy {
            check("wall-surface-energy", w, w >= 0.0, "≥ 0")?;
        }
        if let Some(a) = self.adhesion_range {
            check("adhesion-range", a, a > 0.0 && a <= 0.5, "in (0, 0.5]")?;
        }
        check("rolling", self.rolling, self.rolling >= 0.0, "≥ 0")?;
        check("friction", self.friction, self.friction >= 0.0, "≥ 0")?;
        let d_max = powder.fit().d_max_um;
        if let Some(w) = self.width_um {
            check(
                "width-um",
                w,
                w >= 3.0 * d_max,
                &format!("at least 3 d_max = {:.0} µm", 3.0 * d_max),
            )?;
        }
        Ok(powder)
    }

    fn set_contact(&self, contact: &mut ContactParams) {
        contact.surface_energy_ratio = self.surface_energy;
        contact.wall_surface_energy_ratio = self.wall_surface_energy.unwrap_or(self.surface_energy);
        if let Some(a) = self.adhesion_range {
            contact.adhesion_range_rel = a;
        }
        contact.rolling_friction = self.rolling;
        contact.wall_rolling_friction = self.rolling;
        contact.friction = self.friction;
        contact.wall_friction = self.friction;
    }
}

impl RecoatSettings {
    /// The run's parameters, checked.
    ///
    /// # Errors
    /// A [`SettingError`] naming the first bad setting.
    pub fn params(&self) -> Result<RecoatParams, SettingError> {
        let c = &self.common;
        let powder = c.checked_powder()?;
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
        // Without a gap of its own the blade sits at the layer thickness,
        // so a too-small gap is the layer's fault.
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
        c.set_contact(&mut p.contact);
        p.numerics.threads = c.threads;
        p.validate()?;
        Ok(p)
    }
}

impl ReposeSettings {
    /// The run's parameters, checked.
    ///
    /// # Errors
    /// A [`SettingError`] naming the first bad setting.
    pub fn params(&self) -> Result<ReposeParams, SettingError> {
        let c = &self.common;
        let powder = c.checked_powder()?;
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
        c.set_contact(&mut p.contact);
        p.numerics.threads = c.threads;
        p.validate()?;
        Ok(p)
    }
}

/// The settings of either scenario, addressable by name: how a study sets
/// the values its file gives.
#[derive(Debug, Clone, PartialEq)]
pub enum Settings {
    /// A spreading run.
    Recoat(RecoatSettings),
    /// An angle-of-repose run.
    Repose(ReposeSettings),
    /// A funnel angle-of-repose run.
    Funnel(FunnelSettings),
}

/// One setting, to be assigned: the kinds of value a setting takes.
#[derive(Debug, PartialEq)]
pub enum Field<'a> {
    /// A number.
    Number(&'a mut f64),
    /// A number that may be left to the scenario's default.
    OptionalNumber(&'a mut Option<f64>),
    /// A count or seed.
    Count(&'a mut u64),
    /// A thread count.
    Threads(&'a mut usize),
    /// Text (the sieve range).
    Text(&'a mut String),
    /// A switch (`true` or `false`).
    Flag(&'a mut bool),
}

impl Settings {
    /// The defaults of `kind`.
    pub fn new(kind: ScenarioKind) -> Self {
        match kind {
            ScenarioKind::Recoat => Settings::Recoat(RecoatSettings::default()),
            ScenarioKind::Repose => Settings::Repose(ReposeSettings::default()),
            ScenarioKind::Funnel => Settings::Funnel(FunnelSettings::default()),
        }
    }

    /// Which scenario.
    pub fn kind(&self) -> ScenarioKind {
        match self {
            Settings::Recoat(_) => ScenarioKind::Recoat,
            Settings::Repose(_) => ScenarioKind::Repose,
            Settings::Funnel(_) => ScenarioKind::Funnel,
        }
    }

    /// The powder and contact settings.
    pub fn common_mut(&mut self) -> &mut PowderSettings {
        match self {
            Settings::Recoat(s) => &mut s.common,
            Settings::Repose(s) => &mut s.common,
            Settings::Funnel(s) => &mut s.common,
        }
    }

    /// The names of every setting of `kind`, as on the command line.
    pub fn names(kind: ScenarioKind) -> Vec<&'static str> {
        let own: &[&str] = match kind {
            ScenarioKind::Recoat => &[
                "layer-um",
                "gap-um",
                "velocity-mm-s",
                "length-mm",
                "plate-friction",
                "plate-rolling",
            ],
            ScenarioKind::Repose => &["platform-um", "column-height-um", "relax-ms"],
            ScenarioKind::Funnel => &[
                "platform-um",
                "outlet-um",
                "square",
                "lift-velocity-mm-s",
                "relax-ms",
            ],
        };
        own.iter().chain(&COMMON_NAMES).copied().collect()
    }

    /// The setting called `name` (command-line spelling), if the scenario
    /// has one.
    pub fn field(&mut self, name: &str) -> Option<Field<'_>> {
        match self {
            Settings::Recoat(s) => Some(match name {
                "layer-um" => Field::Number(&mut s.layer_um),
                "gap-um" => Field::OptionalNumber(&mut s.gap_um),
                "velocity-mm-s" => Field::Number(&mut s.velocity_mm_s),
                "length-mm" => Field::Number(&mut s.length_mm),
                "plate-friction" => Field::Number(&mut s.plate_friction),
                "plate-rolling" => Field::Number(&mut s.plate_rolling),
                _ => return common_field(&mut s.common, name),
            }),
            Settings::Repose(s) => Some(match name {
                "platform-um" => Field::OptionalNumber(&mut s.platform_um),
                "column-height-um" => Field::OptionalNumber(&mut s.column_height_um),
                "relax-ms" => Field::Number(&mut s.relax_ms),
                _ => return common_field(&mut s.common, name),
            }),
            Settings::Funnel(s) => Some(match name {
                "platform-um" => Field::Number(&mut s.platform_um),
                "outlet-um" => Field::Number(&mut s.outlet_um),
                "square" => Field::Flag(&mut s.square),
                "lift-velocity-mm-s" => Field::Number(&mut s.lift_velocity_mm_s),
                "relax-ms" => Field::Number(&mut s.relax_ms),
                _ => return common_field(&mut s.common, name),
            }),
        }
    }

    /// The scenario, checked.
    ///
    /// # Errors
    /// A [`SettingError`] naming the first bad setting.
    pub fn scenario(&self) -> Result<Scenario, SettingError> {
        Ok(match self {
            Settings::Recoat(s) => Scenario::Recoat(s.params()?),
            Settings::Repose(s) => Scenario::Repose(s.params()?),
            Settings::Funnel(s) => Scenario::Funnel(s.params()?),
        })
    }
}

/// The powder and contact settings every scenario has, as
/// [`common_field`] names them.
const COMMON_NAMES: [&str; 9] = [
    "powder",
    "surface-energy",
    "wall-surface-energy",
    "adhesion-range",
    "rolling",
    "friction",
    "width-um",
    "seed",
    "threads",
];

fn common_field<'a>(c: &'a mut PowderSettings, name: &str) -> Option<Field<'a>> {
    Some(match name {
        "powder" => Field::Text(&mut c.powder),
        "surface-energy" => Field::Number(&mut c.surface_energy),
        "wall-surface-energy" => Field::OptionalNumber(&mut c.wall_surface_energy),
        "adhesion-range" => Field::OptionalNumber(&mut c.adhesion_range),
        "rolling" => Field::Number(&mut c.rolling),
        "friction" => Field::Number(&mut c.friction),
        "width-um" => Field::OptionalNumber(&mut c.width_um),
        "seed" => Field::Count(&mut c.seed),
        "threads" => Field::Threads(&mut c.threads),
        _ => return None,
    })
}

/// A scenario ready to run.
#[derive(Debug, Clone, PartialEq)]
pub enum Scenario {
    /// Spreading one layer.
    Recoat(RecoatParams),
    /// Angle of repose.
    Repose(ReposeParams),
    /// Angle of repose from the funnel.
    Funnel(FunnelParams),
}

/// What a scenario produced.
#[derive(Debug, Clone)]
pub enum Outcome {
    /// A spread layer.
    Recoat(RecoatResult),
    /// A heap.
    Repose(ReposeResult),
    /// A heap from the funnel.
    Funnel(FunnelResult),
}

impl Scenario {
    /// Which scenario.
    pub fn kind(&self) -> ScenarioKind {
        match self {
            Scenario::Recoat(_) => ScenarioKind::Recoat,
            Scenario::Repose(_) => ScenarioKind::Repose,
            Scenario::Funnel(_) => ScenarioKind::Funnel,
        }
    }

    /// Runs it; `progress` is called every few hundred steps.
    ///
    /// # Errors
    /// A [`ParamError`] if the parameters do not validate.
    pub fn run(&self, progress: impl FnMut(Progress)) -> Result<Outcome, ParamError> {
        Ok(match self {
            Scenario::Recoat(p) => Outcome::Recoat(run_recoat(p, progress)?),
            Scenario::Repose(p) => Outcome::Repose(run_repose(p, progress)?),
            Scenario::Funnel(p) => Outcome::Funnel(run_funnel(p, progress)?),
        })
    }
}

/// What a spreading run reports (`metrics.json` of `recoater dem recoat`).
#[derive(Debug, Serialize)]
pub struct RecoatReport<'a> {
    /// Mean packing fraction of the layer.
    pub packing_fraction_mean: f64,
    /// Its standard deviation along the layer.
    pub packing_fraction_std: f64,
    /// Surface roughness, µm.
    pub roughness_um: f64,
    /// Mean horizontal blade force, N/m.
    pub fx_mean_n_per_m: f64,
    /// RMS horizontal blade force, N/m.
    pub fx_rms_n_per_m: f64,
    /// Mean vertical blade force, N/m.
    pub fz_mean_n_per_m: f64,
    /// RMS vertical blade force, N/m.
    pub fz_rms_n_per_m: f64,
    /// Particles simulated.
    pub particles: usize,
    /// Time steps.
    pub steps: u64,
    /// Wall time, s.
    pub wall_time_s: f64,
    /// Wall time per stage.
    pub stage_times: StageTimes,
    /// Packing fraction of each volume along the window.
    pub packing_bins: &'a [f64],
    /// The parameters run.
    pub params: &'a RecoatParams,
}

/// What an angle-of-repose run reports (`metrics.json` of `recoater dem
/// repose`).
#[derive(Debug, Serialize)]
pub struct ReposeReport<'a> {
    /// Angle of repose, degrees (mean of both flanks).
    pub angle_deg: f64,
    /// Left flank, degrees.
    pub left_deg: f64,
    /// Right flank, degrees.
    pub right_deg: f64,
    /// Fixed-base angle, degrees.
    pub base_angle_deg: f64,
    /// Heap height, µm.
    pub height_um: f64,
    /// Particles simulated.
    pub particles: usize,
    /// Particles left on the platform.
    pub particles_on_platform: usize,
    /// Time steps.
    pub steps: u64,
    /// Wall time, s.
    pub wall_time_s: f64,
    /// The parameters run.
    pub params: &'a ReposeParams,
}

/// Either report; serialises as the report itself.
#[derive(Debug, Serialize)]
#[serde(untagged)]
pub enum Report<'a> {
    /// A spreading run's.
    Recoat(RecoatReport<'a>),
    /// An angle-of-repose run's.
    Repose(ReposeReport<'a>),
    /// A funnel run's.
    Funnel(FunnelReport<'a>),
}

impl<'a> From<&'a RecoatResult> for RecoatReport<'a> {
    fn from(r: &'a RecoatResult) -> Self {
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
}

impl<'a> From<&'a ReposeResult> for ReposeReport<'a> {
    fn from(r: &'a ReposeResult) -> Self {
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
}

impl Outcome {
    /// The report of what was measured.
    pub fn report(&self) -> Report<'_> {
        match self {
            Outcome::Recoat(r) => Report::Recoat(r.into()),
            Outcome::Repose(r) => Report::Repose(r.into()),
            Outcome::Funnel(r) => Report::Funnel(r.into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_named_setting_can_be_set_and_no_other() {
        for kind in [
            ScenarioKind::Recoat,
            ScenarioKind::Repose,
            ScenarioKind::Funnel,
        ] {
            let mut s = Settings::new(kind);
            for name in Settings::names(kind) {
                assert!(s.field(name).is_some(), "{name}");
            }
            assert!(s.field("out").is_none());
            assert!(s.field("layer_um").is_none());
        }
        let mut s = Settings::new(ScenarioKind::Repose);
        assert!(s.field("layer-um").is_none());
    }

    #[test]
    fn errors_name_the_setting_as_the_command_line_does() {
        let s = ReposeSettings {
            column_height_um: Some(-5.0),
            ..ReposeSettings::default()
        };
        assert_eq!(
            s.params().unwrap_err().to_string(),
            "--column-height-um -5: must be > 0"
        );
        let mut r = RecoatSettings::default();
        r.common.powder = "20-10".into();
        let e = r.params().unwrap_err().to_string();
        assert!(e.starts_with("--powder \"20-10\""), "{e}");
    }

    #[test]
    fn the_walls_take_the_particles_surface_energy_unless_given_their_own() {
        let mut r = RecoatSettings::default();
        r.common.surface_energy = 2.0;
        let p = r.params().unwrap();
        assert_eq!(p.contact.surface_energy_ratio, 2.0);
        assert_eq!(p.contact.wall_surface_energy_ratio, 2.0);
        r.common.wall_surface_energy = Some(0.0);
        let p = r.params().unwrap();
        assert_eq!(p.contact.surface_energy_ratio, 2.0);
        assert_eq!(p.contact.wall_surface_energy_ratio, 0.0);
        r.common.wall_surface_energy = Some(-1.0);
        assert_eq!(
            r.params().unwrap_err().to_string(),
            "--wall-surface-energy -1: must be ≥ 0"
        );
        r.common.wall_surface_energy = None;
        assert_eq!(r.params().unwrap().contact.adhesion_range_rel, 0.03);
        r.common.adhesion_range = Some(0.01);
        assert_eq!(r.params().unwrap().contact.adhesion_range_rel, 0.01);
        r.common.adhesion_range = Some(0.0);
        assert_eq!(
            r.params().unwrap_err().to_string(),
            "--adhesion-range 0: must be in (0, 0.5]"
        );
    }

    #[test]
    fn the_defaults_are_the_command_lines() {
        let r = RecoatSettings::default().params().unwrap();
        assert_eq!(r.powder, SizeSpec::MEDIUM);
        assert_eq!(r.layer_um, 90.0);
        assert_eq!(r.numerics.threads, 0);
        let p = ReposeSettings::default().params().unwrap();
        assert_eq!(p.platform_um, ReposeParams::default().platform_um);
        assert_eq!(p.relax_ms, 8.0);
    }
}
