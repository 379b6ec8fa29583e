//! The powder kind: measured angles of repose and spread layers
//! (`observations.csv`) against the embedded DEM. The base model is the DEM
//! with no cohesion and no rolling resistance; the candidates are
//! `cohesion` (surface energy γ/γ0) and `rolling_resistance` (μ_r).
//!
//! The DEM is not linear in either parameter, so each candidate is first
//! fitted on its own by a profile over its parameter: the DEM is run at a
//! grid of values for every measured condition (cached, several seeds), the
//! predictions are interpolated in the logarithm of the parameter, and the
//! value with the least weighted residual is kept, with the interval where
//! χ² rises by 1 as its uncertainty. The candidate then enters the generic
//! loop of [`super::analyse`] as one column — the DEM's response to it at
//! that value — with a linear scale whose fit near 1 confirms it; the
//! report gives the physical parameter. Residuals are in units of each
//! observation's noise (measurement noise from replicates, or the defaults
//! below, and the DEM's own seed-to-seed spread), so the noise gate is a χ²
//! test.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use dem::{RecoatParams, ReposeParams, SizeSpec, run_recoat, run_repose};
use serde::{Deserialize, Serialize};

use super::{Conditional, Confusion, Effect, Kind, ParamSpec, Problem, Run};
use crate::positioner::files::{FileError, err, next_record, open_csv};

/// The header of `observations.csv`, in order.
pub const HEADER: [&str; 9] = [
    "type",
    "powder",
    "layer_um",
    "velocity_mm_s",
    "angle_deg",
    "packing_fraction",
    "roughness_um",
    "fx_n_per_m",
    "fz_n_per_m",
];

/// Measurement noise assumed where a condition has no replicates: the
/// thesis's angle-of-repose spread over 16 runs (1.6–2.2°), and comparable
/// figures for the layer measures.
const DEFAULT_NOISE: [f64; 5] = [2.0, 0.02, 2.0, 0.002, 0.002];

/// Surface energies over γ0 the DEM is run at for `cohesion`.
pub const GAMMA_GRID: [f64; 5] = [0.25, 0.5, 1.0, 2.0, 4.0];
/// Rolling resistance coefficients the DEM is run at for
/// `rolling_resistance`.
pub const ROLLING_GRID: [f64; 5] = [0.025, 0.05, 0.1, 0.2, 0.4];
/// Surface energies of the joint grid: the DEM run at both effects
/// together, for data in which both are missing (the two responses do not
/// add: either alone already steepens the heap).
pub const JOINT_GAMMA: [f64; 3] = [0.5, 1.0, 2.0];
/// Rolling resistances of the joint grid.
pub const JOINT_ROLLING: [f64; 3] = [0.05, 0.1, 0.2];

/// Version of the measures kept in the cache of DEM results, beyond the
/// DEM's own [`sim_hal::powder_dem::MODEL_VERSION`]: 2 measured a heap
/// whose peak stays at a platform edge on its one flank, 3 takes the
/// fixed-base angle of the heap (tan α = 2 H / D).
const MEASURES_VERSION: u32 = 3;

/// Size of the DEM runs behind a powder dataset (`"dem"` in dataset.json).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DemBudget {
    /// Scale of the repose column height and of the spread window's length
    /// relative to the `recoater dem` defaults (1: the defaults).
    pub scale: f64,
    /// Seeds per parameter value and condition.
    pub seeds: u64,
}

impl Default for DemBudget {
    fn default() -> Self {
        Self {
            scale: 1.0,
            seeds: 2,
        }
    }
}

/// What one row measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Metric {
    Angle,
    Packing,
    Roughness,
    Fx,
    Fz,
}

impl Metric {
    const ALL: [Metric; 5] = [
        Metric::Angle,
        Metric::Packing,
        Metric::Roughness,
        Metric::Fx,
        Metric::Fz,
    ];
    fn index(self) -> usize {
        self as usize
    }
    fn column(self) -> &'static str {
        HEADER[4 + self.index()]
    }
    fn axis_label(self) -> &'static str {
        match self {
            Metric::Angle => "angle of repose, °",
            Metric::Packing => "packing fraction",
            Metric::Roughness => "roughness, µm",
            Metric::Fx => "shear force, N/m",
            Metric::Fz => "normal force, N/m",
        }
    }
}

/// A measured condition: a repose test of a powder, or a spread layer of a
/// powder at a layer thickness and velocity.
#[derive(Debug, Clone, PartialEq)]
struct Condition {
    repose: bool,
    powder: String,
    layer_um: f64,
    velocity_mm_s: f64,
}

impl Condition {
    fn label(&self) -> String {
        if self.repose {
            format!("repose, {} µm powder", self.powder)
        } else {
            format!(
                "recoat, {} µm powder, {} µm layer at {} mm/s",
                self.powder, self.layer_um, self.velocity_mm_s
            )
        }
    }
}

/// One measured value.
struct Obs {
    cond: usize,
    metric: Metric,
    value: f64,
}

