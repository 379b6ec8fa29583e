//! The powder pistons: the build platform that drops by one layer before a
//! pass, and the supply platform that rises to dose powder for it.
//!
//! On the HAMR machine the pistons are moved by the print workflow, outside
//! the recoater; [`ExternalPlatform`] stands for that case. The simulated
//! machine moves its own.

use std::future::Future;

/// What kind of failure a platform reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ErrorKind {
    /// A layer thickness the platform cannot make.
    OutOfRange,
    /// The device is gone.
    Disconnected,
    /// Anything else.
    Other,
}

/// A platform error.
pub trait Error: std::error::Error + Send + Sync + 'static {
    /// The category of this error, for generic handling.
    fn kind(&self) -> ErrorKind;
}

/// Names a driver's error type.
pub trait ErrorType {
    /// The driver's own error.
    type Error: Error;
}

/// The build and supply pistons.
pub trait Platform: ErrorType + Send {
    /// Lowers the build platform by `layer_um` and doses powder for it.
    /// Returns when the pistons are in place.
    ///
    /// # Errors
    /// [`ErrorKind::OutOfRange`] for a non-positive or non-finite thickness.
    fn prepare_layer(
        &mut self,
        layer_um: f64,
    ) -> impl Future<Output = Result<(), Self::Error>> + Send;

    /// Told the pass that follows: its layer and blade velocity, before
    /// the blade moves. Real pistons need nothing from it and the provided
    /// method does nothing; a simulated machine prepares the powder's
    /// response to that pass here (it may take seconds).
    ///
    /// # Errors
    /// Whatever the preparation reports; the pass should not start.
    fn prepare_pass(
        &mut self,
        layer_um: f64,
        velocity_mm_s: f64,
    ) -> impl Future<Output = Result<(), Self::Error>> + Send {
        let _ = (layer_um, velocity_mm_s);
        async { Ok(()) }
    }
}

/// Pistons that something outside this daemon positions (the print
/// workflow, or the operator). `prepare_layer` only checks and logs.
#[derive(Debug, Default, Clone)]
pub struct ExternalPlatform {
    last_layer_um: Option<f64>,
}

impl ExternalPlatform {
    /// The layer thickness of the last `prepare_layer` call.
    pub fn last_layer_um(&self) -> Option<f64> {
        self.last_layer_um
    }
}

/// The error of [`ExternalPlatform`].
#[derive(Debug, thiserror::Error)]
#[error("layer thickness {0} µm must be a positive number")]
pub struct BadLayer(pub f64);

impl Error for BadLayer {
    fn kind(&self) -> ErrorKind {
        ErrorKind::OutOfRange
    }
}

impl ErrorType for ExternalPlatform {
    type Error = BadLayer;
}

impl Platform for ExternalPlatform {
    async fn prepare_layer(&mut self, layer_um: f64) -> Result<(), BadLayer> {
        if !(layer_um.is_finite() && layer_um > 0.0) {
            return Err(BadLayer(layer_um));
        }
        self.last_layer_um = Some(layer_um);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn external_platform_checks_the_thickness() {
        let mut p = ExternalPlatform::default();
        assert!(p.prepare_layer(0.0).await.is_err());
        assert!(p.prepare_layer(f64::NAN).await.is_err());
        assert_eq!(p.last_layer_um(), None);
        p.prepare_layer(50.0).await.unwrap();
        assert_eq!(p.last_layer_um(), Some(50.0));
    }
}
