//! A height gauge on the blade mount (the thesis used a Keyence LJ-G5000
//! laser profilometer): used only to identify the positioner, never in the
//! loop. Synchronous: one reading is quick.

/// Why a reading failed.
#[derive(Debug, Clone, thiserror::Error)]
#[error("height gauge: {0}")]
pub struct GaugeError(pub String);

/// Reads the heights of the blade mount's left and right ends, µm down.
pub trait HeightGauge: Send {
    /// One reading (left, right), µm, positive = down.
    ///
    /// # Errors
    /// [`GaugeError`] if the gauge cannot be read.
    fn read_um(&mut self) -> Result<(f64, f64), GaugeError>;
}
