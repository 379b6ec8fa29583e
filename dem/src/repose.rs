//! The angle-of-repose scenario (thesis 5.5): a column of powder on a
//! small platform is lifted slowly, the powder runs out into a heap, what
//! falls over the platform's edges is removed, and the heap's flanks are
//! measured. Periodic across y, so the heap is a ridge.

use std::time::Instant;

use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use super::contact::ContactParams;
use super::geometry::{Shape, Wall};
use super::metrics;
use super::neighbors::Domain;
use super::psd::SizeSpec;
use super::scenario::{self, Numerics, ParamError, Phase, Progress};
use super::system::Simulation;

/// Parameters of an angle-of-repose run; `Default` is the calibrated
/// medium powder at CI scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReposeParams {
    /// Size distribution.
    pub powder: SizeSpec,
    /// Particle density, kg/m³.
    pub density_kg_m3: f64,
    /// Contact model, including γ/γ0.
    pub contact: ContactParams,
    /// Time step, skin and threads.
    pub numerics: Numerics,
    /// Platform length along x, µm.
    pub platform_um: f64,
    /// Periodic width, µm.
    pub width_um: f64,
    /// Inner width of the column, µm.
    pub column_width_um: f64,
    /// Height of the loose powder in the column, µm.
    pub column_height_um: f64,
    /// Lift velocity of the column, mm/s.
    pub lift_velocity_mm_s: f64,
    /// Longest settling time after the column has cleared the powder, ms.
    pub relax_ms: f64,
    /// Settling ends early once no particle moves faster than this, mm/s.
    pub rest_speed_mm_s: f64,
    /// Seed.
    pub seed: u64,
}

impl Default for ReposeParams {
    fn default() -> Self {
        Self {
            powder: SizeSpec::MEDIUM,
            density_kg_m3: 4430.0,
            contact: ContactParams::default(),
            numerics: Numerics::default(),
            platform_um: 600.0,
            width_um: 135.0,
            column_width_um: 240.0,
            column_height_um: 1100.0,
            lift_velocity_mm_s: 40.0,
            relax_ms: 8.0,
            rest_speed_mm_s: 2.0,
            seed: 1,
        }
    }
}

impl ReposeParams {
    /// Checks every parameter.
    ///
    /// # Errors
    /// A [`ParamError`] naming the first bad parameter.
    pub fn validate(&self) -> Result<(), ParamError> {
        self.powder.validate()?;
        self.contact.validate()?;
        self.numerics.validate()?;
        for (name, v) in [
            ("density_kg_m3", self.density_kg_m3),
            ("platform_um", self.platform_um),
            ("column_width_um", self.column_width_um),
            ("column_height_um", self.column_height_um),
            ("lift_velocity_mm_s", self.lift_velocity_mm_s),
            ("relax_ms", self.relax_ms),
            ("rest_speed_mm_s", self.rest_speed_mm_s),
        ] {
            scenario::positive(name, v)?;
        }
        let psd = self.powder.fit();
        if !(self.width_um.is_finite() && self.width_um >= 3.0 * psd.d_max_um) {
            return Err(ParamError(format!(
                "width_um must be at least 3 d_max = {:.0} µm, got {}",
                3.0 * psd.d_max_um,
                self.width_um
            )));
        }
        if self.column_width_um >= self.platform_um || self.column_width_um < 3.0 * psd.d_max_um {
            return Err(ParamError(format!(
                "column_width_um must be between 3 d_max and platform_um, got {}",
                self.column_width_um
            )));
        }
        Ok(())
    }
}

/// Result of [`run_repose`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReposeResult {
    /// The parameters run.
    pub params: ReposeParams,
    /// Angle of repose, mean of both flanks, degrees.
    pub angle_deg: f64,
    /// Left flank, degrees.
    pub left_deg: f64,
    /// Right flank, degrees.
    pub right_deg: f64,
    /// Fixed-base angle, tan α = 2 H / D over the platform, degrees
    /// ([`metrics::fixed_base_angle_deg`], smoothed over ±1 d_max).
    pub base_angle_deg: f64,
    /// Heap height, µm.
    pub height_um: f64,
    /// Particles simulated.
    pub particles: usize,
    /// Particles left on the platform.
    pub particles_on_platform: usize,
    /// Silhouette (x µm, height µm).
    pub profile: Vec<(f64, f64)>,
    /// Steps taken.
    pub steps: u64,
    /// Simulated time, s.
    pub simulated_s: f64,
    /// Wall-clock time, s.
    pub wall_time_s: f64,
}

