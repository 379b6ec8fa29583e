//! The driver's error type and how each case maps onto the stepper trait's
//! [`ErrorKind`], which is all the daemon looks at.

use crate::stepper::{self, ErrorKind, MachineState, MoveRejection};

use super::protocol::LineError;

/// Errors of the TinyG driver.
#[derive(Debug, Clone, thiserror::Error)]
pub enum TinygError {
    /// Target or feed outside the limits; nothing was sent.
    #[error(transparent)]
    Move(#[from] MoveRejection),
    /// An absolute move before homing.
    #[error("the axis is not homed; home it before an absolute move")]
    NotHomed,
    /// The board answered with a non-zero status code.
    #[error("TinyG refused {line:?}: status {code}: {message}")]
    Status {
        /// The line sent.
        line: String,
        /// Firmware status code.
        code: u64,
        /// Firmware message, if it gave one.
        message: String,
    },
    /// The board is in an alarm, shutdown or panic state.
    #[error("TinyG in {state:?} (status {code}): {message}")]
    Alarm {
        /// Machine state.
        state: MachineState,
        /// Firmware status code of the exception, 0 if none was reported.
        code: u64,
        /// Firmware message.
        message: String,
    },
    /// No response within the time allowed.
    #[error("no response from the TinyG: {0}")]
    Timeout(String),
    /// The serial link is down.
    #[error("TinyG link down: {0}")]
    Disconnected(String),
    /// A line the driver refuses to send.
    #[error(transparent)]
    Line(#[from] LineError),
}

impl stepper::Error for TinygError {
    fn kind(&self) -> ErrorKind {
        match self {
            TinygError::Move(_) => ErrorKind::OutOfRange,
            TinygError::NotHomed => ErrorKind::NotHomed,
            TinygError::Alarm { .. } => ErrorKind::Alarm,
            TinygError::Timeout(_) => ErrorKind::Timeout,
            TinygError::Disconnected(_) => ErrorKind::Disconnected,
            TinygError::Status { .. } => ErrorKind::Protocol,
            TinygError::Line(_) => ErrorKind::Other,
        }
    }
}