fn read(file: &Path) -> Result<(Vec<Condition>, Vec<Obs>), FileError> {
    let (mut rdr, h) = open_csv(file)?;
    if h != HEADER {
        return Err(err(
            file,
            1,
            "-",
            format!("header must be `{}`", HEADER.join(",")),
        ));
    }
    let mut conds: Vec<Condition> = Vec::new();
    let mut obs = Vec::new();
    for rec in rdr.records() {
        let (line, rec) = next_record(file, rec)?;
        let cell = |k: usize| rec.get(k).unwrap_or("").trim();
        let num = |k: usize| -> Result<Option<f64>, FileError> {
            let s = cell(k);
            if s.is_empty() {
                return Ok(None);
            }
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(Some(v)),
                _ => Err(err(file, line, HEADER[k], format!("{s:?} is not a number"))),
            }
        };
        let repose = match cell(0) {
            "repose" => true,
            "recoat" => false,
            other => {
                return Err(err(
                    file,
                    line,
                    "type",
                    format!("{other:?}: must be `repose` or `recoat`"),
                ));
            }
        };
        let powder = cell(1).to_string();
        if let Err(e) = SizeSpec::parse_sieve(&powder) {
            return Err(err(file, line, "powder", e));
        }
        let (layer, velocity) = (num(2)?, num(3)?);
        let cond = if repose {
            Condition {
                repose,
                powder,
                layer_um: 0.0,
                velocity_mm_s: 0.0,
            }
        } else {
            let Some(layer) = layer.filter(|v| *v > 0.0) else {
                return Err(err(file, line, "layer_um", "a recoat needs a layer > 0"));
            };
            let Some(velocity) = velocity.filter(|v| *v > 0.0) else {
                return Err(err(
                    file,
                    line,
                    "velocity_mm_s",
                    "a recoat needs a velocity > 0",
                ));
            };
            Condition {
                repose,
                powder,
                layer_um: layer,
                velocity_mm_s: velocity,
            }
        };
        let ci = match conds.iter().position(|c| *c == cond) {
            Some(i) => i,
            None => {
                conds.push(cond);
                conds.len() - 1
            }
        };
        let mut any = false;
        for m in Metric::ALL {
            let Some(v) = num(4 + m.index())? else {
                continue;
            };
            if repose != (m == Metric::Angle) {
                return Err(err(
                    file,
                    line,
                    m.column(),
                    if repose {
                        "a repose row measures only angle_deg"
                    } else {
                        "a recoat row has no angle_deg"
                    },
                ));
            }
            any = true;
            obs.push(Obs {
                cond: ci,
                metric: m,
                value: v,
            });
        }
        if !any {
            return Err(err(
                file,
                line,
                if repose {
                    "angle_deg"
                } else {
                    "packing_fraction"
                },
                "the row measures nothing",
            ));
        }
    }
    if conds.len() < 2 {
        return Err(err(
            file,
            1,
            "-",
            format!(
                "{} measured condition(s): need at least 2, since whole conditions are held out to judge the fit",
                conds.len()
            ),
        ));
    }
    Ok((conds, obs))
}

/// The DEM's measures of one condition at (γ/γ0, μ_r) with one seed:
/// angle, packing, roughness, Fx, Fz (NaN where not applicable).
fn simulate(c: &Condition, gamma: f64, mur: f64, seed: u64, budget: &DemBudget) -> [f64; 5] {
    let powder = SizeSpec::parse_sieve(&c.powder).expect("checked");
    let scale = powder.fit().d_max_um / SizeSpec::MEDIUM.fit().d_max_um;
    let mut out = [f64::NAN; 5];
    if c.repose {
        let d = ReposeParams::default();
        let mut p = ReposeParams {
            powder,
            platform_um: d.platform_um * scale,
            width_um: d.width_um * scale,
            column_width_um: d.column_width_um * scale,
            column_height_um: d.column_height_um * scale * budget.scale,
            seed,
            ..d
        };
        set_contact(&mut p.contact, gamma, mur);
        p.numerics.threads = 1;
        if let Ok(r) = run_repose(&p, |_| {}) {
            out[0] = r.base_angle_deg;
        }
    } else {
        let mut p = RecoatParams {
            powder,
            layer_um: c.layer_um,
            velocity_mm_s: c.velocity_mm_s,
            width_um: 4.0 * powder.fit().d_max_um,
            window_mm: 0.3 * budget.scale,
            seed,
            ..RecoatParams::default()
        };
        set_contact(&mut p.contact, gamma, mur);
        p.numerics.threads = 1;
        if let Ok(r) = run_recoat(&p, |_| {}) {
            let m = r.metrics;
            out[1] = m.packing_fraction_mean;
            out[2] = m.roughness_um;
            out[3] = m.fx_mean_n_per_m;
            out[4] = m.fz_mean_n_per_m;
        }
    }
    out
}

fn set_contact(c: &mut dem::ContactParams, gamma: f64, mur: f64) {
    c.surface_energy_ratio = gamma;
    c.wall_surface_energy_ratio = gamma;
    c.rolling_friction = mur;
    c.wall_rolling_friction = mur;
}

/// DEM results by key, in memory and (with `RECOATER_DEM_CACHE`) on disk.
struct Cache {
    dir: Option<PathBuf>,
    mem: Mutex<BTreeMap<String, [f64; 5]>>,
}

impl Cache {
    fn new(dir: Option<PathBuf>) -> Self {
        Self {
            dir,
            mem: Mutex::new(BTreeMap::new()),
        }
    }

