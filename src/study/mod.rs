//! DEM parameter studies: a study file (TOML) names a scenario, fixed and
//! swept parameters, seeds and metrics; `recoater dem sweep` runs every
//! point × seed as a task, on this machine ([`local`]) or as one Slurm job
//! array ([`slurm`]), and collects the results. See docs/studies.md.
//!
//! Every task is the hidden `recoater dem sweep-task --dir DIR --task N`,
//! run as a process of its own by either executor: it reads the study
//! copied into `DIR`, runs its scenario, and writes its result (or its
//! error) into `DIR/points/` by rename, so a result file is whole or
//! absent. A rerun skips the tasks with a result, reruns the others, and
//! refuses a directory whose study differs from the file given.

pub mod local;
pub mod slurm;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use clap::Parser;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::dem_cli::{DemCmd, Failure, bad, create_dir, write_atomic};

/// `recoater dem sweep STUDY.toml --out DIR`.
#[derive(Debug, Clone, clap::Args)]
pub struct SweepArgs {
    /// The study file.
    pub study: PathBuf,
    /// Output directory: the study, each task's result in `points/`,
    /// `results.csv`, `summary.csv` and the plots.
    #[arg(long)]
    pub out: PathBuf,
    /// Where the tasks run.
    #[arg(long, value_enum, default_value = "local")]
    pub executor: Executor,
    /// Tasks at once on this machine (default: the cores over the DEM
    /// threads per task).
    #[arg(long)]
    pub jobs: Option<usize>,
}

/// Where a study's tasks run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Executor {
    /// A pool of worker processes on this machine.
    Local,
    /// One Slurm job array, submitted with `sbatch` and followed with
    /// `squeue`/`sacct`.
    Slurm,
}

/// `recoater dem sweep-task --dir DIR --task N`.
#[derive(Debug, Clone, clap::Args)]
pub struct TaskArgs {
    /// The study's output directory.
    #[arg(long)]
    pub dir: PathBuf,
    /// Task number (point × seeds + seed − 1).
    #[arg(long)]
    pub task: usize,
}

/// Which DEM scenario a study runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scenario {
    /// `recoater dem recoat`.
    Recoat,
    /// `recoater dem repose`.
    Repose,
}

impl Scenario {
    fn name(self) -> &'static str {
        match self {
            Scenario::Recoat => "recoat",
            Scenario::Repose => "repose",
        }
    }

    /// The metrics a task of this scenario reports.
    pub fn metrics(self) -> &'static [&'static str] {
        match self {
            Scenario::Recoat => &[
                "packing_fraction_mean",
                "packing_fraction_std",
                "roughness_um",
                "fx_mean_n_per_m",
                "fx_rms_n_per_m",
                "fz_mean_n_per_m",
                "fz_rms_n_per_m",
                "particles",
                "steps",
            ],
            Scenario::Repose => &[
                "angle_deg",
                "left_deg",
                "right_deg",
                "base_angle_deg",
                "height_um",
                "particles",
                "particles_on_platform",
                "steps",
            ],
        }
    }
}

/// Swept values: a list, or `{from, to, steps}` evenly spaced (`log =
/// true`: geometrically).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Values {
    /// The values themselves.
    List(Vec<toml::Value>),
    /// A range.
    Range {
        /// First value.
        from: f64,
        /// Last value.
        to: f64,
        /// Number of values, at least 2.
        steps: usize,
        /// Geometric spacing.
        #[serde(default)]
        log: bool,
    },
}

/// Resources of each Slurm array task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlurmSpec {
    /// CPUs per task (`--cpus-per-task`).
    pub cpus: u32,
    /// Memory per task, MB (`--mem`).
    pub memory_mb: u64,
    /// Time limit per task (`--time`, `HH:MM:SS` or `D-HH:MM:SS`).
    pub time_limit: String,
    /// Partition (`--partition`), if the cluster wants one.
    pub partition: Option<String>,
    /// Account (`--account`), if the cluster wants one.
    pub account: Option<String>,
    /// Seconds between two looks at the queue.
    pub poll_s: f64,
}

