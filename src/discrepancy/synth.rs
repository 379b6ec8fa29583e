//! Blind-test datasets: writes positioner and force datasets in which
//! chosen effects are hidden with known magnitudes, for the tests and the
//! bench. The truth stays with the caller; the workflow sees only files.

use std::path::Path;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

use super::positioner::{creep_feature, hysteresis_feature};
use crate::force::G;

/// What a positioner dataset hides.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionerTruth {
    /// Gain of the left side, µm/V.
    pub gain_um_per_v: f64,
    /// Right minus left gain, µm/V (`side_asymmetry`).
    pub right_minus_left_um_per_v: f64,
    /// Hysteretic share of the stroke, µm (`hysteresis`).
    pub preisach_um: f64,
    /// Creep, µm per V per decade (`creep`).
    pub creep_um_per_v_decade: f64,
    /// Height noise, µm rms.
    pub noise_um: f64,
    /// Whether the runs hold the voltage (4 s) at every reversal.
    pub holds: bool,
}

/// The voltages and times of one run: reversals drawn from `rng`, 0.05 V
/// steps every 0.05 s, optional 4 s holds sampled every 0.1 s at each
/// reversal, back to 0 V at the end.
fn run_path(rng: &mut StdRng, holds: bool) -> (Vec<f64>, Vec<f64>) {
    let mut targets = vec![10.0];
    for k in 0..5 {
        let x: f64 = rng.random_range(0.5..4.5);
        targets.push(if k % 2 == 0 { x } else { 10.0 - x });
    }
    targets.push(0.0);
    let (mut t, mut v) = (0.0, 0.0);
    let (mut ts, mut vs) = (vec![0.0], vec![0.0]);
    for &target in &targets {
        let target = (f64::round(target * 20.0)) / 20.0;
        while (v - target).abs() > 1e-9 {
            v += if target > v { 0.05 } else { -0.05 };
            v = (v * 20.0).round() / 20.0;
            t += 0.05;
            ts.push(t);
            vs.push(v);
        }
        if holds {
            for _ in 0..40 {
                t += 0.1;
                ts.push(t);
                vs.push(v);
            }
        }
    }
    (ts, vs)
}

/// Writes a positioner dataset of `runs` runs into `dir`.
///
/// # Errors
/// I/O errors.
pub fn positioner(
    dir: &Path,
    truth: &PositionerTruth,
    runs: usize,
    seed: u64,
) -> std::io::Result<()> {
    let mut rng = StdRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, truth.noise_um.max(0.0)).expect("finite noise");
    let mut entries = Vec::new();
    for r in 0..runs {
        let (t, v) = run_path(&mut rng, truth.holds);
        let h = hysteresis_feature(&v);
        let c = creep_feature(&t, &v);
        let name = format!("sweep{}.csv", r + 1);
        let mut s = String::from("t_s,left_v,right_v,left_um,right_um\n");
        for i in 0..t.len() {
            let common = truth.preisach_um * h[i] + truth.creep_um_per_v_decade * c[i];
            let left = truth.gain_um_per_v * v[i] + common + noise.sample(&mut rng);
            let right = (truth.gain_um_per_v + truth.right_minus_left_um_per_v) * v[i]
                + common
                + noise.sample(&mut rng);
            s.push_str(&format!(
                "{:.3},{:.3},{:.3},{left:.5},{right:.5}\n",
                t[i], v[i], v[i]
            ));
        }
        std::fs::write(dir.join(&name), s)?;
        entries.push(serde_json::json!({
            "file": name,
            "protocol": if truth.holds {
                "random reversals, 0.05 V steps, 4 s holds at each reversal"
            } else {
                "random reversals, 0.05 V steps, no holds"
            },
        }));
    }
    let d = serde_json::json!({"kind": "positioner", "runs": entries});
    std::fs::write(dir.join("dataset.json"), serde_json::to_string_pretty(&d)?)
}

