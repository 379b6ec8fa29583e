//! The angle-of-repose experiment as the thesis ran it (5.5.1–5.5.3): a
//! funnel of 60° pitch with a 1 mm outlet starts with its outlet on a
//! square platform, is raised at a steady pace while powder runs out of it
//! into a heap, and is kept topped up; the powder that runs over the
//! platform's edges falls away. Once powder has run off both edges the
//! heap is complete: the funnel is taken away with what is left in it,
//! the heap comes to rest, and its silhouette from the side is measured.
//!
//! The funnel's walls have a surface of their own, smooth and without
//! adhesion by default: the thesis's funnel simulation ran out without
//! help, where the experiment needed the funnel tapped to start the finer
//! powders (5.5.1), and with the walls as cohesive as the powder a
//! cohesive powder arches over the outlet and rides up with the funnel.
//!
//! Two beds: the full square platform in 3-D (a conical funnel), or a
//! periodic slab across y (a slot funnel with two plates; the heap is a
//! ridge), which costs a fraction of the particles.

use std::time::Instant;

use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use super::contact::ContactParams;
use super::geometry::{Grip, Shape, Wall};
use super::metrics;
use super::neighbors::Domain;
use super::psd::SizeSpec;
use super::scenario::{self, Numerics, ParamError, Phase, Progress};
use super::system::Simulation;

/// The platform and what the heap is built on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Bed {
    /// The square platform in 3-D under a conical funnel.
    Square,
    /// A slab of the platform, periodic across y, under a slot funnel.
    Slab {
        /// Periodic depth, µm (at least 3 d_max).
        depth_um: f64,
    },
}

/// Parameters of a funnel angle-of-repose run; `Default` is the thesis's
/// funnel on its smallest platform (2.5 mm), as a slab 270 µm (6 d_max) deep, with
/// the calibrated medium powder.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FunnelParams {
    /// Size distribution.
    pub powder: SizeSpec,
    /// Particle density, kg/m³.
    pub density_kg_m3: f64,
    /// Contact model, including γ/γ0.
    pub contact: ContactParams,
    /// Time step, skin and threads.
    pub numerics: Numerics,
    /// Side of the square platform, µm.
    pub platform_um: f64,
    /// Square platform in 3-D or a periodic slab of it.
    pub bed: Bed,
    /// Outlet diameter (slot width on a slab), µm.
    pub outlet_um: f64,
    /// Slope of the funnel's walls from the horizontal, degrees.
    pub pitch_deg: f64,
    /// Height of powder kept in the funnel above the outlet, µm.
    pub head_um: f64,
    /// Coulomb friction of the funnel's walls (no rolling resistance).
    pub funnel_friction: f64,
    /// Adhesion of the funnel's walls as a fraction of the other walls'.
    pub funnel_adhesion: f64,
    /// Speed at which the funnel is raised, mm/s.
    pub lift_velocity_mm_s: f64,
    /// Particles that must have run off each side before the heap counts
    /// as complete.
    pub overflow_particles: usize,
    /// Longest settling time after the funnel is taken away, ms.
    pub relax_ms: f64,
    /// Settling ends early once no particle moves faster than this, mm/s.
    pub rest_speed_mm_s: f64,
    /// Seed.
    pub seed: u64,
}

impl Default for FunnelParams {
    fn default() -> Self {
        Self {
            powder: SizeSpec::MEDIUM,
            density_kg_m3: 4430.0,
            contact: ContactParams::default(),
            numerics: Numerics::default(),
            platform_um: 2500.0,
            bed: Bed::Slab { depth_um: 270.0 },
            outlet_um: 1000.0,
            pitch_deg: 60.0,
            head_um: 600.0,
            funnel_friction: 0.2,
            funnel_adhesion: 0.0,
            lift_velocity_mm_s: 10.0,
            overflow_particles: 50,
            relax_ms: 200.0,
            rest_speed_mm_s: 2.0,
            seed: 1,
        }
    }
}

