//! The simulated machine: the plant state every device shares, the
//! [`SimMachine`] that hands the devices out, and the probe that reads the
//! plant's true state for tests and diagnostics.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use hal::Clock;
use hal::piezo::PiezoVolts;
use hal::stepper::MachineState;

use crate::defects::LayerDefects;
use crate::devices::{SimBridges, SimGauge, SimPiezo, SimPlatform, SimStepper};
use crate::hysteresis::PreisachPlant;
use crate::motion::Motion;
use crate::params::{MachineSpec, SimParams};
use crate::powder_dem;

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
pub(crate) struct Plant {
    pub(crate) motion: Motion,
    pub(crate) left: PreisachPlant,
    pub(crate) right: PreisachPlant,
    pub(crate) volts: PiezoVolts,
    pub(crate) volts_at: Option<Duration>,
    pub(crate) min_v: f64,
    pub(crate) max_v: f64,
    pub(crate) layer_um: f64,
    pub(crate) moves_accepted: u64,
    pub(crate) last_feedhold_s: Option<f64>,
    /// The DEM forces prepared for the current pass.
    pub(crate) dem: Option<Arc<powder_dem::DemProfile>>,
    /// A load placed on the blade by hand (calibration weights).
    pub(crate) external: Option<ExternalLoad>,
    /// Layers the pistons have prepared since power-up.
    pub(crate) layers_prepared: u64,
    /// This layer's dose multiplier and avalanches (natural scatter).
    pub(crate) variation: (f64, Option<Arc<crate::powder::Avalanches>>),
    /// What the current print makes go wrong in this layer.
    pub(crate) defects: Option<Arc<LayerDefects>>,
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
    pub(crate) fn feedhold(&mut self, now: f64) {
        if self.motion.status(now).2 != MachineState::Hold {
            self.last_feedhold_s = Some(now);
        }
        self.motion.feedhold(now);
    }

    pub(crate) fn apply_volts(&mut self, v: PiezoVolts, now: Duration) {
        self.left.apply_at(v.left_v, now.as_secs_f64());
        self.right.apply_at(v.right_v, now.as_secs_f64());
        self.volts = v;
        self.volts_at = Some(now);
        self.min_v = self.min_v.min(v.left_v).min(v.right_v);
        self.max_v = self.max_v.max(v.left_v).max(v.right_v);
    }
}

/// What every device of one machine holds: the plant, the clock and the
/// parameters.
#[derive(Clone)]
pub(crate) struct Shared {
    pub(crate) plant: Arc<Mutex<Plant>>,
    pub(crate) clock: Clock,
    pub(crate) spec: MachineSpec,
    pub(crate) params: Arc<SimParams>,
}

impl Shared {
    /// The plant, even after a panic elsewhere poisoned the lock: the safe
    /// state must stay reachable from panic paths.
    pub(crate) fn plant(&self) -> MutexGuard<'_, Plant> {
        self.plant.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(crate) fn now(&self) -> f64 {
        self.clock.now_s()
    }
}

/// The simulated machine; hands out its devices.
#[derive(Clone)]
pub struct SimMachine {
    pub(crate) shared: Shared,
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
            layers_prepared: 0,
            variation: (1.0, None),
            defects: None,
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

    /// The parameters the machine was made with.
    pub fn params(&self) -> &SimParams {
        &self.shared.params
    }

    /// The machine's clock.
    pub fn clock(&self) -> Clock {
        self.shared.clock
    }

    /// The horizontal axis.
    pub fn stepper(&self) -> SimStepper {
        SimStepper::new(self.shared.clone())
    }

    /// The two piezo outputs.
    pub fn piezo(&self) -> SimPiezo {
        SimPiezo::new(self.shared.clone())
    }

    /// The four bridges.
    pub fn bridges(&self) -> SimBridges {
        SimBridges::new(self.shared.clone())
    }

    /// A profilometer on the blade mount with `noise_um` rms noise.
    pub fn gauge(&self, noise_um: f64) -> SimGauge {
        SimGauge::new(self.shared.clone(), noise_um)
    }

    /// The powder pistons.
    pub fn platform(&self) -> SimPlatform {
        SimPlatform::new(self.shared.clone())
    }

    /// Places a static load on the blade (a calibration weight), or takes
    /// it off with `None`; the bridges read it from their next sample on.
    pub fn place_load(&self, load: Option<ExternalLoad>) {
        self.shared.plant().external = load;
    }

    /// Sets what goes wrong in the layers from now on (a print's defects
    /// resolved for its next layer), or clears it with `None`.
    pub fn set_layer_defects(&self, defects: Option<LayerDefects>) {
        self.shared.plant().defects = defects.map(Arc::new);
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

#[cfg(test)]
mod tests {
    use hal::stepper::Stepper;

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
