//! Validation of the DEM model against analytic results: two-sphere
//! impacts (restitution, contact time), pull-off (DMT force and the force–
//! gap law), a sphere on an incline (stick, roll, slide thresholds) and the
//! packing fraction of poured monodisperse spheres.

use std::f64::consts::PI;

use dem::contact::{self, ContactModel, ContactParams, NormalLaw};
use dem::geometry::Wall;
use dem::neighbors::Domain;
use dem::psd::SizeSpec;
use dem::scenario::{self, Numerics};
use dem::{SimConfig, Simulation};
use rand::SeedableRng;

const RHO: f64 = 4430.0;
const R: f64 = 17e-6;

fn mass(r: f64) -> f64 {
    RHO * 4.0 / 3.0 * PI * r * r * r
}

fn open_domain() -> Domain {
    Domain {
        lo: [-1e-3; 3],
        hi: [1e-3; 3],
        periodic: [false; 3],
    }
}

/// A simulation with the contact model referred to two spheres of radius
/// R, a time step of `1/steps_per_contact` of the shortest contact, no
/// gravity unless given.
fn sim_with(
    p: &ContactParams,
    steps_per_contact: f64,
    gravity: [f64; 3],
    domain: Domain,
) -> Simulation {
    let model = ContactModel::new(p, R, mass(R));
    let tc = model.contact_time_s(0.5 * mass(R), 0.5 * R);
    Simulation::new(
        SimConfig {
            domain,
            gravity_m_s2: gravity,
            contact: model,
            dt_s: tc / steps_per_contact,
            skin_m: 0.2 * R,
            threads: 1,
        },
        RHO,
    )
}

fn no_adhesion(law: NormalLaw, e: f64) -> ContactParams {
    ContactParams {
        law,
        restitution: e,
        surface_energy_ratio: 0.0,
        wall_surface_energy_ratio: 0.0,
        ..ContactParams::default()
    }
}

/// Head-on impact of two free spheres at relative speed `v`: (restitution,
/// contact time in s). The contact time is the time with overlap > 0,
/// with the crossings interpolated linearly within a step.
fn impact(p: &ContactParams, v: f64) -> (f64, f64) {
    let mut sim = sim_with(p, 400.0, [0.0; 3], open_domain());
    let gap = 0.002 * R;
    let a = sim.add_particle([-R - gap, 0.0, 0.0], R);
    let b = sim.add_particle([R + gap, 0.0, 0.0], R);
    sim.set_velocity(a, [0.5 * v, 0.0, 0.0]);
    sim.set_velocity(b, [-0.5 * v, 0.0, 0.0]);
    let dt = sim.dt_s();
    let overlap = |s: &Simulation| 2.0 * R - (s.positions()[b][0] - s.positions()[a][0]);
    let (mut t_in, mut t_out) = (None, None);
    let mut prev = overlap(&sim);
    for _ in 0..200_000 {
        sim.step();
        let o = overlap(&sim);
        let t = sim.time_s();
        if t_in.is_none() && o > 0.0 {
            t_in = Some(t - dt * o / (o - prev));
        }
        if t_in.is_some() && o <= 0.0 {
            t_out = Some(t - dt * o / (o - prev));
            break;
        }
        prev = o;
    }
    for _ in 0..10 {
        sim.step();
    }
    let v_after = sim.velocities()[b][0] - sim.velocities()[a][0];
    (
        v_after / v,
        t_out.expect("separated") - t_in.expect("touched"),
    )
}

#[test]
fn linear_spring_impact_restitution_and_contact_time() {
    for e in [0.4, 0.8] {
        let p = no_adhesion(NormalLaw::LinearSpring, e);
        let (e_meas, tc) = impact(&p, 0.08);
        eprintln!("linear e = {e}: measured e {e_meas:.5}, t_c {tc:e}");
        // Set restitution, within 1 %.
        assert!((e_meas - e).abs() < 0.01 * e, "e = {e}: measured {e_meas}");
        // Analytic contact time π / (ω0 √(1 − ζ²)), ω0 = √(k/m*), within 1 %.
        let model = ContactModel::new(&p, R, mass(R));
        let zeta = contact::linear_damping_ratio(e);
        let tc_exact = contact::linear_contact_time_s(model.stiffness, 0.5 * mass(R), zeta);
        eprintln!("linear e = {e}: analytic t_c {tc_exact:e}");
        assert!(
            (tc - tc_exact).abs() < 0.01 * tc_exact,
            "e = {e}: t_c {tc} vs {tc_exact}"
        );
    }
}