impl Default for SlurmSpec {
    fn default() -> Self {
        Self {
            cpus: 1,
            memory_mb: 2048,
            time_limit: "01:00:00".into(),
            partition: None,
            account: None,
            poll_s: 2.0,
        }
    }
}

/// A plot of the summary: metrics against one swept parameter, one line
/// per value of another.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotSpec {
    /// Output file in the study directory (`.svg`).
    pub file: String,
    /// Swept parameter on the x axis.
    pub x: String,
    /// Swept parameter with one line per value (optional).
    pub lines: Option<String>,
    /// Metrics, one panel each.
    pub metrics: Vec<String>,
    /// Title.
    #[serde(default)]
    pub title: String,
}

/// A study file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Study {
    /// What it is, for people.
    pub name: String,
    /// The scenario every task runs.
    pub scenario: Scenario,
    /// Seeds per point (1, 2, …).
    #[serde(default = "one")]
    pub seeds: u64,
    /// Metrics kept in the results (any of the scenario's).
    pub metrics: Vec<String>,
    /// DEM threads per task.
    #[serde(default = "one_usize")]
    pub threads: usize,
    /// Parameters every task shares: flags of `recoater dem recoat|repose`
    /// with `_` for `-` (`velocity_mm_s = 10`).
    #[serde(default)]
    pub fixed: BTreeMap<String, toml::Value>,
    /// Swept parameters: every combination is a point.
    pub sweep: BTreeMap<String, Values>,
    /// Resources on a Slurm cluster.
    #[serde(default)]
    pub slurm: SlurmSpec,
    /// Plots of the summary.
    #[serde(default, rename = "plot")]
    pub plots: Vec<PlotSpec>,
}

fn one() -> u64 {
    1
}

fn one_usize() -> usize {
    1
}

/// The flags a study may not set: the study sets them.
const RESERVED: [&str; 3] = ["seed", "threads", "out"];

/// One task: a point and a seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    /// Task number.
    pub id: usize,
    /// Point number.
    pub point: usize,
    /// Seed.
    pub seed: u64,
    /// The swept parameters of the point.
    pub params: BTreeMap<String, toml::Value>,
}

/// What a finished task wrote.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskResult {
    /// Task number.
    pub task: usize,
    /// Point number.
    pub point: usize,
    /// Seed.
    pub seed: u64,
    /// The point's swept parameters.
    pub params: BTreeMap<String, toml::Value>,
    /// Metrics by name (success).
    #[serde(default)]
    pub metrics: BTreeMap<String, f64>,
    /// Wall time of the scenario, s.
    pub wall_time_s: f64,
    /// Why it failed (failure).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The study's hash it belongs to.
    pub study_hash: String,
}

