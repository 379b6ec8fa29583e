//! Blade forces from the DEM for the simulated machine: a short window of
//! the spreading run ([`dem::run_recoat`]) for the pass's layer,
//! velocity and powder, run once or read from a cache, and its force
//! statistics played onto the whole traverse.
//!
//! The window gives the steady shear and normal force per unit blade width
//! (mean and standard deviation) and the correlation length of their
//! fluctuations along the travel. The traverse gets the mean plus a
//! stationary Gauss–Markov fluctuation with the same standard deviation and
//! correlation length (a first-order autoregressive sequence on a grid of a
//! quarter of the correlation length, interpolated linearly), times the
//! blade length.
//!
//! The window's heap is far smaller than the machine's (a fraction of a
//! square millimetre in cross-section against some ten), and the force of a
//! heap on a blade grows with its cross-section (Rankine: ∝ H² ∝ A). So the
//! played force is also scaled by the machine's heap cross-section at the
//! blade, from the mass balance of [`crate::powder::PowderBed::heap_kg_per_m`]
//! with the layer laid at its nominal thickness, over the window's:
//! `F(x) = L · f_DEM(x) · A_heap(x) / A_window`, solid cross-sections.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use dem::{self, RecoatParams, RecoatResult, SizeSpec};

/// Version of the DEM model and of the statistics drawn from it. It is part
/// of every cache key: raise it whenever either changes. 3: spring
/// histories turned into the tangent plane without rescaling and particles
/// renumbered along the cells (the same statistics, other realisations).
pub const MODEL_VERSION: u32 = 3;

/// Where the simulated blade forces come from (`sim.powder.model`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PowderModel {
    /// A DEM window for each layer and velocity ([`DemWindow`]); the
    /// default.
    #[default]
    Dem,
    /// The analytic heap model of [`crate::powder`]: instant, no cache,
    /// for tests sized to its closed-form forces.
    Analytic,
}

/// The DEM window run for a pass (`[sim.powder.dem]`). The defaults are the
/// calibrated medium powder in a window of 4 d_max by 0.3 mm (some 500
/// particles at a 90 µm layer), which runs in a few seconds at 50 mm/s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DemWindow {
    /// Sieve range of the powder, µm: `0-25`, `15-45` or `45-106`.
    pub powder: String,
    /// Surface energy over γ0 = 0.1 mJ/m².
    pub surface_energy: f64,
    /// Rolling resistance coefficient μ_r.
    pub rolling: f64,
    /// Periodic width of the window across the blade, µm (≥ 3 d_max).
    pub width_um: f64,
    /// Length of build plate the window spreads over, mm.
    pub length_mm: f64,
    /// Slowest blade velocity the window is run at, mm/s: slower passes
    /// use the window at this velocity. The window's cost grows as 1/v (a
    /// 10 mm/s window takes five times as long as a 50 mm/s one).
    pub min_velocity_mm_s: f64,
    /// Seed of the window's particles.
    pub seed: u64,
    /// Directory of cached windows (one JSON file per key); None: the
    /// daemon's `data_dir/dem-cache`, or no cache outside the daemon.
    pub cache_dir: Option<PathBuf>,
}

impl Default for DemWindow {
    fn default() -> Self {
        Self {
            powder: "15-45".into(),
            surface_energy: 1.0,
            rolling: 0.1,
            width_um: 180.0,
            length_mm: 0.3,
            min_velocity_mm_s: 50.0,
            seed: 1,
            cache_dir: None,
        }
    }
}

impl DemWindow {
    /// The velocity the window for a pass at `velocity_mm_s` is run at.
    pub fn window_velocity_mm_s(&self, velocity_mm_s: f64) -> f64 {
        velocity_mm_s.max(self.min_velocity_mm_s)
    }

    /// The spreading run for a pass at a layer and velocity.
    ///
    /// # Errors
    /// The first bad setting or argument, named.
    pub fn params(
        &self,
        layer_um: f64,
        velocity_mm_s: f64,
    ) -> Result<RecoatParams, DemWindowError> {
        if !(self.min_velocity_mm_s.is_finite() && self.min_velocity_mm_s > 0.0) {
            return Err(DemWindowError::MinVelocity(self.min_velocity_mm_s));
        }
        let velocity_mm_s = self.window_velocity_mm_s(velocity_mm_s);
        let powder = SizeSpec::by_name(&self.powder)
            .ok_or_else(|| DemWindowError::UnknownPowder(self.powder.clone()))?;
        let mut p = RecoatParams {
            powder,
            layer_um,
            velocity_mm_s,
            width_um: self.width_um,
            window_mm: self.length_mm,
            seed: self.seed,
            ..RecoatParams::default()
        };
        p.contact.surface_energy_ratio = self.surface_energy;
        p.contact.wall_surface_energy_ratio = self.surface_energy;
        p.contact.rolling_friction = self.rolling;
        p.contact.wall_rolling_friction = self.rolling;
        // One thread: the daemon's other tasks keep the second core.
        p.numerics.threads = 1;
        p.validate()?;
        Ok(p)
    }

