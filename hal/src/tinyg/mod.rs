//! The TinyG (and g2core) driver: a [`Stepper`](crate::stepper::Stepper)
//! over a serial line, or over any byte stream a [`Connector`] yields.
//!
//! [`protocol`] is the pure protocol layer (framing, parsing, `stat`
//! tables, line checks). The link actor (`link`) owns the connection: the
//! connect sequence, a reader and a writer task per connection (realtime
//! characters jump the line queue), line-mode flow control, state tracking
//! from reports, the watchdog, resynchronisation and reconnection. The
//! [`TinyG`] handle talks to the actor and reads the state it keeps. See
//! `docs/tinyg.md`.

mod error;
mod handle;
mod link;
pub mod protocol;
mod settings;
mod state;

pub use error::TinygError;
pub use handle::TinyG;
pub use link::{Connector, SerialConnector, Transport};
pub use settings::TinygSettings;
