//! The device front ends over the shared plant: the axis, the piezo
//! outputs, the bridges, the profilometer and the pistons, each
//! implementing its `hal` trait.

use std::sync::Arc;
use std::time::Duration;

use hal::bridge::{self, BridgeBlock, BridgeInput, SampleRate};
use hal::piezo::{self, PiezoLimits, PiezoOutput, PiezoVolts};
use hal::platform::{self, Platform};
use hal::stepper::{self, AxisLimits, Stepper, StepperStatus};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

use crate::error::SimError;
use crate::machine::Shared;
use crate::powder::PowderBed;
use crate::powder_dem;

/// The simulated axis.
pub struct SimStepper {
    shared: Shared,
}

impl SimStepper {
    pub(crate) fn new(shared: Shared) -> Self {
        Self { shared }
    }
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

impl SimPiezo {
    pub(crate) fn new(shared: Shared) -> Self {
        Self { shared }
    }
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

impl SimBridges {
    /// Stopped, with the bridge noise seeded from `params.seed`.
    pub(crate) fn new(shared: Shared) -> Self {
        let rng = StdRng::seed_from_u64(shared.params.seed);
        Self {
            shared,
            running: None,
            rng,
        }
    }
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
        // oldest blocks, and is told so. The buffer is wall-clock time: a
        // simulation sped up by `time_scale` holds that much more device
        // time, so a stall of the host costs what it would on the machine
        // and a fast test is no more fragile than a real pass.
        let now = self.shared.now();
        let buffer_s = params.buffer_s * params.time_scale.max(1.0);
        let behind = ((now - buffer_s - start) / block_s).floor() as i64 - seq as i64;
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
        let defects = p.defects.clone();
        // This layer's bed: its own dose (the print's, scattered) and
        // avalanche phase.
        let (dose_mult, avalanches) = p.variation.clone();
        let base_dose = defects
            .as_ref()
            .and_then(|d| d.dose_factor)
            .unwrap_or(params.powder.dose_factor);
        let bed = PowderBed {
            dose_factor: base_dose * dose_mult,
            avalanches,
            ..params.powder.clone()
        };
        let drag_scale = defects.as_ref().map_or(1.0, |d| d.drag_scale);
        let mut samples_uv = Vec::with_capacity(n);
        for i in 0..n {
            let t = t0 + i as f64 * dt;
            let (x, v) = p.motion.sample(t);
            let hop = defects.as_ref().map_or(0.0, |d| d.hop_um(t));
            let (gl, gr) = (gap_left + hop, gap_right + hop);
            let mut load = bed.load_with(dem.as_deref(), x, v, layer, gl, gr);
            load.fx_n *= drag_scale;
            load.fz_n *= drag_scale;
            let mut uv = params
                .flexure
                .bridges_uv(load.fx_n, load.fz_n, load.position);
            if let Some(d) = &defects {
                for extra in d.loads(&bed, x, v, hop, gl, gr) {
                    let e = params
                        .flexure
                        .bridges_uv(extra.fx_n, extra.fz_n, extra.position);
                    for (s, e) in uv.iter_mut().zip(e) {
                        *s += e;
                    }
                }
            }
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

impl SimGauge {
    /// `noise_um` rms noise, seeded apart from the bridges' noise.
    pub(crate) fn new(shared: Shared, noise_um: f64) -> Self {
        let rng = StdRng::seed_from_u64(shared.params.seed ^ 0x9e37_79b9);
        Self {
            shared,
            rng,
            noise: Normal::new(0.0, noise_um.max(0.0)).expect("finite noise"),
        }
    }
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

impl SimPlatform {
    pub(crate) fn new(shared: Shared) -> Self {
        Self { shared }
    }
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
        let mut p = self.shared.plant();
        p.layer_um = layer_um;
        // Each layer's dose and avalanches differ a little from the last.
        let bed = &self.shared.params.powder;
        let mut rng = StdRng::seed_from_u64(
            self.shared.params.seed ^ p.layers_prepared.wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let scatter = Normal::new(1.0, bed.dose_scatter).expect("validated scatter");
        let avalanches = crate::powder::Avalanches::draw(&mut rng, bed.overflow_mm + 10.0, 1.0);
        p.variation = (
            scatter.sample(&mut rng).max(0.0),
            Some(Arc::new(avalanches)),
        );
        p.layers_prepared += 1;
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
        .map_err(|e| SimError::Dem(e.to_string()))?;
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