    /// Checks the settings with a typical layer and velocity.
    ///
    /// # Errors
    /// The first bad setting, named.
    pub fn validate(&self) -> Result<(), DemWindowError> {
        self.params(60.0, 50.0).map(|_| ())
    }
}

/// A DEM window that cannot be run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DemWindowError {
    /// The floor under the window's velocity is not a positive speed.
    #[error("min_velocity_mm_s must be > 0, got {0}")]
    MinVelocity(f64),
    /// Not one of the thesis's three powders.
    #[error("powder {0:?}: unknown; use 0-25, 15-45 or 45-106")]
    UnknownPowder(String),
    /// The run's parameters do not validate (shown without the DEM's
    /// prefix: the parameter is named).
    #[error("{}", .0.0)]
    Param(#[from] dem::ParamError),
}

/// Force statistics of one DEM window: what the cache holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemForceStats {
    /// [`MODEL_VERSION`] of the run.
    pub model_version: u32,
    /// The run's parameters.
    pub params: RecoatParams,
    /// Mean shear force per blade width over the build plate, N/m.
    pub fx_mean_n_per_m: f64,
    /// Its standard deviation, N/m.
    pub fx_std_n_per_m: f64,
    /// Mean normal force per blade width, N/m.
    pub fz_mean_n_per_m: f64,
    /// Its standard deviation, N/m.
    pub fz_std_n_per_m: f64,
    /// Travel over which the shear fluctuation's autocorrelation falls to
    /// 1/e, mm.
    pub correlation_mm: f64,
    /// Solid cross-section of the window's heap (particle volume per unit
    /// width), m².
    pub window_heap_solid_m2: f64,
    /// Packing fraction of the spread layer.
    pub packing_fraction: f64,
    /// Surface roughness of the layer, µm.
    pub roughness_um: f64,
    /// Particles simulated.
    pub particles: usize,
    /// Wall-clock time of the run, s.
    pub wall_time_s: f64,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// Lag (in samples) at which the autocorrelation of `v` first falls below
/// 1/e; at least 1.
fn correlation_lag(v: &[f64]) -> usize {
    let (m, s) = mean_std(v);
    if s == 0.0 || v.len() < 4 {
        return 1;
    }
    let c0 = s * s * v.len() as f64;
    for lag in 1..v.len() / 2 {
        let c: f64 = v
            .iter()
            .zip(&v[lag..])
            .map(|(a, b)| (a - m) * (b - m))
            .sum();
        if c / c0 < (-1.0f64).exp() {
            return lag;
        }
    }
    v.len() / 2
}

impl DemForceStats {
    /// The statistics of a spreading run, over the samples taken while the
    /// blade crosses the measured build plate.
    pub fn from_result(r: &RecoatResult) -> Self {
        let m = &r.metrics;
        let x0 = 2.0 * m.d_max_um * 1e-3;
        let x1 = x0 + r.params.window_mm;
        let steady: Vec<_> = r
            .series
            .iter()
            .filter(|f| f.x_mm >= x0 && f.x_mm <= x1)
            .collect();
        let fx: Vec<f64> = steady.iter().map(|f| f.fx_n_per_m).collect();
        let fz: Vec<f64> = steady.iter().map(|f| f.fz_n_per_m).collect();
        let (fx_mean, fx_std) = mean_std(&fx);
        let (fz_mean, fz_std) = mean_std(&fz);
        let dx_mm = if steady.len() >= 2 {
            (steady[steady.len() - 1].x_mm - steady[0].x_mm) / (steady.len() - 1) as f64
        } else {
            r.params.window_mm
        };
        let d50_mm = r.params.powder.fit().d50_um() * 1e-3;
        let p = &r.params;
        let d_max_m = m.d_max_um * 1e-6;
        // The dose of [`dem::run_recoat`]: `dose_factor` layers at φ = 0.55
        // over the whole travel of the blade front.
        let travel_m = 3.0 * d_max_m + p.window_mm * 1e-3 + p.blade.thickness_um * 1e-6;
        let window_heap_solid_m2 = p.dose_factor * 0.55 * p.layer_um * 1e-6 * travel_m;
        let correlation_mm =
            (correlation_lag(&fx) as f64 * dx_mm).clamp(0.1 * d50_mm, 0.5 * r.params.window_mm);
        Self {
            model_version: MODEL_VERSION,
            params: r.params,
            fx_mean_n_per_m: fx_mean,
            fx_std_n_per_m: fx_std,
            fz_mean_n_per_m: fz_mean,
            fz_std_n_per_m: fz_std,
            correlation_mm,
            window_heap_solid_m2,
            packing_fraction: m.packing_fraction_mean,
            roughness_um: m.roughness_um,
            particles: m.particles,
            wall_time_s: m.wall_time_s,
        }
    }
}