#[test]
fn hertz_impact_restitution_is_velocity_independent_and_contact_time_analytic() {
    for v in [0.02, 0.1] {
        let (e_meas, _) = impact(&no_adhesion(NormalLaw::Hertz, 0.5), v);
        eprintln!("hertz v = {v}: e {e_meas:.5}");
        // Restitution 0.5 at every impact speed, within 1 %.
        assert!((e_meas - 0.5).abs() < 0.005, "v = {v}: e = {e_meas}");
    }
    // Undamped Hertz contact time 2.9432 (15 m* / (16 E* √R*))^{2/5} v^{−1/5}
    // (e = 1), within 1 %.
    let p = no_adhesion(NormalLaw::Hertz, 1.0);
    let model = ContactModel::new(&p, R, mass(R));
    for v in [0.02, 0.1] {
        let (e_meas, tc) = impact(&p, v);
        let exact = contact::hertz_contact_time_s(model.stiffness, 0.5 * R, 0.5 * mass(R), v);
        eprintln!("hertz v = {v}: t_c {tc:e} vs {exact:e}, e {e_meas}");
        assert!(
            (tc - exact).abs() < 0.01 * exact,
            "v = {v}: {tc} vs {exact}"
        );
        assert!((e_meas - 1.0).abs() < 0.01, "elastic: {e_meas}");
    }
}

fn adhesive() -> ContactParams {
    ContactParams {
        surface_energy_ratio: 1.0,
        ..ContactParams::default()
    }
}

#[test]
fn pull_off_force_is_dmt() {
    // Sphere b touching a fixed sphere a, pulled away by a slowly rising
    // force: it lets go when the force reaches 4πγR* (within 1 %).
    let p = adhesive();
    let mut sim = sim_with(&p, 40.0, [0.0; 3], open_domain());
    let a = sim.add_particle([0.0; 3], R);
    let b = sim.add_particle([2.0 * R, 0.0, 0.0], R);
    sim.set_fixed(a, true);
    let f_po = 4.0 * PI * 1e-4 * (0.5 * R);
    let steps = 40_000.0;
    let mut released = None;
    for s in 0..(2 * steps as u64) {
        let f = f_po * s as f64 / steps;
        sim.set_external_force(b, [f, 0.0, 0.0]);
        sim.step();
        let overlap = 2.0 * R - sim.positions()[b][0];
        if overlap < 0.0 {
            released = Some(f);
            break;
        }
    }
    let f = released.expect("separates");
    eprintln!("pull-off {f:e} N vs {f_po:e} N");
    assert!(
        (f - f_po).abs() < 0.01 * f_po,
        "pulled off at {f} N, DMT {f_po} N"
    );
}

#[test]
fn force_gap_curve_follows_the_law() {
    // Sphere b driven away from a fixed sphere a at 0.1 mm/s from 0.5 %
    // overlap to beyond the cut-off: the contact force on b equals
    // k δ − c v_n − 4πγR* in contact and −4πγR* (1 − g/g_c) in the tail
    // (to 1e-6 of the pull-off force), and is zero beyond g_c.
    let p = adhesive();
    let mut sim = sim_with(&p, 40.0, [0.0; 3], open_domain());
    let model = sim.config().contact;
    let a = sim.add_particle([0.0; 3], R);
    let b = sim.add_particle([2.0 * R - 0.005 * R, 0.0, 0.0], R);
    sim.set_fixed(a, true);
    sim.set_fixed(b, true);
    let v = 1e-4;
    sim.set_velocity(b, [v, 0.0, 0.0]);
    let rs = 0.5 * R;
    let f_po = 4.0 * PI * 1e-4 * rs;
    let g_c = model.adhesion_cutoff_m;
    let c = 2.0 * model.damping * (0.5 * mass(R) * model.stiffness).sqrt();
    let (mut in_contact, mut in_tail, mut beyond) = (0, 0, 0);
    for _ in 0..200_000 {
        sim.step();
        let delta = 2.0 * R - sim.positions()[b][0];
        let f = sim.contact_force_n(b)[0];
        let expected = if delta > 0.0 {
            in_contact += 1;
            model.stiffness * delta - c * v - f_po
        } else if -delta < g_c {
            in_tail += 1;
            -f_po * (1.0 + delta / g_c)
        } else {
            beyond += 1;
            0.0
        };
        assert!(
            (f - expected).abs() < 1e-6 * f_po,
            "δ = {delta:e}: {f:e} vs {expected:e}"
        );
        if -delta > 1.5 * g_c {
            break;
        }
    }
    assert!(in_contact > 100 && in_tail > 100 && beyond > 0);
}

