//! `recoater dem export`, `import` and `crosscheck` with LIGGGHTS 3.8 as a
//! real subprocess (Debian package `liggghts`, which `.ci/run` installs):
//! the deck runs, LIGGGHTS starts from the embedded run's own particles,
//! the import measures its dump, the two codes agree on a cohesion-free
//! heap within their seed scatter, and bad input changes nothing.

use std::path::Path;
use std::process::{Command, Output};

fn recoater(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(args)
        .output()
        .expect("runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn liggghts(dir: &Path) {
    // (`-screen none` crashes LIGGGHTS 3.8 as it reads a mesh.)
    let o = Command::new("liggghts")
        .args([
            "-in",
            "in.recoater",
            "-echo",
            "none",
            "-screen",
            "screen.txt",
        ])
        .current_dir(dir)
        .output()
        .expect("LIGGGHTS is installed (Debian package liggghts; .ci/run installs it)");
    assert!(o.status.success(), "liggghts failed: {}", stderr(&o));
}

/// A small cohesive column (about 200 particles of the coarse powder's
/// cut, a few seconds in either code).
const SMALL: [&str; 10] = [
    "--powder",
    "45-106",
    "--column-height-um",
    "1200",
    "--surface-energy",
    "1",
    "--relax-ms",
    "4",
    "--seed",
    "2",
];

#[test]
fn an_exported_column_runs_in_liggghts_from_the_same_particles_and_is_measured() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let d = dir.to_str().unwrap();
    let mut args = vec!["dem", "export", "--engine", "liggghts", "repose"];
    args.extend(SMALL);
    args.extend(["--out", d]);
    let o = recoater(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "in.recoater",
        "particles.data",
        "platform.stl",
        "column-left.stl",
        "column-right.stl",
        "scenario.json",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let deck = std::fs::read_to_string(dir.join("in.recoater")).unwrap();
    assert!(deck.contains("cohesion sjkr") && deck.contains("rolling_friction epsd2"));

    // The data file holds the embedded run's own column, particle for
    // particle (to the printed precision).
    let params: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("scenario.json")).unwrap()).unwrap();
    let p: dem::ReposeParams = serde_json::from_value(params["params"].clone()).unwrap();
    let fill = dem::repose::column_fill(&p).unwrap();
    let data = std::fs::read_to_string(dir.join("particles.data")).unwrap();
    let atoms: Vec<Vec<f64>> = data
        .split("Atoms\n\n")
        .nth(1)
        .unwrap()
        .lines()
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(atoms.len(), fill.len());
    assert!(fill.len() > 100, "{} particles", fill.len());
    for (a, (pos, r)) in atoms.iter().zip(&fill) {
        assert!((a[2] - 2.0 * r).abs() < 1e-12 * r.max(1.0));
        for k in 0..3 {
            assert!((a[4 + k] - pos[k]).abs() < 1e-15, "{a:?} against {pos:?}");
        }
    }

    liggghts(&dir);
    let o = recoater(&["dem", "import", "--engine", "liggghts", d]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["engine"], "liggghts");
    assert_eq!(m["particles"].as_u64().unwrap() as usize, fill.len());
    let on = m["particles_on_platform"].as_u64().unwrap() as usize;
    assert!(on > 20 && on <= fill.len(), "{on} on the platform");
    let angle = m["angle_deg"].as_f64().unwrap();
    let base = m["base_angle_deg"].as_f64().unwrap();
    assert!(
        angle > 5.0 && angle < 70.0 && base > 5.0 && base < 80.0,
        "{m}"
    );
    let profile = std::fs::read_to_string(dir.join("profile.csv")).unwrap();
    assert!(profile.starts_with("x_um,height_um\n") && profile.lines().count() > 10);
}

#[test]
fn an_exported_spreading_run_runs_in_liggghts_and_its_layer_and_blade_force_are_measured() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let d = dir.to_str().unwrap();
    let o = recoater(&[
        "dem", "export", "--engine", "liggghts", "recoat", "--seed", "5", "--out", d,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in ["blade.stl", "plate.stl", "supply.stl", "particles.data"] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let rec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("scenario.json")).unwrap()).unwrap();
    assert_eq!(rec["scenario"], "recoat");
    let p: dem::RecoatParams = serde_json::from_value(rec["params"].clone()).unwrap();
    let fill = dem::recoat::heap_fill(&p).unwrap();
    assert_eq!(rec["particles"].as_u64().unwrap() as usize, fill.len());
    liggghts(&dir);
    let o = recoater(&["dem", "import", "--engine", "liggghts", d]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap();
    let phi = m["packing_fraction_mean"].as_f64().unwrap();
    assert!(phi > 0.05 && phi < 0.7, "{m}");
    assert!(m["roughness_um"].as_f64().unwrap() > 0.0);
    // The blade pushed the heap: a force against the travel while it ran.
    let forces = std::fs::read_to_string(dir.join("forces.csv")).unwrap();
    assert!(forces.starts_with("t_s,x_mm,fx_n_per_m,fz_n_per_m\n"));
    let fx: Vec<f64> = forces
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert!(fx.len() > 100, "{} samples", fx.len());
    assert!(fx.iter().copied().fold(0.0, f64::max) > 0.0);
}