/// The cache file name of a run: the model version and every parameter
/// that matters, readable, so a stale entry is never picked up.
pub fn cache_key(p: &RecoatParams) -> String {
    let c = &p.contact;
    let powder = match p.powder {
        SizeSpec::Sieve { min_um, max_um, .. } => format!("{min_um}-{max_um}"),
        SizeSpec::Percentiles {
            d10_um,
            d50_um,
            d90_um,
        } => format!("{d10_um}_{d50_um}_{d90_um}"),
        SizeSpec::Mono { d_um } => format!("mono{d_um}"),
    };
    // Parameters beyond the named ones (contact law, numerics, heap) are
    // folded into a digest of their JSON.
    let rest = serde_json::to_string(p).expect("parameters serialize");
    let digest = rest.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    });
    format!(
        "v{MODEL_VERSION}_p{powder}_g{}_r{}_layer{}_v{}_w{}_l{}_s{}_{digest:016x}.json",
        c.surface_energy_ratio,
        c.rolling_friction,
        p.layer_um,
        p.velocity_mm_s,
        p.width_um,
        p.window_mm,
        p.seed
    )
}

/// The window's statistics for a layer and velocity: read from `cache`
/// if it holds them, otherwise run (seconds; call it off the async
/// threads) and stored there. A cache that cannot be written is only
/// logged.
///
/// # Errors
/// Bad settings, named.
pub fn load_or_run(
    window: &DemWindow,
    cache: Option<&Path>,
    layer_um: f64,
    velocity_mm_s: f64,
) -> Result<DemForceStats, DemWindowError> {
    let p = window.params(layer_um, velocity_mm_s)?;
    let path = cache.map(|d| d.join(cache_key(&p)));
    if let Some(path) = &path {
        if let Ok(text) = std::fs::read_to_string(path) {
            match serde_json::from_str::<DemForceStats>(&text) {
                Ok(s) if s.model_version == MODEL_VERSION && s.params == p => return Ok(s),
                _ => tracing::warn!(path = %path.display(), "ignoring a stale DEM cache entry"),
            }
        }
    }
    let r = dem::run_recoat(&p, |_| {})?;
    let stats = DemForceStats::from_result(&r);
    tracing::info!(
        layer_um,
        velocity_mm_s,
        fx_n_per_m = stats.fx_mean_n_per_m,
        particles = stats.particles,
        wall_s = stats.wall_time_s,
        "DEM window run"
    );
    if let Some(path) = &path {
        if let Err(e) = store(path, &stats) {
            tracing::warn!(path = %path.display(), "DEM cache not written: {e}");
        }
    }
    Ok(stats)
}

fn store(path: &Path, stats: &DemForceStats) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(
        &tmp,
        serde_json::to_vec_pretty(stats).expect("stats serialize"),
    )?;
    std::fs::rename(&tmp, path)
}

/// The window's forces laid out along the traverse, per unit blade width.
#[derive(Debug, Clone, PartialEq)]
pub struct DemProfile {
    /// The statistics played.
    pub stats: DemForceStats,
    /// Layer it is for, µm.
    pub layer_um: f64,
    start_mm: f64,
    end_mm: f64,
    dx_mm: f64,
    fx: Vec<f64>,
    fz: Vec<f64>,
}

impl DemProfile {
    /// Lays `stats` out from `start_mm` to `end_mm` for a blade
    /// `blade_length_mm` long; the fluctuations are drawn from `seed`.
    ///
    /// The window is a strip of the blade `width_um` wide; strips further
    /// apart than that push on different force chains, so over the whole
    /// blade the fluctuation of the force per width shrinks by
    /// √(width / blade length).
    pub fn new(
        stats: DemForceStats,
        start_mm: f64,
        end_mm: f64,
        blade_length_mm: f64,
        seed: u64,
    ) -> Self {
        let averaging = (stats.params.width_um * 1e-3 / blade_length_mm)
            .sqrt()
            .min(1.0);
        let dx_mm = 0.25 * stats.correlation_mm;
        let n = (((end_mm - start_mm) / dx_mm).ceil() as usize + 2).min(10_000_000);
        let a = (-dx_mm / stats.correlation_mm).exp();
        let b = (1.0 - a * a).sqrt();
        let mut rng = StdRng::seed_from_u64(seed);
        let mut series = |mean: f64, std: f64| {
            let mut e: f64 = StandardNormal.sample(&mut rng);
            (0..n)
                .map(|_| {
                    let v = mean + std * e;
                    let z: f64 = StandardNormal.sample(&mut rng);
                    e = a * e + b * z;
                    v
                })
                .collect::<Vec<f64>>()
        };
        let fx = series(stats.fx_mean_n_per_m, averaging * stats.fx_std_n_per_m);
        let fz = series(stats.fz_mean_n_per_m, averaging * stats.fz_std_n_per_m);
        Self {
            layer_um: stats.params.layer_um,
            stats,
            start_mm,
            end_mm,
            dx_mm,
            fx,
            fz,
        }
    }

