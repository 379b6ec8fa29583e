//! `recoater dem sweep` and the hidden `recoater dem sweep-task`: the flags
//! of a parameter study (the study itself is [`crate::study`]), and which
//! of its errors are the input's (exit code 2) and which are not (1).

use std::path::PathBuf;

use super::Failure;
use crate::study::{self, StudyError};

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

/// The exit code of a study's error: 2 when the study file, its directory
/// or the task asked for is wrong (nothing ran), 1 otherwise.
fn failure(e: StudyError) -> Failure {
    let code = match e {
        StudyError::Read { .. }
        | StudyError::Parse { .. }
        | StudyError::Invalid { .. }
        | StudyError::Tasks(_)
        | StudyError::Marker { .. }
        | StudyError::OtherStudy { .. }
        | StudyError::NoSuchTask { .. }
        | StudyError::NoJobId => 2,
        StudyError::Io { .. }
        | StudyError::Write(_)
        | StudyError::Csv { .. }
        | StudyError::Font(_)
        | StudyError::Plot { .. }
        | StudyError::Binary { .. }
        | StudyError::Spawn(_)
        | StudyError::Log(_)
        | StudyError::Slurm(_)
        | StudyError::TaskFailed { .. }
        | StudyError::Unfinished(_) => 1,
    };
    Failure {
        code,
        message: e.to_string(),
    }
}

/// Runs `recoater dem sweep`.
///
/// # Errors
/// A [`Failure`]: 2 for a bad study or a directory of another study; 1
/// when a task failed or the run was interrupted.
pub fn sweep(a: &SweepArgs) -> Result<String, Failure> {
    study::sweep(&study::SweepOptions {
        study: a.study.clone(),
        out: a.out.clone(),
        executor: match a.executor {
            Executor::Local => study::Executor::Local,
            Executor::Slurm => study::Executor::Slurm,
        },
        jobs: a.jobs,
    })
    .map_err(failure)
}

/// Runs `recoater dem sweep-task`.
///
/// # Errors
/// A [`Failure`]: 2 when the directory or task is not a study's; 1 when
/// the scenario failed.
pub fn task(a: &TaskArgs) -> Result<String, Failure> {
    study::task(&a.dir, a.task).map_err(failure)
}
