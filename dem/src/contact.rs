//! Force laws between two spheres and between a sphere and a wall: normal
//! spring (linear or Hertz) with restitution-matched damping, Coulomb
//! friction and rolling resistance with spring histories, and DMT adhesion
//! with a linearised van der Waals tail.
//!
//! Sign conventions: `n` is the unit vector from the partner (particle *j*
//! or the wall) to particle *i*; `overlap` δ > 0 in contact, the gap is −δ;
//! every force returned acts on *i* (the partner gets the opposite).

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use crate::scenario::ParamError;

/// Shape of the elastic normal force.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormalLaw {
    /// Linear penalty spring `F = k δ` with a viscous dashpot (Table 5.1).
    #[default]
    LinearSpring,
    /// Hertz `F = (4/3) E* √R* δ^{3/2}` with the non-linear damper
    /// `c ∝ δ^{1/4}` (Tsuji type), whose restitution is velocity-independent.
    Hertz,
}

/// Physical contact parameters. Defaults: the calibrated medium powder
/// (see `docs/dem.md` for the reasoning behind each value).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactParams {
    /// Elastic normal law.
    pub law: NormalLaw,
    /// Normal coefficient of restitution of a non-adhesive impact, 0 < e ≤ 1.
    pub restitution: f64,
    /// Particle–particle Coulomb friction coefficient μ.
    pub friction: f64,
    /// Particle–particle rolling resistance coefficient μ_r (torque limit
    /// μ_r R* F_c).
    pub rolling_friction: f64,
    /// Particle–wall (plate, blade) friction coefficient.
    pub wall_friction: f64,
    /// Particle–wall rolling resistance coefficient.
    pub wall_rolling_friction: f64,
    /// Particle–particle surface energy over γ0 ([`GAMMA0_J_M2`]): 0, 0.25,
    /// 1 (the calibrated medium powder) or 4 in the thesis studies.
    pub surface_energy_ratio: f64,
    /// Particle–wall surface energy over γ0.
    pub wall_surface_energy_ratio: f64,
    /// Range of the linearised van der Waals tail, as a fraction of the
    /// reference (median) particle radius: the adhesive force falls from the
    /// pull-off force at contact to zero at this gap.
    pub adhesion_range_rel: f64,
    /// Penetration allowed for the reference pair hitting at
    /// `max_velocity_m_s`, as a fraction of the reference radius; sets the
    /// penalty stiffness.
    pub max_overlap_rel: f64,
    /// Impact velocity the stiffness is designed for, m/s.
    pub max_velocity_m_s: f64,
    /// Tangential spring stiffness over normal stiffness (2/7 makes the
    /// tangential and normal periods equal for spheres).
    pub tangential_stiffness_ratio: f64,
    /// Rolling spring stiffness over tangential stiffness.
    pub rolling_stiffness_ratio: f64,
}

/// γ0, the surface energy calibrated for the medium Ti-6Al-4V powder
/// (thesis 5.5.3; the thesis prints mJ/mm², the paper it cites mJ/m²), J/m².
pub const GAMMA0_J_M2: f64 = 1e-4;

impl Default for ContactParams {
    fn default() -> Self {
        Self {
            law: NormalLaw::LinearSpring,
            restitution: 0.4,
            friction: 0.5,
            rolling_friction: 0.1,
            wall_friction: 0.5,
            wall_rolling_friction: 0.1,
            surface_energy_ratio: 1.0,
            wall_surface_energy_ratio: 1.0,
            adhesion_range_rel: 0.03,
            max_overlap_rel: 0.02,
            max_velocity_m_s: 0.1,
            tangential_stiffness_ratio: 2.0 / 7.0,
            rolling_stiffness_ratio: 1.0,
        }
    }
}