/// A sphere resting on a floor under gravity tilted by θ (tan θ = `tan`),
/// for `t_s`: (displacement along the slope, slip velocity, velocity).
fn incline(p: &ContactParams, tan: f64, t_s: f64) -> (f64, f64, f64) {
    let th = tan.atan();
    let g = [9.81 * th.sin(), 0.0, -9.81 * th.cos()];
    let mut sim = sim_with(p, 20.0, g, open_domain());
    sim.add_wall(Wall::floor(0.0));
    let i = sim.add_particle([0.0, 0.0, R], R);
    let n = (t_s / sim.dt_s()).ceil() as u64;
    sim.run(n);
    let x = sim.positions()[i][0];
    let v = sim.velocities()[i][0];
    let w = sim.angular_velocities()[i][1];
    (x, v - R * w, v)
}

#[test]
fn incline_slides_above_three_and_a_half_mu_and_rolls_below() {
    // Without rolling resistance a sphere rolls without slipping while
    // tan θ < 3.5 μ (friction needed: (2/7) m g sin θ ≤ μ m g cos θ) and
    // slides above; checked at ±5 % of the threshold.
    let mu = 0.5;
    let p = ContactParams {
        wall_friction: mu,
        wall_rolling_friction: 0.0,
        surface_energy_ratio: 0.0,
        wall_surface_energy_ratio: 0.0,
        ..ContactParams::default()
    };
    let t = 2e-3;
    let (_, slip, v) = incline(&p, 0.95 * 3.5 * mu, t);
    eprintln!("incline 0.95: slip {slip:e} v {v:e}");
    let th = (0.95 * 3.5 * mu).atan();
    // Rolling: v = (5/7) g sin θ t (within 2 %), no slip (< 1 % of v).
    let v_roll = 5.0 / 7.0 * 9.81 * th.sin() * t;
    assert!(
        (v - v_roll).abs() < 0.02 * v_roll,
        "rolling {v} vs {v_roll}"
    );
    assert!(slip.abs() < 0.01 * v, "slip {slip} at v {v}");
    let (_, slip, v) = incline(&p, 1.05 * 3.5 * mu, t);
    eprintln!("incline 1.05: slip {slip:e} v {v:e}");
    let th = (1.05 * 3.5 * mu).atan();
    // Sliding: v = g (sin θ − μ cos θ) t (within 2 %), and it slips.
    let v_slide = 9.81 * (th.sin() - mu * th.cos()) * t;
    assert!(
        (v - v_slide).abs() < 0.02 * v_slide,
        "sliding {v} vs {v_slide}"
    );
    assert!(slip > 0.02 * v, "slip {slip} at v {v}");
}

#[test]
fn incline_with_rolling_resistance_holds_up_to_mu_r() {
    // With Coulomb rolling resistance μ_r the sphere stays put while
    // tan θ ≤ μ_r and rolls above; at ±5 % of μ_r. Rolling, it gains
    // a = (5/7) g (sin θ − μ_r cos θ).
    let mur = 0.1;
    let p = ContactParams {
        wall_friction: 0.5,
        wall_rolling_friction: mur,
        surface_energy_ratio: 0.0,
        wall_surface_energy_ratio: 0.0,
        ..ContactParams::default()
    };
    let t = 10e-3;
    let th = (1.05 * mur).atan();
    let a = 5.0 / 7.0 * 9.81 * (th.sin() - mur * th.cos());
    let s_roll = 0.5 * a * t * t;
    let (x_hold, _, v_hold) = incline(&p, 0.95 * mur, t);
    let (x_roll, _, _) = incline(&p, 1.05 * mur, t);
    eprintln!("rolling: hold {x_hold:e} v {v_hold:e}; roll {x_roll:e} vs {s_roll:e}");
    assert!(
        x_hold.abs() < 1e-2 * s_roll && v_hold.abs() < 1e-6,
        "held: moved {x_hold:e} m, v {v_hold:e}"
    );
    assert!(
        x_roll > 0.7 * s_roll && x_roll < 1.3 * s_roll,
        "rolls {x_roll:e} m vs {s_roll:e} m"
    );
}

