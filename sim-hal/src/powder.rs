//! Analytic powder-drag model: the forces on the blade while it pushes a heap
//! of powder from the supply platform across the build platform.
//!
//! Along the travel the blade meets, in order, the supply platform (raised
//! to dose powder), the build platform (lowered by one layer) and the
//! overflow slot. The heap ahead of the blade grows over the supply, loses
//! one layer's worth of powder per mm over the build platform, and falls into
//! the overflow. Per unit blade length, with bulk density ρ_b = φ·ρ, heap
//! mass m′, cross-section A = m′/ρ_b and height H = √(2A·tan θ) for a
//! triangular heap at the angle of repose θ:
//!
//! - shear `Fx = L · (½ K_p ρ_b g H² + μ m′ g) · (1 + c_v v) · ripple(x)`,
//!   the passive earth pressure of the heap on the blade face (Rankine,
//!   `K_p = (1 + sin θ)/(1 − sin θ)`) plus sliding friction of the heap on
//!   the bed, growing slowly with velocity;
//! - normal `Fz = tan δ · L ½ K_p ρ_b g H² · …`, the wall friction of the
//!   powder sliding up the blade face, which lifts the blade;
//! - if the blade is set lower than the powder surface (negative gap) it
//!   digs in and the normal force rises steeply.
//!
//! The load position along the blade moves towards the side with the
//! smaller gap. Forces act only while the blade moves forward over powder:
//! the return stroke runs with the blade up, over an empty path.

use std::f64::consts::PI;

use crate::powder_dem::{DemProfile, DemWindow, PowderModel};

/// Standard gravity, m/s².
const G: f64 = 9.81;

/// Geometry and material of the simulated powder bed.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PowderBed {
    /// Where the blade forces over the powder come from: the DEM (default)
    /// or the analytic heap model below.
    pub model: PowderModel,
    /// The DEM window run for each layer and velocity.
    pub dem: DemWindow,
    /// Start of the supply platform, mm from home.
    pub supply_start_mm: f64,
    /// End of the supply platform, mm.
    pub supply_end_mm: f64,
    /// Start of the build platform, mm.
    pub build_start_mm: f64,
    /// End of the build platform, mm.
    pub build_end_mm: f64,
    /// Edge of the overflow slot, mm: the heap falls in here.
    pub overflow_mm: f64,
    /// Length of the blade in contact with powder, mm.
    pub blade_length_mm: f64,
    /// Particle material density, kg/m³ (Ti-6Al-4V: 4430).
    pub density_kg_m3: f64,
    /// Packing fraction of the powder in the heap and the bed.
    pub packing_fraction: f64,
    /// Angle of repose, degrees (medium Ti-6Al-4V: 43).
    pub repose_deg: f64,
    /// Powder–bed sliding friction coefficient.
    pub friction: f64,
    /// Powder–blade wall friction angle, degrees.
    pub wall_friction_deg: f64,
    /// Relative increase of drag per mm/s of blade velocity.
    pub velocity_coeff_per_mm_s: f64,
    /// Powder dosed per layer, as a multiple of what the layer needs.
    pub dose_factor: f64,
    /// Normal stiffness when the blade digs into the powder, N per µm of
    /// mean penetration.
    pub dig_stiffness_n_per_um: f64,
    /// Relative amplitude of the force ripple from heap avalanches.
    pub ripple: f64,
    /// A part standing proud of the powder (a collision hazard): its start
    /// along the travel, mm; none if absent.
    pub obstacle_x_mm: Option<f64>,
    /// Its length along the travel, mm.
    pub obstacle_length_mm: f64,
    /// How far it stands above the build surface, µm.
    pub obstacle_height_um: f64,
    /// Compaction stiffness of the powder under the blade tip, N per µm the
    /// tip presses down (a hopping blade's normal-force swing).
    pub compaction_n_per_um: f64,
    /// Layer-to-layer scatter of the dose, relative standard deviation (a
    /// piston's stroke and the heap's packing vary from layer to layer).
    pub dose_scatter: f64,
    /// This layer's avalanches: a random relative fluctuation along the
    /// travel, drawn afresh for every layer by the plant (avalanches do not
    /// repeat from layer to layer); without one, a fixed two-tone ripple.
    #[serde(skip)]
    pub avalanches: Option<std::sync::Arc<Avalanches>>,
}

