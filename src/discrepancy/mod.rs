//! The discrepancy workflow: loads a dataset of measured runs, fits the
//! project's base model, and names, fits and checks the missing effect.
//!
//! Every kind (positioner, force, powder) turns its runs into one
//! [`Problem`]: observations `y`, the base model's columns and each
//! candidate effect's columns, all linear in their parameters, so a base
//! fit, a candidate fit and a joint fit are the same least-squares problem
//! with different columns. The generic loop in [`analyse`] then runs: base
//! fit on the training runs → noise gate → candidates ranked by how much of
//! the residual their signature explains (ΔBIC) → joint fit with the
//! parameters already in the model → margin over the runner-up and
//! confusable pairs → held-out gap with a block-bootstrap interval → accept
//! greedily, or stop with `ambiguous` or `none`. Thresholds are the
//! constants re-exported here; docs/discrepancy.md explains them.
//!
//! Files: `dataset` (dataset.json), `problem` (the linear form), `stats`
//! (least squares, noise gate, bootstrap), `analyse` (the loop), `run`
//! (the command and the daemon's inline datasets), `error`; the kinds
//! `positioner`, `force`, `powder`; `report` and `synth`.

mod analyse;
mod dataset;
mod error;
mod problem;
mod run;
mod stats;

pub mod force;
pub mod positioner;
pub mod powder;
pub mod report;
pub mod synth;

pub use analyse::{
    Accepted, Analysis, Estimate, MIN_DELTA_BIC, MIN_HELDOUT_REDUCTION, RUNNER_UP_MARGIN, Rejected,
    Scored, Verdict, analyse, heldout_runs,
};
pub use dataset::{Dataset, Kind, Run, load_dataset};
pub use error::Error;
pub use problem::{
    Conditional, Confusion, Effect, ParamSpec, PlotUnits, Problem, Progress, problem, problem_with,
};
pub use run::{RunsError, dataset_from_runs, read_inline, run_cmd, run_cmd_with, run_inline};
pub use stats::{BOOTSTRAP, Fit, GATE_P, GATE_SHUFFLES, Gate, lstsq};