/// Pours monodisperse spheres into a periodic box and returns the packing
/// fraction away from the floor and the free surface.
fn poured_packing(friction: f64, seed: u64) -> f64 {
    let d = 34e-6;
    let p = ContactParams {
        friction,
        wall_friction: friction,
        rolling_friction: 0.0,
        wall_rolling_friction: 0.0,
        surface_energy_ratio: 0.0,
        wall_surface_energy_ratio: 0.0,
        restitution: 0.4,
        ..ContactParams::default()
    };
    let spec = SizeSpec::Mono { d_um: 34.0 };
    let psd = spec.fit();
    let (lx, ly, h) = (7.0 * d, 7.0 * d, 40.0 * d);
    let domain = Domain {
        lo: [0.0, 0.0, -d],
        hi: [lx, ly, h + d],
        periodic: [true, true, false],
    };
    let numerics = Numerics {
        threads: 1,
        ..Numerics::default()
    };
    let mut sim = scenario::powder_simulation(&p, &numerics, &psd, RHO, domain);
    sim.add_wall(Wall::floor(0.0));
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n = scenario::fill_box(
        &mut sim,
        &mut rng,
        &psd,
        [0.0, 0.0, 0.0],
        [lx, ly, h],
        0.3 * lx * ly * h,
    );
    assert!(n > 1000, "{n} placed");
    let dt = sim.dt_s();
    let max = (60e-3 / dt) as u64;
    for s in 0..max {
        sim.step();
        if s > 2000 && s % 500 == 0 && sim.max_speed_m_s() < 1e-3 {
            break;
        }
    }
    let top = sim.positions().iter().map(|q| q[2]).fold(0.0f64, f64::max);
    let (z0, z1) = (4.0 * d, top - 4.0 * d);
    let vol: f64 = sim
        .positions()
        .iter()
        .map(|q| dem::metrics::sphere_volume_in_box(q[0], q[2], 0.5 * d, -1.0, 1.0, z0, z1))
        .sum();
    vol / (lx * ly * (z1 - z0))
}

#[test]
fn poured_frictionless_spheres_pack_near_random_close_packing() {
    // Random close packing of frictionless spheres: 0.63–0.65.
    let phi = poured_packing(0.0, 1);
    eprintln!("frictionless φ {phi:.4}");
    assert!((0.63..=0.65).contains(&phi), "φ = {phi}");
}

#[test]
fn poured_frictional_spheres_pack_looser() {
    // μ = 0.5 poured packings: 0.58–0.62.
    let phi = poured_packing(0.5, 2);
    eprintln!("μ = 0.5 φ {phi:.4}");
    assert!((0.58..=0.62).contains(&phi), "φ = {phi}");
}

/// A wall at rest is left out of a particle's row of walls while it is
/// far away (system.rs, `build_wall_candidates`). A sphere dropped from 50
/// radii above the floor, far beyond that margin, must still land on it
/// and bounce, and a wall moved onto a resting sphere must push it at the
/// next step. Without the rows' rebuilds the sphere would fall through
/// (z < 0) and stay at rest.
#[test]
fn walls_far_away_still_catch_particles_and_moved_walls_act_at_once() {
    let p = no_adhesion(NormalLaw::LinearSpring, 0.5);
    let mut sim = sim_with(&p, 50.0, [0.0, 0.0, -9.81], open_domain());
    sim.add_wall(Wall::floor(-5e-4));
    let a = sim.add_particle([0.0, 0.0, -5e-4 + 51.0 * R], R);
    let mut lowest = f64::INFINITY;
    let mut bounced = false;
    for _ in 0..400_000 {
        sim.step();
        let z = sim.positions()[a][2] + 5e-4;
        lowest = lowest.min(z);
        if lowest < 1.5 * R && sim.velocities()[a][2] > 0.0 {
            bounced = true;
            break;
        }
    }
    assert!(bounced, "never bounced (lowest centre {:.3} R)", lowest / R);
    assert!(
        lowest > 0.9 * R,
        "sank {:.3} R into the floor",
        1.0 - lowest / R
    );

    let mut sim = sim_with(&p, 50.0, [0.0; 3], open_domain());
    let w = sim.add_wall(Wall::floor(-10.0 * R));
    let b = sim.add_particle([0.0; 3], R);
    sim.run(10);
    assert_eq!(sim.velocities()[b], [0.0; 3]);
    // Move the floor up so that it overlaps the sphere by 1 % of R.
    sim.wall_mut(w).offset_m = [0.0, 0.0, 9.01 * R];
    sim.step();
    assert!(
        sim.velocities()[b][2] > 0.0,
        "the moved wall did not push: v = {:?}",
        sim.velocities()[b]
    );
}
