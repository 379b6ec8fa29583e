//! The one error type of the simulated devices, and how each HAL trait
//! classifies it.

use hal::piezo::{self, WriteRejection};
use hal::stepper::{self, MoveRejection};
use hal::{bridge, platform};

/// Errors of the simulated devices.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A move outside the limits.
    #[error(transparent)]
    Move(#[from] MoveRejection),
    /// An absolute move before homing.
    #[error("the axis is not homed; home it before an absolute move")]
    NotHomed,
    /// A piezo write outside the range or slew limit.
    #[error(transparent)]
    Write(#[from] WriteRejection),
    /// `read_block` before `start`.
    #[error("bridge acquisition is not started")]
    NotStarted,
    /// A layer thickness the platform cannot make.
    #[error("layer thickness {0} µm must be a positive number")]
    Layer(f64),
    /// The DEM window for a pass could not be run.
    #[error("DEM powder model: {0}")]
    Dem(String),
}

impl stepper::Error for SimError {
    fn kind(&self) -> stepper::ErrorKind {
        match self {
            SimError::Move(_) => stepper::ErrorKind::OutOfRange,
            SimError::NotHomed => stepper::ErrorKind::NotHomed,
            _ => stepper::ErrorKind::Other,
        }
    }
}

impl piezo::Error for SimError {
    fn kind(&self) -> piezo::ErrorKind {
        match self {
            SimError::Write(WriteRejection::Range { .. }) => piezo::ErrorKind::OutOfRange,
            SimError::Write(WriteRejection::Slew { .. }) => piezo::ErrorKind::SlewRate,
            _ => piezo::ErrorKind::Other,
        }
    }
}

impl bridge::Error for SimError {
    fn kind(&self) -> bridge::ErrorKind {
        match self {
            SimError::NotStarted => bridge::ErrorKind::NotStarted,
            _ => bridge::ErrorKind::Other,
        }
    }
}

impl platform::Error for SimError {
    fn kind(&self) -> platform::ErrorKind {
        match self {
            SimError::Layer(_) => platform::ErrorKind::OutOfRange,
            _ => platform::ErrorKind::Other,
        }
    }
}