/// What a force dataset hides.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceTruth {
    /// Combined normal sensitivity, µV/N.
    pub normal_uv_per_n: f64,
    /// Combined shear sensitivity, µV/N.
    pub shear_uv_per_n: f64,
    /// Zero drift of the normal and shear signals, µV/s (`zero_drift`).
    pub drift_uv_per_s: [f64; 2],
    /// Normal signal per N of shear, shear signal per N of normal, µV/N
    /// (`crosstalk`).
    pub crosstalk_uv_per_n: [f64; 2],
    /// Normal p, p², shear p, p² sensitivity terms, µV/N (`load_position`).
    pub position_uv_per_n: [f64; 4],
    /// Creep under load: normal signal per N of normal load, shear signal
    /// per N of shear load, per second the load has been on, µV/(N·s)
    /// (`load_creep`).
    pub creep_uv_per_n_s: [f64; 2],
    /// The sessions' protocol.
    pub protocol: ForceProtocol,
    /// How the sessions' clocks and zeros relate.
    pub sessions: Sessions,
    /// Sessions in the dataset (the last third held out).
    pub runs: usize,
    /// Noise of one combined reading, µV rms.
    pub noise_uv: f64,
}

/// How a force dataset's sessions share a clock and a zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sessions {
    /// Each session its own clock from 0, zeroed at its first reading:
    /// the record the calibration sequence writes.
    Separate,
    /// One long logging run split into files: the time stamps continue
    /// from session to session (10 min between them) and the bridges are
    /// never zeroed again, so an unloaded reading holds the drift since
    /// the first session's first reading.
    OneLog,
    /// The time stamps continue as in [`Sessions::OneLog`], but each
    /// session is zeroed at its first reading.
    ContinuingZeroed,
}

/// How a force dataset's sessions were measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ForceProtocol {
    /// At p = −1, 0, +1 the normal weights 1–50 g and the shear weights
    /// 50–150 g, each read once after an unloaded reading.
    Steps,
    /// The same weights, each read 4 times 20 s apart while it stays on,
    /// after an unloaded reading.
    Holds,
    /// A creep test without zero checks: one unloaded reading, then 50 g
    /// normal at p = 0 read 12 times 20 s apart. Zero drift and load creep
    /// look alike in it.
    CreepTest,
}

/// Writes a force dataset of `runs` sessions into `dir` by `truth.protocol`
/// (one reading every 20 s).
///
/// # Errors
/// I/O errors.
pub fn force(dir: &Path, truth: &ForceTruth, runs: usize, seed: u64) -> std::io::Result<()> {
    let mut rng = StdRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, truth.noise_uv.max(0.0) / 2f64.sqrt()).expect("finite noise");
    let mut entries = Vec::new();
    // Where the next session's clock starts, on a clock that continues.
    let mut clock = 0.0;
    for r in 0..runs {
        let name = format!("cal{}.csv", r + 1);
        let mut s = String::from(
            "t_s,mass_g,axis,position,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv\n",
        );
        let (mut t, drift_from) = match truth.sessions {
            Sessions::Separate => (0.0, 0.0),
            Sessions::OneLog => (clock, 0.0),
            Sessions::ContinuingZeroed => (clock, clock),
        };
        let mut zero = [0.0; 2];
        // Positions in a session-dependent order, so runs differ.
        let mut positions = [-1.0, 0.0, 1.0];
        if r % 2 == 1 {
            positions.reverse();
        }
        let mut row =
            |s: &mut String, t: f64, m: f64, axis: &str, p: f64, t_on: f64, rng: &mut StdRng| {
                let f = m * 1e-3 * G;
                let (fz, fx) = if axis == "normal" { (f, 0.0) } else { (0.0, f) };
                let creep = [
                    truth.creep_uv_per_n_s[0] * fz * t_on,
                    truth.creep_uv_per_n_s[1] * fx * t_on,
                ];
                let d = [
                    truth.drift_uv_per_s[0] * (t - drift_from),
                    truth.drift_uv_per_s[1] * (t - drift_from),
                ];
                let pos = truth.position_uv_per_n;
                let n = (truth.normal_uv_per_n + pos[0] * p + pos[1] * p * p) * fz
                    + truth.crosstalk_uv_per_n[0] * fx;
                let sh = (truth.shear_uv_per_n + pos[2] * p + pos[3] * p * p) * fx
                    + truth.crosstalk_uv_per_n[1] * fz;
                let out = if m == 0.0 {
                    zero = d;
                    [d[0], d[1]]
                } else {
                    [
                        n + creep[0] + d[0] - zero[0],
                        sh + creep[1] + d[1] - zero[1],
                    ]
                };
                let split = |y: f64, rng: &mut StdRng| {
                    let l = 0.5 * (1.0 - p) * y + noise.sample(rng);
                    (l, y - 0.5 * (1.0 - p) * y + noise.sample(rng))
                };
                let (nl, nr) = split(out[0], rng);
                let (sl, sr) = split(out[1], rng);
                s.push_str(&format!(
                    "{t:.1},{m},{axis},{p},{nl:.5},{nr:.5},{sl:.5},{sr:.5}\n"
                ));
            };
        match truth.protocol {
            ForceProtocol::Steps | ForceProtocol::Holds => {
                let reads = if truth.protocol == ForceProtocol::Holds {
                    4
                } else {
                    1
                };
                for &p in &positions {
                    for (axis, masses) in [
                        ("normal", &[1.0, 2.0, 5.0, 10.0, 20.0, 50.0][..]),
                        ("shear", &[50.0, 70.0, 100.0, 120.0, 150.0][..]),
                    ] {
                        for &m in masses {
                            row(&mut s, t, 0.0, axis, p, 0.0, &mut rng);
                            t += 20.0;
                            for k in 0..reads {
                                row(&mut s, t, m, axis, p, 20.0 * f64::from(k), &mut rng);
                                t += 20.0;
                            }
                        }
                    }
                }
            }
            ForceProtocol::CreepTest => {
                row(&mut s, t, 0.0, "normal", 0.0, 0.0, &mut rng);
                t += 20.0;
                for k in 0..12 {
                    row(
                        &mut s,
                        t,
                        50.0,
                        "normal",
                        0.0,
                        20.0 * f64::from(k),
                        &mut rng,
                    );
                    t += 20.0;
                }
            }
        }
        std::fs::write(dir.join(&name), s)?;
        clock = t + 3600.0;
        entries.push(serde_json::json!({
            "file": name,
            "protocol": match truth.protocol {
                ForceProtocol::Steps => "weights at p = -1, 0, +1, normal 1-50 g and shear 50-150 g, unloaded reading before each",
                ForceProtocol::Holds => "weights at p = -1, 0, +1, normal 1-50 g and shear 50-150 g, each held for 4 readings 20 s apart, unloaded reading before each",
                ForceProtocol::CreepTest => "creep test: one unloaded reading, then 50 g normal at p = 0 held for 12 readings 20 s apart",
            },
        }));
    }
    let d = serde_json::json!({"kind": "force", "runs": entries});
    std::fs::write(dir.join("dataset.json"), serde_json::to_string_pretty(&d)?)
}