impl FunnelParams {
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
            ("outlet_um", self.outlet_um),
            ("head_um", self.head_um),
            ("lift_velocity_mm_s", self.lift_velocity_mm_s),
            ("relax_ms", self.relax_ms),
            ("rest_speed_mm_s", self.rest_speed_mm_s),
        ] {
            scenario::positive(name, v)?;
        }
        for (name, v) in [
            ("funnel_friction", self.funnel_friction),
            ("funnel_adhesion", self.funnel_adhesion),
        ] {
            scenario::non_negative(name, v)?;
        }
        if !(self.pitch_deg.is_finite() && self.pitch_deg >= 30.0 && self.pitch_deg <= 85.0) {
            return Err(ParamError(format!(
                "pitch_deg must be between 30 and 85, got {}",
                self.pitch_deg
            )));
        }
        let d_max = self.powder.fit().d_max_um;
        if self.outlet_um < 4.0 * d_max {
            return Err(ParamError(format!(
                "outlet_um must be at least 4 d_max = {:.0} µm, got {}",
                4.0 * d_max,
                self.outlet_um
            )));
        }
        if self.platform_um < self.outlet_um {
            return Err(ParamError(format!(
                "platform_um must be at least outlet_um = {}, got {}",
                self.outlet_um, self.platform_um
            )));
        }
        if let Bed::Slab { depth_um } = self.bed
            && !(depth_um.is_finite() && depth_um >= 3.0 * d_max)
        {
            return Err(ParamError(format!(
                "bed.depth_um must be at least 3 d_max = {:.0} µm, got {depth_um}",
                3.0 * d_max
            )));
        }
        if self.overflow_particles == 0 {
            return Err(ParamError("overflow_particles must be ≥ 1".into()));
        }
        Ok(())
    }
}

/// Result of [`run_funnel`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FunnelResult {
    /// The parameters run.
    pub params: FunnelParams,
    /// Angle of repose from the side view, degrees: the least-squares
    /// slope of each flank, both flanks (and on the square platform both
    /// side views) averaged.
    pub angle_deg: f64,
    /// Each flank's angle, degrees: left and right of the view along y,
    /// then (square platform) of the view along x.
    pub flanks_deg: Vec<f64>,
    /// Fixed-base angle, tan α = 2 H / L, degrees.
    pub base_angle_deg: f64,
    /// The steepest slope of the flanks, degrees, as the thesis measured
    /// its heaps (5.5.2): each flank's steepest run a quarter of the
    /// half-platform wide (at least 4 d_max), all flanks averaged.
    pub steepest_deg: f64,
    /// Each flank's steepest slope, degrees, in the order of `flanks_deg`.
    pub steepest_flanks_deg: Vec<f64>,
    /// Where each flank's steepest slope sits, in the order of
    /// `flanks_deg`: the distance of its window's centre from the
    /// platform's centre as a fraction of half the platform (1 is the
    /// edge; NaN where the flank has no window).
    #[serde(default)]
    pub steepest_at: Vec<f64>,
    /// Heap height, µm.
    pub height_um: f64,
    /// Whether powder ran off both edges before the funnel ran out of
    /// height (false: the heap never reached the edges, for instance
    /// because the powder arched over the outlet).
    pub complete: bool,
    /// Whether the heap came to rest (no particle faster than
    /// `rest_speed_mm_s`) within `relax_ms` of the funnel's removal; a
    /// heap measured while still moving is not at its angle of repose.
    pub settled: bool,
    /// How long it settled, ms.
    pub relaxed_ms: f64,
    /// Particles put into the funnel.
    pub particles: usize,
    /// Particles left on the platform.
    pub particles_on_platform: usize,
    /// Silhouette along x seen along y (x µm, height µm).
    pub profile: Vec<(f64, f64)>,
    /// Steps taken.
    pub steps: u64,
    /// Simulated time, s.
    pub simulated_s: f64,
    /// Wall-clock time, s.
    pub wall_time_s: f64,
}

/// What a funnel run reports (`metrics.json` of `recoater dem funnel`):
/// the result without the silhouette.
#[derive(Debug, Serialize)]
pub struct FunnelReport<'a> {
    /// Angle of repose from the side view(s), degrees.
    pub angle_deg: f64,
    /// Each flank's angle, degrees.
    pub flanks_deg: &'a [f64],
    /// Fixed-base angle, degrees.
    pub base_angle_deg: f64,
    /// Steepest slope of the flanks, degrees.
    pub steepest_deg: f64,
    /// Each flank's steepest slope, degrees.
    pub steepest_flanks_deg: &'a [f64],
    /// Where each flank's steepest slope sits, fraction of half the
    /// platform from its centre.
    pub steepest_at: &'a [f64],
    /// Heap height, µm.
    pub height_um: f64,
    /// Whether powder ran off both edges.
    pub complete: bool,
    /// Whether the heap came to rest before it was measured.
    pub settled: bool,
    /// How long it settled, ms.
    pub relaxed_ms: f64,
    /// Particles put into the funnel.
    pub particles: usize,
    /// Particles left on the platform.
    pub particles_on_platform: usize,
    /// Time steps.
    pub steps: u64,
    /// Simulated time, s.
    pub simulated_s: f64,
    /// Wall time, s.
    pub wall_time_s: f64,
    /// The parameters run.
    pub params: &'a FunnelParams,
}

