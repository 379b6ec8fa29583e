//! The DEM runs behind a powder dataset: their size, the parameter grids
//! they are run at, one run per (condition, γ/γ0, μ_r, seed), all of them
//! on every core, and the cache that keeps their measures between runs of
//! the workflow.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Mutex;

use dem::{RecoatParams, ReposeParams, SizeSpec, run_recoat, run_repose};
use serde::{Deserialize, Serialize};

use super::observations::{Condition, Metric};
use crate::discrepancy::Progress;

/// Surface energies over γ0 the DEM is run at for `cohesion`.
pub const GAMMA_GRID: [f64; 5] = [0.25, 0.5, 1.0, 2.0, 4.0];
/// Rolling resistance coefficients the DEM is run at for
/// `rolling_resistance`.
pub const ROLLING_GRID: [f64; 5] = [0.025, 0.05, 0.1, 0.2, 0.4];
/// Surface energies of the joint grid: the DEM run at both effects
/// together, for data in which both are missing (the two responses do not
/// add: either alone already steepens the heap). It reaches below the
/// cohesion grid's second node so that a mix at γ/γ0 0.5 is not fitted on
/// the grid's edge, where its interval would be cut off.
pub const JOINT_GAMMA: [f64; 4] = [0.25, 0.5, 1.0, 2.0];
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
    /// First of the joint grid's seeds (`joint_first_seed` ..
    /// `joint_first_seed + seeds − 1`; the other grids use 1 ..= `seeds`).
    /// The fit of both effects together rests on the joint grid alone (the
    /// base cancels from it), so another value gives that fit an
    /// independent set of DEM realisations.
    pub joint_first_seed: u64,
}

impl Default for DemBudget {
    fn default() -> Self {
        Self {
            scale: 1.0,
            seeds: 2,
            joint_first_seed: 1,
        }
    }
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
pub(super) struct Cache {
    dir: Option<PathBuf>,
    mem: Mutex<BTreeMap<String, [f64; 5]>>,
}

impl Cache {
    pub(super) fn new(dir: Option<PathBuf>) -> Self {
        Self {
            dir,
            mem: Mutex::new(BTreeMap::new()),
        }
    }

    pub(super) fn key(c: &Condition, gamma: f64, mur: f64, seed: u64, b: &DemBudget) -> String {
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

    pub(super) fn get(&self, key: &str) -> Option<[f64; 5]> {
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

    pub(super) fn put(&self, key: &str, v: [f64; 5]) {
        self.mem.lock().expect("cache lock").insert(key.into(), v);
        if let Some(dir) = &self.dir {
            let vals: Vec<Option<f64>> = v.iter().map(|x| x.is_finite().then_some(*x)).collect();
            let _ = std::fs::create_dir_all(dir);
            // A cache: a failed write only costs a recomputation later.
            let text = serde_json::to_string(&vals).unwrap_or_default();
            let _ = crate::fsutil::write_atomic(&dir.join(format!("{key}.json")), text.as_bytes());
        }
    }
}

/// Runs every (condition, γ, μ_r, seed) job not cached, on all cores,
/// telling `progress` after each.
pub(super) fn run_all(
    jobs: &[(usize, f64, f64, u64)],
    conds: &[Condition],
    b: &DemBudget,
    cache: &Cache,
    progress: &(dyn Fn(&Progress) + Sync),
) {
    let todo: Vec<&(usize, f64, f64, u64)> = jobs
        .iter()
        .filter(|(c, g, r, s)| cache.get(&Cache::key(&conds[*c], *g, *r, *s, b)).is_none())
        .collect();
    let cached = jobs.len() - todo.len();
    let start = std::time::Instant::now();
    let report = |done: usize, current: String| {
        let elapsed_s = start.elapsed().as_secs_f64();
        let ran = done - cached;
        let eta_s = (ran > 0).then(|| elapsed_s / ran as f64 * (jobs.len() - done) as f64);
        progress(&Progress {
            done,
            total: jobs.len(),
            cached,
            current,
            elapsed_s,
            eta_s,
        });
    };
    report(
        cached,
        format!("{} DEM runs to simulate, {cached} in the cache", todo.len()),
    );
    let next = std::sync::atomic::AtomicUsize::new(0);
    let finished = std::sync::atomic::AtomicUsize::new(cached);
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
                    let done = finished.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                    report(
                        done,
                        format!("{}, γ/γ0 {g}, μ_r {r}, seed {seed}", conds[c].label()),
                    );
                }
            });
        }
    });
}