/// An effect the blind tests hide.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hidden {
    /// Positioner `hysteresis`.
    Hysteresis,
    /// Positioner `creep`.
    Creep,
    /// Positioner `side_asymmetry`.
    SideAsymmetry,
    /// Force `zero_drift`.
    ZeroDrift,
    /// Force `crosstalk`.
    Crosstalk,
    /// Force `load_position`.
    LoadPosition,
    /// Force `load_creep`.
    LoadCreep,
}

impl Hidden {
    /// The effect's name in report.json.
    pub fn name(self) -> &'static str {
        match self {
            Hidden::Hysteresis => "hysteresis",
            Hidden::Creep => "creep",
            Hidden::SideAsymmetry => "side_asymmetry",
            Hidden::ZeroDrift => "zero_drift",
            Hidden::Crosstalk => "crosstalk",
            Hidden::LoadPosition => "load_position",
            Hidden::LoadCreep => "load_creep",
        }
    }

    /// Whether it is a positioner effect.
    pub fn is_positioner(self) -> bool {
        matches!(
            self,
            Hidden::Hysteresis | Hidden::Creep | Hidden::SideAsymmetry
        )
    }
}

/// A blind case: the truth of either kind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Truth {
    /// A positioner dataset.
    Positioner(PositionerTruth),
    /// A force dataset.
    Force(ForceTruth),
}

impl Truth {
    /// The plant with no effect hidden at `noise` (µm or µV).
    pub fn base(positioner: bool, noise: f64) -> Self {
        if positioner {
            Truth::Positioner(PositionerTruth {
                gain_um_per_v: 6.8,
                right_minus_left_um_per_v: 0.0,
                preisach_um: 0.0,
                creep_um_per_v_decade: 0.0,
                noise_um: noise,
                holds: true,
            })
        } else {
            Truth::Force(ForceTruth {
                normal_uv_per_n: -32.7,
                shear_uv_per_n: 20.9,
                drift_uv_per_s: [0.0; 2],
                crosstalk_uv_per_n: [0.0; 2],
                position_uv_per_n: [0.0; 4],
                creep_uv_per_n_s: [0.0; 2],
                protocol: ForceProtocol::Steps,
                sessions: Sessions::Separate,
                runs: 3,
                noise_uv: noise,
            })
        }
    }