impl ContactParams {
    /// Checks every field.
    ///
    /// # Errors
    /// The first bad field (prefixed `contact.`) and why.
    pub fn validate(&self) -> Result<(), ParamError> {
        let check = |name: &str, v: f64, ok: bool, want: &str| {
            if v.is_finite() && ok {
                Ok(())
            } else {
                Err(ParamError(format!(
                    "contact.{name} must be {want}, got {v}"
                )))
            }
        };
        let r = self.restitution;
        check("restitution", r, r > 0.0 && r <= 1.0, "in (0, 1]")?;
        for (name, v) in [
            ("friction", self.friction),
            ("rolling_friction", self.rolling_friction),
            ("wall_friction", self.wall_friction),
            ("wall_rolling_friction", self.wall_rolling_friction),
            ("surface_energy_ratio", self.surface_energy_ratio),
            ("wall_surface_energy_ratio", self.wall_surface_energy_ratio),
            ("adhesion_range_rel", self.adhesion_range_rel),
            (
                "tangential_stiffness_ratio",
                self.tangential_stiffness_ratio,
            ),
            ("rolling_stiffness_ratio", self.rolling_stiffness_ratio),
        ] {
            check(name, v, v >= 0.0, "≥ 0")?;
        }
        let o = self.max_overlap_rel;
        check("max_overlap_rel", o, o > 0.0 && o < 0.5, "in (0, 0.5)")?;
        let v = self.max_velocity_m_s;
        check("max_velocity_m_s", v, v > 0.0, "> 0")?;
        if (self.surface_energy_ratio > 0.0 || self.wall_surface_energy_ratio > 0.0)
            && self.adhesion_range_rel <= 0.0
        {
            return Err(ParamError(
                "contact.adhesion_range_rel must be > 0 with adhesion".into(),
            ));
        }
        Ok(())
    }
}

/// Derived coefficients of one kind of interaction (particle–particle or
/// particle–wall).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interaction {
    /// Coulomb friction coefficient.
    pub friction: f64,
    /// Rolling resistance coefficient.
    pub rolling_friction: f64,
    /// 4πγ: the DMT pull-off force per unit reduced radius, N/m.
    pub pull_off_per_radius_n_m: f64,
}

/// Contact model with its stiffness and damping derived from
/// [`ContactParams`] and a reference particle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactModel {
    /// Normal law.
    pub law: NormalLaw,
    /// Linear: spring stiffness k, N/m. Hertz: effective modulus E*, Pa.
    pub stiffness: f64,
    /// Linear: damping ratio ζ. Hertz: dimensionless damper α in
    /// `F_d = −α √(m* k_h) δ^{1/4} δ̇`.
    pub damping: f64,
    /// Tangential over normal stiffness.
    pub kt_ratio: f64,
    /// Rolling over tangential stiffness.
    pub kr_ratio: f64,
    /// Gap at which the adhesive tail vanishes, m.
    pub adhesion_cutoff_m: f64,
    /// Particle–particle coefficients.
    pub particle: Interaction,
    /// Particle–wall coefficients.
    pub wall: Interaction,
    /// Designed impact velocity, m/s.
    pub max_velocity_m_s: f64,
}

/// Damping ratio of a linear spring–dashpot with restitution `e`:
/// ζ = −ln e / √(π² + ln² e).
///
/// ```
/// let z = dem::contact::linear_damping_ratio(1.0);
/// assert_eq!(z, 0.0);
/// let z = dem::contact::linear_damping_ratio(0.5);
/// assert!((z - 0.2154).abs() < 1e-4);
/// ```
pub fn linear_damping_ratio(e: f64) -> f64 {
    let l = e.ln();
    -l / (PI * PI + l * l).sqrt()
}

/// Contact duration of a linear spring–dashpot, s:
/// t_c = π / (ω0 √(1 − ζ²)), ω0 = √(k/m*).
pub fn linear_contact_time_s(k_n_m: f64, m_star_kg: f64, zeta: f64) -> f64 {
    PI / ((k_n_m / m_star_kg).sqrt() * (1.0 - zeta * zeta).sqrt())
}

/// Contact duration of an undamped Hertz impact at `v_m_s`, s:
/// t_c = 2.9432 (15 m* / (16 E* √R*))^{2/5} v^{−1/5}.
pub fn hertz_contact_time_s(e_star_pa: f64, r_star_m: f64, m_star_kg: f64, v_m_s: f64) -> f64 {
    2.943_2 * (15.0 * m_star_kg / (16.0 * e_star_pa * r_star_m.sqrt())).powf(0.4) * v_m_s.powf(-0.2)
}

