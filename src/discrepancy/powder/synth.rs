//! Blind-test datasets of the powder kind: repose tests from the DEM at a
//! hidden truth, with measurement noise, written as a dataset directory.

use std::path::Path;

use super::grid::{Cache, DemBudget, run_all};
use super::observations::{Condition, HEADER};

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
    run_all(&jobs, &conds, &t.budget, &cache, &|_| {});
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
        "dem": {
            "scale": t.budget.scale,
            "seeds": t.budget.seeds,
            "joint_first_seed": t.budget.joint_first_seed,
        },
    });
    std::fs::write(
        dir.join("dataset.json"),
        serde_json::to_string_pretty(&d).map_err(std::io::Error::other)?,
    )
}