    /// Adds `effect` at magnitude `x` (its own unit; for a force effect the
    /// scale of a fixed direction of its parameters).
    pub fn hide(&mut self, effect: Hidden, x: f64) {
        match (self, effect) {
            (Truth::Positioner(t), Hidden::Hysteresis) => t.preisach_um = x,
            (Truth::Positioner(t), Hidden::Creep) => t.creep_um_per_v_decade = x,
            (Truth::Positioner(t), Hidden::SideAsymmetry) => t.right_minus_left_um_per_v = x,
            (Truth::Force(t), Hidden::ZeroDrift) => t.drift_uv_per_s = [x, -0.6 * x],
            (Truth::Force(t), Hidden::Crosstalk) => t.crosstalk_uv_per_n = [0.6 * x, x],
            // The shape of the thesis's combined shear transfer function
            // (20.4, 19.5, 22.7 µV/N at p = −1, 0, +1) and a weaker one in
            // the normal signal.
            (Truth::Force(t), Hidden::LoadPosition) => {
                t.position_uv_per_n = [0.05 * x, 0.15 * x, 0.56 * x, x]
            }
            (Truth::Force(t), Hidden::LoadCreep) => t.creep_uv_per_n_s = [-x, 0.6 * x],
            _ => panic!("{} is not an effect of this kind", effect.name()),
        }
    }

    /// The true parameters of `effect`, in report.json's order.
    pub fn params(&self, effect: Hidden) -> Vec<f64> {
        match (self, effect) {
            (Truth::Positioner(t), Hidden::Hysteresis) => vec![t.preisach_um],
            (Truth::Positioner(t), Hidden::Creep) => vec![t.creep_um_per_v_decade],
            (Truth::Positioner(t), Hidden::SideAsymmetry) => vec![t.right_minus_left_um_per_v],
            (Truth::Force(t), Hidden::ZeroDrift) => t.drift_uv_per_s.to_vec(),
            (Truth::Force(t), Hidden::Crosstalk) => t.crosstalk_uv_per_n.to_vec(),
            (Truth::Force(t), Hidden::LoadPosition) => t.position_uv_per_n.to_vec(),
            (Truth::Force(t), Hidden::LoadCreep) => t.creep_uv_per_n_s.to_vec(),
            _ => Vec::new(),
        }
    }

    /// Writes the dataset (positioner: 3 runs, 2 training and 1 held out;
    /// force: `runs` sessions, the last third held out).
    ///
    /// # Errors
    /// I/O errors.
    pub fn write(&self, dir: &Path, seed: u64) -> std::io::Result<()> {
        match self {
            Truth::Positioner(t) => positioner(dir, t, 3, seed),
            Truth::Force(t) => force(dir, t, t.runs, seed),
        }
    }
}

/// The RMS residual that `effect` at unit magnitude leaves after the base
/// model is refitted to noise-free data: the effect's size as the base
/// model sees it. The workflow's detection limit is then about
/// `noise / unit_residual(effect)`, since an effect must be as large as
/// the noise to cut the held-out gap by 30 %.
///
/// # Panics
/// If the temporary dataset cannot be written or analysed.
pub fn unit_residual(effect: Hidden, holds: bool) -> f64 {
    let dir = std::env::temp_dir().join(format!(
        "recoater-unit-{}-{}-{holds}",
        effect.name(),
        std::process::id()
    ));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let mut t = Truth::base(effect.is_positioner(), 0.0);
    match &mut t {
        Truth::Positioner(p) => p.holds = holds,
        // Load creep shows only while a load stays on.
        Truth::Force(f) if effect == Hidden::LoadCreep => f.protocol = ForceProtocol::Holds,
        Truth::Force(_) => {}
    }
    t.hide(effect, 1.0);
    t.write(&dir, 1).expect("dataset");
    let d = super::load_dataset(&dir).expect("dataset loads");
    let p = super::problem(&d).expect("problem");
    let rows: Vec<usize> = (0..p.y.len()).collect();
    let cols: Vec<&[f64]> = p.base.columns.iter().map(Vec::as_slice).collect();
    let f = super::lstsq(&cols, &p.y, &rows).expect("base fit");
    let _ = std::fs::remove_dir_all(&dir);
    (f.rss / rows.len() as f64).sqrt()
}
