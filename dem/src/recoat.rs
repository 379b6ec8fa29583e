//! The spreading scenario: a heap on the supply floor ahead of a rigid
//! blade, a build plate one layer below the supply floor, the blade moving
//! at the recoat velocity; the layer it leaves is measured.
//!
//! x runs along the travel with the build plate starting at x = 0, y across
//! the blade (periodic), z up from the build plate.

use std::time::Instant;

use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use super::contact::ContactParams;
use super::geometry::{Shape, Wall};
use super::metrics;
use super::neighbors::Domain;
use super::psd::SizeSpec;
use super::scenario::{self, Numerics, ParamError, Phase, Progress, non_negative, positive};
use super::system::Simulation;
use super::system::StageTimes;

/// Shape of the blade's tip: a flat vertical front face, a flat bottom.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BladeGeometry {
    /// Blade thickness along the travel, µm.
    pub thickness_um: f64,
    /// Radius of the bottom edges, µm (0: sharp).
    pub edge_radius_um: f64,
}

impl Default for BladeGeometry {
    fn default() -> Self {
        Self {
            thickness_um: 50.0,
            edge_radius_um: 0.0,
        }
    }
}

/// Parameters of one spreading run. `Default` is the calibrated medium
/// powder (15–45 µm, γ = γ0) at CI scale (about a thousand particles).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecoatParams {
    /// Size distribution.
    pub powder: SizeSpec,
    /// Particle density, kg/m³ (Ti-6Al-4V).
    pub density_kg_m3: f64,
    /// Contact model, including γ/γ0 and rolling resistance.
    pub contact: ContactParams,
    /// Time step, skin and threads.
    pub numerics: Numerics,
    /// Friction coefficient of the build plate and the supply floor.
    /// They stand for a rough plate or the previous powder layer: a sphere
    /// resting in the hollow between three touching spheres of a layer
    /// below sits on contacts inclined 35.3° from the vertical, so pushing
    /// it out takes a tangential force of at least tan 35.3° = 0.71 of its
    /// load before any friction; a smooth wall's μ = 0.5 would let the
    /// spread layer slide away with the heap.
    pub plate_friction: f64,
    /// Rolling resistance coefficient of the build plate and the supply
    /// floor (the same argument for rolling out of the hollow).
    pub plate_rolling_friction: f64,
    /// Layer thickness: how far the build plate lies below the supply
    /// floor, µm (default 2 d_max of the medium powder).
    pub layer_um: f64,
    /// Height of the blade tip above the build plate, µm (None: the layer
    /// thickness, level with the supply floor).
    pub gap_um: Option<f64>,
    /// Blade velocity, mm/s.
    pub velocity_mm_s: f64,
    /// Periodic width across the blade, µm (default 4 d_max).
    pub width_um: f64,
    /// Length of the build plate over which the layer is measured, mm.
    pub window_mm: f64,
    /// Powder in the heap over what a layer of packing fraction 0.55 over
    /// the whole travel would take.
    pub dose_factor: f64,
    /// Height of the block of loose powder the heap settles from, µm.
    pub heap_height_um: f64,
    /// Blade tip shape.
    pub blade: BladeGeometry,
    /// Longest settling time before the blade moves, ms (settling ends
    /// earlier once no particle moves faster than `rest_speed_mm_s`).
    pub settle_ms: f64,
    /// Speed below which the heap counts as settled, mm/s.
    pub rest_speed_mm_s: f64,
    /// Settling time after it stops, ms.
    pub relax_ms: f64,
    /// Length of the packing-fraction volumes along x, µm (None: d_max).
    pub bin_um: Option<f64>,
    /// Interval of the force time series, µs.
    pub sample_interval_us: f64,
    /// Seed of sizes and positions.
    pub seed: u64,
}

impl Default for RecoatParams {
    fn default() -> Self {
        Self {
            powder: SizeSpec::MEDIUM,
            density_kg_m3: 4430.0,
            contact: ContactParams::default(),
            numerics: Numerics::default(),
            plate_friction: 1.0,
            plate_rolling_friction: 0.5,
            layer_um: 90.0,
            gap_um: None,
            velocity_mm_s: 50.0,
            width_um: 180.0,
            window_mm: 0.5,
            dose_factor: 1.6,
            heap_height_um: 400.0,
            blade: BladeGeometry::default(),
            settle_ms: 15.0,
            rest_speed_mm_s: 2.0,
            relax_ms: 0.2,
            bin_um: None,
            sample_interval_us: 10.0,
            seed: 1,
        }
    }
}

