//! What the scenarios share: numerical settings, the time-step rule,
//! progress reports, parameter errors, and filling a box with particles.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::contact::{ContactModel, ContactParams};
use super::neighbors::Domain;
use super::psd::Lognormal;
use super::system::{SimConfig, Simulation};

/// Standard gravity, m/s².
pub const G_M_S2: f64 = 9.81;

/// Numerical settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Numerics {
    /// Shortest contact duration over the time step (≥ 5; 10 by default:
    /// velocity Verlet is stable up to about 1.6 and resolves a contact
    /// well from about 10).
    pub dt_safety: f64,
    /// Verlet skin over the median radius.
    pub skin_rel: f64,
    /// Worker threads (0: one per core). Results do not depend on it.
    pub threads: usize,
}

impl Default for Numerics {
    fn default() -> Self {
        Self {
            dt_safety: 10.0,
            skin_rel: 0.2,
            threads: 0,
        }
    }
}

impl Numerics {
    /// Checks the fields.
    ///
    /// # Errors
    /// The first bad field and why.
    pub fn validate(&self) -> Result<(), ParamError> {
        if !(self.dt_safety.is_finite() && self.dt_safety >= 5.0) {
            return Err(ParamError(format!(
                "numerics.dt_safety must be ≥ 5, got {}",
                self.dt_safety
            )));
        }
        if !(self.skin_rel.is_finite() && self.skin_rel > 0.0 && self.skin_rel <= 2.0) {
            return Err(ParamError(format!(
                "numerics.skin_rel must be in (0, 2], got {}",
                self.skin_rel
            )));
        }
        Ok(())
    }
}

/// A parameter set that cannot be run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid DEM parameter: {0}")]
pub struct ParamError(pub String);

/// Where a scenario is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Powder settling before anything moves.
    Settle,
    /// The blade spreading, or the column lifting.
    Move,
    /// Letting the result come to rest.
    Relax,
}

/// A progress report, sent every few hundred steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Current phase.
    pub phase: Phase,
    /// Simulated time, s.
    pub t_s: f64,
    /// Share of the whole run done, 0–1 (an estimate).
    pub fraction: f64,
    /// Steps so far.
    pub steps: u64,
    /// Active particles.
    pub particles: usize,
}

impl Progress {
    /// Where `sim` stands in `phase` of a run planned at `total_steps`.
    pub(crate) fn of(sim: &Simulation, phase: Phase, total_steps: f64) -> Self {
        Self {
            phase,
            t_s: sim.time_s(),
            fraction: (sim.steps() as f64 / total_steps).min(1.0),
            steps: sim.steps(),
            particles: sim.active().iter().filter(|a| **a).count(),
        }
    }
}

/// Checks that the parameter `name` is a finite number above zero.
pub(crate) fn positive(name: &str, v: f64) -> Result<(), ParamError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ParamError(format!("{name} must be > 0, got {v}")))
    }
}

/// Checks that the parameter `name` is a finite number, zero or above.
pub(crate) fn non_negative(name: &str, v: f64) -> Result<(), ParamError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ParamError(format!("{name} must be ≥ 0, got {v}")))
    }
}

/// The time step: the shortest contact duration (two of the smallest
/// particles) over `dt_safety`, s.
pub fn time_step_s(model: &ContactModel, psd: &Lognormal, density: f64, dt_safety: f64) -> f64 {
    let r = 0.5e-6 * psd.d_min_um;
    let m = density * 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
    model.contact_time_s(0.5 * m, 0.5 * r) / dt_safety
}

/// The contact model of a powder: stiffness referred to its volume median.
pub fn contact_model(p: &ContactParams, psd: &Lognormal, density: f64) -> ContactModel {
    let r = 0.5e-6 * psd.d50_um();
    let m = density * 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
    ContactModel::new(p, r, m)
}

/// A simulation of one powder in `domain` with gravity −z.
pub fn powder_simulation(
    contact: &ContactParams,
    numerics: &Numerics,
    psd: &Lognormal,
    density: f64,
    domain: Domain,
) -> Simulation {
    let model = contact_model(contact, psd, density);
    let dt = time_step_s(&model, psd, density, numerics.dt_safety);
    Simulation::new(
        SimConfig {
            domain,
            gravity_m_s2: [0.0, 0.0, -G_M_S2],
            contact: model,
            dt_s: dt,
            skin_m: numerics.skin_rel * 0.5e-6 * psd.d50_um(),
            threads: numerics.threads,
        },
        density,
    )
}

/// The particles `fill` places in an empty simulation of this powder and
/// box: centre and radius, m, in the order a run numbers them. What
/// another code is handed to start from a run's own initial state.
pub fn placed_particles(
    contact: &ContactParams,
    numerics: &Numerics,
    psd: &Lognormal,
    density: f64,
    domain: Domain,
    fill: impl FnOnce(&mut Simulation),
) -> Vec<([f64; 3], f64)> {
    let mut sim = powder_simulation(contact, numerics, psd, density, domain);
    fill(&mut sim);
    sim.positions()
        .iter()
        .copied()
        .zip(sim.radii().iter().copied())
        .collect()
}

