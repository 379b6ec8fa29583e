//! The simulated recoater: one coherent machine whose stepper, piezo
//! outputs, bridges and platforms implement the `hal` traits.
//!
//! All devices share one plant state: the axis kinematics ([`motion`]), the
//! piezo-and-lever hysteresis of each side ([`hysteresis`]), the powder bed
//! and the forces it puts on the blade ([`powder`]), and the flexures that
//! turn those forces into bridge signals ([`flexure`]). Time is a
//! [`hal::Clock`] that may run faster than wall time.
#![warn(missing_docs)]

pub mod flexure;
pub mod hysteresis;
pub mod motion;
pub mod powder;
pub mod powder_dem;
pub mod tinyg_emu;

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use hal::Clock;
use hal::bridge::{self, BRIDGES, BridgeBlock, BridgeInput, SampleRate};
use hal::piezo::{self, PiezoLimits, PiezoOutput, PiezoVolts, WriteRejection};
use hal::platform::{self, Platform};
use hal::stepper::{self, AxisLimits, MachineState, MoveRejection, Stepper, StepperStatus};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

use flexure::FlexureResponse;
use hysteresis::PreisachPlant;
use motion::Motion;
use powder::PowderBed;

/// Which front end drives the simulated axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SimStepperKind {
    /// The in-process [`SimStepper`].
    #[default]
    Model,
    /// The TinyG driver, talking to [`tinyg_emu`] over a pseudo-terminal.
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

/// Errors of the simulated devices.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A move outside the limits.
    #[error(transparent)]
    Move(#[from] MoveRejection),
    /// An absolute move before homing.
    #[error("the axis is not homed; home it before an absolute move")]
    NotHomed,
    /// A piezo write outside the range or slew limit.
    #[error(transparent)]
    Write(#[from] WriteRejection),
    /// `read_block` before `start`.
    #[error("bridge acquisition is not started")]
    NotStarted,
    /// A layer thickness the platform cannot make.
    #[error("layer thickness {0} µm must be a positive number")]
    Layer(f64),
    /// The DEM window for a pass could not be run.
    #[error("DEM powder model: {0}")]
    Dem(String),
}

impl stepper::Error for SimError {
    fn kind(&self) -> stepper::ErrorKind {
        match self {
            SimError::Move(_) => stepper::ErrorKind::OutOfRange,
            SimError::NotHomed => stepper::ErrorKind::NotHomed,
            _ => stepper::ErrorKind::Other,
        }
    }
}

impl piezo::Error for SimError {
    fn kind(&self) -> piezo::ErrorKind {
        match self {
            SimError::Write(WriteRejection::Range { .. }) => piezo::ErrorKind::OutOfRange,
            SimError::Write(WriteRejection::Slew { .. }) => piezo::ErrorKind::SlewRate,
            _ => piezo::ErrorKind::Other,
        }
    }
}

impl bridge::Error for SimError {
    fn kind(&self) -> bridge::ErrorKind {
        match self {
            SimError::NotStarted => bridge::ErrorKind::NotStarted,
            _ => bridge::ErrorKind::Other,
        }
    }
}

impl platform::Error for SimError {
    fn kind(&self) -> platform::ErrorKind {
        match self {
            SimError::Layer(_) => platform::ErrorKind::OutOfRange,
            _ => platform::ErrorKind::Other,
        }
    }
}

/// What the simulated plant is really doing, for tests and diagnostics.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PlantSnapshot {
    /// Carriage position, mm.
    pub x_mm: f64,
    /// Carriage velocity, mm/s.
    pub velocity_mm_s: f64,
    /// Controller state.
    pub state: MachineState,
    /// Whether the axis is homed.
    pub homed: bool,
    /// Voltages on the piezo outputs now.
    pub piezo: PiezoVolts,
    /// Lowest voltage ever applied to either output, V.
    pub piezo_min_v: f64,
    /// Highest voltage ever applied to either output, V.
    pub piezo_max_v: f64,
    /// Blade-mount displacement at the left end, µm down.
    pub blade_left_um: f64,
    /// Blade-mount displacement at the right end, µm down.
    pub blade_right_um: f64,
    /// Thickness the build platform last dropped by, µm.
    pub layer_um: f64,
    /// Moves the axis has accepted (homing included).
    pub moves_accepted: u64,
    /// Device time at which the axis last received a feedhold that put it
    /// into hold, s; one received while already held changes nothing and
    /// is not recorded.
    pub last_feedhold_s: Option<f64>,
}