/// The DEM at every condition — at the base, along both candidates' grids
/// with the seeds 1..=`budget.seeds`, and on the joint grid with as many
/// from `budget.joint_first_seed`.
pub(super) struct DemRuns<'c> {
    conds: &'c [Condition],
    budget: &'c DemBudget,
    seeds: Vec<u64>,
    joint_seeds: Vec<u64>,
    cache: Cache,
}

impl<'c> DemRuns<'c> {
    /// Runs every one not in the cache (`RECOATER_DEM_CACHE` when set).
    pub(super) fn new(
        conds: &'c [Condition],
        budget: &'c DemBudget,
        progress: &(dyn Fn(&Progress) + Sync),
    ) -> Self {
        let cache = Cache::new(std::env::var_os("RECOATER_DEM_CACHE").map(PathBuf::from));
        let n = budget.seeds.max(1);
        let seeds: Vec<u64> = (1..=n).collect();
        let first = budget.joint_first_seed.max(1);
        let joint_seeds: Vec<u64> = (first..first + n).collect();
        let mut jobs = Vec::new();
        for c in 0..conds.len() {
            for (&s, &sj) in seeds.iter().zip(&joint_seeds) {
                jobs.push((c, 0.0, 0.0, s));
                for &g in &GAMMA_GRID {
                    jobs.push((c, g, 0.0, s));
                }
                for &r in &ROLLING_GRID {
                    jobs.push((c, 0.0, r, s));
                }
                for &g in &JOINT_GAMMA {
                    for &r in &JOINT_ROLLING {
                        jobs.push((c, g, r, sj));
                    }
                }
            }
        }
        run_all(&jobs, conds, budget, &cache, progress);
        Self {
            conds,
            budget,
            seeds,
            joint_seeds,
            cache,
        }
    }

    /// Seeds per parameter value and condition.
    pub(super) fn seeds(&self) -> usize {
        self.seeds.len()
    }

    /// Metric `m` of condition `c` at (γ/γ0 `g`, μ_r `r`): the mean over
    /// the seeds, and the variance of a measurement about that mean
    /// (`replicated`: whether the metric's noise comes from replicates).
    pub(super) fn mean(&self, c: usize, g: f64, r: f64, m: Metric, replicated: bool) -> (f64, f64) {
        // Both parameters set: a node of the joint grid, with its own seeds.
        let seeds = if g > 0.0 && r > 0.0 {
            &self.joint_seeds
        } else {
            &self.seeds
        };
        let v: Vec<f64> = seeds
            .iter()
            .map(|&s| {
                self.cache
                    .get(&Cache::key(&self.conds[c], g, r, s, self.budget))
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
        let factor = if replicated { 1.0 / n } else { 1.0 + 1.0 / n };
        (mu, var * factor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cached_result_is_read_back_by_another_cache_on_the_same_directory() {
        let dir = tempfile::tempdir().unwrap();
        let cache = Cache::new(Some(dir.path().join("dem")));
        cache.put("k", [1.5, f64::NAN, -2.0, 0.0, 3.25]);
        // A fresh cache (another process) finds it on disk, NaN kept as
        // "no value", and no temporary file is left beside it.
        let back = Cache::new(Some(dir.path().join("dem")))
            .get("k")
            .expect("on disk");
        assert_eq!(back[0], 1.5);
        assert!(back[1].is_nan());
        assert_eq!(&back[2..], &[-2.0, 0.0, 3.25]);
        let names: Vec<_> = std::fs::read_dir(dir.path().join("dem"))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names, ["k.json"]);
    }
}