    fn key(c: &Condition, gamma: f64, mur: f64, seed: u64, b: &DemBudget) -> String {
        format!(
            "powder-v{}.{MEASURES_VERSION}-{}-{}-{}-{}-g{gamma}-r{mur}-s{seed}-x{}",
            sim_hal::powder_dem::MODEL_VERSION,
            if c.repose { "repose" } else { "recoat" },
            c.powder,
            c.layer_um,
            c.velocity_mm_s,
            b.scale
        )
    }

    fn get(&self, key: &str) -> Option<[f64; 5]> {
        if let Some(v) = self.mem.lock().expect("cache lock").get(key) {
            return Some(*v);
        }
        let dir = self.dir.as_ref()?;
        let text = std::fs::read_to_string(dir.join(format!("{key}.json"))).ok()?;
        let v: Vec<Option<f64>> = serde_json::from_str(&text).ok()?;
        let mut out = [f64::NAN; 5];
        for (o, x) in out.iter_mut().zip(v) {
            *o = x.unwrap_or(f64::NAN);
        }
        // Read from disk once; later lookups stay in memory.
        self.mem.lock().expect("cache lock").insert(key.into(), out);
        Some(out)
    }

    fn put(&self, key: &str, v: [f64; 5]) {
        self.mem.lock().expect("cache lock").insert(key.into(), v);
        if let Some(dir) = &self.dir {
            let vals: Vec<Option<f64>> = v.iter().map(|x| x.is_finite().then_some(*x)).collect();
            let _ = std::fs::create_dir_all(dir);
            let tmp = dir.join(format!("{key}.json.tmp{}", std::process::id()));
            if std::fs::write(&tmp, serde_json::to_string(&vals).unwrap_or_default()).is_ok() {
                let _ = std::fs::rename(&tmp, dir.join(format!("{key}.json")));
            }
        }
    }
}

/// Runs every (condition, γ, μ_r, seed) job not cached, on all cores.
fn run_all(jobs: &[(usize, f64, f64, u64)], conds: &[Condition], b: &DemBudget, cache: &Cache) {
    let todo: Vec<&(usize, f64, f64, u64)> = jobs
        .iter()
        .filter(|(c, g, r, s)| cache.get(&Cache::key(&conds[*c], *g, *r, *s, b)).is_none())
        .collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    std::thread::scope(|s| {
        for _ in 0..threads.min(todo.len()) {
            s.spawn(|| {
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&&(c, g, r, seed)) = todo.get(k) else {
                        break;
                    };
                    let v = simulate(&conds[c], g, r, seed, b);
                    cache.put(&Cache::key(&conds[c], g, r, seed, b), v);
                }
            });
        }
    });
}

/// The observations of each condition and metric (its replicates), in
/// the order of the file.
struct ReplicateGroups(Vec<Vec<usize>>);

impl ReplicateGroups {
    fn new(conds: usize, obs: &[Obs]) -> Self {
        let mut g = vec![Vec::new(); conds * Metric::ALL.len()];
        for (i, o) in obs.iter().enumerate() {
            g[o.cond * Metric::ALL.len() + o.metric.index()].push(i);
        }
        Self(g)
    }
    fn conds(&self) -> usize {
        self.0.len() / Metric::ALL.len()
    }
    fn of(&self, cond: usize, m: Metric) -> &[usize] {
        &self.0[cond * Metric::ALL.len() + m.index()]
    }
}

/// Measurement noise per metric, from the replicates.
struct ReplicateNoise {
    /// Pooled over every replicated condition; `None` without replicates.
    pooled: [Option<f64>; 5],
    /// A condition's own, where the conditions' scatters differ.
    own: Vec<[Option<f64>; 5]>,
}

impl ReplicateNoise {
    fn of(&self, cond: usize, m: Metric) -> f64 {
        let i = m.index();
        self.own[cond][i]
            .or(self.pooled[i])
            .unwrap_or(DEFAULT_NOISE[i])
    }
}

