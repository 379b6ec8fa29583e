//! The open-loop blade positioner: hysteresis models of the two piezo
//! sides, their identification from sweeps, planning of voltages for target
//! heights (level or tilted), and the sweep/target/plan file formats.

pub mod eval;
pub mod files;
pub mod fit;
pub mod model;

use serde::{Deserialize, Serialize};

use fit::{Baselines, FitReport};
use model::PreisachSide;

/// A fitted two-sided positioner model with its memory state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PositionerModel {
    /// Content identifier of the fitted parameters.
    pub id: String,
    /// Left side.
    pub left: PreisachSide,
    /// Right side.
    pub right: PreisachSide,
    /// Fit quality, left side.
    pub fit_left: FitReport,
    /// Fit quality, right side.
    pub fit_right: FitReport,
    /// Thesis baselines, left side.
    pub baseline_left: Baselines,
    /// Thesis baselines, right side.
    pub baseline_right: Baselines,
}

/// A number for a message: fixed-point when modest, scientific otherwise.
fn short(v: f64) -> String {
    if v.abs() < 1e6 {
        format!("{v:.3}")
    } else {
        format!("{v:.3e}")
    }
}

/// A target outside what the blade can reach.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "{side} target {} µm is outside the achievable range {min_um:.3}..={max_um:.3} µm",
    short(*target_um)
)]
pub struct Unreachable {
    /// `left` or `right`.
    pub side: &'static str,
    /// The target.
    pub target_um: f64,
    /// Lowest reachable height.
    pub min_um: f64,
    /// Highest reachable height.
    pub max_um: f64,
}

/// Left and right DAQ voltages.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SideVolts {
    /// Left, V.
    pub left_v: f64,
    /// Right, V.
    pub right_v: f64,
}

impl PositionerModel {
    /// Builds the model from fitted sides, naming it by its parameters.
    pub fn new(
        left: (PreisachSide, FitReport, Baselines),
        right: (PreisachSide, FitReport, Baselines),
    ) -> Self {
        let mut m = Self {
            id: String::new(),
            left: left.0,
            right: right.0,
            fit_left: left.1,
            fit_right: right.1,
            baseline_left: left.2,
            baseline_right: right.2,
        };
        m.id = m.parameter_id();
        m
    }

    /// A stable identifier of the parameters (not of the memory state).
    pub fn parameter_id(&self) -> String {
        use std::hash::{Hash, Hasher};
        let mut hasher = std::collections::hash_map::DefaultHasher::new();
        for side in [&self.left, &self.right] {
            side.k.hash(&mut hasher);
            side.linear_um_per_v.to_bits().hash(&mut hasher);
            for w in &side.weights_um {
                w.to_bits().hash(&mut hasher);
            }
        }
        format!("pz-{:016x}", hasher.finish())
    }

    /// Highest level height both sides reach, µm.
    pub fn max_level_um(&self) -> f64 {
        self.left.stroke_um().min(self.right.stroke_um())
    }

    /// Voltages that put the left end at `left_um` and the right end at
    /// `right_um` from the current state, without changing it.
    ///
    /// # Errors
    /// [`Unreachable`] naming the side and its range.
    pub fn solve(&self, left_um: f64, right_um: f64) -> Result<SideVolts, Unreachable> {
        let l = self
            .left
            .inverse(left_um)
            .map_err(|(min_um, max_um)| Unreachable {
                side: "left",
                target_um: left_um,
                min_um,
                max_um,
            })?;
        let r = self
            .right
            .inverse(right_um)
            .map_err(|(min_um, max_um)| Unreachable {
                side: "right",
                target_um: right_um,
                min_um,
                max_um,
            })?;
        Ok(SideVolts {
            left_v: l,
            right_v: r,
        })
    }

    /// Records that `v` was applied; returns the predicted heights.
    pub fn apply(&mut self, v: SideVolts) -> (f64, f64) {
        (self.left.apply(v.left_v), self.right.apply(v.right_v))
    }

    /// Plans and applies one target: the voltages for it.
    ///
    /// # Errors
    /// [`Unreachable`]; the state is unchanged then.
    pub fn plan(&mut self, left_um: f64, right_um: f64) -> Result<SideVolts, Unreachable> {
        let v = self.solve(left_um, right_um)?;
        self.apply(v);
        Ok(v)
    }

    /// The predicted heights now (left, right), µm.
    pub fn heights_um(&self) -> (f64, f64) {
        (self.left.height_um(), self.right.height_um())
    }

    /// Forgets the history (after the 0 → 10 → 0 V wipe-out).
    pub fn wipe(&mut self) {
        self.left.wipe();
        self.right.wipe();
    }
}

/// Left and right targets for a blade at `height_um` with `tilt_um` =
/// right − left.
pub fn level_targets(height_um: f64, tilt_um: f64) -> (f64, f64) {
    (height_um - 0.5 * tilt_um, height_um + 0.5 * tilt_um)
}