impl<'a> From<&'a FunnelResult> for FunnelReport<'a> {
    fn from(r: &'a FunnelResult) -> Self {
        FunnelReport {
            angle_deg: r.angle_deg,
            flanks_deg: &r.flanks_deg,
            base_angle_deg: r.base_angle_deg,
            steepest_deg: r.steepest_deg,
            steepest_flanks_deg: &r.steepest_flanks_deg,
            steepest_at: &r.steepest_at,
            height_um: r.height_um,
            complete: r.complete,
            settled: r.settled,
            relaxed_ms: r.relaxed_ms,
            particles: r.particles,
            particles_on_platform: r.particles_on_platform,
            steps: r.steps,
            simulated_s: r.simulated_s,
            wall_time_s: r.wall_time_s,
            params: &r.params,
        }
    }
}

/// The funnel's walls and where its inside is.
struct Funnel {
    walls: Vec<usize>,
    /// Half the outlet, m.
    half_outlet: f64,
    /// Cotangent of the pitch.
    cot: f64,
    /// Wall half-thickness, m.
    half_t: f64,
    /// Height of the walls above the outlet, m.
    height: f64,
    /// The axis (x, y), m; on a slab only x counts.
    axis: [f64; 2],
    square: bool,
}

impl Funnel {
    /// The outlet's height, m.
    fn outlet_z(&self, sim: &Simulation) -> f64 {
        sim.wall(self.walls[0]).offset_m[2]
    }

    /// Whether a sphere at `p` of radius `r` lies inside the funnel with
    /// the outlet at `z0`, clear of its walls.
    fn holds(&self, p: [f64; 3], r: f64, z0: f64) -> bool {
        let dz = p[2] - z0;
        if dz < 0.0 || dz > self.height {
            return false;
        }
        let reach = if self.square {
            let (dx, dy) = (p[0] - self.axis[0], p[1] - self.axis[1]);
            (dx * dx + dy * dy).sqrt()
        } else {
            (p[0] - self.axis[0]).abs()
        };
        let sin = 1.0 / (1.0 + self.cot * self.cot).sqrt();
        reach + (r + self.half_t) / sin < self.half_outlet + dz * self.cot
    }
}