/// Runs one angle-of-repose simulation.
///
/// # Errors
/// A [`ParamError`] if the parameters do not validate.
pub fn run_repose(
    params: &ReposeParams,
    mut progress: impl FnMut(Progress),
) -> Result<ReposeResult, ParamError> {
    params.validate()?;
    let start = Instant::now();
    let p = params;
    let psd = p.powder.fit();
    let dmax = psd.d_max_um * 1e-6;
    let l = p.platform_um * 1e-6;
    let (c, h) = (p.column_width_um * 1e-6, p.column_height_um * 1e-6);
    let drop_z = -3.0 * dmax;
    let mut sim = scenario::powder_simulation(
        &p.contact,
        &p.numerics,
        &psd,
        p.density_kg_m3,
        column_domain(p),
    );
    sim.add_wall(Wall::fixed(Shape::Slab {
        x_min: -0.5 * l,
        x_max: 0.5 * l,
        z_min: -1e-3,
        z_max: 0.0,
        corner_m: 0.0,
    }));
    let wt = 2.0 * dmax;
    let left = sim.add_wall(Wall::fixed(Shape::Slab {
        x_min: -0.5 * c - wt,
        x_max: -0.5 * c,
        z_min: 0.0,
        z_max: 2.0 * h,
        corner_m: 0.0,
    }));
    let right = sim.add_wall(Wall::fixed(Shape::Slab {
        x_min: 0.5 * c,
        x_max: 0.5 * c + wt,
        z_min: 0.0,
        z_max: 2.0 * h,
        corner_m: 0.0,
    }));
    fill_column(&mut sim, p);
    let n = sim.len();
    let dt = sim.dt_s();
    let vl = p.lift_velocity_mm_s * 1e-3;
    let lift_steps = ((h + dmax) / vl / dt).ceil() as u64;
    let relax_steps = (p.relax_ms * 1e-3 / dt).ceil() as u64;
    let total = (lift_steps + relax_steps) as f64;
    let mut report =
        |sim: &super::system::Simulation, phase| progress(Progress::of(sim, phase, total));
    let cull = |sim: &mut super::system::Simulation| {
        for i in 0..sim.len() {
            if sim.active()[i] && sim.positions()[i][2] < drop_z {
                sim.deactivate(i);
            }
        }
    };
    sim.wall_mut(left).velocity_m_s = [0.0, 0.0, vl];
    sim.wall_mut(right).velocity_m_s = [0.0, 0.0, vl];
    // Lift the column until its bottom edge is a d_max above the top of
    // the fill; particles that stick to the column walls ride up with them
    // and are taken away with the column, as powder left on the cylinder
    // is in the experiment.
    let lift_to = h + dmax;
    let mut s = 0u64;
    while sim.wall(left).offset_m[2] < lift_to {
        sim.step();
        s += 1;
        if s % 200 == 0 {
            cull(&mut sim);
            if s % 1000 == 0 {
                report(&sim, Phase::Move);
            }
        }
    }
    let bottom = sim.wall(left).offset_m[2];
    for i in 0..sim.len() {
        if sim.active()[i] && sim.positions()[i][2] - sim.radii()[i] > bottom - 0.5 * dmax {
            sim.deactivate(i);
        }
    }
    // Take the column away.
    for wid in [left, right] {
        let wall = sim.wall_mut(wid);
        wall.velocity_m_s = [0.0; 3];
        wall.offset_m = [0.0, 0.0, 1.0];
    }
    let rest = p.rest_speed_mm_s * 1e-3;
    for s in 0..relax_steps {
        sim.step();
        if s % 200 == 0 {
            cull(&mut sim);
            if s > 0 && sim.max_speed_m_s() < rest {
                break;
            }
            if s % 1000 == 0 {
                report(&sim, Phase::Relax);
            }
        }
    }
    cull(&mut sim);
    report(&sim, Phase::Relax);
    let heap = measure_heap(params, sim.positions(), sim.radii(), sim.active());
    Ok(ReposeResult {
        params: *params,
        angle_deg: heap.angle_deg,
        left_deg: heap.left_deg,
        right_deg: heap.right_deg,
        base_angle_deg: heap.base_angle_deg,
        height_um: heap.height_um,
        particles: n,
        particles_on_platform: heap.particles_on_platform,
        profile: heap.profile,
        steps: sim.steps(),
        simulated_s: sim.time_s(),
        wall_time_s: start.elapsed().as_secs_f64(),
    })
}

