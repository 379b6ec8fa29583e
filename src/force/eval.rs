//! Accuracy of the force calibration on the simulated bridges: a scripted
//! calibration session through [`FlexureResponse`] with bridge noise, and
//! held-out combined loads recovered by the matrix calibration, by the
//! thesis's combined transfer functions and by the true response (the noise
//! floor).
//!
//! Averaging n samples of white Gaussian noise gives Gaussian noise of
//! σ/√n, so a reading averaged over many raw samples is simulated as one
//! draw of that width.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use sim_hal::flexure::FlexureResponse;

use super::{CalPoint, Calibration, Columns, ForceModel, G, Load, fit_rows, invert, invert_with};

/// Full scale of the held-out loads, N.
pub const FULL_SCALE_N: f64 = 1.5;
/// Positions are scored for applied loads above this, N.
pub const PLACED_ABOVE_N: f64 = 0.2;
/// Load positions of the calibration weights (thesis procedure): over the
/// left flexure, at the blade centre, over the right flexure.
pub const CAL_POSITIONS: [f64; 3] = [-1.0, 0.0, 1.0];
/// Normal calibration weights, g (thesis 4.4.2).
pub const NORMAL_WEIGHTS_G: [f64; 6] = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0];
/// Shear calibration weights, g.
pub const SHEAR_WEIGHTS_G: [f64; 6] = [50.0, 70.0, 90.0, 110.0, 130.0, 150.0];

/// The simulated bridges and how they are read.
#[derive(Debug, Clone)]
pub struct SimSession {
    /// True response of the flexures.
    pub flexure: FlexureResponse,
    /// Bridge noise, µV rms per raw 50 kS/s sample.
    pub noise_uv: f64,
    /// Raw samples averaged into one recorded (decimated) sample.
    pub decimation: usize,
    /// Decimated samples averaged into one calibration reading (and into
    /// the unloaded reading it is zeroed against).
    pub cal_samples: usize,
    /// Decimated samples averaged into one held-out reading.
    pub held_out_samples: usize,
    rng: StdRng,
}

impl SimSession {
    /// The default simulated machine (`SimParams::default()`: Tables
    /// 4.3/4.4 with cross-talk, 0.3 µV rms raw noise), the daemon's ×50
    /// decimation, calibration readings of 1000 decimated samples (1 s) and
    /// held-out readings of one decimated sample.
    pub fn new(seed: u64) -> Self {
        let p = sim_hal::SimParams::default();
        Self {
            flexure: p.flexure,
            noise_uv: p.noise_uv,
            decimation: 50,
            cal_samples: 1000,
            held_out_samples: 1,
            rng: StdRng::seed_from_u64(seed),
        }
    }

    /// Bridge noise of an average of `samples` decimated samples, µV rms.
    pub fn noise_of_average_uv(&self, samples: usize) -> f64 {
        self.noise_uv / ((self.decimation * samples.max(1)) as f64).sqrt()
    }

    /// One reading of the four bridges, µV, averaged over `samples`
    /// decimated samples, for a shear load `fx_n` and a downward load
    /// `fz_down_n` (calibration directions) at `position`.
    pub fn read_uv(
        &mut self,
        fx_n: f64,
        fz_down_n: f64,
        position: f64,
        samples: usize,
    ) -> [f64; 4] {
        let noise = Normal::new(0.0, self.noise_of_average_uv(samples)).expect("finite noise");
        let mut uv = self.flexure.bridges_uv(fx_n, -fz_down_n, position);
        for u in &mut uv {
            *u += noise.sample(&mut self.rng);
        }
        uv
    }

    /// A calibration session like the thesis's: at each position the normal
    /// weights, then the shear weights, each reading averaged over
    /// [`SimSession::cal_samples`] and zeroed against an unloaded reading of
    /// the same length.
    pub fn calibration(&mut self, positions: &[f64]) -> Vec<CalPoint> {
        let mut out = Vec::new();
        for &p in positions {
            for (normal, masses) in [(true, NORMAL_WEIGHTS_G), (false, SHEAR_WEIGHTS_G)] {
                for g in masses {
                    let f = g * 1e-3 * G;
                    let (fz, fx) = if normal { (f, 0.0) } else { (0.0, f) };
                    let n = self.cal_samples;
                    let unloaded = self.read_uv(0.0, 0.0, p, n);
                    let loaded = self.read_uv(fx, fz, p, n);
                    out.push(CalPoint {
                        fz_n: fz,
                        fx_n: fx,
                        position: p,
                        uv: std::array::from_fn(|k| loaded[k] - unloaded[k]),
                    });
                }
            }
        }
        out
    }
}