impl RecoatParams {
    /// The blade gap above the build plate, µm.
    pub fn gap(&self) -> f64 {
        self.gap_um.unwrap_or(self.layer_um)
    }

    /// Checks every parameter.
    ///
    /// # Errors
    /// A [`ParamError`] naming the first bad parameter.
    pub fn validate(&self) -> Result<(), ParamError> {
        self.powder.validate()?;
        self.contact.validate()?;
        self.numerics.validate()?;
        positive("density_kg_m3", self.density_kg_m3)?;
        non_negative("plate_friction", self.plate_friction)?;
        non_negative("plate_rolling_friction", self.plate_rolling_friction)?;
        positive("layer_um", self.layer_um)?;
        positive("velocity_mm_s", self.velocity_mm_s)?;
        positive("window_mm", self.window_mm)?;
        positive("heap_height_um", self.heap_height_um)?;
        positive("blade.thickness_um", self.blade.thickness_um)?;
        non_negative("blade.edge_radius_um", self.blade.edge_radius_um)?;
        non_negative("settle_ms", self.settle_ms)?;
        positive("rest_speed_mm_s", self.rest_speed_mm_s)?;
        non_negative("relax_ms", self.relax_ms)?;
        positive("sample_interval_us", self.sample_interval_us)?;
        if !(self.dose_factor.is_finite() && self.dose_factor >= 1.0) {
            return Err(ParamError(format!(
                "dose_factor must be ≥ 1, got {}",
                self.dose_factor
            )));
        }
        let psd = self.powder.fit();
        let gap = self.gap();
        if !(gap.is_finite() && gap >= psd.d_min_um) {
            return Err(ParamError(format!(
                "gap_um {gap} is smaller than the smallest particle, d_min = {:.1} µm",
                psd.d_min_um
            )));
        }
        if !(self.width_um.is_finite() && self.width_um >= 3.0 * psd.d_max_um) {
            return Err(ParamError(format!(
                "width_um must be at least 3 d_max = {:.0} µm, got {}",
                3.0 * psd.d_max_um,
                self.width_um
            )));
        }
        if let Some(b) = self.bin_um {
            positive("bin_um", b)?;
            if b > 1e3 * self.window_mm {
                return Err(ParamError(format!(
                    "bin_um {b} is longer than the window ({} mm)",
                    self.window_mm
                )));
            }
        }
        if self.velocity_mm_s * 1e-3 > 20.0 * self.contact.max_velocity_m_s {
            return Err(ParamError(format!(
                "velocity_mm_s {} is far above the velocity the contact stiffness is designed for ({} m/s)",
                self.velocity_mm_s, self.contact.max_velocity_m_s
            )));
        }
        Ok(())
    }
}

/// One sample of the blade force time series.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ForceSample {
    /// Time since the blade started, s.
    pub t_s: f64,
    /// Blade front face position from the start of the build plate, mm.
    pub x_mm: f64,
    /// Shear force per unit blade width, positive against the travel, N/m.
    pub fx_n_per_m: f64,
    /// Normal force per unit blade width, positive pushing the blade up,
    /// N/m.
    pub fz_n_per_m: f64,
}

/// Measures of a spread layer and of the blade forces.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RecoatMetrics {
    /// Mean packing fraction of the layer volumes (plate to blade gap).
    pub packing_fraction_mean: f64,
    /// Standard deviation of the packing fraction between volumes.
    pub packing_fraction_std: f64,
    /// Standard deviation of the surface height map, µm (bare plate
    /// counts as height 0).
    pub roughness_um: f64,
    /// Mean surface height, µm.
    pub mean_height_um: f64,
    /// Share of the map covered by powder.
    pub coverage: f64,
    /// Mean shear force per width while the blade crosses the plate, N/m.
    pub fx_mean_n_per_m: f64,
    /// RMS shear force per width, N/m.
    pub fx_rms_n_per_m: f64,
    /// Mean normal force per width, N/m.
    pub fz_mean_n_per_m: f64,
    /// RMS normal force per width, N/m.
    pub fz_rms_n_per_m: f64,
    /// Particles simulated.
    pub particles: usize,
    /// Particles centred in the measured window below the gap.
    pub particles_in_layer: usize,
    /// Smallest and largest diameters of the distribution, µm.
    pub d_min_um: f64,
    /// Largest diameter, µm.
    pub d_max_um: f64,
    /// Time step, s.
    pub dt_s: f64,
    /// Steps taken.
    pub steps: u64,
    /// Simulated time, s.
    pub simulated_s: f64,
    /// Wall-clock time, s.
    pub wall_time_s: f64,
    /// Wall-clock time per stage.
    pub stage_times: StageTimes,
}

