//! Statistical equivalence with the build before the kernel's rounding
//! changed.
//!
//! Turning spring histories into the tangent plane without rescaling them
//! and renumbering particles along the cells change every result in its
//! last bits, and a chaotic granular flow turns that into a different run
//! of the same statistics. So the check is statistical: three values of
//! two fixed scenarios — the angle of the default lifted-column repose heap
//! (medium powder, γ0), the packing fraction and the mean horizontal blade
//! force of the CI-scale spreading run (0.3 mm window at V0 = 10 mm/s,
//! γ0) — over seeds 1–8, against the same values of the previous build,
//! stored in `tests/data/equivalence-baseline.json` with the commit that
//! made them.
//!
//! Criterion, per value: the difference of the two means within three
//! standard errors of that difference (Welch: √(s²_old/8 + s²_new/8)).
//! For one value of two builds with the same statistics that fails with
//! probability 0.3 %; the runs are deterministic, so a build either passes
//! or fails, never by chance on a rerun. What it can detect follows from
//! the scatter: the tiny default heap's angle varies by some 10° from seed
//! to seed, so only a shift of the mean angle above about 15° fails it;
//! packing above about 0.045 (a fifth) and the blade force above about
//! 0.33 mN/m (a quarter) (measured scatter in `docs/dem.md`, "Statistical
//! equivalence between builds").
//!
//! `DEM_EQUIVALENCE_WRITE=1` writes the baseline from the build under test
//! instead of comparing (how the stored file was made, on the previous
//! build).

use std::path::PathBuf;

use dem::{RecoatParams, ReposeParams, run_recoat, run_repose};
use serde_json::{Value, json};

const SEEDS: u64 = 8;

fn baseline_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/equivalence-baseline.json")
}

/// (angle of repose °, packing fraction, mean Fx N/m) of one seed.
fn values(seed: u64) -> [f64; 3] {
    let mut r = ReposeParams {
        seed,
        ..ReposeParams::default()
    };
    r.numerics.threads = 1;
    let angle = run_repose(&r, |_| {}).expect("valid repose").angle_deg;
    let mut p = RecoatParams {
        window_mm: 0.3,
        velocity_mm_s: 10.0,
        seed,
        ..RecoatParams::default()
    };
    p.numerics.threads = 1;
    let m = run_recoat(&p, |_| {}).expect("valid recoat").metrics;
    [angle, m.packing_fraction_mean, m.fx_mean_n_per_m]
}

fn all_seeds() -> Vec<[f64; 3]> {
    std::thread::scope(|s| {
        let h: Vec<_> = (1..=SEEDS)
            .map(|seed| s.spawn(move || values(seed)))
            .collect();
        h.into_iter().map(|h| h.join().expect("run")).collect()
    })
}

fn mean_var(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    let v = x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, v)
}

const NAMES: [&str; 3] = ["angle_deg", "packing_fraction", "fx_n_per_m"];

#[test]
fn scenario_values_match_the_previous_build_within_their_seed_scatter() {
    let runs = all_seeds();
    let column = |k: usize| runs.iter().map(|r| r[k]).collect::<Vec<f64>>();
    if std::env::var_os("DEM_EQUIVALENCE_WRITE").is_some() {
        let mut doc = serde_json::Map::new();
        doc.insert(
            "made_by".into(),
            json!("DEM_EQUIVALENCE_WRITE=1 cargo test -p recoater-dem --test dem_equivalence"),
        );
        doc.insert(
            "build".into(),
            json!(std::env::var("DEM_EQUIVALENCE_BUILD").unwrap_or_default()),
        );
        doc.insert("seeds".into(), json!((1..=SEEDS).collect::<Vec<_>>()));
        for (k, name) in NAMES.iter().enumerate() {
            doc.insert((*name).into(), json!(column(k)));
        }
        let text = serde_json::to_string_pretty(&Value::Object(doc)).expect("json");
        std::fs::write(baseline_path(), text + "\n").expect("write baseline");
        return;
    }
    let base: Value =
        serde_json::from_str(&std::fs::read_to_string(baseline_path()).expect("baseline"))
            .expect("baseline json");
    let mut failures = Vec::new();
    for (k, name) in NAMES.iter().enumerate() {
        let old: Vec<f64> = base[name]
            .as_array()
            .expect("baseline column")
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect();
        assert_eq!(old.len(), SEEDS as usize, "{name}: baseline seeds");
        let new = column(k);
        let ((mo, vo), (mn, vn)) = (mean_var(&old), mean_var(&new));
        let se = (vo / old.len() as f64 + vn / new.len() as f64).sqrt();
        let z = (mn - mo) / se;
        eprintln!(
            "{name}: previous {mo:.4e} ± {:.2e}, this build {mn:.4e} ± {:.2e} (s.e.), difference {z:+.2} s.e.",
            (vo / old.len() as f64).sqrt(),
            (vn / new.len() as f64).sqrt()
        );
        if z.abs() > 3.0 {
            failures.push(format!("{name}: {z:+.2} standard errors"));
        }
    }
    assert!(failures.is_empty(), "not equivalent: {failures:?}");
}
