//! The simulation's parameters: the machine facts it shares with the real
//! hardware's configuration ([`MachineSpec`]) and the settings only the
//! simulation has ([`SimParams`]), with the ranges those settings must lie
//! in ([`SimParams::validate`]).

use hal::bridge::{BRIDGES, SampleRate};
use hal::piezo::PiezoLimits;
use hal::stepper::AxisLimits;

use crate::flexure::FlexureResponse;
use crate::powder::PowderBed;
use crate::powder_dem::PowderModel;

/// Which front end drives the simulated axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SimStepperKind {
    /// The in-process [`SimStepper`](crate::SimStepper).
    #[default]
    Model,
    /// The TinyG driver, talking to [`tinyg_emu`](crate::tinyg_emu) over a
    /// pseudo-terminal.
    Emulator,
}

/// Settings of the simulation that the real machine does not have.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimParams {
    /// Which front end drives the axis.
    pub stepper: SimStepperKind,
    /// Device seconds per wall-clock second.
    pub time_scale: f64,
    /// Seed of the bridge noise.
    pub seed: u64,
    /// Where the carriage stands at power-up, mm (the axis is not homed).
    pub start_x_mm: f64,
    /// Acceleration of every move, mm/s².
    pub accel_mm_s2: f64,
    /// Feed of the homing cycle, mm/s.
    pub homing_feed_mm_s: f64,
    /// Width of the major loop at mid-range as a share of the stroke.
    pub hysteresis_width_fraction: f64,
    /// Creep per decade of time after a step, relative.
    pub creep_per_decade: f64,
    /// Relays per side of the Preisach threshold grid.
    pub preisach_grid: usize,
    /// Blade-mount height at which the blade tip is level with the build
    /// surface before the platform drops, µm.
    pub blade_reference_um: f64,
    /// Samples per bridge block.
    pub block_samples: usize,
    /// Bridge noise, µV rms per raw sample.
    pub noise_uv: f64,
    /// Bridge zero offsets, µV, in bridge order.
    pub offsets_uv: [f64; BRIDGES],
    /// How far a reader may fall behind before samples are lost, s of
    /// wall-clock time (`time_scale` × as much device time).
    pub buffer_s: f64,
    /// Bridge responses of the flexures.
    pub flexure: FlexureResponse,
    /// The powder bed.
    pub powder: PowderBed,
}

impl Default for SimParams {
    fn default() -> Self {
        Self {
            stepper: SimStepperKind::Model,
            time_scale: 1.0,
            seed: 1,
            start_x_mm: 12.0,
            accel_mm_s2: 1000.0,
            homing_feed_mm_s: 25.0,
            hysteresis_width_fraction: 0.10,
            creep_per_decade: 0.005,
            preisach_grid: 60,
            blade_reference_um: 30.0,
            block_samples: 100,
            noise_uv: 0.3,
            offsets_uv: [14.2, -9.5, 21.3, -16.8],
            buffer_s: 2.0,
            flexure: FlexureResponse::default(),
            powder: PowderBed::default(),
        }
    }
}

/// A simulation parameter outside its allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{field}` = {value}: {allowed}")]
pub struct SimParamError {
    /// The parameter, dotted from [`SimParams`], e.g. `powder.repose_deg`.
    pub field: &'static str,
    /// The value found.
    pub value: String,
    /// What is allowed.
    pub allowed: String,
}

/// `Ok` if `value` is finite and `ok`, else the error naming `field`.
fn check(field: &'static str, value: f64, ok: bool, allowed: &str) -> Result<(), SimParamError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(SimParamError {
            field,
            value: value.to_string(),
            allowed: allowed.to_string(),
        })
    }
}

impl SimParams {
    /// Checks every setting against its allowed range; `axis` bounds the
    /// start position and the homing feed. The DEM window is checked only
    /// when the DEM drives the blade forces.
    ///
    /// # Errors
    /// The first setting found out of range.
    pub fn validate(&self, axis: &AxisLimits) -> Result<(), SimParamError> {
        self.validate_plant(axis)?;
        self.validate_bridges()?;
        self.validate_powder()
    }

    fn validate_plant(&self, axis: &AxisLimits) -> Result<(), SimParamError> {
        check(
            "time_scale",
            self.time_scale,
            self.time_scale > 0.0 && self.time_scale <= 1000.0,
            "must be in 0 < scale <= 1000",
        )?;
        check(
            "start_x_mm",
            self.start_x_mm,
            self.start_x_mm >= axis.min_mm && self.start_x_mm <= axis.max_mm,
            "must lie within the axis soft limits",
        )?;
        check(
            "accel_mm_s2",
            self.accel_mm_s2,
            self.accel_mm_s2 > 0.0 && self.accel_mm_s2 <= 100_000.0,
            "must be in 0 < a <= 100000 mm/s²",
        )?;
        check(
            "homing_feed_mm_s",
            self.homing_feed_mm_s,
            self.homing_feed_mm_s > 0.0 && self.homing_feed_mm_s <= axis.max_feed_mm_s,
            "must be in 0 < v <= axis.max_velocity_mm_s",
        )?;
        check(
            "hysteresis_width_fraction",
            self.hysteresis_width_fraction,
            (0.0..=0.3).contains(&self.hysteresis_width_fraction),
            "must be in 0..=0.3 (share of the stroke)",
        )?;
        check(
            "creep_per_decade",
            self.creep_per_decade,
            (0.0..=0.1).contains(&self.creep_per_decade),
            "must be in 0..=0.1",
        )?;
        check(
            "preisach_grid",
            self.preisach_grid as f64,
            (1..=200).contains(&self.preisach_grid),
            "must be an integer in 1..=200",
        )
    }