#[derive(Debug)]
struct Plant {
    motion: Motion,
    left: PreisachPlant,
    right: PreisachPlant,
    volts: PiezoVolts,
    volts_at: Option<Duration>,
    min_v: f64,
    max_v: f64,
    layer_um: f64,
    moves_accepted: u64,
    last_feedhold_s: Option<f64>,
    /// The DEM forces prepared for the current pass.
    dem: Option<Arc<powder_dem::DemProfile>>,
    /// A load placed on the blade by hand (calibration weights).
    external: Option<ExternalLoad>,
}

/// A static load on the blade, such as a calibration weight.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExternalLoad {
    /// Shear force, N, positive against the travel.
    pub fx_n: f64,
    /// Normal force, N, positive pushing the blade up (a weight is
    /// negative).
    pub fz_n: f64,
    /// Where it sits along the blade, −1 left flexure … +1 right.
    pub position: f64,
}

impl Plant {
    /// A feedhold received at device time `now` (from any front end).
    fn feedhold(&mut self, now: f64) {
        if self.motion.status(now).2 != MachineState::Hold {
            self.last_feedhold_s = Some(now);
        }
        self.motion.feedhold(now);
    }

    fn apply_volts(&mut self, v: PiezoVolts, now: Duration) {
        self.left.apply_at(v.left_v, now.as_secs_f64());
        self.right.apply_at(v.right_v, now.as_secs_f64());
        self.volts = v;
        self.volts_at = Some(now);
        self.min_v = self.min_v.min(v.left_v).min(v.right_v);
        self.max_v = self.max_v.max(v.left_v).max(v.right_v);
    }
}

#[derive(Clone)]
struct Shared {
    plant: Arc<Mutex<Plant>>,
    clock: Clock,
    spec: MachineSpec,
    params: Arc<SimParams>,
}

impl Shared {
    /// The plant, even after a panic elsewhere poisoned the lock: the safe
    /// state must stay reachable from panic paths.
    fn plant(&self) -> MutexGuard<'_, Plant> {
        self.plant.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn now(&self) -> f64 {
        self.clock.now_s()
    }
}

/// The simulated machine; hands out its devices.
#[derive(Clone)]
pub struct SimMachine {
    shared: Shared,
}

impl SimMachine {
    /// A machine at power-up: carriage at `params.start_x_mm`, not homed,
    /// both piezos at 0 V, with a fresh clock at `params.time_scale`.
    pub fn new(spec: MachineSpec, params: SimParams) -> Self {
        let clock = Clock::scaled(params.time_scale);
        let fs = spec.piezo.max_v;
        let plant = Plant {
            motion: Motion::new(
                params.start_x_mm,
                params.accel_mm_s2,
                params.homing_feed_mm_s,
            ),
            left: PreisachPlant::new(
                spec.stroke_left_um,
                params.hysteresis_width_fraction,
                fs,
                params.preisach_grid,
            )
            .with_creep(params.creep_per_decade),
            right: PreisachPlant::new(
                spec.stroke_right_um,
                params.hysteresis_width_fraction,
                fs,
                params.preisach_grid,
            )
            .with_creep(params.creep_per_decade),
            volts: PiezoVolts::SAFE,
            volts_at: None,
            min_v: 0.0,
            max_v: 0.0,
            layer_um: 0.0,
            moves_accepted: 0,
            external: None,
            last_feedhold_s: None,
            dem: None,
        };
        Self {
            shared: Shared {
                plant: Arc::new(Mutex::new(plant)),
                clock,
                spec,
                params: Arc::new(params),
            },
        }
    }

    /// The machine's clock.
    pub fn clock(&self) -> Clock {
        self.shared.clock
    }