/// Runs one funnel angle-of-repose simulation.
///
/// # Errors
/// A [`ParamError`] if the parameters do not validate.
pub fn run_funnel(
    params: &FunnelParams,
    mut progress: impl FnMut(Progress),
) -> Result<FunnelResult, ParamError> {
    params.validate()?;
    let start = Instant::now();
    let p = params;
    let psd = p.powder.fit();
    let dmax = psd.d_max_um * 1e-6;
    let l = p.platform_um * 1e-6;
    let b = p.outlet_um * 1e-6;
    let head = p.head_um * 1e-6;
    let cot = 1.0 / p.pitch_deg.to_radians().tan();
    let square = matches!(p.bed, Bed::Square);
    let depth = match p.bed {
        Bed::Square => l,
        Bed::Slab { depth_um } => depth_um * 1e-6,
    };
    // The funnel rises at most until the heap could stand at 80° on the
    // platform; its walls hold the head and a refill layer above it.
    let max_lift = 0.5 * l * 80f64.to_radians().tan();
    let refill = (0.5 * head).max(3.0 * dmax);
    let wall_h = head + refill + 2.0 * dmax;
    let half_top = 0.5 * b + wall_h * cot;
    let half_x = (0.5 * l).max(half_top) + 4.0 * dmax;
    let drop_z = -3.0 * dmax;
    let domain = Domain {
        lo: [
            -half_x,
            if square { 0.5 * l - half_x } else { 0.0 },
            drop_z - dmax,
        ],
        hi: [
            half_x,
            if square { 0.5 * l + half_x } else { depth },
            max_lift + wall_h + dmax,
        ],
        periodic: [false, !square, false],
    };
    let mut sim =
        scenario::powder_simulation(&p.contact, &p.numerics, &psd, p.density_kg_m3, domain);
    let axis = [0.0, 0.5 * depth];
    if square {
        sim.add_wall(Wall::fixed(Shape::Block {
            lo: [-0.5 * l, 0.0, -1e-3],
            hi: [0.5 * l, l, 0.0],
        }));
    } else {
        sim.add_wall(Wall::fixed(Shape::Slab {
            x_min: -0.5 * l,
            x_max: 0.5 * l,
            z_min: -1e-3,
            z_max: 0.0,
            corner_m: 0.0,
        }));
    }
    // The walls' centre line starts half a thickness up and in, so that
    // the rounded rim rests on the platform and the opening is the outlet.
    let half_t = dmax;
    let a = [0.5 * b + half_t, half_t];
    let top = [a[0] + (wall_h - half_t) * cot, wall_h];
    let surface = Grip {
        friction: p.funnel_friction,
        rolling_friction: 0.0,
        adhesion: p.funnel_adhesion,
    };
    let walls = if square {
        vec![
            sim.add_wall(
                Wall::fixed(Shape::Cone {
                    axis,
                    a,
                    b: top,
                    half_thickness_m: half_t,
                })
                .with_surface(surface),
            ),
        ]
    } else {
        [1.0, -1.0]
            .into_iter()
            .map(|s: f64| {
                sim.add_wall(
                    Wall::fixed(Shape::Plate {
                        a: [s * a[0], a[1]],
                        b: [s * top[0], top[1]],
                        half_thickness_m: half_t,
                    })
                    .with_surface(surface),
                )
            })
            .collect()
    };
    let funnel = Funnel {
        walls,
        half_outlet: 0.5 * b,
        cot,
        half_t,
        height: wall_h,
        axis,
        square,
    };
    let mut rng = StdRng::seed_from_u64(p.seed);
    // The bounding box of the funnel's inside between two heights, the
    // outlet at `zo`.
    let bounds = |zo: f64, z0: f64, z1: f64| {
        let half = 0.5 * b + (z1 - zo) * cot;
        let y = if square {
            (axis[1] - half, axis[1] + half)
        } else {
            (0.0, depth)
        };
        ([-half, y.0, z0], [half, y.1, z1])
    };
    // Fill the funnel up to the head, loosely; it settles on the platform.
    let (lo, hi) = bounds(0.0, 0.0, head);
    fill_funnel(&mut sim, &mut rng, &psd, &funnel, lo, hi, 0.0);
    let dt = sim.dt_s();
    let vl = p.lift_velocity_mm_s * 1e-3;
    let settle_steps = (5e-3 / dt).ceil() as u64;
    let lift_steps = (max_lift / vl / dt).ceil() as u64;
    let relax_steps = (p.relax_ms * 1e-3 / dt).ceil() as u64;
    let total = (settle_steps + lift_steps + relax_steps) as f64;
    let report = |sim: &Simulation, phase, progress: &mut dyn FnMut(Progress)| {
        progress(Progress::of(sim, phase, total))
    };
    let rest = p.rest_speed_mm_s * 1e-3;
    for s in 0..settle_steps {
        sim.step();
        if s % 200 == 199 && sim.max_speed_m_s() < rest {
            break;
        }
    }
    report(&sim, Phase::Settle, &mut progress);
    // Raise the funnel, top it up and count what runs off each side.
    for &w in &funnel.walls {
        sim.wall_mut(w).velocity_m_s = [0.0, 0.0, vl];
    }
    let mut spilled = [0usize; 2];
    let mut complete = false;
    let mut s = 0u64;
    while funnel.outlet_z(&sim) < max_lift {
        sim.step();
        s += 1;
        if s % 200 != 0 {
            continue;
        }
        cull(&mut sim, drop_z, |q| {
            let side = if square {
                // The side of the nearer edge, by diagonal quadrant.
                let (dx, dy) = (q[0] - axis[0], q[1] - axis[1]);
                usize::from(if dx.abs() >= dy.abs() {
                    dx > 0.0
                } else {
                    dy > 0.0
                })
            } else {
                usize::from(q[0] > 0.0)
            };
            spilled[side] += 1;
        });
        if spilled.iter().all(|&n| n >= p.overflow_particles) {
            complete = true;
            break;
        }
        let z0 = funnel.outlet_z(&sim);
        let level = (0..sim.len())
            .filter(|&i| sim.active()[i] && funnel.holds(sim.positions()[i], 0.0, z0))
            .map(|i| sim.positions()[i][2] + sim.radii()[i])
            .fold(z0, f64::max);
        if level < z0 + head {
            let (lo, hi) = bounds(z0, level + dmax, level + dmax + refill);
            fill_funnel(&mut sim, &mut rng, &psd, &funnel, lo, hi, z0);
        }
        if s % 5000 == 0 {
            report(&sim, Phase::Move, &mut progress);
        }
    }
    // Take the funnel away with the powder still in it.
    let z0 = funnel.outlet_z(&sim);
    for i in 0..sim.len() {
        if sim.active()[i] && sim.positions()[i][2] > z0 {
            sim.deactivate(i);
        }
    }
    for &w in &funnel.walls {
        let wall = sim.wall_mut(w);
        wall.velocity_m_s = [0.0; 3];
        wall.offset_m = [0.0, 0.0, 1.0];
    }
    let relax_start = sim.time_s();
    let mut settled = false;
    for s in 0..relax_steps {
        sim.step();
        if s % 200 == 0 {
            cull(&mut sim, drop_z, |_| {});
            if s > 0 && sim.max_speed_m_s() < rest {
                settled = true;
                break;
            }
            if s % 5000 == 0 {
                report(&sim, Phase::Relax, &mut progress);
            }
        }
    }
    let relaxed_ms = (sim.time_s() - relax_start) * 1e3;
    cull(&mut sim, drop_z, |_| {});
    report(&sim, Phase::Relax, &mut progress);
    // The side views: along y (the silhouette over x) and, on the square
    // platform, along x.
    let spacing = 0.25 * psd.d50_um() * 1e-6;
    let (map, ny) = metrics::height_map(
        sim.positions(),
        sim.radii(),
        sim.active(),
        -0.5 * l,
        0.5 * l,
        depth,
        spacing,
        0.0,
    );
    let nx = map.len() / ny;
    let view_y: Vec<(f64, f64)> = (0..nx)
        .map(|ix| {
            let top = map[ix * ny..(ix + 1) * ny]
                .iter()
                .copied()
                .fold(0.0f64, f64::max);
            (-0.5 * l + (ix as f64 + 0.5) * l / nx as f64, top)
        })
        .collect();
    let mut views = vec![view_y.clone()];
    if square {
        views.push(
            (0..ny)
                .map(|jy| {
                    let top = (0..nx).map(|ix| map[ix * ny + jy]).fold(0.0f64, f64::max);
                    (-0.5 * l + (jy as f64 + 0.5) * l / ny as f64, top)
                })
                .collect(),
        );
    }
    let mut flanks = Vec::new();
    let mut steepest = Vec::new();
    let mut steepest_at = Vec::new();
    let mut base = Vec::new();
    let window = (0.125 * l).max(4.0 * dmax);
    for v in &views {
        let (_, left, right) = metrics::heap_angle_deg(v, -0.5 * l, 0.5 * l, dmax);
        flanks.extend([left, right]);
        for run in metrics::steepest_flanks(v, -0.5 * l, 0.5 * l, dmax, window) {
            steepest.push(run.map_or(f64::NAN, |r| r.angle_deg));
            steepest_at.push(run.map_or(f64::NAN, |r| r.x_m.abs() / (0.5 * l)));
        }
        base.push(metrics::fixed_base_angle_deg(v, l, dmax));
    }
    let mean_finite = |v: &[f64]| {
        let finite: Vec<f64> = v.iter().copied().filter(|a| a.is_finite()).collect();
        if finite.is_empty() {
            f64::NAN
        } else {
            finite.iter().sum::<f64>() / finite.len() as f64
        }
    };
    let angle = mean_finite(&flanks);
    let height = view_y.iter().map(|q| q.1).fold(0.0f64, f64::max);
    Ok(FunnelResult {
        params: *params,
        angle_deg: angle,
        flanks_deg: flanks,
        base_angle_deg: base.iter().sum::<f64>() / base.len() as f64,
        steepest_deg: mean_finite(&steepest),
        steepest_flanks_deg: steepest,
        steepest_at,
        height_um: height * 1e6,
        complete,
        settled,
        relaxed_ms,
        particles: sim.len(),
        particles_on_platform: sim.active().iter().filter(|a| **a).count(),
        profile: view_y.iter().map(|(x, z)| (x * 1e6, z * 1e6)).collect(),
        steps: sim.steps(),
        simulated_s: sim.time_s(),
        wall_time_s: start.elapsed().as_secs_f64(),
    })
}