    fn validate_bridges(&self) -> Result<(), SimParamError> {
        check(
            "block_samples",
            self.block_samples as f64,
            (1..=100_000).contains(&self.block_samples),
            "must be an integer in 1..=100000",
        )?;
        check(
            "noise_uv",
            self.noise_uv,
            self.noise_uv >= 0.0 && self.noise_uv <= 1000.0,
            "must be in 0..=1000 µV",
        )?;
        check(
            "buffer_s",
            self.buffer_s,
            self.buffer_s > 0.0 && self.buffer_s <= 600.0,
            "must be in 0 < t <= 600 s",
        )?;
        for v in self.offsets_uv {
            check(
                "offsets_uv",
                v,
                v.abs() <= 1e5,
                "each must be within ±100000 µV",
            )?;
        }
        for v in self.flexure.cross_talk {
            check(
                "flexure.cross_talk",
                v,
                v.abs() <= 0.5,
                "each must be within ±0.5 (a fraction of the bridge's own sensitivity)",
            )?;
        }
        Ok(())
    }

    fn validate_powder(&self) -> Result<(), SimParamError> {
        let w = &self.powder;
        check(
            "powder",
            w.overflow_mm,
            w.supply_start_mm < w.supply_end_mm
                && w.supply_end_mm <= w.build_start_mm
                && w.build_start_mm < w.build_end_mm
                && w.build_end_mm <= w.overflow_mm,
            "needs supply_start_mm < supply_end_mm <= build_start_mm < build_end_mm <= overflow_mm",
        )?;
        check(
            "powder.blade_length_mm",
            w.blade_length_mm,
            w.blade_length_mm > 0.0,
            "must be > 0 mm",
        )?;
        check(
            "powder.density_kg_m3",
            w.density_kg_m3,
            w.density_kg_m3 > 0.0,
            "must be > 0 kg/m³",
        )?;
        check(
            "powder.packing_fraction",
            w.packing_fraction,
            w.packing_fraction > 0.0 && w.packing_fraction < 0.75,
            "must be in 0 < φ < 0.75",
        )?;
        check(
            "powder.repose_deg",
            w.repose_deg,
            w.repose_deg > 0.0 && w.repose_deg < 90.0,
            "must be in 0 < θ < 90°",
        )?;
        check(
            "powder.dose_factor",
            w.dose_factor,
            w.dose_factor >= 0.0 && w.dose_factor <= 10.0,
            "must be in 0..=10",
        )?;
        check(
            "powder.compaction_n_per_um",
            w.compaction_n_per_um,
            w.compaction_n_per_um >= 0.0 && w.compaction_n_per_um <= 1.0,
            "must be in 0..=1 N/µm",
        )?;
        check(
            "powder.dose_scatter",
            w.dose_scatter,
            w.dose_scatter >= 0.0 && w.dose_scatter <= 0.3,
            "must be in 0..=0.3",
        )?;
        if w.model == PowderModel::Dem {
            w.dem.validate().map_err(|e| SimParamError {
                field: "powder.dem",
                value: "this table".into(),
                allowed: e.to_string(),
            })?;
        }
        Ok(())
    }
}

/// Facts about the machine shared with the real hardware's configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MachineSpec {
    /// Soft limits of the axis.
    pub axis: AxisLimits,
    /// Limits of the piezo outputs.
    pub piezo: PiezoLimits,
    /// Bridge sample rate.
    pub sample_rate: SampleRate,
    /// Left blade-mount stroke at full scale, µm.
    pub stroke_left_um: f64,
    /// Right blade-mount stroke at full scale, µm.
    pub stroke_right_um: f64,
}

impl Default for MachineSpec {
    /// The HAMR recoater: 0–320 mm at up to 150 mm/s, 0–10 V at 50 V/s
    /// into a 15 V/V amplifier, 50 kS/s bridges, strokes 63.8 and 72.5 µm.
    fn default() -> Self {
        Self {
            axis: AxisLimits {
                min_mm: 0.0,
                max_mm: 320.0,
                max_feed_mm_s: 150.0,
            },
            piezo: PiezoLimits {
                min_v: 0.0,
                max_v: 10.0,
                slew_v_per_s: 50.0,
                amplifier_gain: 15.0,
            },
            sample_rate: SampleRate::from_divisor(1).expect("valid divisor"),
            stroke_left_um: 63.8,
            stroke_right_um: 72.5,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_a_bad_value_names_its_field() {
        let axis = MachineSpec::default().axis;
        SimParams::default().validate(&axis).unwrap();
        let p = SimParams {
            start_x_mm: axis.max_mm + 1.0,
            ..SimParams::default()
        };
        let e = p.validate(&axis).unwrap_err();
        assert_eq!(e.field, "start_x_mm");
        assert_eq!(e.allowed, "must lie within the axis soft limits");
        let mut p = SimParams::default();
        p.powder.repose_deg = f64::NAN;
        assert_eq!(p.validate(&axis).unwrap_err().field, "powder.repose_deg");
    }
}