    /// The horizontal axis.
    pub fn stepper(&self) -> SimStepper {
        SimStepper {
            shared: self.shared.clone(),
        }
    }

    /// The two piezo outputs.
    pub fn piezo(&self) -> SimPiezo {
        SimPiezo {
            shared: self.shared.clone(),
        }
    }

    /// The four bridges.
    pub fn bridges(&self) -> SimBridges {
        SimBridges {
            shared: self.shared.clone(),
            running: None,
            rng: StdRng::seed_from_u64(self.shared.params.seed),
        }
    }

    /// A profilometer on the blade mount with `noise_um` rms noise.
    pub fn gauge(&self, noise_um: f64) -> SimGauge {
        SimGauge {
            shared: self.shared.clone(),
            rng: StdRng::seed_from_u64(self.shared.params.seed ^ 0x9e37_79b9),
            noise: Normal::new(0.0, noise_um.max(0.0)).expect("finite noise"),
        }
    }

    /// The powder pistons.
    pub fn platform(&self) -> SimPlatform {
        SimPlatform {
            shared: self.shared.clone(),
        }
    }

    /// Places a static load on the blade (a calibration weight), or takes
    /// it off with `None`; the bridges read it from their next sample on.
    pub fn place_load(&self, load: Option<ExternalLoad>) {
        self.shared.plant().external = load;
    }

    /// The true state of the plant now.
    pub fn probe(&self) -> PlantSnapshot {
        let now = self.shared.now();
        let mut p = self.shared.plant();
        let (x_mm, velocity_mm_s, state) = p.motion.status(now);
        let homed = p.motion.homed(now);
        PlantSnapshot {
            x_mm,
            velocity_mm_s,
            state,
            homed,
            piezo: p.volts,
            piezo_min_v: p.min_v,
            piezo_max_v: p.max_v,
            blade_left_um: p.left.displacement_at(now),
            blade_right_um: p.right.displacement_at(now),
            layer_um: p.layer_um,
            moves_accepted: p.moves_accepted,
            last_feedhold_s: p.last_feedhold_s,
        }
    }
}

/// The simulated axis.
pub struct SimStepper {
    shared: Shared,
}

impl stepper::ErrorType for SimStepper {
    type Error = SimError;
}

impl Stepper for SimStepper {
    fn limits(&self) -> AxisLimits {
        self.shared.spec.axis
    }

    async fn home(&mut self) -> Result<(), SimError> {
        let now = self.shared.now();
        let mut p = self.shared.plant();
        p.motion.queue_home(now);
        p.moves_accepted += 1;
        Ok(())
    }

    async fn move_to(&mut self, x_mm: f64, feed_mm_s: f64) -> Result<(), SimError> {
        self.shared.spec.axis.check_move(x_mm, feed_mm_s)?;
        let now = self.shared.now();
        let mut p = self.shared.plant();
        if !p.motion.homed(now) {
            return Err(SimError::NotHomed);
        }
        p.motion.queue_move(now, x_mm, feed_mm_s);
        p.moves_accepted += 1;
        Ok(())
    }

    async fn feedhold(&mut self) -> Result<(), SimError> {
        let now = self.shared.now();
        self.shared.plant().feedhold(now);
        Ok(())
    }

    async fn resume(&mut self) -> Result<(), SimError> {
        let now = self.shared.now();
        self.shared.plant().motion.resume(now);
        Ok(())
    }

    async fn flush_queue(&mut self) -> Result<(), SimError> {
        let now = self.shared.now();
        self.shared.plant().motion.flush(now);
        Ok(())
    }

    async fn status(&mut self) -> Result<StepperStatus, SimError> {
        let at = self.shared.clock.now();
        let now = at.as_secs_f64();
        let mut p = self.shared.plant();
        let (position_mm, velocity_mm_s, state) = p.motion.status(now);
        Ok(StepperStatus {
            position_mm,
            velocity_mm_s,
            state,
            homed: p.motion.homed(now),
            at,
        })
    }

    fn emergency_stop(&mut self) {
        let now = self.shared.now();
        let mut p = self.shared.plant();
        p.feedhold(now);
        p.motion.flush(now);
    }

