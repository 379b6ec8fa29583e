//! The simulation's parameters: the machine facts it shares with the real
//! hardware's configuration ([`MachineSpec`]) and the settings only the
//! simulation has ([`SimParams`]).

use hal::bridge::{BRIDGES, SampleRate};
use hal::piezo::PiezoLimits;
use hal::stepper::AxisLimits;

use crate::flexure::FlexureResponse;
use crate::powder::PowderBed;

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
    /// Data a reader may fall behind before samples are lost, s.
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
