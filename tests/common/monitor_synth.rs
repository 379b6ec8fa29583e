//! Print layers' force traces as the daemon records them, made from the
//! simulated machine's powder and contact laws (`sim_hal::powder`,
//! `sim_hal::defects`) without the devices: the layer monitor's blind test
//! (tests/monitor_blind.rs) and its benchmark (benches/monitor.rs).
//!
//! Rows at the daemon's 1 kS/s after decimation; shear and normal force of
//! the powder and of each defect, the load position of their sum (the
//! force-weighted position, as the load-position calibration reports it)
//! and white noise per row at the print's noise level. The powder's own
//! layer-to-layer variation is the simulated bed's: a dose scattered by 2 %
//! and avalanches that do not repeat between layers.
#![allow(dead_code)]

use std::sync::Arc;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use recoater::monitor::MonitorSettings;
use recoater::trace::TraceRow;
use sim_hal::defects::LayerDefects;
use sim_hal::powder::{Avalanches, PowderBed};

/// Trace rows per second after decimation (50 kS/s / 50).
pub const ROW_HZ: f64 = 1000.0;
/// One print's conditions, drawn from its seed.
pub struct Print {
    pub bed: PowderBed,
    pub velocity_mm_s: f64,
    pub layer_um: f64,
    pub noise_n: f64,
    pub rng: StdRng,
}

impl Print {
    pub fn draw(seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        // The three powders of the thesis (angle of repose 33/43/63°).
        let repose = [33.0, 43.0, 63.0][rng.random_range(0..3)];
        let bed = PowderBed {
            repose_deg: repose,
            friction: rng.random_range(0.4..0.8),
            ..PowderBed::default()
        };
        Self {
            bed,
            velocity_mm_s: rng.random_range(50.0..150.0),
            layer_um: [30.0, 50.0, 80.0][rng.random_range(0..3)],
            noise_n: [0.0005, 0.002, 0.005][rng.random_range(0..3)],
            rng,
        }
    }

    /// One layer's trace with `defects`.
    pub fn layer(&mut self, defects: &LayerDefects) -> Vec<TraceRow> {
        let dose = Normal::new(1.0, self.bed.dose_scatter)
            .unwrap()
            .sample(&mut self.rng);
        let bed = PowderBed {
            dose_factor: defects.dose_factor.unwrap_or(self.bed.dose_factor) * dose,
            avalanches: Some(Arc::new(Avalanches::draw(&mut self.rng, 320.0, 1.0))),
            ..self.bed.clone()
        };
        let noise = Normal::new(0.0, self.noise_n).unwrap();
        let v = self.velocity_mm_s;
        let dt = 1.0 / ROW_HZ;
        let end = 290.0;
        let n = (end / v / dt) as usize;
        let gap = self.layer_um;
        (0..n)
            .map(|i| {
                let t = i as f64 * dt;
                let x = 5.0 + v * t;
                let hop = defects.hop_um(t);
                let mut load = bed.load(x, v, self.layer_um, gap + hop, gap + hop);
                load.fx_n *= defects.drag_scale;
                load.fz_n *= defects.drag_scale;
                let mut loads = vec![load];
                loads.extend(defects.loads(&bed, x, v, hop, gap + hop, gap + hop));
                let fx: f64 = loads.iter().map(|l| l.fx_n).sum();
                let fz: f64 = loads.iter().map(|l| l.fz_n).sum();
                let fx_m = fx + noise.sample(&mut self.rng);
                let fz_m = fz + noise.sample(&mut self.rng);
                // The calibration places loads above a few mN; its position
                // error grows as the load shrinks.
                let position = (fz.abs() > 0.003).then(|| {
                    let p = loads.iter().map(|l| l.fz_n * l.position).sum::<f64>() / fz;
                    (p + noise.sample(&mut self.rng) / fz.abs()).clamp(-1.0, 1.0)
                });
                TraceRow {
                    t_s: t,
                    x_mm: x,
                    fx_n: fx_m,
                    fz_n: fz_m,
                    uv: [0.0; 4],
                    position,
                }
            })
            .collect()
    }

    /// Layer-to-layer noise of the drag: the standard deviation over clean
    /// layers of the shear force in one 0.5 mm bin, median over the build
    /// platform.
    pub fn drag_noise(&mut self, settings: &MonitorSettings) -> f64 {
        let layers: Vec<Vec<f64>> = (0..8)
            .map(|_| {
                let rows = self.layer(&LayerDefects::default());
                bin_fx(&rows, settings)
            })
            .collect();
        let nb = layers[0].len();
        let mut sds: Vec<f64> = (0..nb)
            .map(|b| {
                let v: Vec<f64> = layers.iter().map(|l| l[b]).collect();
                let m = v.iter().sum::<f64>() / v.len() as f64;
                (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
            })
            .collect();
        sds.sort_by(f64::total_cmp);
        sds[nb / 2]
    }

    /// Height above the gap that gives a contact of shear `fx_n`.
    pub fn height_for_fx(&self, fx_n: f64) -> f64 {
        self.layer_um + fx_n / (0.8 * self.bed.dig_stiffness_n_per_um)
    }
}

pub fn bin_fx(rows: &[TraceRow], s: &MonitorSettings) -> Vec<f64> {
    let nb = ((s.build_end_mm - s.build_start_mm) / s.bin_mm).ceil() as usize;
    let mut sum = vec![(0.0, 0.0); nb];
    for r in rows {
        if r.x_mm >= s.build_start_mm && r.x_mm < s.build_end_mm {
            let b = ((r.x_mm - s.build_start_mm) / s.bin_mm) as usize;
            sum[b.min(nb - 1)].0 += r.fx_n;
            sum[b.min(nb - 1)].1 += 1.0;
        }
    }
    sum.iter()
        .map(|(s, n): &(f64, f64)| s / n.max(1.0))
        .collect()
}