/// The heap's avalanches along one pass: a stationary Gaussian fluctuation
/// of the drag with unit variance and exponential correlation over
/// `correlation_mm` (an Ornstein–Uhlenbeck process in x), sampled on a grid
/// and interpolated.
#[derive(Debug, Clone, PartialEq)]
pub struct Avalanches {
    step_mm: f64,
    values: Vec<f64>,
}

impl Avalanches {
    /// Drawn from `rng` over `0 … length_mm`.
    pub fn draw(rng: &mut impl rand::Rng, length_mm: f64, correlation_mm: f64) -> Self {
        use rand_distr::{Distribution, StandardNormal};
        let step_mm = 0.05;
        let n = (length_mm / step_mm).ceil() as usize + 2;
        let a = (-step_mm / correlation_mm.max(1e-6)).exp();
        let b = (1.0 - a * a).sqrt();
        let mut v: f64 = StandardNormal.sample(rng);
        let values = (0..n)
            .map(|_| {
                let out = v;
                let e: f64 = StandardNormal.sample(rng);
                v = a * v + b * e;
                out
            })
            .collect();
        Self { step_mm, values }
    }

    /// The fluctuation at `x_mm` (0 outside the drawn range).
    pub fn at(&self, x_mm: f64) -> f64 {
        let u = x_mm / self.step_mm;
        if u.is_nan() || u < 0.0 {
            return 0.0;
        }
        let i = u.floor() as usize;
        match (self.values.get(i), self.values.get(i + 1)) {
            (Some(a), Some(b)) => a + (b - a) * (u - i as f64),
            _ => 0.0,
        }
    }
}

impl Default for PowderBed {
    fn default() -> Self {
        Self {
            model: PowderModel::Analytic,
            dem: DemWindow::default(),
            supply_start_mm: 40.0,
            supply_end_mm: 100.0,
            build_start_mm: 120.0,
            build_end_mm: 260.0,
            overflow_mm: 275.0,
            blade_length_mm: 60.0,
            density_kg_m3: 4430.0,
            packing_fraction: 0.5,
            repose_deg: 43.0,
            friction: 0.6,
            wall_friction_deg: 20.0,
            velocity_coeff_per_mm_s: 0.002,
            dose_factor: 1.5,
            dig_stiffness_n_per_um: 0.05,
            ripple: 0.1,
            obstacle_x_mm: None,
            obstacle_length_mm: 5.0,
            obstacle_height_um: 150.0,
            compaction_n_per_um: 0.005,
            dose_scatter: 0.02,
            avalanches: None,
        }
    }
}

/// Forces on the blade, N, and where along the blade they act.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BladeLoad {
    /// Shear force, positive against the travel.
    pub fx_n: f64,
    /// Normal force, positive pushing the blade up.
    pub fz_n: f64,
    /// Load position, −1 at the left flexure … +1 at the right.
    pub position: f64,
}

fn overlap(x: f64, a: f64, b: f64) -> f64 {
    (x.min(b) - a).max(0.0)
}

impl PowderBed {
    /// Whether the blade at `x_mm` is over powder (heap or bed).
    pub fn over_powder(&self, x_mm: f64) -> bool {
        x_mm >= self.supply_start_mm && x_mm < self.overflow_mm
    }

    /// Heap mass per metre of blade ahead of a blade at `x_mm`, kg/m, for a
    /// layer of `layer_um` laid with a mean gap of `gap_um`.
    pub fn heap_kg_per_m(&self, x_mm: f64, layer_um: f64, gap_um: f64) -> f64 {
        if !self.over_powder(x_mm) {
            return 0.0;
        }
        let rho_b = self.density_kg_m3 * self.packing_fraction;
        let build_len_m = (self.build_end_mm - self.build_start_mm) * 1e-3;
        let supply_len = (self.supply_end_mm - self.supply_start_mm).max(1e-9);
        let dosed = rho_b * self.dose_factor * layer_um * 1e-6 * build_len_m;
        let collected =
            dosed * overlap(x_mm, self.supply_start_mm, self.supply_end_mm) / supply_len;
        let laid = rho_b
            * gap_um.max(0.0)
            * 1e-6
            * overlap(x_mm, self.build_start_mm, self.build_end_mm)
            * 1e-3;
        (collected - laid).max(0.0)
    }

