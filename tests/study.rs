//! DEM parameter studies (issue 11) through the real binary: the local
//! executor, resuming after Ctrl-C, a changed study refused, a failing
//! point reported without stopping the others, bad study files, and the
//! Slurm executor on a real single-node cluster (started by
//! `.ci/slurm-cluster.sh`; with `RECOATER_TEST_SLURM=required`, as in
//! `.ci/run`, a missing cluster fails the test instead of skipping it).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Six repose points of the coarse powder with a short column (about a
/// second each).
const SIX: &str = r#"
name = "six repose points"
scenario = "repose"
seeds = 1
metrics = ["angle_deg", "particles_on_platform"]

[fixed]
powder = "45-106"
column_height_um = 500

[sweep]
surface_energy = [0.0, 0.5, 1.0]
rolling = [0.05, 0.2]

[slurm]
cpus = 1
memory_mb = 500
time_limit = "00:10:00"
poll_s = 0.5

[[plot]]
file = "angle.svg"
x = "surface_energy"
lines = "rolling"
metrics = ["angle_deg"]
"#;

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

fn sweep(study: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "dem",
        "sweep",
        study.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    recoater(&args)
}

/// results.csv without the wall times: (task, parameters and metrics).
fn results(out: &Path) -> Vec<String> {
    let t = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let mut lines = t.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(head.last(), Some(&"wall_time_s"), "{head:?}");
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            f[..f.len() - 1].join(",")
        })
        .collect()
}

fn slurm_available() -> bool {
    // Up: idle, or busy with another test's jobs (the tests run at once).
    let up = Command::new("sinfo")
        .args(["-h", "-o", "%T"])
        .output()
        .is_ok_and(|o| {
            let states = String::from_utf8_lossy(&o.stdout).to_string();
            o.status.success()
                && states.split_whitespace().any(|s| {
                    ["idle", "mixed", "allocated", "completing"]
                        .contains(&s.trim_end_matches(['*', '~', '#']))
                })
        });
    if !up {
        assert_ne!(
            std::env::var("RECOATER_TEST_SLURM").as_deref(),
            Ok("required"),
            "no Slurm node up: start one with `.ci/slurm-cluster.sh start`"
        );
        eprintln!("skipped: no Slurm cluster here (`.ci/slurm-cluster.sh start` makes one)");
    }
    up
}

