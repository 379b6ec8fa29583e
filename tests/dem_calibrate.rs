//! `recoater dem calibrate` through the real binary: a funnel study run by
//! `recoater dem sweep` and fitted; a study directory of known angles
//! (written as the study's tasks write them) from which a known surface
//! energy is recovered within its interval; bad inputs refused by name
//! with nothing written.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use recoater::study::{Study, TaskResult, result_path};
use serde_json::Value;

fn recoater(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn write(dir: &Path, name: &str, body: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, body).unwrap();
    p
}

fn calibrate(study: &Path, measured: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["dem", "calibrate", study.to_str().unwrap()];
    args.extend_from_slice(extra);
    args.extend([
        "--measured",
        measured.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    recoater(&args)
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Two funnel heaps of the small test size (600 µm slab of platform under
/// a 240 µm slot) at γ/γ0 0.25 and 0.5, one seed each, run by the study
/// executor; a measured medium powder whose angle is the mean of the two
/// is placed by the fit at the geometric mean of the two surface
/// energies, √(0.25 · 0.5) = 0.354, with no residual.
#[test]
fn a_funnel_study_is_fitted() {
    let dir = tempfile::tempdir().unwrap();
    let study = write(
        dir.path(),
        "funnel.toml",
        r#"
name = "small funnel"
scenario = "funnel"
seeds = 1
metrics = ["angle_deg", "base_angle_deg", "complete"]

[fixed]
powder = "15-45"
platform_um = 600
outlet_um = 240
width_um = 150
lift_velocity_mm_s = 20
relax_ms = 5
square = false

[sweep]
surface_energy = [0.25, 0.5]
"#,
    );
    let runs = dir.path().join("runs");
    let o = recoater(&[
        "dem",
        "sweep",
        study.to_str().unwrap(),
        "--out",
        runs.to_str().unwrap(),
        "--jobs",
        "2",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let metric = |task: usize, name: &str| -> f64 {
        json(&result_path(&runs, task))["metrics"][name]
            .as_f64()
            .unwrap()
    };
    for t in 0..2 {
        assert_eq!(metric(t, "complete"), 1.0, "task {t}: the heap completed");
    }
    let (a0, a1) = (metric(0, "angle_deg"), metric(1, "angle_deg"));
    let measured = write(
        dir.path(),
        "measured.csv",
        &format!(
            "powder,angle_deg,sd_deg,n\n15-45,{},2.0,16\n",
            0.5 * (a0 + a1)
        ),
    );
    let out = dir.path().join("fit");
    let o = calibrate(&runs, &measured, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let c = json(&out.join("calibration.json"));
    let k = c["best"]["gamma_ratio"].as_f64().unwrap();
    assert!(
        (k / 0.125f64.sqrt() - 1.0).abs() < 2e-3,
        "γ/γ0 {k} from angles {a0}° and {a1}°"
    );
    let r = c["best"]["residuals"][0]["residual_deg"].as_f64().unwrap();
    assert!(r.abs() < 0.05, "{r}°");
    assert_eq!(c["best"]["dof"], 0);
    assert!(c["verdict"].as_str().unwrap().contains("one powder"));
    let svg = std::fs::read_to_string(out.join("calibration.svg")).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("15-45"),
        "{svg:.200}"
    );

    // The same two heaps as single runs of `recoater dem funnel` (the
    // study's flags on the command line, the powder named `medium`): the
    // same angles bit for bit, the same fit from their directories, and
    // with the study beside them every point pools two seeds.
    let singles: Vec<PathBuf> = ["0.25", "0.5"]
        .iter()
        .map(|g| dir.path().join(format!("run-{g}")))
        .collect();
    let children: Vec<_> = ["0.25", "0.5"]
        .iter()
        .zip(&singles)
        .map(|(g, run)| {
            // The study's fixed values and its point, as flags.
            let flags = "dem funnel --powder medium --platform-um 600 --outlet-um 240 \
                         --width-um 150 --lift-velocity-mm-s 20 --relax-ms 5 --seed 1";
            Command::new(env!("CARGO_BIN_EXE_recoater"))
                .args(flags.split_whitespace())
                .args(["--surface-energy", g, "--out", run.to_str().unwrap()])
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for ((child, run), task_angle) in children.into_iter().zip(&singles).zip([a0, a1]) {
        let o = child.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", text(&o));
        let angle = json(&run.join("metrics.json"))["angle_deg"]
            .as_f64()
            .unwrap();
        assert_eq!(angle.to_bits(), task_angle.to_bits(), "{}", run.display());
    }
    let fit_of = |dirs: &[&Path], out: &Path| {
        let mut args = vec!["dem", "calibrate"];
        args.extend(dirs.iter().map(|d| d.to_str().unwrap()));
        args.extend([
            "--measured",
            measured.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let o = recoater(&args);
        assert!(o.status.success(), "{}", text(&o));
        json(&out.join("calibration.json"))
    };
    let from_runs = fit_of(&[&singles[0], &singles[1]], &dir.path().join("fit-runs"));
    assert_eq!(from_runs["best"]["gamma_ratio"], c["best"]["gamma_ratio"]);
    assert_eq!(from_runs["simulated"], c["simulated"]);
    let pooled = fit_of(
        &[&runs, &singles[0], &singles[1]],
        &dir.path().join("fit-pooled"),
    );
    let points = pooled["simulated"][0]["points"].as_array().unwrap();
    assert_eq!(points.len(), 2, "{pooled}");
    assert!(points.iter().all(|p| p["n"] == 2), "{pooled}");
}

/// The angle a synthetic DEM gives: 40° + 8° per doubling of γ/γ0.
fn dem_angle(g: f64) -> f64 {
    40.0 + 8.0 * g.log2()
}

/// A repose study's directory holding the results its tasks would have
/// written: `dem_angle` plus ±1° from seed to seed (alternating, so the
/// point means are exact), and one heap that did not complete (funnel)
/// with a wild angle, which the fit must leave out.
fn synthetic_study(dir: &Path, name: &str, scenario: &str, sweep: &str) -> PathBuf {
    let runs = dir.join(name);
    std::fs::create_dir_all(runs.join("points")).unwrap();
    let metrics = if scenario == "funnel" {
        r#"["angle_deg", "complete"]"#
    } else {
        r#"["angle_deg"]"#
    };
    let body = format!(
        "name = \"synthetic\"\nscenario = \"{scenario}\"\nseeds = 4\nmetrics = {metrics}\n\n[fixed]\npowder = \"15-45\"\n\n[sweep]\n{sweep}\n"
    );
    let toml = write(&runs, "study.toml", &body);
    let study = Study::load(&toml).unwrap();
    let hash = study.hash();
    for t in study.tasks().unwrap() {
        let g = t.params.get("surface_energy").map_or(1.0, |v| {
            v.as_float().or(v.as_integer().map(|i| i as f64)).unwrap()
        });
        let mut metrics = BTreeMap::new();
        let wiggle = if t.seed % 2 == 0 { 1.0 } else { -1.0 };
        let incomplete = scenario == "funnel" && t.point == 2 && t.seed == 1;
        metrics.insert(
            "angle_deg".to_string(),
            if incomplete {
                85.0
            } else {
                dem_angle(g) + wiggle
            },
        );
        if scenario == "funnel" {
            metrics.insert("complete".into(), if incomplete { 0.0 } else { 1.0 });
        }
        let r = TaskResult {
            task: t.id,
            point: t.point,
            seed: t.seed,
            params: t.params.clone(),
            metrics,
            wall_time_s: 1.0,
            error: None,
            study_hash: hash.clone(),
        };
        std::fs::write(result_path(&runs, t.id), serde_json::to_vec(&r).unwrap()).unwrap();
    }
    runs
}

/// Three powders measured at the angles the synthetic DEM gives at
/// γ/γ0 = 1.3 (times their Bond factors), the DEM's runs in two studies:
/// the fit pools them, recovers 1.3 inside its 95 % interval, the
/// interval as wide as the errors say, χ² small, the incomplete heaps
/// left out.
#[test]
fn a_known_surface_energy_is_recovered_within_its_interval() {
    let dir = tempfile::tempdir().unwrap();
    let a = synthetic_study(
        dir.path(),
        "a",
        "funnel",
        "surface_energy = [0.125, 0.5, 2.0, 8.0]",
    );
    let runs = synthetic_study(
        dir.path(),
        "b",
        "funnel",
        "surface_energy = [0.25, 1.0, 4.0]",
    );
    let k = 1.3f64;
    // Off the curve by a quarter of a degree each way: a χ² of a few.
    let m = format!(
        "# coarse, medium, fine as the medium distribution\npowder,angle_deg,sd_deg,n,simulated_as,gamma_factor\n45-106,{:.4},1.6,16,15-45,0.25\n15-45,{:.4},2.2,16,15-45,1\n0-25,{:.4},1.7,16,15-45,4\n",
        dem_angle(0.25 * k) + 0.25,
        dem_angle(k) - 0.25,
        dem_angle(4.0 * k) + 0.25
    );
    let measured = write(dir.path(), "thesis.csv", &m);
    let out = dir.path().join("fit");
    let o = calibrate(&runs, &measured, &out, &[a.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let line = String::from_utf8_lossy(&o.stdout);
    assert!(
        line.contains("γ/γ0 = 1.") && line.contains("explains"),
        "{line}"
    );
    let c = json(&out.join("calibration.json"));
    let b = &c["best"];
    let fitted = b["gamma_ratio"].as_f64().unwrap();
    let (lo, hi) = (
        b["ci95"][0].as_f64().unwrap(),
        b["ci95"][1].as_f64().unwrap(),
    );
    assert!(lo < k && k < hi, "{k} outside {lo} … {hi}");
    assert!((fitted / k - 1.0).abs() < 0.05, "{fitted}");
    // Each powder's error √(σ²/n + s.e.²): σ/√16 = 0.4–0.55° and the
    // DEM's s.e. of four seeds at ±1°, √(4/3)/2 = 0.58° (three seeds:
    // 0.67°), about 0.75° in all; at 8° per doubling three powders give
    // Δχ² = 3.84 at log2(k'/k) = ±√(3.84/3)·0.75/8 = ±0.11.
    let width = (hi / lo).log2();
    assert!(width > 0.15 && width < 0.3, "log2 width {width}");
    assert!(b["chi2"].as_f64().unwrap() < 5.0, "{b}");
    assert_eq!(b["dof"], 2);
    // Both studies' points, in order; the heaps that did not complete
    // (each study's third point, seed 1: γ/γ0 2 and 4) are left out.
    let points = c["simulated"][0]["points"].as_array().unwrap();
    let gammas: Vec<f64> = points
        .iter()
        .map(|p| p["gamma_ratio"].as_f64().unwrap())
        .collect();
    assert_eq!(gammas, [0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0]);
    let left: Vec<u64> = points
        .iter()
        .map(|p| p["left_out"].as_u64().unwrap())
        .collect();
    assert_eq!(left, [0, 0, 0, 0, 1, 1, 0]);
    assert_eq!(points[4]["n"], 3);
    // The same study twice would count its runs twice: refused.
    let o = calibrate(
        &runs,
        &measured,
        &dir.path().join("twice"),
        &[runs.to_str().unwrap()],
    );
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("given twice"), "{}", text(&o));
    assert!(!dir.path().join("twice").exists());
    assert!(out.join("calibration.svg").is_file());
}

#[test]
fn inputs_that_cannot_be_fitted_are_refused_by_name_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let runs = synthetic_study(
        dir.path(),
        "repose",
        "repose",
        "surface_energy = [0.5, 1.0, 2.0]",
    );
    let good = "powder,angle_deg,sd_deg,n\n15-45,40,2,16\n";
    let not_a_heap = dir.path().join("recoat-run");
    std::fs::create_dir(&not_a_heap).unwrap();
    write(&not_a_heap, "metrics.json", r#"{"phi": 0.4, "params": {}}"#);
    let cases: Vec<(String, &Path, &str)> = vec![
        (
            "powder,angle_deg,sd_deg,n\n15-45,95,2,16\n".into(),
            &runs,
            "line 2: angle_deg \"95\"",
        ),
        (
            "powder,angle_deg,sd_deg,n\n15-45,40,2,0\n".into(),
            &runs,
            "line 2: n \"0\"",
        ),
        (
            "powder,angle_deg,sd_deg,n,colour\n15-45,40,2,16,red\n".into(),
            &runs,
            "unknown column \"colour\"",
        ),
        (
            "powder,angle_deg,n\n15-45,40,16\n".into(),
            &runs,
            "needs powder, angle_deg, sd_deg and n",
        ),
        (
            "powder,angle_deg,sd_deg,n\nsand,40,2,16\n".into(),
            &runs,
            "line 2: powder",
        ),
        (
            "powder,angle_deg,sd_deg,n\n15-45,40,2,16\n15-45,41,2,16\n".into(),
            &runs,
            "line 3: powder 15-45 given twice",
        ),
        // Not simulated: the coarse powder as itself.
        (
            "powder,angle_deg,sd_deg,n\n45-106,33,2,16\n".into(),
            &runs,
            "no simulation of 45-106",
        ),
        // Outside the simulated surface energies at any one scale.
        (
            "powder,angle_deg,sd_deg,n,simulated_as,gamma_factor\n45-106,33,2,16,15-45,0.01\n15-45,43,2,16,15-45,1\n".into(),
            &runs,
            "no surface energy lies inside",
        ),
        // Not a study directory.
        (good.into(), dir.path(), "study.toml"),
        // A run directory whose metrics are not a funnel's or repose's.
        (good.into(), &not_a_heap, "params.powder"),
    ];
    for (k, (body, study, want)) in cases.iter().enumerate() {
        let measured = write(dir.path(), &format!("m{k}.csv"), body);
        let out = dir.path().join(format!("out{k}"));
        let o = calibrate(study, &measured, &out, &[]);
        assert_eq!(o.status.code(), Some(2), "case {k}: {}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "case {k}: want {want:?} in {err}");
        assert!(!out.exists(), "case {k}: {} was written", out.display());
    }
    // A study that does not sweep the surface energy.
    let flat = synthetic_study(dir.path(), "flat", "funnel", "rolling = [0.05, 0.1]");
    let measured = write(dir.path(), "good.csv", good);
    let out = dir.path().join("flat-fit");
    let o = calibrate(&flat, &measured, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("does not sweep surface_energy"),
        "{}",
        text(&o)
    );
    assert!(!out.exists());
    // A metric the study does not keep.
    let o = calibrate(&runs, &measured, &out, &["--metric", "base_angle_deg"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("keeps no base_angle_deg"), "{}", text(&o));
    assert!(!out.exists());
}
