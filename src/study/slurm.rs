//! The Slurm executor: one job array for the study's unfinished tasks
//! (array index = task number), written to `DIR/slurm/`, submitted with
//! `sbatch`, followed with `squeue` while it runs and `sacct` once it has
//! left the queue. Results arrive in `DIR/points/` as the array tasks
//! write them (the directory must be on a file system the nodes share).
//! A task that ended without a result is reported with its Slurm state and
//! the tail of its log; running the study again submits those alone.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use super::run::create_dir;
use super::{Study, StudyError, Task, error_path, result_path};
use crate::fsutil::write_atomic;

/// A Slurm command that did not do its job.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    /// The command cannot be started.
    #[error("`{command}` cannot run ({source}): is Slurm installed here?")]
    Missing {
        /// The command (`sbatch`).
        command: String,
        /// Why.
        source: std::io::Error,
    },
    /// The command ran and failed.
    #[error("`{command}` failed: {stderr}")]
    Failed {
        /// The command line.
        command: String,
        /// What it said on stderr.
        stderr: String,
    },
}

/// Runs a Slurm command; its stdout.
fn slurm(cmd: &str, args: &[&str]) -> Result<String, SlurmError> {
    let out = Command::new(cmd)
        .args(args)
        .output()
        .map_err(|source| SlurmError::Missing {
            command: cmd.into(),
            source,
        })?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        Err(SlurmError::Failed {
            command: format!("{cmd} {}", args.join(" ")),
            stderr: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        })
    }
}

/// Compresses task numbers into Slurm's array syntax (`0-5,8,10-11`).
pub fn array_spec(ids: &[usize]) -> String {
    let mut out = String::new();
    let mut k = 0;
    while k < ids.len() {
        let mut j = k;
        while j + 1 < ids.len() && ids[j + 1] == ids[j] + 1 {
            j += 1;
        }
        if !out.is_empty() {
            out.push(',');
        }
        if j == k {
            let _ = write!(out, "{}", ids[k]);
        } else {
            let _ = write!(out, "{}-{}", ids[k], ids[j]);
        }
        k = j + 1;
    }
    out
}

/// The batch script of the array.
pub fn script(dir: &Path, study: &Study, ids: &[usize], exe: &Path) -> String {
    let s = &study.slurm;
    let mut text = String::from("#!/bin/bash\n");
    let name: String = study
        .name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .take(40)
        .collect();
    let _ = writeln!(text, "#SBATCH --job-name=recoater-{name}");
    let _ = writeln!(text, "#SBATCH --array={}", array_spec(ids));
    if study.engine == super::StudyEngine::Liggghts {
        // The MPI ranks of each task's `mpirun`.
        let _ = writeln!(text, "#SBATCH --ntasks={}", s.tasks);
    }
    let _ = writeln!(text, "#SBATCH --cpus-per-task={}", s.cpus);
    let _ = writeln!(text, "#SBATCH --mem={}M", s.memory_mb);
    let _ = writeln!(text, "#SBATCH --time={}", s.time_limit);
    let _ = writeln!(
        text,
        "#SBATCH --output={}/slurm/logs/task-%a.out",
        dir.display()
    );
    if let Some(p) = &s.partition {
        let _ = writeln!(text, "#SBATCH --partition={p}");
    }
    if let Some(a) = &s.account {
        let _ = writeln!(text, "#SBATCH --account={a}");
    }
    let _ = writeln!(
        text,
        "exec '{}' dem sweep-task --dir '{}' --task \"$SLURM_ARRAY_TASK_ID\"",
        exe.display(),
        dir.display()
    );
    text
}

/// The array tasks still in the queue, by task number, with their state.
fn queued(job: &str) -> Result<BTreeMap<usize, String>, SlurmError> {
    // `%K` is the array index; a pending range shows as `3-5`.
    let text = slurm("squeue", &["-h", "-r", "-j", job, "-o", "%K %T"])?;
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let mut it = line.split_whitespace();
        let (Some(idx), Some(state)) = (it.next(), it.next()) else {
            continue;
        };
        if let Ok(i) = idx.parse() {
            out.insert(i, state.to_string());
        }
    }
    Ok(out)
}