/// Takes out every particle that has fallen below `drop_z`, telling
/// `removed` where each one was.
fn cull(sim: &mut Simulation, drop_z: f64, mut removed: impl FnMut([f64; 3])) {
    for i in 0..sim.len() {
        let q = sim.positions()[i];
        if sim.active()[i] && q[2] < drop_z {
            removed(q);
            sim.deactivate(i);
        }
    }
}

/// Pours loose powder (a solid fraction of 0.3) into the part of the box
/// [lo, hi] inside the funnel with its outlet at `z0`.
fn fill_funnel(
    sim: &mut Simulation,
    rng: &mut StdRng,
    psd: &super::psd::Lognormal,
    funnel: &Funnel,
    lo: [f64; 3],
    hi: [f64; 3],
    z0: f64,
) {
    // The inside's volume between the box's heights, clear of the walls by
    // a median radius.
    let sin = 1.0 / (1.0 + funnel.cot * funnel.cot).sqrt();
    let margin = (0.5e-6 * psd.d50_um() + funnel.half_t) / sin;
    let zm = 0.5 * (lo[2] + hi[2]) - z0;
    let reach = (funnel.half_outlet + zm * funnel.cot - margin).max(0.0);
    let section = if funnel.square {
        std::f64::consts::PI * reach * reach
    } else {
        2.0 * reach * (hi[1] - lo[1])
    };
    let vol = section * (hi[2] - lo[2]);
    scenario::fill_region(sim, rng, psd, lo, hi, 0.3 * vol, |q, r| {
        funnel.holds(q, r, z0)
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_parameters_are_refused_by_name() {
        let bad = |f: fn(&mut FunnelParams)| {
            let mut p = FunnelParams::default();
            f(&mut p);
            p.validate().unwrap_err().0
        };
        assert!(bad(|p| p.outlet_um = 50.0).contains("outlet_um"));
        assert!(bad(|p| p.platform_um = 500.0).contains("platform_um"));
        assert!(bad(|p| p.pitch_deg = 90.0).contains("pitch_deg"));
        assert!(bad(|p| p.bed = Bed::Slab { depth_um: 10.0 }).contains("depth_um"));
        assert!(bad(|p| p.lift_velocity_mm_s = f64::NAN).contains("lift_velocity"));
        assert!(FunnelParams::default().validate().is_ok());
    }

    #[test]
    fn the_inside_of_a_funnel_widens_with_height_at_its_pitch() {
        // A 1 mm outlet, 60° walls 10 µm thick, 2 mm high, axis at the
        // origin. At height h above the outlet the inside reaches
        // 0.5 mm + h cot 60° from the axis, less the wall and the sphere
        // measured across the slope (÷ sin 60°).
        let cot = 1.0 / 60f64.to_radians().tan();
        let f = |square| Funnel {
            walls: Vec::new(),
            half_outlet: 0.5e-3,
            cot,
            half_t: 10e-6,
            height: 2e-3,
            axis: [0.0, 0.0],
            square,
        };
        let r = 20e-6;
        let sin = 60f64.to_radians().sin();
        let h = 1e-3;
        let edge = 0.5e-3 + h * cot - (r + 10e-6) / sin;
        for square in [false, true] {
            let f = f(square);
            assert!(f.holds([0.0, 0.0, h], r, 0.0));
            assert!(f.holds([edge - 1e-7, 0.0, h], r, 0.0));
            assert!(!f.holds([edge + 1e-7, 0.0, h], r, 0.0));
            // Below the outlet or above the walls is outside.
            assert!(!f.holds([0.0, 0.0, -1e-6], r, 0.0));
            assert!(!f.holds([0.0, 0.0, 2.1e-3], r, 0.0));
            // The outlet moves with the funnel.
            assert!(f.holds([0.0, 0.0, 3e-3], r, 2e-3));
        }
        // A cone measures the distance from its axis; a slot only x.
        let d = 0.8 * edge;
        assert!(f(false).holds([d, 5e-3, h], r, 0.0));
        assert!(!f(true).holds([d, d, h], r, 0.0));
    }
}