/// Result of [`run_recoat`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecoatResult {
    /// The parameters run.
    pub params: RecoatParams,
    /// Summary measures.
    pub metrics: RecoatMetrics,
    /// Packing fraction of each volume along the window.
    pub packing_bins: Vec<f64>,
    /// Blade force time series.
    pub series: Vec<ForceSample>,
}

/// Runs one spreading simulation. `progress` is called every few hundred
/// steps.
///
/// # Errors
/// A [`ParamError`] if the parameters do not validate.
pub fn run_recoat(
    params: &RecoatParams,
    mut progress: impl FnMut(Progress),
) -> Result<RecoatResult, ParamError> {
    params.validate()?;
    let wall_start = Instant::now();
    let p = params;
    let psd = p.powder.fit();
    let (dmin, dmax) = (psd.d_min_um * 1e-6, psd.d_max_um * 1e-6);
    let g = RecoatGeometry::of(p);
    let (w, t, gap, thick) = (g.width_m, g.layer_m, g.gap_m, g.blade_thickness_m);
    let (x_end, heap_h, x_b0) = (g.x_end_m, g.heap_height_m, g.blade_start_m);
    let domain = g.domain;
    let mut sim =
        scenario::powder_simulation(&p.contact, &p.numerics, &psd, p.density_kg_m3, domain);
    let (mu_p, mur_p) = (p.plate_friction, p.plate_rolling_friction);
    sim.add_wall(Wall::floor(0.0).with_grip(mu_p, mur_p));
    sim.add_wall(
        Wall::fixed(Shape::Slab {
            x_min: domain.lo[0] - 1e-3,
            x_max: 0.0,
            z_min: -1e-3,
            z_max: t,
            corner_m: 0.0,
        })
        .with_grip(mu_p, mur_p),
    );
    let mut blade = Wall::fixed(Shape::Slab {
        x_min: -thick,
        x_max: 0.0,
        z_min: gap,
        z_max: gap + 3.0 * heap_h + 1e-3,
        corner_m: p.blade.edge_radius_um * 1e-6,
    });
    blade.offset_m = [x_b0, 0.0, 0.0];
    let blade_id = sim.add_wall(blade);
    fill_heap(&mut sim, p, &g);
    let dt = sim.dt_s();
    let v = p.velocity_mm_s * 1e-3;
    let settle_steps = (p.settle_ms * 1e-3 / dt).ceil() as u64;
    let move_steps = ((x_end - x_b0) / v / dt).ceil() as u64;
    let relax_steps = (p.relax_ms * 1e-3 / dt).ceil() as u64;
    let total = (settle_steps + move_steps + relax_steps).max(1) as f64;
    let report_every = 500u64;
    let mut report =
        |sim: &super::system::Simulation, phase| progress(Progress::of(sim, phase, total));
    // The heap starts as a loose block in the air: let it fall and come to
    // rest before the blade moves (a 400 µm drop alone takes 9 ms).
    let rest = p.rest_speed_mm_s * 1e-3;
    for s in 0..settle_steps {
        sim.step();
        if s % report_every == 0 {
            if s > 0 && sim.max_speed_m_s() < rest {
                break;
            }
            report(&sim, Phase::Settle);
        }
    }
    sim.wall_mut(blade_id).velocity_m_s = [v, 0.0, 0.0];
    let sample_steps = ((p.sample_interval_us * 1e-6 / dt).round() as u64).max(1);
    let mut series = Vec::with_capacity((move_steps / sample_steps + 2) as usize);
    let t_move = sim.time_s();
    let mut s = 0u64;
    loop {
        let front = sim.wall(blade_id).offset_m[0];
        if front >= x_end {
            break;
        }
        sim.step();
        s += 1;
        if s % sample_steps == 0 {
            let f = sim.wall_force_n(blade_id);
            series.push(ForceSample {
                t_s: sim.time_s() - t_move,
                x_mm: sim.wall(blade_id).offset_m[0] * 1e3,
                fx_n_per_m: -f[0] / w,
                fz_n_per_m: f[2] / w,
            });
        }
        if s % report_every == 0 {
            report(&sim, Phase::Move);
        }
    }
    sim.wall_mut(blade_id).velocity_m_s = [0.0; 3];
    for s in 0..relax_steps {
        sim.step();
        if s % report_every == 0 {
            report(&sim, Phase::Relax);
        }
    }
    report(&sim, Phase::Relax);

    let layer = measure_layer(p, sim.positions(), sim.radii(), sim.active(), &series);
    let metrics = RecoatMetrics {
        packing_fraction_mean: layer.packing_fraction_mean,
        packing_fraction_std: layer.packing_fraction_std,
        roughness_um: layer.roughness_um,
        mean_height_um: layer.mean_height_um,
        coverage: layer.coverage,
        fx_mean_n_per_m: layer.fx_mean_n_per_m,
        fx_rms_n_per_m: layer.fx_rms_n_per_m,
        fz_mean_n_per_m: layer.fz_mean_n_per_m,
        fz_rms_n_per_m: layer.fz_rms_n_per_m,
        particles: sim.len(),
        particles_in_layer: layer.particles_in_layer,
        d_min_um: dmin * 1e6,
        d_max_um: dmax * 1e6,
        dt_s: dt,
        steps: sim.steps(),
        simulated_s: sim.time_s(),
        wall_time_s: wall_start.elapsed().as_secs_f64(),
        stage_times: sim.stage_times(),
    };
    Ok(RecoatResult {
        params: *params,
        metrics,
        packing_bins: layer.packing_bins,
        series,
    })
}