/// A held-out combined load, in the calibration's directions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldOutLoad {
    /// Shear load, N.
    pub fx_n: f64,
    /// Downward load, N.
    pub fz_n: f64,
    /// Load position.
    pub position: f64,
}

impl HeldOutLoad {
    /// |F|, N.
    pub fn magnitude_n(&self) -> f64 {
        self.fx_n.hypot(self.fz_n)
    }
}

/// `n` random combined loads: |F| uniform in 0.05 … [`FULL_SCALE_N`],
/// direction uniform around the circle but at least 10° away from either
/// axis (so both components are at least 17 % of |F|, of either sign), and
/// positions uniform in ±(0.1 … 0.9), away from the calibration positions.
pub fn held_out_loads(n: usize, seed: u64) -> Vec<HeldOutLoad> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let f = 0.05 + (FULL_SCALE_N - 0.05) * rng.random::<f64>();
            let quadrant = f64::from(rng.random_range(0..4u8));
            let angle = (quadrant * 90.0 + 10.0 + 70.0 * rng.random::<f64>()).to_radians();
            let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
            HeldOutLoad {
                fx_n: f * angle.cos(),
                fz_n: f * angle.sin(),
                position: side * (0.1 + 0.8 * rng.random::<f64>()),
            }
        })
        .collect()
}

/// What one method recovered from the held-out readings, and its errors.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodResult {
    /// Recovered load for each held-out load, in the same order.
    pub recovered: Vec<Load>,
    /// RMS error of Fx, N.
    pub fx_rms_n: f64,
    /// RMS error of Fz, N.
    pub fz_rms_n: f64,
    /// Largest |Fx| error, N.
    pub fx_max_n: f64,
    /// Largest |Fz| error, N.
    pub fz_max_n: f64,
    /// RMS position error over applied loads above [`PLACED_ABOVE_N`] that
    /// were placed; `None` for a method that does not place loads.
    pub position_rms: Option<f64>,
    /// Largest position error over the same loads.
    pub position_max: Option<f64>,
    /// Applied loads above [`PLACED_ABOVE_N`] that got no position.
    pub unplaced: usize,
}

impl MethodResult {
    fn score(loads: &[HeldOutLoad], recovered: Vec<Load>) -> Self {
        let n = loads.len().max(1) as f64;
        let (mut sx, mut sz, mut mx, mut mz) = (0.0, 0.0, 0.0f64, 0.0f64);
        let (mut sp, mut mp, mut placed, mut unplaced) = (0.0, 0.0f64, 0usize, 0usize);
        for (l, r) in loads.iter().zip(&recovered) {
            let (ex, ez) = (r.fx_n - l.fx_n, r.fz_n - l.fz_n);
            sx += ex * ex;
            sz += ez * ez;
            mx = mx.max(ex.abs());
            mz = mz.max(ez.abs());
            if l.magnitude_n() > PLACED_ABOVE_N {
                match r.position {
                    Some(p) => {
                        let e = p - l.position;
                        sp += e * e;
                        mp = mp.max(e.abs());
                        placed += 1;
                    }
                    None => unplaced += 1,
                }
            }
        }
        let places = recovered.iter().any(|r| r.position.is_some());
        Self {
            recovered,
            fx_rms_n: (sx / n).sqrt(),
            fz_rms_n: (sz / n).sqrt(),
            fx_max_n: mx,
            fz_max_n: mz,
            position_rms: places.then(|| (sp / placed.max(1) as f64).sqrt()),
            position_max: places.then_some(mp),
            unplaced,
        }
    }

    /// The larger of the Fx and Fz RMS errors as % of [`FULL_SCALE_N`].
    pub fn worst_rms_pct_fs(&self) -> f64 {
        100.0 * self.fx_rms_n.max(self.fz_rms_n) / FULL_SCALE_N
    }
}