/// Restitution of the dimensionless damped Hertz oscillator
/// ẍ = −x^{3/2} − α x^{1/4} ẋ, x(0) = 0, ẋ(0) = 1 (RK4).
fn hertz_restitution(alpha: f64) -> f64 {
    let f = |x: f64, v: f64| {
        let xp = x.max(0.0);
        -xp * xp.sqrt() - alpha * xp.sqrt().sqrt() * v
    };
    let h = 2e-4;
    let (mut x, mut v) = (0.0f64, 1.0f64);
    for _ in 0..200_000 {
        let (k1x, k1v) = (v, f(x, v));
        let (k2x, k2v) = (v + 0.5 * h * k1v, f(x + 0.5 * h * k1x, v + 0.5 * h * k1v));
        let (k3x, k3v) = (v + 0.5 * h * k2v, f(x + 0.5 * h * k2x, v + 0.5 * h * k2v));
        let (k4x, k4v) = (v + h * k3v, f(x + h * k3x, v + h * k3v));
        let xn = x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x);
        let vn = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        if xn <= 0.0 && vn < 0.0 {
            // Linear interpolation to the crossing.
            let s = x / (x - xn);
            return -(v + s * (vn - v));
        }
        if vn >= 0.0 && xn <= 0.0 {
            return 0.0;
        }
        x = xn;
        v = vn;
    }
    0.0
}