/// Where things are in a spreading run: the measured window, the blade's
/// path, the heap and the box. Lengths in m; x from the start of the build
/// plate, z from the plate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecoatGeometry {
    /// Periodic width.
    pub width_m: f64,
    /// Layer thickness: the supply floor's height above the plate.
    pub layer_m: f64,
    /// Blade tip above the plate.
    pub gap_m: f64,
    /// Blade thickness.
    pub blade_thickness_m: f64,
    /// Start of the measured window.
    pub window_start_m: f64,
    /// End of the measured window.
    pub window_end_m: f64,
    /// Where the blade's front face stops.
    pub x_end_m: f64,
    /// Where the blade's front face starts (behind the heap).
    pub blade_start_m: f64,
    /// Height of the loose heap block.
    pub heap_height_m: f64,
    /// Solid volume of powder in the heap.
    pub solid_m3: f64,
    /// The simulation box.
    pub domain: Domain,
}

impl RecoatGeometry {
    /// The geometry of `p` (expected valid).
    pub fn of(p: &RecoatParams) -> Self {
        let dmax = p.powder.fit().d_max_um * 1e-6;
        let w = p.width_um * 1e-6;
        let t = p.layer_um * 1e-6;
        let thick = p.blade.thickness_um * 1e-6;
        let x_w0 = 2.0 * dmax;
        let x_w1 = x_w0 + p.window_mm * 1e-3;
        let x_end = x_w1 + thick + dmax;
        let solid = p.dose_factor * 0.55 * t * w * x_end;
        let heap_h = p.heap_height_um * 1e-6;
        let heap_l = solid / (0.3 * w * heap_h);
        let x_b0 = -heap_l - 0.5 * dmax;
        Self {
            width_m: w,
            layer_m: t,
            gap_m: p.gap() * 1e-6,
            blade_thickness_m: thick,
            window_start_m: x_w0,
            window_end_m: x_w1,
            x_end_m: x_end,
            blade_start_m: x_b0,
            heap_height_m: heap_h,
            solid_m3: solid,
            domain: Domain {
                lo: [x_b0 - thick - dmax, 0.0, -dmax],
                hi: [x_end + 1.5 * heap_l + 1e-3, w, t + 1.5 * heap_h + dmax],
                periodic: [false, true, false],
            },
        }
    }
}

/// Pours the loose heap block on the supply floor in front of the blade
/// from the run's seed.
fn fill_heap(sim: &mut Simulation, p: &RecoatParams, g: &RecoatGeometry) {
    let psd = p.powder.fit();
    let dmax = psd.d_max_um * 1e-6;
    let mut rng = StdRng::seed_from_u64(p.seed);
    scenario::fill_box(
        sim,
        &mut rng,
        &psd,
        [g.blade_start_m + 0.02 * dmax, 0.0, g.layer_m],
        [-0.02 * dmax, g.width_m, g.layer_m + g.heap_height_m],
        g.solid_m3,
    );
}

