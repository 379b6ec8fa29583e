//! The simulated recoater: one coherent machine whose stepper, piezo
//! outputs, bridges and platforms implement the `hal` traits.
//!
//! All devices share one plant state: the axis kinematics ([`motion`]), the
//! piezo-and-lever hysteresis of each side ([`hysteresis`]), the powder bed
//! and the forces it puts on the blade ([`powder`]), and the flexures that
//! turn those forces into bridge signals ([`flexure`]). Time is a
//! [`hal::Clock`] that may run faster than wall time.
#![warn(missing_docs)]

pub mod defects;
pub mod flexure;
pub mod hysteresis;
pub mod motion;
pub mod powder;
pub mod powder_dem;
pub mod tinyg_emu;

mod devices;
mod error;
mod machine;
mod params;

pub use devices::{SimBridges, SimGauge, SimPiezo, SimPlatform, SimStepper};
pub use error::SimError;
pub use machine::{ExternalLoad, PlantSnapshot, SimMachine};
pub use params::{MachineSpec, SimParamError, SimParams, SimStepperKind};