/// The Hertz damper α that gives restitution `e` (bisection on the
/// dimensionless oscillator; e is independent of the impact velocity).
pub fn hertz_damping_for_restitution(e: f64) -> f64 {
    if e >= 1.0 {
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0f64, 8.0f64);
    for _ in 0..50 {
        let mid = 0.5 * (lo + hi);
        if hertz_restitution(mid) > e {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

impl ContactModel {
    /// Derives stiffness and damping so that two reference particles
    /// (radius `ref_radius_m`, mass `ref_mass_kg` each) meeting head-on at
    /// `max_velocity_m_s` overlap by `max_overlap_rel · ref_radius_m`.
    pub fn new(p: &ContactParams, ref_radius_m: f64, ref_mass_kg: f64) -> Self {
        let m_star = 0.5 * ref_mass_kg;
        let r_star = 0.5 * ref_radius_m;
        let delta = p.max_overlap_rel * ref_radius_m;
        let v = p.max_velocity_m_s;
        let (stiffness, damping) = match p.law {
            // ½ m* v² = ½ k δ².
            NormalLaw::LinearSpring => (
                m_star * v * v / (delta * delta),
                linear_damping_ratio(p.restitution),
            ),
            // ½ m* v² = (2/5) k_h δ^{5/2}, k_h = (4/3) E* √R*.
            NormalLaw::Hertz => {
                let k_h = 1.25 * m_star * v * v / delta.powf(2.5);
                (
                    k_h * 0.75 / r_star.sqrt(),
                    hertz_damping_for_restitution(p.restitution),
                )
            }
        };
        let inter = |mu: f64, mur: f64, gamma: f64| Interaction {
            friction: mu,
            rolling_friction: mur,
            pull_off_per_radius_n_m: 4.0 * PI * gamma,
        };
        Self {
            law: p.law,
            stiffness,
            damping,
            kt_ratio: p.tangential_stiffness_ratio,
            kr_ratio: p.rolling_stiffness_ratio,
            adhesion_cutoff_m: if p.surface_energy_ratio > 0.0 || p.wall_surface_energy_ratio > 0.0
            {
                p.adhesion_range_rel * ref_radius_m
            } else {
                0.0
            },
            particle: inter(
                p.friction,
                p.rolling_friction,
                p.surface_energy_ratio * GAMMA0_J_M2,
            ),
            wall: inter(
                p.wall_friction,
                p.wall_rolling_friction,
                p.wall_surface_energy_ratio * GAMMA0_J_M2,
            ),
            max_velocity_m_s: v,
        }
    }

    /// Shortest contact duration for a pair of reduced mass `m_star_kg` and
    /// radius `r_star_m` (Hertz: at the designed velocity), s.
    pub fn contact_time_s(&self, m_star_kg: f64, r_star_m: f64) -> f64 {
        match self.law {
            NormalLaw::LinearSpring => {
                linear_contact_time_s(self.stiffness, m_star_kg, self.damping)
            }
            NormalLaw::Hertz => {
                hertz_contact_time_s(self.stiffness, r_star_m, m_star_kg, self.max_velocity_m_s)
            }
        }
    }

    /// Elastic normal force at overlap `delta_m` > 0 and the tangent
    /// stiffness dF/dδ there, for reduced radius `r_star_m`.
    #[inline]
    pub fn elastic(&self, delta_m: f64, r_star_m: f64) -> (f64, f64) {
        self.elastic_with(
            self.spring_prefactor(r_star_m),
            delta_m,
            &self.overlap_roots(delta_m),
        )
    }

    /// The overlap-independent factor of the elastic force: linear, the
    /// stiffness k; Hertz, k_h = (4/3) E* √R*.
    #[inline]
    fn spring_prefactor(&self, r_star_m: f64) -> f64 {
        match self.law {
            NormalLaw::LinearSpring => self.stiffness,
            NormalLaw::Hertz => 4.0 / 3.0 * self.stiffness * r_star_m.sqrt(),
        }
    }

    /// Elastic force and tangent stiffness from the spring prefactor.
    #[inline(always)]
    fn elastic_with(&self, k: f64, delta_m: f64, roots: &OverlapRoots) -> (f64, f64) {
        match self.law {
            NormalLaw::LinearSpring => (k * delta_m, k),
            NormalLaw::Hertz => {
                let s = roots.sqrt;
                (k * delta_m * s, 1.5 * k * s)
            }
        }
    }

    /// The roots of the overlap `delta_m` that this model's normal law
    /// needs: δ^{1/2} and δ^{1/4} for Hertz, none for the linear spring;
    /// zero when the surfaces do not touch (δ ≤ 0).
    #[inline(always)]
    pub fn overlap_roots(&self, delta_m: f64) -> OverlapRoots {
        match self.law {
            NormalLaw::LinearSpring => OverlapRoots::default(),
            NormalLaw::Hertz if delta_m <= 0.0 => OverlapRoots::default(),
            NormalLaw::Hertz => {
                let sqrt = delta_m.sqrt();
                OverlapRoots {
                    sqrt,
                    fourth: sqrt.sqrt(),
                }
            }
        }
    }

    /// Everything about a pair that does not change while it is listed:
    /// reduced radius and mass, the spring and damper prefactors and the
    /// particle–particle pull-off force. The pair loop takes these from the
    /// neighbour list instead of recomputing two divisions and up to two
    /// square roots per contact and step; the arithmetic is the same, so
    /// are the results.
    #[inline]
    pub fn pair_consts(&self, r_star_m: f64, m_star_kg: f64, inter: &Interaction) -> PairConsts {
        let k = self.spring_prefactor(r_star_m);
        let damper = match self.law {
            NormalLaw::LinearSpring => 2.0 * self.damping * (m_star_kg * k).sqrt(),
            NormalLaw::Hertz => self.damping * (m_star_kg * k).sqrt(),
        };
        PairConsts {
            r_star_m,
            spring: k,
            damper,
            pull_off_n: inter.pull_off_per_radius_n_m * r_star_m,
        }
    }

    /// Normal damping coefficient, N·s/m, at overlap `delta_m` (Hertz: the
    /// prefactor times δ^{1/4}).
    #[inline(always)]
    fn damper_with(&self, c0: f64, roots: &OverlapRoots) -> f64 {
        match self.law {
            NormalLaw::LinearSpring => c0,
            NormalLaw::Hertz => c0 * roots.fourth,
        }
    }

    /// Adhesive force magnitude (attractive, ≥ 0) at overlap `delta_m`
    /// (negative: a gap): the DMT pull-off force 4πγR* in contact, falling
    /// linearly to zero at the cut-off gap.
    ///
    /// ```
    /// use dem::contact::{ContactModel, ContactParams};
    /// let m = ContactModel::new(&ContactParams::default(), 17e-6, 9e-11);
    /// let r = 8.5e-6;
    /// let f0 = 4.0 * std::f64::consts::PI * 1e-4 * r;
    /// assert!((m.adhesion(1e-9, r, &m.particle) - f0).abs() < 1e-20);
    /// let g = m.adhesion_cutoff_m;
    /// assert!((m.adhesion(-0.5 * g, r, &m.particle) - 0.5 * f0).abs() < 1e-20);
    /// assert_eq!(m.adhesion(-g, r, &m.particle), 0.0);
    /// ```
    #[inline]
    pub fn adhesion(&self, delta_m: f64, r_star_m: f64, inter: &Interaction) -> f64 {
        self.adhesion_with(inter.pull_off_per_radius_n_m * r_star_m, delta_m)
    }

    #[inline(always)]
    fn adhesion_with(&self, f0: f64, delta_m: f64) -> f64 {
        if delta_m >= 0.0 {
            f0
        } else if self.adhesion_cutoff_m > 0.0 && -delta_m < self.adhesion_cutoff_m {
            f0 * (1.0 + delta_m / self.adhesion_cutoff_m)
        } else {
            0.0
        }
    }

    /// Force, tangential-force torque factor and rolling torque of one
    /// interaction with kinematics `c`, for a pair whose constants `pc`
    /// come from [`ContactModel::pair_consts`] with the same `inter`.
    /// `hist` is the contact's spring history: tangential displacement
    /// (0..3) and rolling displacement (3..6), m; it is reset when the
    /// surfaces separate.
    #[inline(always)]
    pub fn interact(
        &self,
        inter: &Interaction,
        pc: &PairConsts,
        c: &ContactState,
        hist: &mut [f64; 6],
        dt: f64,
    ) -> ContactForce {
        self.interact_rooted(inter, pc, c, &self.overlap_roots(c.overlap_m), hist, dt)
    }

    /// [`ContactModel::interact`] with the overlap's roots already taken
    /// ([`ContactModel::overlap_roots`] of `c.overlap_m`). The pair loop
    /// takes the roots of all of a particle's contacts first: the square
    /// roots are the slowest operations of a contact, and taken together
    /// they overlap in the processor instead of each waiting for the one
    /// before.
    #[inline(always)]
    pub fn interact_rooted(
        &self,
        inter: &Interaction,
        pc: &PairConsts,
        c: &ContactState,
        roots: &OverlapRoots,
        hist: &mut [f64; 6],
        dt: f64,
    ) -> ContactForce {
        let n = c.n;
        let delta = c.overlap_m;
        if delta <= 0.0 {
            *hist = [0.0; 6];
            let fa = self.adhesion_with(pc.pull_off_n, delta);
            return ContactForce {
                force: scale(n, -fa),
                lever: [0.0; 3],
                rolling_torque: [0.0; 3],
            };
        }
        let (fel, kn_tan) = self.elastic_with(pc.spring, delta, roots);
        let fpo = pc.pull_off_n;
        let vn = dot(c.v_rel, n);
        let cn = self.damper_with(pc.damper, roots);
        let fn_total = fel - cn * vn - fpo;
        // Adhesion loads the contact like an extra normal force: the
        // friction limits use the elastic force plus the pull-off force.
        let fc = (fel + fpo).max(0.0);

        // Tangential spring: turn the stored displacement into the current
        // tangent plane by dropping its normal component, then integrate.
        let vt = sub(c.v_rel, scale(n, vn));
        let kt = self.kt_ratio * kn_tan;
        let ct = self.kt_ratio * cn;
        let mut xi = to_tangent_plane([hist[0], hist[1], hist[2]], n);
        xi = add(xi, scale(vt, dt));
        let mut ft = sub(scale(xi, -kt), scale(vt, ct));
        let lim = inter.friction * fc;
        let ft_mag2 = dot(ft, ft);
        if ft_mag2 > lim * lim {
            ft = scale(ft, lim / ft_mag2.sqrt());
            // Sliding: the spring takes the length consistent with the limit.
            xi = if kt > 0.0 {
                scale(add(ft, scale(vt, ct)), -1.0 / kt)
            } else {
                [0.0; 3]
            };
        }
        hist[0] = xi[0];
        hist[1] = xi[1];
        hist[2] = xi[2];

        // Rolling spring on the relative rolling velocity R* (ω_i − ω_j) × n.
        let mut torque_r = [0.0; 3];
        let kr = self.kr_ratio * kt;
        let mur = inter.rolling_friction;
        if mur > 0.0 && kr > 0.0 {
            let vr = scale(cross(c.omega_rel, n), pc.r_star_m);
            let mut xr = to_tangent_plane([hist[3], hist[4], hist[5]], n);
            xr = add(xr, scale(vr, dt));
            let cr = self.kr_ratio * ct;
            let mut fr = sub(scale(xr, -kr), scale(vr, cr));
            let lim_r = mur * fc;
            let fr2 = dot(fr, fr);
            if fr2 > lim_r * lim_r {
                fr = scale(fr, lim_r / fr2.sqrt());
                xr = scale(add(fr, scale(vr, cr)), -1.0 / kr);
            }
            hist[3] = xr[0];
            hist[4] = xr[1];
            hist[5] = xr[2];
            torque_r = scale(cross(n, fr), pc.r_star_m);
        } else {
            hist[3] = 0.0;
            hist[4] = 0.0;
            hist[5] = 0.0;
        }
        ContactForce {
            force: add(scale(n, fn_total), ft),
            lever: cross(n, ft),
            rolling_torque: torque_r,
        }
    }
}

/// The parts of a contact law that depend only on the pair (see
/// [`ContactModel::pair_consts`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PairConsts {
    /// Reduced radius R*, m.
    pub r_star_m: f64,
    /// Spring prefactor: linear k, N/m; Hertz k_h = (4/3) E* √R*, N/m^{3/2}.
    pub spring: f64,
    /// Damper prefactor: linear 2ζ√(m* k), N·s/m; Hertz α√(m* k_h).
    pub damper: f64,
    /// Pull-off force 4πγR*, N.
    pub pull_off_n: f64,
}

/// Roots of a positive overlap that a normal law needs (see
/// [`ContactModel::overlap_roots`]); zero where the law needs none.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OverlapRoots {
    /// δ^{1/2}.
    pub sqrt: f64,
    /// δ^{1/4}.
    pub fourth: f64,
}

/// Kinematics of one interaction, as seen from particle *i*.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactState {
    /// Unit normal from the partner to *i*.
    pub n: [f64; 3],
    /// Overlap δ, m (negative: gap).
    pub overlap_m: f64,
    /// Velocity of *i*'s surface point relative to the partner's at the
    /// contact, m/s.
    pub v_rel: [f64; 3],
    /// ω_i − ω_j, rad/s.
    pub omega_rel: [f64; 3],
}

