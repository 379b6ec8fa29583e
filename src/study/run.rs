//! Running a study: preparing its directory, the sweep that runs the
//! unfinished tasks on an executor and collects the results, and the one
//! task an executor runs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::collect::collect;
use super::{CheckError, Study, StudyEngine, StudyError, Task, TaskResult, describe, local, slurm};
use crate::fsutil::write_atomic;

/// Where a study's tasks run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Executor {
    /// A pool of worker processes on this machine.
    Local,
    /// One Slurm job array, submitted with `sbatch` and followed with
    /// `squeue`/`sacct`.
    Slurm,
}

/// What `recoater dem sweep` was asked to do.
#[derive(Debug, Clone)]
pub struct SweepOptions {
    /// The study file.
    pub study: PathBuf,
    /// Output directory.
    pub out: PathBuf,
    /// Where the tasks run.
    pub executor: Executor,
    /// Tasks at once on this machine (default: the cores over the DEM
    /// threads per task).
    pub jobs: Option<usize>,
}

/// Creates `dir` and its parents.
pub(crate) fn create_dir(dir: &Path) -> Result<(), StudyError> {
    std::fs::create_dir_all(dir).map_err(|source| StudyError::Io {
        path: dir.into(),
        source,
    })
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
fn prepare(dir: &Path, study_file: &Path, study: &Study) -> Result<(), StudyError> {
    let hash = study.hash();
    let marker = dir.join("study.json");
    if let Ok(text) = std::fs::read_to_string(&marker) {
        let old: Value = serde_json::from_str(&text).map_err(|source| StudyError::Marker {
            path: marker.clone(),
            source,
        })?;
        if old["hash"] != hash {
            return Err(StudyError::OtherStudy {
                dir: dir.into(),
                found: old["hash"].as_str().unwrap_or("?").into(),
                hash,
            });
        }
    }
    create_dir(&dir.join("points"))?;
    let text = std::fs::read(study_file).map_err(|source| StudyError::Read {
        path: study_file.into(),
        source,
    })?;
    write_atomic(&dir.join("study.toml"), &text)?;
    let m = serde_json::json!({"hash": hash, "name": study.name, "scenario": study.scenario});
    write_atomic(&marker, m.to_string().as_bytes())?;
    Ok(())
}

/// `recoater dem sweep`: runs the study's unfinished tasks and collects the
/// results.
///
/// # Errors
/// A [`StudyError`]: a bad study or a directory of another study; tasks
/// that failed (named, with their errors) or did not run
/// ([`StudyError::Unfinished`]).
pub fn sweep(a: &SweepOptions) -> Result<String, StudyError> {
    let study = Study::load(&a.study)?;
    prepare(&a.out, &a.study, &study)?;
    let tasks = study.tasks().map_err(StudyError::Tasks)?;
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
    Err(StudyError::Unfinished(msg))
}

/// `recoater dem sweep-task`: runs task `number` of the study in `dir`
/// and writes its result or its error.
///
/// # Errors
/// A [`StudyError`]: the directory or task is not a study's; the scenario
/// failed ([`StudyError::TaskFailed`], its error written too).
pub fn task(dir: &Path, number: usize) -> Result<String, StudyError> {
    let study = Study::load(&dir.join("study.toml"))?;
    let tasks = study.tasks().map_err(StudyError::Tasks)?;
    let t = tasks.get(number).ok_or(StudyError::NoSuchTask {
        task: number,
        count: tasks.len(),
    })?;
    let hash = study.hash();
    let start = std::time::Instant::now();
    let outcome = scenario_metrics(&study, dir, t);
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
                // A yes/no measure (the funnel's `complete`) as 1 or 0.
                if let Some(x) = v.as_f64().or(v.as_bool().map(f64::from)) {
                    r.metrics.insert(k, x);
                }
            }
            if let Some(w) = r.metrics.remove("wall_time_s") {
                r.wall_time_s = w;
            }
            write_atomic(&result_path(dir, t.id), &bytes(&r))?;
            let _ = std::fs::remove_file(error_path(dir, t.id));
            Ok(format!("task {} done in {:.1} s", t.id, r.wall_time_s))
        }
        Err(error) => {
            r.error = Some(error.clone());
            write_atomic(&error_path(dir, t.id), &bytes(&r))?;
            Err(StudyError::TaskFailed { task: t.id, error })
        }
    }
}

/// Runs a task's scenario and returns its scalar metrics by name (what
/// `metrics.json` holds beside the parameters, the packing profile and the
/// stage times), or the error to record for it.
fn scenario_metrics(
    study: &Study,
    dir: &Path,
    t: &Task,
) -> Result<serde_json::Map<String, Value>, String> {
    let scenario = study
        .settings(t)
        .map_err(|e| e.to_string())?
        .scenario()
        .map_err(|e| e.to_string())?;
    let value = match study.engine {
        StudyEngine::Embedded => {
            let outcome = scenario.run(|_| {}).map_err(|e| e.0)?;
            serde_json::to_value(outcome.report()).expect("reports serialize")
        }
        StudyEngine::Liggghts => liggghts_metrics(study, dir, t, &scenario)?,
    };
    let Value::Object(mut map) = value else {
        unreachable!("reports are objects")
    };
    for k in ["params", "packing_bins", "stage_times"] {
        map.remove(k);
    }
    Ok(map)
}

/// A task on LIGGGHTS: the scenario exported to `DIR/liggghts/task-N/`,
/// run there on the study's MPI ranks, and its dump measured by the
/// embedded run's code; the same report fields as an embedded task.
fn liggghts_metrics(
    study: &Study,
    dir: &Path,
    t: &Task,
    scenario: &dem::Scenario,
) -> Result<Value, String> {
    use crate::liggghts::{self, Imported};
    let run = dir.join("liggghts").join(format!("task-{:06}", t.id));
    match scenario {
        dem::Scenario::Repose(p) => liggghts::export_repose(p, &run),
        dem::Scenario::Recoat(p) => liggghts::export_recoat(p, &run),
        dem::Scenario::Funnel(_) => {
            return Err(CheckError::EngineScenario(study.scenario).to_string());
        }
    }
    .map_err(|e| e.to_string())?;
    crate::crosscheck::Engine {
        ranks: study.slurm.tasks,
    }
    .run(&run)
    .map_err(|e| e.to_string())?;
    Ok(match liggghts::import(&run).map_err(|e| e.to_string())? {
        Imported::Repose(m) => serde_json::to_value(m),
        Imported::Recoat(m) => serde_json::to_value(m),
    }
    .expect("reports serialize"))
}