/// Final states from the accounting, by task number, when the cluster
/// keeps accounts.
fn accounted(job: &str) -> BTreeMap<usize, String> {
    let Ok(text) = slurm(
        "sacct",
        &["-n", "-P", "-X", "-j", job, "--format=JobID,State,ExitCode"],
    ) else {
        return BTreeMap::new();
    };
    text.lines()
        .filter_map(|l| {
            let mut f = l.split('|');
            let id = f.next()?;
            let state = f.next()?;
            let code = f.next().unwrap_or("");
            let idx = id.split_once('_')?.1.parse().ok()?;
            Some((idx, format!("{state} (exit {code})")))
        })
        .collect()
}

fn log_tail(path: &Path, lines: usize) -> String {
    std::fs::read_to_string(path)
        .map(|t| {
            let all: Vec<&str> = t.lines().collect();
            all[all.len().saturating_sub(lines)..].join(" | ")
        })
        .unwrap_or_else(|_| "no log".into())
}

/// Submits the array for `todo` and follows it to the end. Returns a note
/// when tasks ended without a result.
///
/// # Errors
/// A [`StudyError`] when Slurm refuses the job or cannot be reached.
pub fn run(dir: &Path, study: &Study, todo: &[Task]) -> Result<Option<String>, StudyError> {
    if todo.is_empty() {
        return Ok(None);
    }
    let dir = dir.canonicalize().map_err(|source| StudyError::Io {
        path: dir.into(),
        source,
    })?;
    let exe = std::env::current_exe().map_err(|source| StudyError::Binary {
        context: "the recoater binary",
        source,
    })?;
    let sdir = dir.join("slurm");
    create_dir(&sdir.join("logs"))?;
    let ids: Vec<usize> = todo.iter().map(|t| t.id).collect();
    for &id in &ids {
        let _ = std::fs::remove_file(error_path(&dir, id));
    }
    let batch = sdir.join("study.sbatch");
    write_atomic(&batch, script(&dir, study, &ids, &exe).as_bytes())?;
    let job = slurm("sbatch", &["--parsable", &batch.display().to_string()])?
        .trim()
        .split(';')
        .next()
        .unwrap_or("")
        .to_string();
    if job.is_empty() {
        return Err(StudyError::NoJobId);
    }
    let mut jobs: Vec<String> = std::fs::read_to_string(sdir.join("jobs.txt"))
        .map(|t| t.lines().map(str::to_string).collect())
        .unwrap_or_default();
    jobs.push(format!("{job} {}", array_spec(&ids)));
    write_atomic(&sdir.join("jobs.txt"), (jobs.join("\n") + "\n").as_bytes())?;
    eprintln!(
        "slurm: job {job}, {} array task(s), script {}",
        ids.len(),
        batch.display()
    );
    let start = Instant::now();
    let poll = Duration::from_secs_f64(study.slurm.poll_s.max(0.2));
    let mut last = String::new();
    loop {
        let q = queued(&job)?;
        let done = ids
            .iter()
            .filter(|&&i| result_path(&dir, i).exists())
            .count();
        let failed = ids
            .iter()
            .filter(|&&i| error_path(&dir, i).exists())
            .count();
        let pending = q.values().filter(|s| s.as_str() == "PENDING").count();
        let running = q.len() - pending;
        let line = format!(
            "slurm job {job}: {done} done, {running} running, {pending} pending, {failed} failed ({:.0} s)",
            start.elapsed().as_secs_f64()
        );
        if line != last {
            eprintln!("{line}");
            last = line;
        }
        if q.is_empty() {
            break;
        }
        std::thread::sleep(poll);
    }
    // Tasks that left the queue without a result: their state and log.
    let missing: Vec<usize> = ids
        .iter()
        .copied()
        .filter(|&i| !result_path(&dir, i).exists())
        .collect();
    if missing.is_empty() {
        return Ok(None);
    }
    let states = accounted(&job);
    let mut note = format!(
        "slurm job {job}: {} task(s) ended without a result",
        missing.len()
    );
    for i in &missing {
        let state = states
            .get(i)
            .cloned()
            .unwrap_or_else(|| "state unknown (no accounting)".into());
        let log = log_tail(&sdir.join("logs").join(format!("task-{i}.out")), 3);
        let _ = write!(note, "\n  task {i}: {state}; log: {log}");
    }
    Ok(Some(note))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn array_ranges_are_compressed() {
        assert_eq!(array_spec(&[0, 1, 2, 3, 5, 7, 8]), "0-3,5,7-8");
        assert_eq!(array_spec(&[4]), "4");
        assert_eq!(array_spec(&[]), "");
    }
}