    /// The machine's heap cross-section at `x_mm` over the DEM window's
    /// (both solid), with the layer laid at its nominal thickness: the
    /// factor the window's force per width is scaled by.
    pub fn dem_heap_factor(&self, x_mm: f64, layer_um: f64, dem: &DemProfile) -> f64 {
        let solid_m2 = self.heap_kg_per_m(x_mm, layer_um, layer_um) / self.density_kg_m3;
        solid_m2 / dem.stats.window_heap_solid_m2.max(1e-30)
    }

    /// Blade load with the powder's forces from `dem` when given (see
    /// [`crate::powder_dem`]), otherwise from the analytic model. The
    /// obstacle, digging in and the load position are the same in both.
    pub fn load_with(
        &self,
        dem: Option<&DemProfile>,
        x_mm: f64,
        v_mm_s: f64,
        layer_um: f64,
        gap_left_um: f64,
        gap_right_um: f64,
    ) -> BladeLoad {
        let Some(dem) = dem else {
            return self.load(x_mm, v_mm_s, layer_um, gap_left_um, gap_right_um);
        };
        let mut load = self.load(x_mm, 0.0, layer_um, gap_left_um, gap_right_um);
        if !self.over_powder(x_mm) || v_mm_s <= 0.0 {
            return load;
        }
        let (fx, fz) = dem.at(x_mm);
        // Starting from rest the heap is mobilised over the first mm/s.
        let scale = v_mm_s.min(1.0)
            * self.blade_length_mm
            * 1e-3
            * self.dem_heap_factor(x_mm, layer_um, dem);
        let dig = (-gap_left_um).max(0.0) + (-gap_right_um).max(0.0);
        load.fx_n += fx * scale;
        load.fz_n += fz * scale + 0.5 * self.dig_stiffness_n_per_um * dig;
        load.position = if gap_left_um + gap_right_um > 0.0 {
            (2.0 * (gap_left_um - gap_right_um) / (gap_left_um + gap_right_um)).clamp(-1.0, 1.0)
        } else {
            0.0
        };
        load
    }