/// Result of one interaction.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ContactForce {
    /// Total force on *i*, N.
    pub force: [f64; 3],
    /// n × F_t: the torque on *i* is −R_i times this, on *j* −R_j times it.
    pub lever: [f64; 3],
    /// Rolling-resistance torque on *i* (the partner gets the opposite), N·m.
    pub rolling_torque: [f64; 3],
}

/// `v` without its component along the unit normal `n`.
///
/// A stored spring displacement lies in the tangent plane of the step that
/// wrote it; the contact normal has turned since by an angle θ of order
/// |v_t| dt / R (about 10⁻³ rad per step while a particle rolls), so the
/// normal component is of order θ |v| and dropping it shortens the spring by
/// a factor cos θ ≈ 1 − θ²/2, some 10⁻⁶ per step. Rescaling to the old
/// length costs a division and a square root per spring and contact, the
/// slowest operations of the pair loop; LIGGGHTS 3.8 does not rescale either
/// (`src/tangential_model_history.h`: the normal component of the shear
/// history is subtracted, nothing more).
#[inline(always)]
fn to_tangent_plane(v: [f64; 3], n: [f64; 3]) -> [f64; 3] {
    sub(v, scale(n, dot(v, n)))
}

/// a + b.
#[inline]
pub fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
/// a − b.
#[inline]
pub fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
/// s·a.
#[inline]
pub fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
/// a · b.
#[inline]
pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
/// a × b.
#[inline]
pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hertz_damper_reproduces_restitution() {
        for e in [0.2, 0.4, 0.7, 0.9] {
            let a = hertz_damping_for_restitution(e);
            assert!((hertz_restitution(a) - e).abs() < 1e-6, "{e}");
        }
        assert!((hertz_restitution(0.0) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn sliding_limit_and_history_reset() {
        let m = ContactModel::new(&ContactParams::default(), 17e-6, 9e-11);
        let c = ContactState {
            n: [0.0, 0.0, 1.0],
            overlap_m: 1e-7,
            v_rel: [0.1, 0.0, 0.0],
            omega_rel: [0.0; 3],
        };
        let pc = m.pair_consts(8.5e-6, 4.5e-11, &m.particle);
        let mut h = [0.0; 6];
        let mut last = ContactForce::default();
        for _ in 0..1000 {
            last = m.interact(&m.particle, &pc, &c, &mut h, 1e-7);
        }
        let (fel, _) = m.elastic(1e-7, 8.5e-6);
        let fpo = m.particle.pull_off_per_radius_n_m * 8.5e-6;
        let lim = 0.5 * (fel + fpo);
        assert!((last.force[0].abs() - lim).abs() < 1e-9 * lim);
        assert!(last.force[0] < 0.0, "friction opposes the slip");
        let sep = ContactState {
            overlap_m: -1.0,
            ..c
        };
        m.interact(&m.particle, &pc, &sep, &mut h, 1e-7);
        assert_eq!(h, [0.0; 6]);
    }
}