/// The acceptance comparison at its smallest: the medium powder without
/// cohesion (friction and rolling resistance on), four seeds on each code
/// from the same columns. Each metric's means must lie within twice their
/// combined standard error. Both codes are deterministic for a seed, so
/// the verdict is too. docs/dem.md gives the table.
#[test]
fn without_cohesion_the_two_codes_agree_within_their_seed_scatter() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("x");
    let o = recoater(&[
        "dem",
        "crosscheck",
        "--engine",
        "liggghts",
        "--seeds",
        "4",
        "repose",
        "--surface-energy",
        "0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let c: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("crosscheck.json")).unwrap()).unwrap();
    assert_eq!(c["seeds"].as_array().unwrap().len(), 4);
    for m in c["metrics"].as_array().unwrap() {
        let (d, se) = (
            m["difference"].as_f64().unwrap(),
            m["combined_se"].as_f64().unwrap(),
        );
        assert!(se > 0.0, "{m}");
        assert!(d.abs() <= 2.0 * se, "{m}");
    }
    assert_eq!(c["verdict"], "agree");
    assert!(out.join("crosscheck.csv").is_file());
    let svg = std::fs::read_to_string(out.join("crosscheck.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("LIGGGHTS"));
    // The same directory again is refused before anything runs.
    let again = recoater(&[
        "dem",
        "crosscheck",
        "--engine",
        "liggghts",
        "repose",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(again.status.code(), Some(2), "{}", stderr(&again));
    assert!(stderr(&again).contains("already holds a crosscheck"));
}

#[test]
fn bad_input_is_refused_by_name_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let o = out.to_str().unwrap();
    for (args, want) in [
        (
            vec!["dem", "export", "--engine", "lammps", "repose", "--out", o],
            "lammps",
        ),
        (
            vec![
                "dem",
                "export",
                "--engine",
                "liggghts",
                "repose",
                "--friction",
                "-1",
                "--out",
                o,
            ],
            "--friction",
        ),
        (
            vec![
                "dem",
                "crosscheck",
                "--engine",
                "liggghts",
                "--seeds",
                "1",
                "repose",
                "--out",
                o,
            ],
            "--seeds 1",
        ),
    ] {
        let r = recoater(&args);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {}", stderr(&r));
        assert!(stderr(&r).contains(want), "{args:?}: {}", stderr(&r));
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
    // An import of a directory that holds no export names the file.
    std::fs::create_dir(&out).unwrap();
    let r = recoater(&["dem", "import", "--engine", "liggghts", o]);
    assert_eq!(r.status.code(), Some(2), "{}", stderr(&r));
    assert!(stderr(&r).contains("scenario.json"), "{}", stderr(&r));
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0);
    // A broken dump is named by its line, and no metrics are written.
    let run = tmp.path().join("run");
    let mut args = vec!["dem", "export", "--engine", "liggghts", "repose"];
    args.extend(SMALL);
    args.extend(["--out", run.to_str().unwrap()]);
    assert!(recoater(&args).status.success());
    std::fs::write(
        run.join("final.dump"),
        "ITEM: TIMESTEP\n5\nITEM: NUMBER OF ATOMS\n1\nITEM: ATOMS id type x y z radius\n1 1 0 0 zz 1e-5\n",
    )
    .unwrap();
    let r = recoater(&[
        "dem",
        "import",
        "--engine",
        "liggghts",
        run.to_str().unwrap(),
    ]);
    assert_eq!(r.status.code(), Some(2), "{}", stderr(&r));
    assert!(
        stderr(&r).contains("final.dump: line 6: not a number"),
        "{}",
        stderr(&r)
    );
    assert!(!run.join("metrics.json").exists());
    // Without LIGGGHTS the crosscheck says what to install.
    let r = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args([
            "dem",
            "crosscheck",
            "--engine",
            "liggghts",
            "--seeds",
            "2",
            "repose",
            "--column-height-um",
            "400",
            "--out",
            tmp.path().join("none").to_str().unwrap(),
        ])
        .env("RECOATER_LIGGGHTS", "/nonexistent/liggghts")
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("install LIGGGHTS"), "{}", stderr(&r));
}