    /// Blade load at `x_mm` moving at `v_mm_s` from the analytic model, for
    /// a layer of `layer_um` and gaps between the blade tip and the build
    /// surface at the left and right ends of the blade.
    pub fn load(
        &self,
        x_mm: f64,
        v_mm_s: f64,
        layer_um: f64,
        gap_left_um: f64,
        gap_right_um: f64,
    ) -> BladeLoad {
        let mut obstacle = BladeLoad::default();
        if let Some(x0) = self.obstacle_x_mm {
            if x_mm >= x0 && x_mm < x0 + self.obstacle_length_mm {
                // The blade tip runs into the part: a stiff contact that
                // pushes the blade up and holds it back.
                let pen = self.obstacle_height_um - 0.5 * (gap_left_um + gap_right_um);
                if pen > 0.0 {
                    let fz = self.dig_stiffness_n_per_um * pen;
                    obstacle = BladeLoad {
                        fx_n: 0.8 * fz,
                        fz_n: fz,
                        position: 0.0,
                    };
                }
            }
        }
        if !self.over_powder(x_mm) || v_mm_s <= 0.0 {
            return obstacle;
        }
        let gap = 0.5 * (gap_left_um + gap_right_um);
        let m = self.heap_kg_per_m(x_mm, layer_um, gap);
        let rho_b = self.density_kg_m3 * self.packing_fraction;
        let theta = self.repose_deg.to_radians();
        let k_p = (1.0 + theta.sin()) / (1.0 - theta.sin());
        let area = m / rho_b;
        let h2 = 2.0 * area * theta.tan();
        let len_m = self.blade_length_mm * 1e-3;
        let passive = 0.5 * k_p * rho_b * G * h2 * len_m;
        let sliding = self.friction * m * G * len_m;
        // Starting from rest the heap is mobilised over the first mm/s.
        let mobilised = (v_mm_s / 1.0).min(1.0);
        let rate = 1.0 + self.velocity_coeff_per_mm_s * v_mm_s;
        let ripple = 1.0
            + self.ripple
                * match &self.avalanches {
                    Some(a) => a.at(x_mm).clamp(-3.0, 3.0),
                    None => {
                        0.6 * (2.0 * PI * x_mm / 3.7).sin()
                            + 0.4 * (2.0 * PI * x_mm / 1.3 + 1.0).sin()
                    }
                };
        let scale = mobilised * rate * ripple;
        let mut fz = self.wall_friction_deg.to_radians().tan() * passive * scale;
        let dig = (-gap_left_um).max(0.0) + (-gap_right_um).max(0.0);
        fz += 0.5 * self.dig_stiffness_n_per_um * dig;
        let position = if gap_left_um + gap_right_um > 0.0 {
            (2.0 * (gap_left_um - gap_right_um) / (gap_left_um + gap_right_um)).clamp(-1.0, 1.0)
        } else {
            0.0
        };
        BladeLoad {
            fx_n: (passive + sliding) * scale + obstacle.fx_n,
            fz_n: fz + obstacle.fz_n,
            position,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_force_off_powder_or_when_not_moving_forward() {
        let bed = PowderBed::default();
        for x in [0.0, 39.9, 275.0, 310.0] {
            assert_eq!(bed.load(x, 100.0, 50.0, 50.0, 50.0), BladeLoad::default());
        }
        assert_eq!(bed.load(150.0, 0.0, 50.0, 50.0, 50.0), BladeLoad::default());
        assert_eq!(
            bed.load(150.0, -100.0, 50.0, 50.0, 50.0),
            BladeLoad::default()
        );
    }

    #[test]
    fn heap_mass_balance() {
        // Dose 1.5 layers: after the build platform a third of the dose is
        // left. ρ_b = 2215 kg/m³, 50 µm, 140 mm: dose = 2215·1.5·50e-6·0.14.
        let bed = PowderBed::default();
        let dose = 2215.0 * 1.5 * 50e-6 * 0.14;
        assert!((bed.heap_kg_per_m(110.0, 50.0, 50.0) - dose).abs() < 1e-12);
        assert!((bed.heap_kg_per_m(265.0, 50.0, 50.0) - dose / 3.0).abs() < 1e-12);
    }

    #[test]
    fn passive_pressure_matches_the_hand_calculation() {
        // At the end of the supply, ripple-free, v = 1 mm/s (rate 1.002):
        // m′ = 0.023258 kg/m, A = 1.05e-5 m², H² = 2A·tan 43°,
        // K_p = (1+sin43°)/(1−sin43°) = 5.29.
        let bed = PowderBed {
            ripple: 0.0,
            ..PowderBed::default()
        };
        let m = 2215.0 * 1.5 * 50e-6 * 0.14;
        let area = m / 2215.0;
        let t = 43f64.to_radians();
        let kp = (1.0 + t.sin()) / (1.0 - t.sin());
        let expected =
            (0.5 * kp * 2215.0 * 9.81 * 2.0 * area * t.tan() + 0.6 * m * 9.81) * 0.06 * 1.002;
        let got = bed.load(105.0, 1.0, 50.0, 50.0, 50.0).fx_n;
        assert!(
            (got - expected).abs() < 1e-12 * expected,
            "{got} vs {expected}"
        );
        assert!(got > 0.03 && got < 0.2, "tens of mN: {got}");
    }

    #[test]
    fn load_moves_towards_the_lower_side_and_digging_lifts() {
        let bed = PowderBed::default();
        let level = bed.load(150.0, 50.0, 50.0, 50.0, 50.0);
        assert_eq!(level.position, 0.0);
        let tilted = bed.load(150.0, 50.0, 50.0, 60.0, 40.0);
        assert!(tilted.position > 0.0);
        let dig = bed.load(150.0, 50.0, 50.0, -10.0, -10.0);
        // 10 µm mean penetration at 0.05 N/µm: 0.5 N more lift.
        assert!(dig.fz_n > level.fz_n + 0.49, "{dig:?}");
    }
}