fn value_text(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

impl Values {
    fn expand(&self, key: &str) -> Result<Vec<toml::Value>, String> {
        match self {
            Values::List(v) if v.is_empty() => Err(format!("sweep.{key}: the list is empty")),
            Values::List(v) => Ok(v.clone()),
            Values::Range {
                from,
                to,
                steps,
                log,
            } => {
                if *steps < 2 || !from.is_finite() || !to.is_finite() {
                    return Err(format!(
                        "sweep.{key}: a range needs finite `from`, `to` and `steps` ≥ 2"
                    ));
                }
                if *log && (*from <= 0.0 || *to <= 0.0) {
                    return Err(format!(
                        "sweep.{key}: a geometric range needs positive ends"
                    ));
                }
                Ok((0..*steps)
                    .map(|k| {
                        let t = k as f64 / (*steps - 1) as f64;
                        let v = if *log {
                            from * (to / from).powf(t)
                        } else {
                            from + (to - from) * t
                        };
                        // Shortest decimal that round-trips, so names and
                        // CSV stay readable.
                        toml::Value::Float((v * 1e9).round() / 1e9)
                    })
                    .collect())
            }
        }
    }
}

impl Study {
    /// Reads and checks a study file: its fields, the scenario's metrics,
    /// and that every point's parameters are flags of the scenario with
    /// values of the right type (values out of range fail their point when
    /// it runs, and do not stop the others).
    ///
    /// # Errors
    /// Exit code 2 naming the file and what is wrong.
    pub fn load(path: &Path) -> Result<Self, Failure> {
        let text =
            std::fs::read_to_string(path).map_err(|e| bad(format!("{}: {e}", path.display())))?;
        let s: Study =
            toml::from_str(&text).map_err(|e| bad(format!("{}: {e}", path.display())))?;
        s.check()
            .map_err(|e| bad(format!("{}: {e}", path.display())))?;
        Ok(s)
    }

    fn check(&self) -> Result<(), String> {
        if self.seeds == 0 {
            return Err("seeds must be at least 1".into());
        }
        if self.threads == 0 {
            return Err("threads must be at least 1".into());
        }
        if self.metrics.is_empty() {
            return Err("metrics: name at least one".into());
        }
        let known = self.scenario.metrics();
        for m in &self.metrics {
            if !known.contains(&m.as_str()) {
                return Err(format!(
                    "metrics: {m:?} is not a metric of the {} scenario (one of {})",
                    self.scenario.name(),
                    known.join(", ")
                ));
            }
        }
        if self.sweep.is_empty() {
            return Err("sweep: name at least one swept parameter".into());
        }
        for key in self.fixed.keys().chain(self.sweep.keys()) {
            if RESERVED.contains(&key.as_str()) {
                return Err(format!(
                    "{key}: set by the study itself (seeds, threads, the output), not a parameter"
                ));
            }
        }
        if let Some(k) = self.fixed.keys().find(|k| self.sweep.contains_key(*k)) {
            return Err(format!("{k}: both fixed and swept"));
        }
        for p in &self.plots {
            for name in std::iter::once(&p.x).chain(&p.lines) {
                if !self.sweep.contains_key(name) {
                    return Err(format!(
                        "plot {:?}: {name:?} is not a swept parameter",
                        p.file
                    ));
                }
            }
            if let Some(m) = p.metrics.iter().find(|m| !self.metrics.contains(m)) {
                return Err(format!(
                    "plot {:?}: metric {m:?} is not in `metrics`",
                    p.file
                ));
            }
            if !p.file.ends_with(".svg") || p.file.contains('/') {
                return Err(format!(
                    "plot {:?}: file must be a plain name ending in .svg",
                    p.file
                ));
            }
        }
        let tasks = self.tasks()?;
        for t in &tasks {
            self.command(t, Path::new("-"))?;
        }
        Ok(())
    }

    /// Every point × seed, in order.
    ///
    /// # Errors
    /// A message naming a bad swept parameter.
    pub fn tasks(&self) -> Result<Vec<Task>, String> {
        let axes: Vec<(String, Vec<toml::Value>)> = self
            .sweep
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.expand(k)?)))
            .collect::<Result<_, String>>()?;
        let mut points: Vec<BTreeMap<String, toml::Value>> = vec![BTreeMap::new()];
        for (k, vals) in &axes {
            points = points
                .into_iter()
                .flat_map(|p| {
                    vals.iter().map(move |v| {
                        let mut q = p.clone();
                        q.insert(k.clone(), v.clone());
                        q
                    })
                })
                .collect();
        }
        Ok(points
            .into_iter()
            .enumerate()
            .flat_map(|(i, params)| {
                (1..=self.seeds).map(move |seed| Task {
                    id: i * self.seeds as usize + (seed - 1) as usize,
                    point: i,
                    seed,
                    params: params.clone(),
                })
            })
            .collect())
    }

    /// The `recoater dem recoat|repose` command of a task, parsed as the
    /// CLI parses it.
    fn command(&self, t: &Task, out: &Path) -> Result<DemCmd, String> {
        #[derive(Parser)]
        #[command(no_binary_name = true)]
        struct Cli {
            #[command(subcommand)]
            cmd: DemCmd,
        }
        let mut argv: Vec<String> = vec![self.scenario.name().into()];
        for (k, v) in self.fixed.iter().chain(&t.params) {
            argv.push(format!("--{}", k.replace('_', "-")));
            argv.push(value_text(v));
        }
        argv.extend([
            "--seed".into(),
            t.seed.to_string(),
            "--threads".into(),
            self.threads.to_string(),
            "--out".into(),
            out.display().to_string(),
        ]);
        Cli::try_parse_from(&argv).map(|c| c.cmd).map_err(|e| {
            let first = e.to_string();
            let first = first
                .lines()
                .next()
                .unwrap_or("")
                .trim_start_matches("error: ");
            format!("point {} ({}): {first}", t.point, describe(&t.params))
        })
    }

    /// Content hash of what decides the results: scenario, seeds, metrics,
    /// fixed and swept parameters (not the name, resources or plots).
    pub fn hash(&self) -> String {
        let key = serde_json::json!({
            "scenario": self.scenario,
            "seeds": self.seeds,
            "metrics": self.metrics,
            "fixed": self.fixed,
            "sweep": self.sweep,
        });
        let d = Sha256::digest(key.to_string().as_bytes());
        d.iter().take(8).map(|b| format!("{b:02x}")).collect()
    }
}