    async fn clear_alarm(&mut self) -> Result<(), SimError> {
        // The in-process axis has no alarm state of its own.
        Ok(())
    }
}

/// The simulated piezo outputs.
pub struct SimPiezo {
    shared: Shared,
}

impl piezo::ErrorType for SimPiezo {
    type Error = SimError;
}

impl PiezoOutput for SimPiezo {
    fn limits(&self) -> PiezoLimits {
        self.shared.spec.piezo
    }

    async fn write(&mut self, volts: PiezoVolts) -> Result<(), SimError> {
        let now = self.shared.clock.now();
        let mut p = self.shared.plant();
        self.shared
            .spec
            .piezo
            .check(p.volts, p.volts_at, volts, now)?;
        p.apply_volts(volts, now);
        Ok(())
    }

    fn last_written(&self) -> PiezoVolts {
        self.shared.plant().volts
    }

    async fn write_safe(&mut self) -> Result<(), SimError> {
        self.emergency_safe();
        Ok(())
    }

    fn emergency_safe(&mut self) {
        let now = self.shared.clock.now();
        self.shared.plant().apply_volts(PiezoVolts::SAFE, now);
    }
}

/// The simulated bridges: signals computed from the plant at each sample
/// time, plus offsets and white noise.
pub struct SimBridges {
    shared: Shared,
    /// Device time of the first sample and the next block number.
    running: Option<(f64, u64)>,
    rng: StdRng,
}

impl bridge::ErrorType for SimBridges {
    type Error = SimError;
}

impl BridgeInput for SimBridges {
    fn sample_rate(&self) -> SampleRate {
        self.shared.spec.sample_rate
    }

    async fn start(&mut self) -> Result<(), SimError> {
        self.running = Some((self.shared.now(), 0));
        Ok(())
    }

    async fn read_block(&mut self) -> Result<BridgeBlock, SimError> {
        let (start, seq) = self.running.ok_or(SimError::NotStarted)?;
        let params = &*self.shared.params;
        let n = params.block_samples.max(1);
        let dt = 1.0 / self.sample_rate().hz();
        let block_s = n as f64 * dt;
        let mut seq = seq;
        let t_end = start + (seq + 1) as f64 * block_s;
        self.shared
            .clock
            .sleep_until(Duration::from_secs_f64(t_end))
            .await;
        // A reader that fell further behind than the buffer loses the
        // oldest blocks, and is told so.
        let now = self.shared.now();
        let behind = ((now - params.buffer_s - start) / block_s).floor() as i64 - seq as i64;
        let lost_blocks = behind.max(0) as u64;
        seq += lost_blocks;
        let t0 = start + seq as f64 * block_s;
        self.running = Some((start, seq + 1));

        let noise = Normal::new(0.0, params.noise_uv.max(0.0)).expect("finite noise");
        let mut p = self.shared.plant();
        let _ = p.motion.status(now);
        let h_left = p.left.displacement_at(now);
        let h_right = p.right.displacement_at(now);
        let layer = p.layer_um;
        // A profile prepared for another layer does not apply.
        let dem = p.dem.clone().filter(|d| d.layer_um == layer);
        let external = p
            .external
            .map(|e| params.flexure.bridges_uv(e.fx_n, e.fz_n, e.position));
        let gap_left = layer + params.blade_reference_um - h_left;
        let gap_right = layer + params.blade_reference_um - h_right;
        let mut samples_uv = Vec::with_capacity(n);
        for i in 0..n {
            let t = t0 + i as f64 * dt;
            let (x, v) = p.motion.sample(t);
            let load = params
                .powder
                .load_with(dem.as_deref(), x, v, layer, gap_left, gap_right);
            let mut uv = params
                .flexure
                .bridges_uv(load.fx_n, load.fz_n, load.position);
            for (k, s) in uv.iter_mut().enumerate() {
                *s += external.map_or(0.0, |e| e[k]);
                *s += params.offsets_uv[k] + noise.sample(&mut self.rng);
            }
            samples_uv.push(uv);
        }
        Ok(BridgeBlock {
            seq,
            t0_s: t0,
            dt_s: dt,
            lost_samples: lost_blocks * n as u64,
            samples_uv,
        })
    }