    /// The window's shear and normal force per blade width played at
    /// `x_mm`, N/m (zero outside the laid-out range), before the heap
    /// scaling.
    pub fn at(&self, x_mm: f64) -> (f64, f64) {
        if x_mm < self.start_mm || x_mm >= self.end_mm {
            return (0.0, 0.0);
        }
        let u = (x_mm - self.start_mm) / self.dx_mm;
        let i = (u.floor() as usize).min(self.fx.len() - 2);
        let w = (u - i as f64).clamp(0.0, 1.0);
        let lerp = |v: &[f64]| v[i] + w * (v[i + 1] - v[i]);
        (lerp(&self.fx), lerp(&self.fz))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats() -> DemForceStats {
        DemForceStats {
            model_version: MODEL_VERSION,
            params: RecoatParams::default(),
            fx_mean_n_per_m: 2.0,
            fx_std_n_per_m: 0.5,
            fz_mean_n_per_m: 0.4,
            fz_std_n_per_m: 0.1,
            correlation_mm: 0.05,
            window_heap_solid_m2: 1e-8,
            packing_fraction: 0.5,
            roughness_um: 10.0,
            particles: 100,
            wall_time_s: 1.0,
        }
    }

    #[test]
    fn the_profile_plays_the_window_statistics_over_the_bed() {
        // A blade as wide as the window: the window's spread.
        let p = DemProfile::new(stats(), 40.0, 275.0, 0.18, 7);
        // Over the build platform: 140 mm is 2,800 correlation lengths, so
        // the sample mean is within 4 σ/√2800 ≈ 0.04 N/m of the mean and
        // the spread within 10 % of σ.
        let xs: Vec<f64> = (0..14_000).map(|i| 120.0 + 0.01 * i as f64).collect();
        let fx: Vec<f64> = xs.iter().map(|&x| p.at(x).0).collect();
        let (m, s) = mean_std(&fx);
        assert!((m - 2.0).abs() < 0.04, "mean {m}");
        assert!((s - 0.5).abs() < 0.05, "std {s}");
        assert_eq!(p.at(39.9), (0.0, 0.0));
        // A blade 100 windows long: a tenth of it.
        let p = DemProfile::new(stats(), 40.0, 275.0, 18.0, 7);
        let fx: Vec<f64> = xs.iter().map(|&x| p.at(x).0).collect();
        let (m, s) = mean_std(&fx);
        assert!((m - 2.0).abs() < 0.04, "mean {m}");
        assert!((s - 0.05).abs() < 0.005, "std {s}");
        assert_eq!(p.at(275.0), (0.0, 0.0));
    }

    #[test]
    fn the_correlation_lag_is_found() {
        // An AR(1) sequence with a = e^(−1/8) has its 1/e point at lag 8.
        let a = (-1.0f64 / 8.0).exp();
        let mut rng = StdRng::seed_from_u64(3);
        let mut e = 0.0;
        let v: Vec<f64> = (0..200_000)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut rng);
                e = a * e + (1.0 - a * a).sqrt() * z;
                e
            })
            .collect();
        let lag = correlation_lag(&v);
        assert!((7..=9).contains(&lag), "lag {lag}");
    }

    #[test]
    fn cache_keys_differ_by_layer_velocity_and_version_fields() {
        let w = DemWindow::default();
        let a = cache_key(&w.params(60.0, 50.0).unwrap());
        let b = cache_key(&w.params(90.0, 50.0).unwrap());
        let c = cache_key(&w.params(60.0, 100.0).unwrap());
        assert!(a.starts_with(&format!("v{MODEL_VERSION}_")), "{a}");
        assert_ne!(a, b);
        assert_ne!(a, c);
        assert_eq!(a, cache_key(&w.params(60.0, 50.0).unwrap()));
    }

    #[test]
    fn bad_window_settings_are_named() {
        let w = DemWindow {
            powder: "1-2".into(),
            ..DemWindow::default()
        };
        assert!(w.validate().unwrap_err().to_string().contains("powder"));
        let w = DemWindow {
            width_um: 10.0,
            ..DemWindow::default()
        };
        assert!(w.validate().unwrap_err().to_string().contains("width_um"));
    }
}