fn describe(params: &BTreeMap<String, toml::Value>) -> String {
    params
        .iter()
        .map(|(k, v)| format!("{k} = {}", value_text(v)))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Where task `id`'s result goes.
pub fn result_path(dir: &Path, id: usize) -> PathBuf {
    dir.join("points").join(format!("task-{id:06}.json"))
}

/// Where task `id`'s error goes.
pub fn error_path(dir: &Path, id: usize) -> PathBuf {
    dir.join("points").join(format!("task-{id:06}.error.json"))
}

/// The state of a study directory: which tasks have results and which
/// failed.
#[derive(Debug, Default)]
pub struct Progress {
    /// Tasks with a result.
    pub done: Vec<TaskResult>,
    /// Tasks that failed, with their errors.
    pub failed: Vec<TaskResult>,
}

/// Reads what the tasks wrote. A result of another study (hash) is not
/// counted.
pub fn progress(dir: &Path, tasks: &[Task], hash: &str) -> Progress {
    let read = |p: PathBuf| -> Option<TaskResult> {
        let text = std::fs::read_to_string(p).ok()?;
        serde_json::from_str::<TaskResult>(&text)
            .ok()
            .filter(|r| r.study_hash == hash)
    };
    let mut out = Progress::default();
    for t in tasks {
        if let Some(r) = read(result_path(dir, t.id)) {
            out.done.push(r);
        } else if let Some(r) = read(error_path(dir, t.id)) {
            out.failed.push(r);
        }
    }
    out
}

/// Prepares `dir` for `study`: creates it with a copy of the study file and
/// its hash, or checks that an existing one holds the same study.
fn prepare(dir: &Path, study_file: &Path, study: &Study) -> Result<(), Failure> {
    let hash = study.hash();
    let marker = dir.join("study.json");
    if let Ok(text) = std::fs::read_to_string(&marker) {
        let old: Value =
            serde_json::from_str(&text).map_err(|e| bad(format!("{}: {e}", marker.display())))?;
        if old["hash"] != hash {
            return Err(bad(format!(
                "{} holds the results of another study (hash {}, this file's is {hash}): the study file changed since; use a new --out, or delete the directory to start over",
                dir.display(),
                old["hash"].as_str().unwrap_or("?")
            )));
        }
    }
    create_dir(&dir.join("points"))?;
    let text =
        std::fs::read(study_file).map_err(|e| bad(format!("{}: {e}", study_file.display())))?;
    write_atomic(&dir.join("study.toml"), &text)?;
    let m = serde_json::json!({"hash": hash, "name": study.name, "scenario": study.scenario});
    write_atomic(&marker, m.to_string().as_bytes())?;
    Ok(())
}

/// `recoater dem sweep`: runs the study's unfinished tasks and collects the
/// results.
///
/// # Errors
/// Exit code 2 for a bad study or a directory of another study; 1 when a
/// task failed (named, with its error) or the run was interrupted.
pub fn sweep(a: &SweepArgs) -> Result<String, Failure> {
    let study = Study::load(&a.study)?;
    prepare(&a.out, &a.study, &study)?;
    let tasks = study.tasks().map_err(bad)?;
    let hash = study.hash();
    let before = progress(&a.out, &tasks, &hash);
    let finished: std::collections::BTreeSet<usize> = before.done.iter().map(|r| r.task).collect();
    let todo: Vec<Task> = tasks
        .iter()
        .filter(|t| !finished.contains(&t.id))
        .cloned()
        .collect();
    eprintln!(
        "{}: {} points × {} seeds = {} tasks; {} finished before, {} to run",
        study.name,
        tasks.len() / study.seeds as usize,
        study.seeds,
        tasks.len(),
        finished.len(),
        todo.len()
    );
    let interrupted = match a.executor {
        Executor::Local => local::run(&a.out, &study, &todo, a.jobs)?,
        Executor::Slurm => slurm::run(&a.out, &study, &todo)?,
    };
    let after = progress(&a.out, &tasks, &hash);
    collect(&a.out, &study, &tasks, &after)?;
    let missing = tasks.len() - after.done.len() - after.failed.len();
    let mut msg = format!(
        "{} of {} tasks done ({} this run), {} failed{}; results in {}",
        after.done.len(),
        tasks.len(),
        after.done.len() - finished.len(),
        after.failed.len(),
        if missing > 0 {
            format!(", {missing} not run")
        } else {
            String::new()
        },
        a.out.join("results.csv").display()
    );
    if after.failed.is_empty() && missing == 0 && interrupted.is_none() {
        return Ok(msg);
    }
    for f in &after.failed {
        msg.push_str(&format!(
            "\n  task {} (point {}, seed {}; {}): {}",
            f.task,
            f.point,
            f.seed,
            describe(&f.params),
            f.error.as_deref().unwrap_or("failed")
        ));
    }
    if let Some(why) = interrupted {
        msg.push_str(&format!("\n{why}; run the same command again to finish"));
    } else if !after.failed.is_empty() || missing > 0 {
        msg.push_str("\nrun the same command again to rerun the failed and missing tasks alone");
    }
    Err(Failure {
        code: 1,
        message: msg,
    })
}

/// `recoater dem sweep-task`: runs one task and writes its result or error.
///
/// # Errors
/// Exit code 2 when the directory or task is not a study's; 1 when the
/// scenario failed (its error is written too).
pub fn task(a: &TaskArgs) -> Result<String, Failure> {
    let study = Study::load(&a.dir.join("study.toml"))?;
    let tasks = study.tasks().map_err(bad)?;
    let t = tasks.get(a.task).ok_or_else(|| {
        bad(format!(
            "task {}: the study has {} tasks",
            a.task,
            tasks.len()
        ))
    })?;
    let hash = study.hash();
    let start = std::time::Instant::now();
    let outcome = study
        .command(t, &a.dir.join("points"))
        .map_err(bad)
        .and_then(|cmd| crate::dem_cli::scenario_metrics(&cmd));
    let mut r = TaskResult {
        task: t.id,
        point: t.point,
        seed: t.seed,
        params: t.params.clone(),
        metrics: BTreeMap::new(),
        wall_time_s: start.elapsed().as_secs_f64(),
        error: None,
        study_hash: hash,
    };
    let bytes = |r: &TaskResult| serde_json::to_vec_pretty(r).expect("results serialize");
    match outcome {
        Ok(map) => {
            for (k, v) in map {
                if let Some(x) = v.as_f64() {
                    r.metrics.insert(k, x);
                }
            }
            if let Some(w) = r.metrics.remove("wall_time_s") {
                r.wall_time_s = w;
            }
            write_atomic(&result_path(&a.dir, t.id), &bytes(&r))?;
            let _ = std::fs::remove_file(error_path(&a.dir, t.id));
            Ok(format!("task {} done in {:.1} s", t.id, r.wall_time_s))
        }
        Err(f) => {
            r.error = Some(f.message.clone());
            write_atomic(&error_path(&a.dir, t.id), &bytes(&r))?;
            Err(Failure {
                code: 1,
                message: format!("task {}: {}", t.id, f.message),
            })
        }
    }
}

/// Writes `results.csv` (one row per task with a result), `summary.csv`
/// (mean and standard error per point) and the plots.
fn collect(dir: &Path, study: &Study, tasks: &[Task], p: &Progress) -> Result<(), Failure> {
    let keys: Vec<&String> = study.sweep.keys().collect();
    let io = |e: csv::Error| Failure {
        code: 1,
        message: format!("{}: {e}", dir.display()),
    };
    let mut done = p.done.clone();
    done.sort_by_key(|r| r.task);
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<String> = vec!["task".into(), "point".into(), "seed".into()];
    head.extend(keys.iter().map(|k| k.to_string()));
    head.extend(study.metrics.iter().cloned());
    head.push("wall_time_s".into());
    w.write_record(&head).map_err(io)?;
    for r in &done {
        let mut row = vec![r.task.to_string(), r.point.to_string(), r.seed.to_string()];
        row.extend(
            keys.iter()
                .map(|k| r.params.get(*k).map(value_text).unwrap_or_default()),
        );
        row.extend(
            study
                .metrics
                .iter()
                .map(|m| r.metrics.get(m).map(|v| format!("{v}")).unwrap_or_default()),
        );
        row.push(format!("{:.3}", r.wall_time_s));
        w.write_record(&row).map_err(io)?;
    }
    write_atomic(
        &dir.join("results.csv"),
        &w.into_inner().expect("in memory"),
    )?;
    let points = summary(study, tasks, &done);
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<String> = vec!["point".into()];
    head.extend(keys.iter().map(|k| k.to_string()));
    head.push("n".into());
    for m in &study.metrics {
        head.push(format!("{m}_mean"));
        head.push(format!("{m}_stderr"));
    }
    w.write_record(&head).map_err(io)?;
    for s in &points {
        let mut row = vec![s.point.to_string()];
        row.extend(
            keys.iter()
                .map(|k| s.params.get(*k).map(value_text).unwrap_or_default()),
        );
        row.push(s.n.to_string());
        for m in &study.metrics {
            let (mean, se) = s.stats.get(m).copied().unwrap_or((f64::NAN, f64::NAN));
            row.push(format!("{mean}"));
            row.push(format!("{se}"));
        }
        w.write_record(&row).map_err(io)?;
    }
    write_atomic(
        &dir.join("summary.csv"),
        &w.into_inner().expect("in memory"),
    )?;
    for plot in &study.plots {
        plot_summary(&dir.join(&plot.file), study, plot, &points)?;
    }
    Ok(())
}

/// One point's summary.
#[derive(Debug, Clone)]
pub struct PointSummary {
    /// Point number.
    pub point: usize,
    /// Its swept parameters.
    pub params: BTreeMap<String, toml::Value>,
    /// Seeds with a result.
    pub n: usize,
    /// Mean and standard error of the mean per metric (NaN without
    /// results; standard error 0 with one).
    pub stats: BTreeMap<String, (f64, f64)>,
}

/// Mean ± standard error per point over its seeds.
pub fn summary(study: &Study, tasks: &[Task], done: &[TaskResult]) -> Vec<PointSummary> {
    let mut out: Vec<PointSummary> = Vec::new();
    for t in tasks.iter().filter(|t| t.seed == 1) {
        let rs: Vec<&TaskResult> = done.iter().filter(|r| r.point == t.point).collect();
        let mut stats = BTreeMap::new();
        for m in &study.metrics {
            let v: Vec<f64> = rs
                .iter()
                .filter_map(|r| r.metrics.get(m).copied())
                .collect();
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let se = if v.len() > 1 {
                (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt()
            } else if v.len() == 1 {
                0.0
            } else {
                f64::NAN
            };
            stats.insert(m.clone(), (if v.is_empty() { f64::NAN } else { mean }, se));
        }
        out.push(PointSummary {
            point: t.point,
            params: t.params.clone(),
            n: rs.len(),
            stats,
        });
    }
    out
}

fn as_f64(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Integer(i) => Some(*i as f64),
        toml::Value::Float(f) => Some(*f),
        _ => None,
    }
}

/// The plot: one panel per metric, the metric's mean ± standard error
/// against `x`, one line per value of `lines`.
fn plot_summary(
    out: &Path,
    study: &Study,
    spec: &PlotSpec,
    points: &[PointSummary],
) -> Result<(), Failure> {
    use plotters::prelude::*;
    let other = |m: String| Failure {
        code: 1,
        message: m,
    };
    crate::plot::register_font().map_err(other)?;
    // Lines: the values of `lines` (or one line), in file order.
    let mut groups: Vec<(String, Vec<&PointSummary>)> = Vec::new();
    for p in points {
        let label = spec
            .lines
            .as_ref()
            .and_then(|l| p.params.get(l))
            .map(value_text)
            .unwrap_or_default();
        match groups.iter_mut().find(|g| g.0 == label) {
            Some(g) => g.1.push(p),
            None => groups.push((label, vec![p])),
        }
    }
    let n = spec.metrics.len().max(1);
    let root = SVGBackend::new(out, (900, 360 * n as u32)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let panels = root.split_evenly((n, 1));
        let palette = [
            RGBColor(31, 95, 191),
            RGBColor(209, 73, 91),
            RGBColor(46, 125, 50),
            RGBColor(178, 106, 0),
            RGBColor(106, 27, 154),
            RGBColor(90, 90, 90),
        ];
        for (panel, metric) in panels.iter().zip(&spec.metrics) {
            let mut pts: Vec<(f64, f64, f64)> = Vec::new();
            for p in points {
                let (Some(x), Some(&(m, se))) =
                    (p.params.get(&spec.x).and_then(as_f64), p.stats.get(metric))
                else {
                    continue;
                };
                if m.is_finite() {
                    pts.push((x, m, se));
                }
            }
            let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
                (a.0.min(p.0), a.1.max(p.0))
            });
            let (y0, y1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
                (a.0.min(p.1 - p.2), a.1.max(p.1 + p.2))
            });
            let (x0, x1) = if x0.is_finite() {
                (x0, x1.max(x0 + 1e-9))
            } else {
                (0.0, 1.0)
            };
            let (y0, y1) = if y0.is_finite() {
                (y0, y1.max(y0 + 1e-9))
            } else {
                (0.0, 1.0)
            };
            let (dx, dy) = (0.05 * (x1 - x0), 0.08 * (y1 - y0));
            let title = if spec.title.is_empty() {
                study.name.clone()
            } else {
                spec.title.clone()
            };
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("{title}: {metric}"), ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d((x0 - dx)..(x1 + dx), (y0 - dy)..(y1 + dy))?;
            chart
                .configure_mesh()
                .x_desc(spec.x.as_str())
                .y_desc(format!("{metric} (mean ± s.e.)"))
                .draw()?;
            for (k, (label, group)) in groups.iter().enumerate() {
                let color = palette[k % palette.len()];
                let mut line: Vec<(f64, f64, f64)> = group
                    .iter()
                    .filter_map(|p| {
                        let x = p.params.get(&spec.x).and_then(as_f64)?;
                        let &(m, se) = p.stats.get(metric)?;
                        m.is_finite().then_some((x, m, se))
                    })
                    .collect();
                line.sort_by(|a, b| a.0.total_cmp(&b.0));
                let name = match &spec.lines {
                    Some(l) => format!("{l} = {label}"),
                    None => metric.clone(),
                };
                chart
                    .draw_series(LineSeries::new(
                        line.iter().map(|p| (p.0, p.1)),
                        color.stroke_width(2),
                    ))?
                    .label(name)
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2))
                    });
                chart.draw_series(line.iter().map(|p| {
                    ErrorBar::new_vertical(p.0, p.1 - p.2, p.1, p.1 + p.2, color.filled(), 6)
                }))?;
            }
            chart
                .configure_series_labels()
                .border_style(BLACK)
                .background_style(WHITE)
                .draw()?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| other(format!("{}: {e}", out.display())))
}