/// Replicates are separate tests (a new heap, a new layer), so their
/// scatter holds the realisation's spread as well as the instrument's, and
/// that spread differs between conditions: a cohesive fine powder's heaps
/// scatter far more than a free-flowing coarse one's. The scatter is
/// pooled over the conditions of a metric unless Bartlett's test says the
/// conditions' variances differ (p < 5 %); then each condition with at
/// least 4 replicates has its own. An own variance s² from n replicates
/// (ν = n − 1) is scaled by ν(ν − 1)/((ν − 2)(ν + 1)): the n residuals of
/// the condition then add up to n in units of it on average (their scatter
/// about the condition's mean contributes exactly ν, the mean's offset a
/// t²_ν of mean ν/(ν − 2)), as they do with a known noise.
fn replicate_noise(reps: &ReplicateGroups, obs: &[Obs]) -> ReplicateNoise {
    let conds = reps.conds();
    let mut out = ReplicateNoise {
        pooled: [None; 5],
        own: vec![[None; 5]; conds],
    };
    for m in Metric::ALL {
        // (condition, ν, s²) of every replicated condition.
        let groups: Vec<(usize, f64, f64)> = (0..conds)
            .filter_map(|c| {
                let v: Vec<f64> = reps.of(c, m).iter().map(|&i| obs[i].value).collect();
                (v.len() > 1).then(|| {
                    let mu = v.iter().sum::<f64>() / v.len() as f64;
                    let nu = (v.len() - 1) as f64;
                    let ss: f64 = v.iter().map(|x| (x - mu).powi(2)).sum();
                    (c, nu, (ss / nu).max(1e-18))
                })
            })
            .collect();
        let dof: f64 = groups.iter().map(|g| g.1).sum();
        if dof < 2.0 {
            continue;
        }
        let pooled = groups.iter().map(|g| g.1 * g.2).sum::<f64>() / dof;
        out.pooled[m.index()] = Some(pooled.sqrt().max(1e-9));
        let k = groups.len() as f64;
        if groups.len() < 2 {
            continue;
        }
        let t = (dof * pooled.ln() - groups.iter().map(|g| g.1 * g.2.ln()).sum::<f64>())
            / (1.0
                + (groups.iter().map(|g| 1.0 / g.1).sum::<f64>() - 1.0 / dof) / (3.0 * (k - 1.0)));
        if t > super::chi2_quantile(k - 1.0, 1.645) {
            for &(c, nu, var) in &groups {
                if nu >= 3.0 {
                    let scale = nu * (nu - 1.0) / ((nu - 2.0) * (nu + 1.0));
                    out.own[c][m.index()] = Some((var * scale).sqrt().max(1e-9));
                }
            }
        }
    }
    out
}

/// Linear interpolation of `ys` over `xs` (ascending) at `x`, in ln x for
/// positive abscissae (the grids are geometric).
fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let t = |v: f64| v.max(1e-9).ln();
    let k = xs.partition_point(|&v| v < x).clamp(1, xs.len() - 1);
    let (x0, x1) = (t(xs[k - 1]), t(xs[k]));
    let w = ((t(x) - x0) / (x1 - x0)).clamp(0.0, 1.0);
    ys[k - 1] + w * (ys[k] - ys[k - 1])
}

/// A candidate fitted alone by its profile.
#[derive(Debug, Clone, Copy)]
pub struct Profile {
    /// Best value of the parameter.
    pub value: f64,
    /// Half the width of its Δχ² = 1 interval.
    pub stderr: f64,
    /// Whether the best value is at an end of the grid: the data want a
    /// value the DEM was not run at, so the fit is not trusted.
    pub at_edge: bool,
}

/// Fits `y ≈ response(x)` (weighted rows in `rows`) over the grid `xs`
/// (with 0 in front: the base) on a fine geometric grid between the grid's
/// ends.
fn profile(xs: &[f64], resp: &[Vec<f64>], y: &[f64], rows: &[usize]) -> Profile {
    let chi2 = |x: f64| -> f64 {
        rows.iter()
            .map(|&i| {
                let r = y[i] - interp(xs, &resp[i], x);
                r * r
            })
            .sum()
    };
    let (lo, hi) = (xs[1], xs[xs.len() - 1]);
    let n = 400;
    let grid: Vec<f64> = (0..=n)
        .map(|k| lo * (hi / lo).powf(k as f64 / n as f64))
        .collect();
    // A grid value where the DEM gave no measure is never the best.
    let vals: Vec<f64> = grid
        .iter()
        .map(|&x| chi2(x))
        .map(|v| if v.is_nan() { f64::INFINITY } else { v })
        .collect();
    let (kbest, &best) = vals
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .expect("grid");
    let inside: Vec<f64> = grid
        .iter()
        .zip(&vals)
        .filter(|(_, v)| **v <= best + 1.0)
        .map(|(x, _)| *x)
        .collect();
    let (a, b) = (inside[0], inside[inside.len() - 1]);
    // Widened by the residual scale when the best fit leaves more than the
    // noise (reduced χ² above 1).
    let dof = rows.len().saturating_sub(1).max(1) as f64;
    let widen = (best / dof).max(1.0).sqrt();
    Profile {
        value: grid[kbest],
        stderr: (0.5 * (b - a) * widen).max(1e-6 * grid[kbest]),
        at_edge: kbest == 0 || kbest == n,
    }
}

/// Bilinear interpolation of a joint-grid table (γ major, μ_r minor) in
/// (ln γ, ln μ_r), clamped to the grid.
fn interp2(table: &[f64], gamma: f64, rolling: f64) -> f64 {
    let locate = |xs: &[f64], x: f64| {
        let k = xs.partition_point(|&v| v < x).clamp(1, xs.len() - 1);
        let w = ((x.ln() - xs[k - 1].ln()) / (xs[k].ln() - xs[k - 1].ln())).clamp(0.0, 1.0);
        (k, w)
    };
    let (a, wa) = locate(&JOINT_GAMMA, gamma);
    let (b, wb) = locate(&JOINT_ROLLING, rolling);
    let at = |i: usize, j: usize| table[i * JOINT_ROLLING.len() + j];
    (1.0 - wa) * ((1.0 - wb) * at(a - 1, b - 1) + wb * at(a - 1, b))
        + wa * ((1.0 - wb) * at(a, b - 1) + wb * at(a, b))
}

/// Both candidates fitted together over the joint grid.
#[derive(Debug, Clone, Copy)]
struct JointProfile {
    gamma: f64,
    rolling: f64,
    /// Half widths of the Δχ² = 1 region along each axis.
    stderr: (f64, f64),
    at_edge: bool,
}