/// The box of the lifted-column scenario: the platform with room beside
/// it, from below the level where falling particles are removed to a
/// d_max above the column's fill; periodic across.
fn column_domain(p: &ReposeParams) -> Domain {
    let dmax = p.powder.fit().d_max_um * 1e-6;
    let (l, w, h) = (
        p.platform_um * 1e-6,
        p.width_um * 1e-6,
        p.column_height_um * 1e-6,
    );
    Domain {
        lo: [-0.5 * l - 4.0 * dmax, 0.0, -4.0 * dmax],
        hi: [0.5 * l + 4.0 * dmax, w, h + dmax],
        periodic: [false, true, false],
    }
}

/// Fills the column loosely (30 % solids, random sequential addition)
/// from the run's seed.
fn fill_column(sim: &mut Simulation, p: &ReposeParams) {
    let psd = p.powder.fit();
    let (w, c, h) = (
        p.width_um * 1e-6,
        p.column_width_um * 1e-6,
        p.column_height_um * 1e-6,
    );
    let mut rng = StdRng::seed_from_u64(p.seed);
    scenario::fill_box(
        sim,
        &mut rng,
        &psd,
        [-0.5 * c, 0.0, 0.0],
        [0.5 * c, w, h],
        0.3 * c * w * h,
    );
}

/// The particles (centre in m, radius in m) a run of `params` starts
/// with, in the order it numbers them: what another code is given to
/// start from the same column (`recoater dem export`).
///
/// # Errors
/// A [`ParamError`] if the parameters do not validate.
pub fn column_fill(params: &ReposeParams) -> Result<Vec<([f64; 3], f64)>, ParamError> {
    params.validate()?;
    Ok(scenario::placed_particles(
        &params.contact,
        &params.numerics,
        &params.powder.fit(),
        params.density_kg_m3,
        column_domain(params),
        |sim| fill_column(sim, params),
    ))
}

/// What is measured on a heap of the lifted-column scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct HeapMeasure {
    /// Angle of repose, mean of both flanks, degrees.
    pub angle_deg: f64,
    /// Left flank, degrees.
    pub left_deg: f64,
    /// Right flank, degrees.
    pub right_deg: f64,
    /// Fixed-base angle, degrees.
    pub base_angle_deg: f64,
    /// Heap height, µm.
    pub height_um: f64,
    /// Particles counted (active ones).
    pub particles_on_platform: usize,
    /// Silhouette (x µm, height µm).
    pub profile: Vec<(f64, f64)>,
}

/// Measures the heap that particles at `pos` (m) with radii `radius` (m)
/// form on the platform of `params`: the silhouette from the surface
/// height map, the angle of a line through each flank and the fixed-base
/// angle. The scenario calls it on its last state; `recoater dem import`
/// calls it on another code's particles, so both are measured alike.
/// `params` is expected to be valid.
pub fn measure_heap(
    params: &ReposeParams,
    pos: &[[f64; 3]],
    radius: &[f64],
    active: &[bool],
) -> HeapMeasure {
    let psd = params.powder.fit();
    let dmax = psd.d_max_um * 1e-6;
    let (l, w) = (params.platform_um * 1e-6, params.width_um * 1e-6);
    let spacing = 0.25 * psd.d50_um() * 1e-6;
    let (map, ny) = metrics::height_map(pos, radius, active, -0.5 * l, 0.5 * l, w, spacing, 0.0);
    let nx = map.len() / ny;
    let hx = l / nx as f64;
    let profile: Vec<(f64, f64)> = (0..nx)
        .map(|ix| {
            let top = map[ix * ny..(ix + 1) * ny]
                .iter()
                .copied()
                .fold(0.0f64, f64::max);
            (-0.5 * l + (ix as f64 + 0.5) * hx, top)
        })
        .collect();
    let (angle, a_l, a_r) = metrics::heap_angle_deg(&profile, -0.5 * l, 0.5 * l, dmax);
    let base_angle = metrics::fixed_base_angle_deg(&profile, l, dmax);
    let height = profile.iter().map(|q| q.1).fold(0.0f64, f64::max);
    HeapMeasure {
        angle_deg: angle,
        left_deg: a_l,
        right_deg: a_r,
        base_angle_deg: base_angle,
        height_um: height * 1e6,
        particles_on_platform: active.iter().filter(|a| **a).count(),
        profile: profile.iter().map(|(x, z)| (x * 1e6, z * 1e6)).collect(),
    }
}