/// Fills the box [lo, hi] with non-overlapping spheres drawn from `psd`
/// (by random sequential addition, largest first) up to a solid volume of
/// `target_m3` or until no more fit. Along a periodic axis the box must
/// span the period and positions wrap; along the others centres keep a
/// radius from the faces. Returns the number placed.
pub fn fill_box<R: Rng + ?Sized>(
    sim: &mut Simulation,
    rng: &mut R,
    psd: &Lognormal,
    lo: [f64; 3],
    hi: [f64; 3],
    target_m3: f64,
) -> usize {
    fill_region(sim, rng, psd, lo, hi, target_m3, |_, _| true)
}

/// [`fill_box`] restricted to the spheres (centre, radius in m) that
/// `inside` accepts: a funnel's inside, say. New spheres are checked
/// against each other only, so the box must be clear of particles.
pub fn fill_region<R: Rng + ?Sized>(
    sim: &mut Simulation,
    rng: &mut R,
    psd: &Lognormal,
    lo: [f64; 3],
    hi: [f64; 3],
    target_m3: f64,
    inside: impl Fn([f64; 3], f64) -> bool,
) -> usize {
    let domain = sim.config().domain;
    let mut diam: Vec<f64> = Vec::new();
    let mut vol = 0.0;
    while vol < target_m3 {
        let d = psd.sample_um(rng) * 1e-6;
        vol += std::f64::consts::PI / 6.0 * d * d * d;
        diam.push(d);
        if diam.len() > 5_000_000 {
            break;
        }
    }
    diam.sort_by(|a, b| b.total_cmp(a));
    let dmax = diam.first().copied().unwrap_or(0.0);
    if dmax == 0.0 {
        return 0;
    }
    // Hash grid of placed spheres, cells at least d_max wide (along a
    // periodic axis a whole number of them spans the period).
    let nc = |k: usize| {
        let cells = (hi[k] - lo[k]) / dmax;
        let cells = if domain.periodic[k] {
            cells.floor()
        } else {
            cells.ceil()
        };
        (cells as usize).max(1)
    };
    let n = [nc(0), nc(1), nc(2)];
    let size = [
        ((hi[0] - lo[0]) / n[0] as f64).max(dmax),
        ((hi[1] - lo[1]) / n[1] as f64).max(dmax),
        ((hi[2] - lo[2]) / n[2] as f64).max(dmax),
    ];
    let mut grid: Vec<Vec<(f64, f64, f64, f64)>> = vec![Vec::new(); n[0] * n[1] * n[2]];
    let cell = |p: [f64; 3]| -> [usize; 3] {
        let mut c = [0; 3];
        for k in 0..3 {
            c[k] = (((p[k] - lo[k]) / size[k]).floor().max(0.0) as usize).min(n[k] - 1);
        }
        c
    };
    let mut placed: Vec<([f64; 3], f64)> = Vec::new();
    for d in diam {
        let r = 0.5 * d;
        for _attempt in 0..200 {
            let mut p = [0.0; 3];
            for k in 0..3 {
                let (a, b) = if domain.periodic[k] {
                    (lo[k], hi[k])
                } else {
                    (lo[k] + r, hi[k] - r)
                };
                if b <= a {
                    p[k] = 0.5 * (lo[k] + hi[k]);
                } else {
                    p[k] = rng.random_range(a..b);
                }
            }
            if !inside(p, r) {
                continue;
            }
            let c = cell(p);
            let mut ok = true;
            'scan: for dx in -1isize..=1 {
                for dy in -1isize..=1 {
                    for dz in -1isize..=1 {
                        let o = [dx, dy, dz];
                        let mut cc = [0usize; 3];
                        for k in 0..3 {
                            let v = c[k] as isize + o[k];
                            if v < 0 || v >= n[k] as isize {
                                if domain.periodic[k] {
                                    cc[k] = v.rem_euclid(n[k] as isize) as usize;
                                } else {
                                    cc[k] = usize::MAX;
                                }
                            } else {
                                cc[k] = v as usize;
                            }
                        }
                        if cc.contains(&usize::MAX) {
                            continue;
                        }
                        for &(x, y, z, rq) in &grid[(cc[0] * n[1] + cc[1]) * n[2] + cc[2]] {
                            let dd = domain.delta(p, [x, y, z]);
                            let s = r + rq;
                            if dd[0] * dd[0] + dd[1] * dd[1] + dd[2] * dd[2] < s * s {
                                ok = false;
                                break 'scan;
                            }
                        }
                    }
                }
            }
            if ok {
                grid[(c[0] * n[1] + c[1]) * n[2] + c[2]].push((p[0], p[1], p[2], r));
                placed.push((p, r));
                break;
            }
        }
    }
    // Spatial order (x slowest, then z, then y) keeps neighbours close in
    // memory.
    let key = |p: [f64; 3]| {
        let c = cell(p);
        (c[0], c[2], c[1])
    };
    placed.sort_by_key(|(p, _)| key(*p));
    for (p, r) in &placed {
        sim.add_particle(*p, *r);
    }
    placed.len()
}