/// Fits `y ≈ joint response(γ, μ_r)` on `rows` over a fine geometric grid
/// inside the joint grid's box, as [`profile`] does for one parameter.
fn joint_profile(resp: &[Vec<f64>], y: &[f64], rows: &[usize]) -> JointProfile {
    let n = 60;
    let axis = |xs: &[f64]| -> Vec<f64> {
        let (lo, hi) = (xs[0], xs[xs.len() - 1]);
        (0..=n)
            .map(|k| lo * (hi / lo).powf(k as f64 / n as f64))
            .collect()
    };
    let (gs, rs) = (axis(&JOINT_GAMMA), axis(&JOINT_ROLLING));
    let mut cells = Vec::with_capacity(gs.len() * rs.len());
    for (a, &g) in gs.iter().enumerate() {
        for (b, &r) in rs.iter().enumerate() {
            let chi2: f64 = rows
                .iter()
                .map(|&i| (y[i] - interp2(&resp[i], g, r)).powi(2))
                .sum();
            cells.push((a, b, if chi2.is_nan() { f64::INFINITY } else { chi2 }));
        }
    }
    let &(ab, bb, best) = cells
        .iter()
        .min_by(|x, y| x.2.total_cmp(&y.2))
        .expect("grid");
    let inside = cells.iter().filter(|c| c.2 <= best + 1.0);
    let (mut a0, mut a1, mut b0, mut b1) = (ab, ab, bb, bb);
    for c in inside {
        a0 = a0.min(c.0);
        a1 = a1.max(c.0);
        b0 = b0.min(c.1);
        b1 = b1.max(c.1);
    }
    let dof = rows.len().saturating_sub(2).max(1) as f64;
    let widen = (best / dof).max(1.0).sqrt();
    JointProfile {
        gamma: gs[ab],
        rolling: rs[bb],
        stderr: (
            (0.5 * (gs[a1] - gs[a0]) * widen).max(1e-6 * gs[ab]),
            (0.5 * (rs[b1] - rs[b0]) * widen).max(1e-6 * rs[bb]),
        ),
        at_edge: ab == 0 || ab == n || bb == 0 || bb == n,
    }
}