    async fn stop(&mut self) -> Result<(), SimError> {
        self.running = None;
        Ok(())
    }
}

/// The simulated profilometer: the plant's true heights plus noise.
pub struct SimGauge {
    shared: Shared,
    rng: StdRng,
    noise: Normal<f64>,
}

impl hal::gauge::HeightGauge for SimGauge {
    fn read_um(&mut self) -> Result<(f64, f64), hal::gauge::GaugeError> {
        let now = self.shared.now();
        let p = self.shared.plant();
        Ok((
            p.left.displacement_at(now) + self.noise.sample(&mut self.rng),
            p.right.displacement_at(now) + self.noise.sample(&mut self.rng),
        ))
    }
}

/// The simulated pistons.
pub struct SimPlatform {
    shared: Shared,
}

impl platform::ErrorType for SimPlatform {
    type Error = SimError;
}

impl Platform for SimPlatform {
    async fn prepare_layer(&mut self, layer_um: f64) -> Result<(), SimError> {
        if !(layer_um.is_finite() && layer_um > 0.0) {
            return Err(SimError::Layer(layer_um));
        }
        // The pistons take a moment to travel.
        self.shared.clock.sleep(Duration::from_millis(200)).await;
        self.shared.plant().layer_um = layer_um;
        Ok(())
    }

    /// With `sim.powder.model = "dem"`, runs the DEM window for this
    /// layer and velocity on the blocking pool (or reads it from the
    /// cache) and lays its force statistics out along the bed.
    async fn prepare_pass(&mut self, layer_um: f64, velocity_mm_s: f64) -> Result<(), SimError> {
        let bed = &self.shared.params.powder;
        if bed.model != powder_dem::PowderModel::Dem {
            return Ok(());
        }
        {
            let p = self.shared.plant();
            if let Some(d) = &p.dem {
                if d.layer_um == layer_um
                    && d.stats.params.velocity_mm_s == bed.dem.window_velocity_mm_s(velocity_mm_s)
                {
                    return Ok(());
                }
            }
        }
        let window = bed.dem.clone();
        let stats = tokio::task::spawn_blocking(move || {
            powder_dem::load_or_run(
                &window,
                window.cache_dir.as_deref(),
                layer_um,
                velocity_mm_s,
            )
        })
        .await
        .map_err(|e| SimError::Dem(e.to_string()))?
        .map_err(SimError::Dem)?;
        let profile = powder_dem::DemProfile::new(
            stats,
            bed.supply_start_mm,
            bed.overflow_mm,
            bed.blade_length_mm,
            self.shared.params.seed,
        );
        self.shared.plant().dem = Some(Arc::new(profile));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(start_paused = true)]
    async fn the_probe_reports_when_the_axis_went_into_its_last_feedhold() {
        let m = SimMachine::new(MachineSpec::default(), SimParams::default());
        let clock = m.clock();
        let mut axis = m.stepper();
        assert_eq!(m.probe().last_feedhold_s, None);
        axis.home().await.unwrap();
        clock.sleep(Duration::from_secs(2)).await;
        axis.move_to(300.0, 100.0).await.unwrap();
        clock.sleep(Duration::from_millis(500)).await;
        let t_hold = clock.now_s();
        axis.feedhold().await.unwrap();
        assert_eq!(m.probe().last_feedhold_s, Some(t_hold));
        // A second feedhold while held changes nothing and is not recorded.
        clock.sleep(Duration::from_millis(100)).await;
        axis.feedhold().await.unwrap();
        assert_eq!(m.probe().last_feedhold_s, Some(t_hold));
        // After the queue is flushed the axis can be held again.
        axis.flush_queue().await.unwrap();
        axis.move_to(0.0, 100.0).await.unwrap();
        clock.sleep(Duration::from_millis(200)).await;
        let t_stop = clock.now_s();
        axis.emergency_stop();
        assert_eq!(m.probe().last_feedhold_s, Some(t_stop));
        assert!(t_stop > t_hold);
    }
}