/// The six-point study on the local executor and on the real Slurm
/// cluster gives the same results, seed for seed (the DEM does not depend
/// on where or with how many threads it runs), and the plot.
#[test]
fn a_study_on_slurm_matches_the_local_executor() {
    if !slurm_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let study = write(dir.path(), "six.toml", SIX);
    let local = dir.path().join("local");
    let o = sweep(&study, &local, &["--jobs", "2"]);
    assert!(o.status.success(), "{}", text(&o));
    let on_slurm = dir.path().join("slurm");
    let o = sweep(&study, &on_slurm, &["--executor", "slurm"]);
    assert!(o.status.success(), "{}", text(&o));
    let log = text(&o);
    assert!(log.contains("slurm: job "), "{log}");
    let script = std::fs::read_to_string(on_slurm.join("slurm/study.sbatch")).unwrap();
    for line in [
        "#SBATCH --array=0-5",
        "#SBATCH --cpus-per-task=1",
        "#SBATCH --mem=500M",
        "#SBATCH --time=00:10:00",
    ] {
        assert!(script.contains(line), "{script}");
    }
    let (a, b) = (results(&local), results(&on_slurm));
    assert_eq!(a.len(), 6);
    assert_eq!(a, b, "local and Slurm results differ");
    // Cohesion steepens the heap at both rolling resistances.
    let angle = |r: &str| r.split(',').nth(5).unwrap().parse::<f64>().unwrap();
    assert!(
        angle(&a[2]) > angle(&a[0]) && angle(&a[5]) > angle(&a[3]),
        "{a:?}"
    );
    for d in [&local, &on_slurm] {
        let svg = std::fs::read_to_string(d.join("angle.svg")).unwrap();
        assert!(
            svg.contains("<svg") && svg.contains("rolling = 0.05"),
            "plot"
        );
    }
    // A rerun on Slurm finds everything done and submits nothing.
    let o = sweep(&study, &on_slurm, &["--executor", "slurm"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("6 finished before, 0 to run"),
        "{}",
        text(&o)
    );
    assert!(!text(&o).contains("slurm: job "), "{}", text(&o));
}

/// A LIGGGHTS study (`engine = "liggghts"`, 2 MPI ranks per task) on the
/// Slurm cluster: each array task asks for the ranks, exports its point,
/// runs `mpirun -np 2 liggghts` inside its allocation and imports the dump;
/// the results equal a local run's (LIGGGHTS is deterministic for a rank
/// count), feed the same summary and plot, and respond to the parameter
/// (more rolling resistance, a steeper heap).
#[test]
fn a_liggghts_study_on_slurm_with_two_ranks_matches_the_local_executor() {
    if !slurm_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let body = r#"
name = "liggghts repose"
scenario = "repose"
engine = "liggghts"
seeds = 1
metrics = ["angle_deg", "base_angle_deg", "particles_on_platform"]

[fixed]
powder = "45-106"
column_height_um = 500
surface_energy = 0.0

[sweep]
rolling = [0.05, 0.2]

[slurm]
cpus = 1
tasks = 2
memory_mb = 500
time_limit = "00:10:00"
poll_s = 0.5

[[plot]]
file = "angle.svg"
x = "rolling"
metrics = ["angle_deg"]
"#;
    let study = write(dir.path(), "lig.toml", body);
    let local = dir.path().join("local");
    let o = sweep(&study, &local, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let on_slurm = dir.path().join("slurm");
    let o = sweep(&study, &on_slurm, &["--executor", "slurm"]);
    assert!(o.status.success(), "{}", text(&o));
    let script = std::fs::read_to_string(on_slurm.join("slurm/study.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --ntasks=2"), "{script}");
    for task in 0..2 {
        let run = on_slurm.join(format!("liggghts/task-{task:06}"));
        let log = std::fs::read_to_string(run.join("log.liggghts")).unwrap();
        assert!(
            log.contains("on 2 procs"),
            "task {task} did not run on 2 ranks"
        );
    }
    let (a, b) = (results(&local), results(&on_slurm));
    assert_eq!(a.len(), 2);
    assert_eq!(a, b, "local and Slurm results differ");
    let angle = |r: &str| r.split(',').nth(4).unwrap().parse::<f64>().unwrap();
    assert!(angle(&a[1]) > angle(&a[0]), "{a:?}");
    for d in [&local, &on_slurm] {
        let svg = std::fs::read_to_string(d.join("angle.svg")).unwrap();
        assert!(svg.contains("<svg"), "plot");
        let summary = std::fs::read_to_string(d.join("summary.csv")).unwrap();
        assert!(summary.lines().count() == 3, "{summary}");
    }
}

/// Ctrl-C during a local study ends it with nothing half-written; the
/// rerun runs only the unfinished tasks and leaves the finished results
/// untouched; a changed study file is refused for that directory.
#[test]
fn an_interrupted_study_resumes_and_a_changed_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let body = SIX.replace("rolling = [0.05, 0.2]", "rolling = [0.05, 0.1, 0.2, 0.3]");
    let study = write(dir.path(), "twelve.toml", &body);
    let out = dir.path().join("out");
    let child = Command::new(env!("CARGO_BIN_EXE_recoater"))
        .args(["dem", "sweep", study.to_str().unwrap(), "--out"])
        .arg(&out)
        .args(["--jobs", "1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let points = out.join("points");
    let count = || {
        std::fs::read_dir(&points).map_or(0, |d| {
            d.filter_map(Result::ok)
                .filter(|e| {
                    let n = e.file_name().to_string_lossy().to_string();
                    n.starts_with("task-") && n.ends_with(".json")
                })
                .count()
        })
    };
    let start = Instant::now();
    while count() < 3 {
        assert!(start.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
    let r = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(r.success());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("interrupted"), "{}", text(&o));
    // Every file in points/ is a whole result; no temporary is read back.
    let mut finished = Vec::new();
    for e in std::fs::read_dir(&points).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if name.starts_with("task-") {
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            assert!(v["metrics"]["angle_deg"].is_number(), "{name}: {v}");
            finished.push((p.clone(), std::fs::read(&p).unwrap()));
        }
    }
    let k = finished.len();
    assert!((3..12).contains(&k), "{k} finished of 12");
    let o = sweep(&study, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains(&format!("{k} finished before, {} to run", 12 - k)),
        "{}",
        text(&o)
    );
    assert!(text(&o).contains(&format!("12 of 12 tasks done ({} this run)", 12 - k)));
    for (p, bytes) in &finished {
        assert_eq!(
            &std::fs::read(p).unwrap(),
            bytes,
            "{} was rewritten",
            p.display()
        );
    }
    assert_eq!(results(&out).len(), 12);

    // The study changed (another column): refused, nothing touched.
    let changed = write(
        dir.path(),
        "twelve.toml",
        &body.replace("column_height_um = 500", "column_height_um = 520"),
    );
    let before = std::fs::read(out.join("results.csv")).unwrap();
    let o = sweep(&changed, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("another study"), "{}", text(&o));
    assert_eq!(std::fs::read(out.join("results.csv")).unwrap(), before);
    // Resources and plots are not part of the study's identity.
    let o = sweep(
        &write(
            dir.path(),
            "twelve.toml",
            &body.replace("memory_mb = 500", "memory_mb = 800"),
        ),
        &out,
        &[],
    );
    assert!(o.status.success(), "{}", text(&o));
}

/// Three points, the second impossible (a negative column).
fn three_one_failing() -> String {
    SIX.replace("column_height_um = 500\n", "").replace(
        "[sweep]\nsurface_energy = [0.0, 0.5, 1.0]\nrolling = [0.05, 0.2]",
        "[sweep]\nsurface_energy = [0.5]\nrolling = [0.1]\ncolumn_height_um = [450, -5, 500]",
    )
}

/// A point with an impossible parameter (a negative column) fails with
/// its error; the other points run and are in the results.
#[test]
fn a_failing_point_is_reported_and_the_others_run() {
    let dir = tempfile::tempdir().unwrap();
    let study = write(dir.path(), "three.toml", &three_one_failing());
    let out = dir.path().join("out");
    let o = sweep(&study, &out, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("2 of 3 tasks done"), "{t}");
    assert!(t.contains("1 failed"), "{t}");
    assert!(
        t.contains("column_height_um = -5") && t.contains("--column-height-um -5: must be > 0"),
        "{t}"
    );
    let rows = results(&out);
    assert_eq!(rows.len(), 2, "{rows:?}");
    let summary = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    assert_eq!(
        summary.lines().count(),
        4,
        "a row per point, n = 0 for the failed one"
    );
    assert!(
        summary
            .lines()
            .any(|l| l.contains(",-5,") && l.contains(",0,NaN")),
        "{summary}"
    );
}

/// Bad study files exit 2 naming the file and the key, and write nothing.
#[test]
fn bad_study_files_are_refused_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    for (i, (from, to, expect)) in [
        (
            "column_height_um = 500",
            "column_height = 500",
            "column-height",
        ),
        ("\"particles_on_platform\"", "\"packing\"", "packing"),
        ("seeds = 1", "seeds = 0", "seeds"),
        ("[0.0, 0.5, 1.0]", "[]", "sweep.surface_energy"),
        ("column_height_um = 500", "seed = 3", "seed"),
        ("x = \"surface_energy\"", "x = \"layer_um\"", "layer_um"),
        ("[0.0, 0.5, 1.0]", "[\"lots\"]", "surface-energy"),
        // The funnel has no column.
        (
            "scenario = \"repose\"",
            "scenario = \"funnel\"",
            "column-height",
        ),
    ]
    .iter()
    .enumerate()
    {
        let study = write(dir.path(), &format!("bad{i}.toml"), &SIX.replace(from, to));
        let out = dir.path().join(format!("out{i}"));
        let o = sweep(&study, &out, &[]);
        assert_eq!(o.status.code(), Some(2), "{to}: {}", text(&o));
        let t = text(&o);
        assert!(
            t.contains(&format!("bad{i}.toml")) && t.contains(expect),
            "{to}: {t}"
        );
        assert!(!out.exists(), "{to}: wrote {}", out.display());
    }
    // LIGGGHTS runs what `recoater dem export` writes, and needs a rank.
    for (i, (body, expect)) in [
        (
            "name = \"f\"\nscenario = \"funnel\"\nengine = \"liggghts\"\nmetrics = [\"angle_deg\"]\n[sweep]\nsurface_energy = [0.5, 1.0]\n",
            "not funnel",
        ),
        (
            &SIX.replace("seeds = 1", "seeds = 1\nengine = \"liggghts\"")
                .replace("poll_s = 0.5", "poll_s = 0.5\ntasks = 0"),
            "slurm.tasks",
        ),
        (
            &SIX.replace("seeds = 1", "seeds = 1\nengine = \"lammps\""),
            "engine",
        ),
    ]
    .iter()
    .enumerate()
    {
        let study = write(dir.path(), &format!("engine{i}.toml"), body);
        let out = dir.path().join(format!("engine{i}"));
        let o = sweep(&study, &out, &[]);
        assert_eq!(o.status.code(), Some(2), "{body}: {}", text(&o));
        assert!(text(&o).contains(expect), "{body}: {}", text(&o));
        assert!(!out.exists());
    }
    let funnel = write(
        dir.path(),
        "square.toml",
        "name = \"f\"\nscenario = \"funnel\"\nmetrics = [\"angle_deg\"]\n[fixed]\nsquare = 3\n[sweep]\nsurface_energy = [0.5, 1.0]\n",
    );
    let out = dir.path().join("square");
    let o = sweep(&funnel, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("'3' for '--square"), "{}", text(&o));
    assert!(!out.exists());
}

/// The studies shipped in config/studies/ are valid and have the sizes
/// their comments give.
#[test]
fn the_shipped_studies_are_valid() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/studies");
    let shipped = [
        ("layer-thickness-reduced.toml", 32),
        ("velocity-reduced.toml", 32),
        ("layer-thickness.toml", 140),
        ("velocity.toml", 120),
        ("funnel-2500.toml", 8),
        ("funnel-2500-between.toml", 12),
        ("funnel-2500-cohesive.toml", 4),
        ("window-convergence.toml", 18),
        ("window-convergence-free.toml", 18),
        ("layer-thickness-converged.toml", 48),
        ("funnel-square-coarse-between.toml", 12),
    ];
    for (file, tasks) in shipped {
        let s = recoater::study::Study::load(&dir.join(file)).unwrap_or_else(|f| panic!("{f}"));
        assert_eq!(s.tasks().unwrap().len(), tasks, "{file}");
    }
    // Every study in the folder is in the list above.
    for entry in std::fs::read_dir(&dir).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(
            shipped.iter().any(|(f, _)| *f == name),
            "config/studies/{name} is not checked here"
        );
    }
}

/// On Slurm, a failing point is reported with its Slurm state and the tail
/// of its log, the others finish, and a rerun submits the failed task
/// alone.
#[test]
fn a_failing_point_on_slurm_is_reported_and_resubmitted_alone() {
    if !slurm_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let study = write(dir.path(), "three.toml", &three_one_failing());
    let out = dir.path().join("out");
    let o = sweep(&study, &out, &["--executor", "slurm"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let t = text(&o);
    assert!(
        t.contains("2 of 3 tasks done") && t.contains("1 failed"),
        "{t}"
    );
    assert!(t.contains("--column-height-um -5: must be > 0"), "{t}");
    // The array task's state and its log's last lines.
    assert!(t.contains("1 task(s) ended without a result"), "{t}");
    assert!(t.contains("task 1: ") && t.contains("log: "), "{t}");
    let o = sweep(&study, &out, &["--executor", "slurm"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let jobs = std::fs::read_to_string(out.join("slurm/jobs.txt")).unwrap();
    let arrays: Vec<&str> = jobs.lines().map(|l| l.split(' ').nth(1).unwrap()).collect();
    assert_eq!(arrays, ["0-2", "1"], "{jobs}");
}