/// The particles (centre m, radius m) a spreading run of `params` starts
/// with, in its order: what another code is given to start from the same
/// heap (`recoater dem export`).
///
/// # Errors
/// A [`ParamError`] if the parameters do not validate.
pub fn heap_fill(params: &RecoatParams) -> Result<Vec<([f64; 3], f64)>, ParamError> {
    params.validate()?;
    let g = RecoatGeometry::of(params);
    Ok(scenario::placed_particles(
        &params.contact,
        &params.numerics,
        &params.powder.fit(),
        params.density_kg_m3,
        g.domain,
        |sim| fill_heap(sim, params, &g),
    ))
}

/// What is measured on a spread layer and its blade force series.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerMeasure {
    /// Packing fraction of each volume along the window.
    pub packing_bins: Vec<f64>,
    /// Their mean.
    pub packing_fraction_mean: f64,
    /// Their standard deviation.
    pub packing_fraction_std: f64,
    /// Surface height map's standard deviation, µm.
    pub roughness_um: f64,
    /// Mean surface height, µm.
    pub mean_height_um: f64,
    /// Share of the map covered by powder.
    pub coverage: f64,
    /// Particles centred in the window below the gap.
    pub particles_in_layer: usize,
    /// Mean shear force per width over the window, N/m.
    pub fx_mean_n_per_m: f64,
    /// RMS shear force per width, N/m.
    pub fx_rms_n_per_m: f64,
    /// Mean normal force per width, N/m.
    pub fz_mean_n_per_m: f64,
    /// RMS normal force per width, N/m.
    pub fz_rms_n_per_m: f64,
}

/// Measures the layer that particles at `pos` (m) with radii `radius` (m)
/// left on the plate, and the blade force `series`, as a spreading run of
/// `params` does at its end. `recoater dem import` calls it on another
/// code's particles and forces.
pub fn measure_layer(
    params: &RecoatParams,
    pos: &[[f64; 3]],
    radius: &[f64],
    active: &[bool],
    series: &[ForceSample],
) -> LayerMeasure {
    let p = params;
    let psd = p.powder.fit();
    let dmax = psd.d_max_um * 1e-6;
    let g = RecoatGeometry::of(p);
    let (w, gap) = (g.width_m, g.gap_m);
    let (x_w0, x_w1, x_end) = (g.window_start_m, g.window_end_m, g.x_end_m);
    let window = p.window_mm * 1e-3;
    let bin = p.bin_um.map_or(dmax, |b| b * 1e-6);
    let nb = ((window / bin).floor() as usize).max(1);
    let bins = metrics::packing_bins(pos, radius, active, x_w0, bin, nb, 0.0, gap, w);
    let (phi, phi_std) = metrics::mean_std(&bins);
    let spacing = 0.1 * psd.d50_um() * 1e-6;
    let (hmap, _) = metrics::height_map(pos, radius, active, x_w0, x_w1, w, spacing, 0.0);
    let (h_mean, h_std) = metrics::mean_std(&hmap);
    let coverage = hmap.iter().filter(|h| **h > 0.0).count() as f64 / hmap.len() as f64;
    let in_layer = pos
        .iter()
        .zip(active)
        .filter(|(q, a)| **a && q[0] >= x_w0 && q[0] < x_w1 && q[2] < gap)
        .count();
    let steady: Vec<&ForceSample> = series
        .iter()
        .filter(|f| f.x_mm * 1e-3 >= x_w0 && f.x_mm * 1e-3 <= x_end)
        .collect();
    let stat = |get: fn(&ForceSample) -> f64| {
        if steady.is_empty() {
            return (0.0, 0.0);
        }
        let n = steady.len() as f64;
        let mean = steady.iter().map(|f| get(f)).sum::<f64>() / n;
        let rms = (steady.iter().map(|f| get(f).powi(2)).sum::<f64>() / n).sqrt();
        (mean, rms)
    };
    let (fx_mean, fx_rms) = stat(|f| f.fx_n_per_m);
    let (fz_mean, fz_rms) = stat(|f| f.fz_n_per_m);
    LayerMeasure {
        packing_bins: bins,
        packing_fraction_mean: phi,
        packing_fraction_std: phi_std,
        roughness_um: h_std * 1e6,
        mean_height_um: h_mean * 1e6,
        coverage,
        particles_in_layer: in_layer,
        fx_mean_n_per_m: fx_mean,
        fx_rms_n_per_m: fx_rms,
        fz_mean_n_per_m: fz_mean,
        fz_rms_n_per_m: fz_rms,
    }
}