/// Builds the powder problem: runs (or reads from the cache) the DEM for
/// every condition at the base and on both candidates' grids, and fits each
/// candidate's profile on the training conditions.
///
/// # Errors
/// [`FileError`] for a malformed observations.csv.
pub fn problem(runs: &[Run], budget: &DemBudget) -> Result<Problem, FileError> {
    let file = &runs[0].path;
    let (conds, obs) = read(file)?;
    let cache = Cache::new(std::env::var_os("RECOATER_DEM_CACHE").map(PathBuf::from));
    let seeds: Vec<u64> = (1..=budget.seeds.max(1)).collect();
    let mut jobs = Vec::new();
    for c in 0..conds.len() {
        for &s in &seeds {
            jobs.push((c, 0.0, 0.0, s));
            for &g in &GAMMA_GRID {
                jobs.push((c, g, 0.0, s));
            }
            for &r in &ROLLING_GRID {
                jobs.push((c, 0.0, r, s));
            }
            for &g in &JOINT_GAMMA {
                for &r in &JOINT_ROLLING {
                    jobs.push((c, g, r, s));
                }
            }
        }
    }
    run_all(&jobs, &conds, budget, &cache);
    let groups = ReplicateGroups::new(conds.len(), &obs);
    let noise = replicate_noise(&groups, &obs);
    let replicated: [bool; 5] = std::array::from_fn(|m| noise.pooled[m].is_some());
    let mean = |c: usize, g: f64, r: f64, m: Metric| -> (f64, f64) {
        let v: Vec<f64> = seeds
            .iter()
            .map(|&s| {
                cache
                    .get(&Cache::key(&conds[c], g, r, s, budget))
                    .expect("run")[m.index()]
            })
            .collect();
        let n = v.len() as f64;
        let mu = v.iter().sum::<f64>() / n;
        let var = if v.len() > 1 {
            v.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        // The model is a mean of n realisations (variance var / n). A
        // measurement without replicates is one realisation whose spread
        // the default noise does not hold: var (1 + 1/n) then.
        let factor = if replicated[m.index()] {
            1.0 / n
        } else {
            1.0 + 1.0 / n
        };
        (mu, var * factor)
    };
    let gammas: Vec<f64> = std::iter::once(0.0).chain(GAMMA_GRID).collect();
    let rollings: Vec<f64> = std::iter::once(0.0).chain(ROLLING_GRID).collect();
    // Every observation's DEM predictions (mean, variance of measured −
    // mean) at the base, along both grids and on the joint grid.
    struct Raw {
        value: f64,
        base: (f64, f64),
        g: Vec<(f64, f64)>,
        r: Vec<(f64, f64)>,
        j: Vec<(f64, f64)>,
        noise: f64,
        /// Largest variance of the model's mean: the replicates' own
        /// variance over the seeds where the metric is replicated (a
        /// realisation's spread is part of what the replicates scatter by,
        /// so the model's mean of n realisations cannot vary by more than
        /// that over n, while a spread estimated from two seeds at each of
        /// several grid values, and the largest of them taken, easily
        /// does); unbounded otherwise.
        cap: f64,
        /// Replicates of the condition and metric (1 without replicates).
        reps: f64,
    }
    let n_seeds = seeds.len() as f64;
    let raw: Vec<Raw> = obs
        .iter()
        .map(|o| Raw {
            value: o.value,
            base: mean(o.cond, 0.0, 0.0, o.metric),
            g: gammas
                .iter()
                .map(|&g| mean(o.cond, g, 0.0, o.metric))
                .collect(),
            r: rollings
                .iter()
                .map(|&r| mean(o.cond, 0.0, r, o.metric))
                .collect(),
            j: JOINT_GAMMA
                .iter()
                .flat_map(|&g| JOINT_ROLLING.iter().map(move |&r| (g, r)))
                .map(|(g, r)| mean(o.cond, g, r, o.metric))
                .collect(),
            noise: noise.of(o.cond, o.metric),
            cap: if replicated[o.metric.index()] {
                noise.of(o.cond, o.metric).powi(2) / n_seeds
            } else {
                f64::INFINITY
            },
            reps: if replicated[o.metric.index()] {
                groups.of(o.cond, o.metric).len() as f64
            } else {
                1.0
            },
        })
        .collect();
    let run_of: Vec<usize> = obs.iter().map(|o| o.cond).collect();
    let region_of: Vec<String> = obs
        .iter()
        .map(|o| format!("{}: {}", conds[o.cond].label(), o.metric.column()))
        .collect();
    let plot_x: Vec<f64> = obs.iter().map(|o| o.cond as f64 + 1.0).collect();
    if raw.iter().any(|r| !(r.value - r.base.0).is_finite()) {
        return Err(err(
            file,
            0,
            "-",
            "the DEM gave no value for a measured condition (a run failed its parameter checks)",
        ));
    }
    // Residuals and responses in units of each observation's noise `s`.
    let scaled = |sig: &[f64]| {
        let unit = |i: usize, t: &[(f64, f64)]| -> Vec<f64> {
            t.iter().map(|m| (m.0 - raw[i].base.0) / sig[i]).collect()
        };
        let y: Vec<f64> = (0..raw.len())
            .map(|i| (raw[i].value - raw[i].base.0) / sig[i])
            .collect();
        let g: Vec<Vec<f64>> = (0..raw.len()).map(|i| unit(i, &raw[i].g)).collect();
        let r: Vec<Vec<f64>> = (0..raw.len()).map(|i| unit(i, &raw[i].r)).collect();
        let j: Vec<Vec<f64>> = (0..raw.len()).map(|i| unit(i, &raw[i].j)).collect();
        (y, g, r, j)
    };
    let held = super::heldout_runs(conds.len());
    let train: Vec<usize> = (0..raw.len())
        .filter(|&i| !held.contains(&run_of[i]))
        .collect();
    // First pass: the measurement's noise and the DEM's realisation spread
    // at the base.
    let sigma0: Vec<f64> = raw
        .iter()
        .map(|r| (r.noise.powi(2) + r.base.1.min(r.cap)).sqrt())
        .collect();
    let (y, resp_g, resp_r, resp_j) = scaled(&sigma0);
    let (pc, pr, pj) = (
        profile(&gammas, &resp_g, &y, &train),
        profile(&rollings, &resp_r, &y, &train),
        joint_profile(&resp_j, &y, &train),
    );
    // Second pass: a cohesive or rolling heap scatters more from seed to
    // seed than a free-flowing one, so the spread is the largest of the
    // base's and of each candidate's at its fitted value; every model is
    // then judged against the same noise.
    let spread: Vec<f64> = raw
        .iter()
        .map(|r| {
            let var = |t: &[(f64, f64)]| t.iter().map(|m| m.1).collect::<Vec<f64>>();
            let spread = r
                .base
                .1
                .max(interp(&gammas, &var(&r.g), pc.value))
                .max(interp(&rollings, &var(&r.r), pr.value))
                .max(interp2(&var(&r.j), pj.gamma, pj.rolling));
            let spread = if spread.is_finite() { spread } else { r.base.1 };
            spread.min(r.cap)
        })
        .collect();
    let sigma: Vec<f64> = raw
        .iter()
        .zip(&spread)
        .map(|(r, v)| (r.noise.powi(2) + v).sqrt())
        .collect();
    let (y, resp_g, resp_r, resp_j) = scaled(&sigma);
    let pc = profile(&gammas, &resp_g, &y, &train);
    let pr = profile(&rollings, &resp_r, &y, &train);
    let pj = joint_profile(&resp_j, &y, &train);
    // The parameters' uncertainties: the model's error is one per
    // condition, shared by its replicates, so each replicate carries it n
    // times over (the condition's mean then has the variance s²/n + v);
    // the fits above count it once per replicate, which keeps their power
    // to tell the candidates apart but would make the intervals too narrow.
    let sigma_u: Vec<f64> = raw
        .iter()
        .zip(&spread)
        .map(|(r, v)| (r.noise.powi(2) + r.reps * v).sqrt())
        .collect();
    let (yu, resp_gu, resp_ru, resp_ju) = scaled(&sigma_u);
    let stderr_c = profile(&gammas, &resp_gu, &yu, &train).stderr;
    let stderr_r = profile(&rollings, &resp_ru, &yu, &train).stderr;
    let stderr_j = joint_profile(&resp_ju, &yu, &train).stderr;
    let col = |xs: &[f64], resp: &[Vec<f64>], x: f64| -> Vec<f64> {
        resp.iter().map(|r| interp(xs, r, x)).collect()
    };
    let train_powders: std::collections::BTreeSet<&str> = train
        .iter()
        .map(|&i| conds[run_of[i]].powder.as_str())
        .collect();
    // The response enters with a scale that must come out near 1; a
    // profile at an end of its grid has no trusted response, and its scale
    // range is empty, so the candidate is refused as unphysical.
    let scale = |name, pr: &Profile| ParamSpec {
        name,
        range: if pr.at_edge { (1.0, 0.0) } else { (0.3, 3.0) },
    };
    // A response with a gap (a DEM run without a measure) is refused the
    // same way, its gap set to 0 so that the fit stays finite.
    let refuse_gaps = |e: &mut Effect| {
        for c in &mut e.columns {
            if c.iter().any(|v| !v.is_finite()) {
                c.iter_mut()
                    .filter(|v| !v.is_finite())
                    .for_each(|v| *v = 0.0);
                for ps in &mut e.params {
                    ps.range = (1.0, 0.0);
                }
            }
        }
    };
    let cohesion_col = col(&gammas, &resp_g, pc.value);
    let rolling_col = col(&rollings, &resp_r, pr.value);
    let joint_col: Vec<f64> = resp_j
        .iter()
        .map(|t| interp2(t, pj.gamma, pj.rolling))
        .collect();
    let minus =
        |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(x, y)| x - y).collect() };
    let joint_scale = ParamSpec {
        name: "response_scale",
        range: if pj.at_edge { (1.0, 0.0) } else { (0.3, 3.0) },
    };
    let joint_physical = vec![
        ("cohesion", "surface_energy_ratio", pj.gamma, stderr_j.0),
        (
            "rolling_resistance",
            "rolling_friction",
            pj.rolling,
            stderr_j.1,
        ),
    ];
    let mut p = Problem {
        kind: Kind::Powder,
        metric: "rms_sigma",
        unit: "σ",
        runs: conds.iter().map(Condition::label).collect(),
        y,
        run_of,
        region_of,
        sequences: Vec::new(),
        base: Effect {
            name: "base",
            signature: "the DEM without cohesion or rolling resistance",
            params: Vec::new(),
            columns: Vec::new(),
        },
        candidates: vec![
            Effect {
                name: "cohesion",
                signature: "a gap that grows as the particles shrink (cohesion over weight ∝ 1/d²)",
                params: vec![scale("response_scale", &pc)],
                columns: vec![cohesion_col.clone()],
            },
            Effect {
                name: "rolling_resistance",
                signature: "a gap of about the same size for every particle size",
                params: vec![scale("response_scale", &pr)],
                columns: vec![rolling_col.clone()],
            },
        ],
        confusions: vec![Confusion {
            a: "cohesion",
            b: "rolling_resistance",
            discriminated: train_powders.len() >= 2,
            measurement: "angles of repose (or layers) of a second sieve range: cohesion's gap grows as the particles shrink, rolling resistance's does not",
        }],
        plot_x,
        plot_labels: (
            "measured condition",
            "measured − DEM base, in units of the noise",
        ),
        display: obs
            .iter()
            .all(|o| o.metric == obs[0].metric)
            .then(|| super::PlotUnits {
                offset: raw.iter().map(|r| r.base.0).collect(),
                scale: sigma.clone(),
                label: obs[0].metric.axis_label(),
            }),
        noise_sigma: Some(sigma),
        replicates: groups.0.into_iter().filter(|g| !g.is_empty()).collect(),
        physical_params: vec![
            ("cohesion", "surface_energy_ratio", pc.value, stderr_c),
            ("rolling_resistance", "rolling_friction", pr.value, stderr_r),
        ],
        // With one effect in the model, the other's column takes the
        // prediction to the DEM at both, fitted jointly.
        conditional: vec![
            Conditional {
                given: "cohesion",
                effect: Effect {
                    name: "rolling_resistance",
                    signature: "with cohesion: the rest of the gap, from the DEM at both",
                    params: vec![joint_scale.clone()],
                    columns: vec![minus(&joint_col, &cohesion_col)],
                },
                physical: joint_physical.clone(),
            },
            Conditional {
                given: "rolling_resistance",
                effect: Effect {
                    name: "cohesion",
                    signature: "with rolling resistance: the rest of the gap, from the DEM at both",
                    params: vec![joint_scale],
                    columns: vec![minus(&joint_col, &rolling_col)],
                },
                physical: joint_physical,
            },
        ],
    };
    p.candidates.iter_mut().for_each(refuse_gaps);
    p.conditional
        .iter_mut()
        .for_each(|c| refuse_gaps(&mut c.effect));
    Ok(p)
}