/// Every method on the same held-out readings.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    /// The matrix calibration fitted to the simulated session.
    pub calibration: Calibration,
    /// The held-out loads.
    pub loads: Vec<HeldOutLoad>,
    /// Their readings, µV.
    pub readings_uv: Vec<[f64; 4]>,
    /// The matrix calibration (4 × 6: Fz, Fx, their moments in p and p²).
    pub matrix: MethodResult,
    /// The thesis method: one combined transfer function per axis, the
    /// means over position of those in the same calibration data.
    pub thesis: MethodResult,
    /// Combined normal transfer function of the thesis method, µV/N.
    pub thesis_normal_uv_per_n: f64,
    /// Combined shear transfer function of the thesis method, µV/N.
    pub thesis_shear_uv_per_n: f64,
    /// The same inversion with the true simulated response: what the noise
    /// alone costs.
    pub noise_floor: MethodResult,
    /// Ablation: the matrix fitted without the p² terms (4 × 4).
    pub matrix_first_order: MethodResult,
    /// Ablation: the matrix without its cross-talk entries (normal bridges'
    /// Fx columns and shear bridges' Fz columns set to zero).
    pub matrix_no_cross_talk: MethodResult,
}

/// The true response's sensitivity columns (per N of downward load, per N
/// of shear) at `p`.
fn true_columns(r: &FlexureResponse, p: f64) -> Columns {
    let fz = r.bridges_uv(0.0, -1.0, p);
    let fx = r.bridges_uv(1.0, 0.0, p);
    std::array::from_fn(|k| [fz[k], fx[k]])
}

/// Calibrates on `session` at [`CAL_POSITIONS`], reads every load once
/// (averaged over [`SimSession::held_out_samples`]) and recovers it with
/// every method.
///
/// # Panics
/// If the simulated calibration cannot be fitted (it always can with the
/// default session).
pub fn compare(session: &mut SimSession, loads: &[HeldOutLoad]) -> Comparison {
    let points = session.calibration(&CAL_POSITIONS);
    let calibration =
        Calibration::fit(&points, vec!["simulated session".into()]).expect("calibration fits");
    let readings_uv: Vec<[f64; 4]> = loads
        .iter()
        .map(|l| {
            let n = session.held_out_samples;
            session.read_uv(l.fx_n, l.fz_n, l.position, n)
        })
        .collect();
    let min_placed = calibration.min_placed_n;
    let by = |f: &dyn Fn(&[f64; 4]) -> Load| -> MethodResult {
        MethodResult::score(loads, readings_uv.iter().map(f).collect())
    };

    let matrix = by(&|uv| calibration.apply(*uv));

    let mean_tf = |axis: &str| {
        let v: Vec<f64> = calibration
            .thesis
            .iter()
            .filter(|t| t.axis == axis)
            .map(|t| t.combined_uv_per_n)
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let (normal_tf, shear_tf) = (mean_tf("normal"), mean_tf("shear"));
    let combined = ForceModel::Combined {
        normal_uv_per_n: normal_tf,
        shear_uv_per_n: shear_tf,
    };
    let thesis = by(&|uv| {
        // The daemon's convention is Fz pushing up; the loads here press down.
        let (fx, fz_up) = combined.forces(uv);
        Load {
            fx_n: fx,
            fz_n: -fz_up,
            position: None,
        }
    });

    let truth = session.flexure;
    let noise_floor = by(&|uv| invert_with(|p| true_columns(&truth, p), *uv, min_placed));

    let loaded: Vec<CalPoint> = points
        .iter()
        .copied()
        .filter(|c| c.fz_n != 0.0 || c.fx_n != 0.0)
        .collect();
    let (first_order, _, _) = fit_rows(&loaded, 4).expect("first-order fit");
    let matrix_first_order = by(&|uv| invert(&first_order, *uv, min_placed));

    let mut no_cross = calibration.matrix.clone();
    for (k, row) in no_cross.iter_mut().enumerate() {
        // Columns alternate Fz, Fx: normal bridges (0, 1) keep the Fz
        // columns, shear bridges (2, 3) the Fx columns.
        let other = if k < 2 { 1 } else { 0 };
        for (j, c) in row.iter_mut().enumerate() {
            if j % 2 == other {
                *c = 0.0;
            }
        }
    }
    let matrix_no_cross_talk = by(&|uv| invert(&no_cross, *uv, min_placed));

    Comparison {
        calibration,
        loads: loads.to_vec(),
        readings_uv,
        matrix,
        thesis,
        thesis_normal_uv_per_n: normal_tf,
        thesis_shear_uv_per_n: shear_tf,
        noise_floor,
        matrix_first_order,
        matrix_no_cross_talk,
    }
}
