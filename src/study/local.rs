//! The local executor: a bounded pool of task processes on this machine,
//! with a progress bar (done / running / failed, ETA). Ctrl-C (or SIGTERM)
//! stops starting tasks and ends the running ones; their results were
//! never written, so a rerun runs them again.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::run::create_dir;
use super::{Study, StudyError, Task, error_path, result_path};

/// Set by the signal handler; the pool checks it between polls.
fn stop_flag() -> Arc<AtomicBool> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    FLAG.get_or_init(|| {
        let f = Arc::new(AtomicBool::new(false));
        let g = Arc::clone(&f);
        // A second handler cannot be installed; then Ctrl-C ends the
        // process the default way, which leaves no partial result either.
        let _ = ctrlc::set_handler(move || g.store(true, Ordering::SeqCst));
        f
    })
    .clone()
}

/// Runs `todo` with at most `jobs` tasks at once (default: cores over the
/// study's DEM threads). Returns why it stopped early, if it did.
///
/// # Errors
/// A [`StudyError`] when a task process cannot be started.
pub fn run(
    dir: &Path,
    study: &Study,
    todo: &[Task],
    jobs: Option<usize>,
) -> Result<Option<String>, StudyError> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per_task = match study.engine {
        super::StudyEngine::Embedded => study.threads,
        super::StudyEngine::Liggghts => study.slurm.tasks as usize,
    };
    let jobs = jobs.unwrap_or(cores / per_task.max(1)).max(1);
    let exe = std::env::current_exe().map_err(|source| StudyError::Binary {
        context: "cannot find the recoater binary",
        source,
    })?;
    let logs = dir.join("logs");
    create_dir(&logs)?;
    let stop = stop_flag();
    stop.store(false, Ordering::SeqCst);
    let bar = indicatif::ProgressBar::new(todo.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} tasks · {msg} · {elapsed} elapsed, ETA {eta}",
        )
        .expect("valid template"),
    );
    let start = Instant::now();
    let mut queue = todo.iter();
    let mut running: Vec<(usize, Child)> = Vec::new();
    let (mut done, mut failed) = (0usize, 0usize);
    let spawn = |t: &Task| -> Result<Child, StudyError> {
        let log = std::fs::File::create(logs.join(format!("task-{:06}.log", t.id))).map_err(
            |source| StudyError::Io {
                path: logs.clone(),
                source,
            },
        )?;
        Command::new(&exe)
            .args(["dem", "sweep-task", "--dir"])
            .arg(dir)
            .args(["--task", &t.id.to_string()])
            .stdin(Stdio::null())
            .stdout(log.try_clone().map_err(StudyError::Log)?)
            .stderr(log)
            .spawn()
            .map_err(StudyError::Spawn)
    };
    let mut interrupted = None;
    loop {
        if stop.load(Ordering::SeqCst) {
            let n = running.len();
            for (_, c) in &mut running {
                let _ = c.kill();
            }
            for (_, c) in &mut running {
                let _ = c.wait();
            }
            running.clear();
            interrupted = Some(format!(
                "interrupted: {n} running task(s) abandoned, {} not started",
                queue.len()
            ));
            break;
        }
        while running.len() < jobs {
            let Some(t) = queue.next() else { break };
            // A stale error of an earlier run is replaced by this run's.
            let _ = std::fs::remove_file(error_path(dir, t.id));
            running.push((t.id, spawn(t)?));
        }
        if running.is_empty() {
            break;
        }
        let mut k = 0;
        while k < running.len() {
            match running[k].1.try_wait() {
                Ok(Some(_)) => {
                    let (id, _) = running.swap_remove(k);
                    if result_path(dir, id).exists() {
                        done += 1;
                    } else {
                        failed += 1;
                    }
                    bar.inc(1);
                }
                Ok(None) => k += 1,
                Err(_) => {
                    running.swap_remove(k);
                    failed += 1;
                    bar.inc(1);
                }
            }
        }
        bar.set_message(format!(
            "{done} done, {} running, {failed} failed",
            running.len()
        ));
        std::thread::sleep(Duration::from_millis(50));
    }
    bar.finish_and_clear();
    eprintln!(
        "local: {done} done, {failed} failed in {:.1} s with {jobs} worker(s)",
        start.elapsed().as_secs_f64()
    );
    Ok(interrupted)
}