/// A powder dataset's hidden truth, for the blind tests.
#[derive(Debug, Clone, PartialEq)]
pub struct PowderTruth {
    /// Surface energy over γ0 (`cohesion`).
    pub gamma: f64,
    /// Rolling resistance (`rolling_resistance`).
    pub rolling: f64,
    /// Sieve ranges with a repose test each, in file order (the last is
    /// held out).
    pub powders: Vec<&'static str>,
    /// Replicates of each test.
    pub replicates: usize,
    /// Measurement noise of an angle, degrees.
    pub noise_deg: f64,
    /// Which DEM realisation of the truth plays the machine (its seeds are
    /// apart from the workflow's; the measurement noise has its own seed).
    pub realisation: u64,
    /// DEM size.
    pub budget: DemBudget,
}

/// Writes `dir/observations.csv` and `dir/dataset.json`: `replicates`
/// repose tests of each powder, each a heap of its own from the DEM at the
/// truth (realisation set `t.realisation`, seeds the workflow does not
/// use), with Gaussian measurement noise drawn from `seed`. DEM runs are kept in `cache` (a directory, as
/// `RECOATER_DEM_CACHE`) when given, so datasets that differ only in their
/// noise share them.
///
/// # Errors
/// I/O errors.
pub fn synthesize(
    dir: &Path,
    t: &PowderTruth,
    seed: u64,
    cache: Option<&Path>,
) -> std::io::Result<()> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, t.noise_deg.max(0.0)).expect("finite noise");
    let conds: Vec<Condition> = t
        .powders
        .iter()
        .map(|p| Condition {
            repose: true,
            powder: (*p).into(),
            layer_um: 0.0,
            velocity_mm_s: 0.0,
        })
        .collect();
    // The "machine": every repose test a new heap, one DEM run per powder
    // and replicate at the truth, with seeds of its own.
    let machine_seed =
        |k: usize, rep: usize| 1000 + 97 * t.realisation + k as u64 + 100_000 * rep as u64;
    let cache = Cache::new(cache.map(Path::to_path_buf));
    let jobs: Vec<(usize, f64, f64, u64)> = (0..conds.len())
        .flat_map(|k| (0..t.replicates).map(move |rep| (k, rep)))
        .map(|(k, rep)| (k, t.gamma, t.rolling, machine_seed(k, rep)))
        .collect();
    run_all(&jobs, &conds, &t.budget, &cache);
    let mut text = HEADER.join(",") + "\n";
    for (k, (c, powder)) in conds.iter().zip(&t.powders).enumerate() {
        for rep in 0..t.replicates {
            let angle = cache
                .get(&Cache::key(
                    c,
                    t.gamma,
                    t.rolling,
                    machine_seed(k, rep),
                    &t.budget,
                ))
                .expect("run")[0];
            let a = angle + noise.sample(&mut rng);
            text.push_str(&format!("repose,{powder},,,{a:.2},,,,\n"));
        }
    }
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("observations.csv"), text)?;
    let d = serde_json::json!({
        "kind": "powder",
        "runs": [{"file": "observations.csv", "protocol": format!("lifted-column angle of repose, {} runs per powder", t.replicates)}],
        "dem": {"scale": t.budget.scale, "seeds": t.budget.seeds},
    });
    std::fs::write(
        dir.join("dataset.json"),
        serde_json::to_string_pretty(&d).map_err(std::io::Error::other)?,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repose(powder: &str) -> Condition {
        Condition {
            repose: true,
            powder: powder.into(),
            layer_um: 0.0,
            velocity_mm_s: 0.0,
        }
    }

    /// Four replicates per condition around 20° with the given half spread
    /// (±a, ±a/3: sample variance 20 a²/27).
    fn angles(spreads: &[f64]) -> Vec<Obs> {
        spreads
            .iter()
            .enumerate()
            .flat_map(|(cond, &a)| {
                [a, a / 3.0, -a / 3.0, -a].map(|d| Obs {
                    cond,
                    metric: Metric::Angle,
                    value: 20.0 + d,
                })
            })
            .collect()
    }

    #[test]
    fn replicate_noise_is_pooled_unless_the_scatters_differ() {
        let conds = [repose("45-106"), repose("25-63"), repose("15-45")];
        let var = |a: f64| 20.0 * a * a / 27.0;
        // Equal scatters: one pooled value, no condition of its own.
        let noise = |spreads: &[f64]| {
            let obs = angles(spreads);
            replicate_noise(&ReplicateGroups::new(conds.len(), &obs), &obs)
        };
        let n = noise(&[1.0, 1.0, 1.0]);
        let pooled = n.pooled[Metric::Angle.index()].unwrap();
        assert!((pooled - var(1.0).sqrt()).abs() < 1e-12);
        assert!((n.of(2, Metric::Angle) - pooled).abs() < 1e-12);
        // One condition scattering 8× as much: Bartlett's test rejects
        // equal variances, and each condition has its own, times
        // ν(ν − 1)/((ν − 2)(ν + 1)) = 1.5 for 4 replicates.
        let n = noise(&[1.0, 1.0, 8.0]);
        assert!((n.of(0, Metric::Angle) - (1.5 * var(1.0)).sqrt()).abs() < 1e-12);
        assert!((n.of(2, Metric::Angle) - (1.5 * var(8.0)).sqrt()).abs() < 1e-12);
        // Without replicates: the default.
        assert_eq!(n.of(0, Metric::Packing), DEFAULT_NOISE[1]);
    }
}
