//! Blade-height models of one piezo side: the hysteresis model used for
//! positioning and the thesis's linear baselines. Pure code.
//!
//! The hysteresis model is a discrete Preisach model whose hysterons ramp
//! over one grid cell instead of jumping: on a `k × k` triangular grid of
//! cells over 0–10 V, the hysteron of cell (i, j) — up-switching in input
//! cell i, down-switching in cell j ≤ i — has a state f ∈ [0, 1]. Rising
//! through cell i, f = max(f, u); falling through cell j, f = min(f, u),
//! with u the position inside the cell. Height = a·v + Σ μᵢⱼ fᵢⱼ (+ creep),
//! with a ≥ 0 and μ ≥ 0, so the model is continuous, piecewise linear and
//! strictly increasing in v from any state: its inverse exists, is unique,
//! and is found cell by cell without iteration over the history.

use serde::{Deserialize, Serialize};

/// Full-scale DAQ voltage.
pub const FULL_SCALE_V: f64 = 10.0;

/// The hysteresis model of one side, with its memory state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreisachSide {
    /// Cells per axis of the threshold grid.
    pub k: usize,
    /// Reversible slope, µm per DAQ volt.
    pub linear_um_per_v: f64,
    /// Hysteron weights μᵢⱼ, µm, row-major over the triangle j ≤ i.
    pub weights_um: Vec<f64>,
    /// Relative creep per decade of time after a step (0 = none).
    pub creep_per_decade: f64,
    /// Hysteron states fᵢⱼ (the memory), same layout as `weights_um`.
    pub state: Vec<f64>,
    /// The input now, V.
    pub input_v: f64,
}

/// Index of cell (i, j), j ≤ i, in the triangular layout.
pub fn tri(i: usize, j: usize) -> usize {
    i * (i + 1) / 2 + j
}

/// Number of hysterons on a `k`-cell grid.
pub fn hysterons(k: usize) -> usize {
    k * (k + 1) / 2
}

impl PreisachSide {
    /// A model with the given weights, at 0 V with every hysteron off.
    pub fn new(k: usize, linear_um_per_v: f64, weights_um: Vec<f64>) -> Self {
        assert_eq!(weights_um.len(), hysterons(k));
        Self {
            k,
            linear_um_per_v,
            weights_um,
            creep_per_decade: 0.0,
            state: vec![0.0; hysterons(k)],
            input_v: 0.0,
        }
    }

    fn cell_v(&self) -> f64 {
        FULL_SCALE_V / self.k as f64
    }

    /// Forgets the history: the state after 0 V → 10 V → 0 V (every
    /// hysteron off, input 0 V).
    pub fn wipe(&mut self) {
        self.state.iter_mut().for_each(|f| *f = 0.0);
        self.input_v = 0.0;
    }

    /// Height now, µm.
    pub fn height_um(&self) -> f64 {
        self.linear_um_per_v * self.input_v
            + self
                .weights_um
                .iter()
                .zip(&self.state)
                .map(|(w, f)| w * f)
                .sum::<f64>()
    }

    /// Applies input `v` (clamped to 0–10 V) and returns the height.
    pub fn apply(&mut self, v: f64) -> f64 {
        Self::step_state(self.k, &mut self.state, self.input_v, v);
        self.input_v = v.clamp(0.0, FULL_SCALE_V);
        self.height_um()
    }

    /// Moves hysteron states `state` from input `from` to input `to`.
    pub fn step_state(k: usize, state: &mut [f64], from: f64, to: f64) {
        let to = to.clamp(0.0, FULL_SCALE_V);
        let dv = FULL_SCALE_V / k as f64;
        if to > from {
            let first = ((from / dv).floor() as usize).min(k - 1);
            let last = ((to / dv).floor() as usize).min(k - 1);
            for i in first..=last {
                let u = ((to - i as f64 * dv) / dv).clamp(0.0, 1.0);
                for j in 0..=i {
                    let f = &mut state[tri(i, j)];
                    *f = f.max(u);
                }
            }
        } else if to < from {
            let first = ((to / dv).floor() as usize).min(k - 1);
            let last = ((from / dv).floor() as usize).min(k - 1);
            for j in first..=last {
                let u = ((to - j as f64 * dv) / dv).clamp(0.0, 1.0);
                for i in j..k {
                    let f = &mut state[tri(i, j)];
                    *f = f.min(u);
                }
            }
        }
    }

    /// The height that input `v` would give from the current state,
    /// without changing it.
    pub fn predict(&self, v: f64) -> f64 {
        let mut s = self.clone();
        s.apply(v)
    }

    /// The input that reaches `target_um` from the current state, or the
    /// reachable range if it cannot be reached. From any state, 0 V gives 0
    /// and 10 V gives the full stroke, so the range is the same always.
    pub fn inverse(&self, target_um: f64) -> Result<f64, (f64, f64)> {
        let range = (0.0, self.stroke_um());
        if !(target_um.is_finite() && target_um >= range.0 - 1e-9 && target_um <= range.1 + 1e-9) {
            return Err(range);
        }
        let y0 = self.height_um();
        let dv = self.cell_v();
        let v0 = self.input_v;
        if (target_um - y0).abs() < 1e-12 {
            return Ok(v0);
        }
        let rising = target_um > y0;
        let mut y = y0;
        let mut v = v0;
        // Walk cell by cell; inside the cell that holds the target, the
        // height is piecewise linear in v and is solved by bisection over
        // that cell's hysterons only.
        loop {
            let cell = if rising {
                ((v / dv).floor() as usize).min(self.k - 1)
            } else {
                let c = (v / dv).ceil() as usize;
                c.saturating_sub(1).min(self.k - 1)
            };
            let (lo, hi) = (cell as f64 * dv, (cell + 1) as f64 * dv);
            let edge = if rising { hi } else { lo };
            let y_edge = self.cell_height(y, v, edge, cell, rising);
            let crossed = if rising {
                y_edge >= target_um
            } else {
                y_edge <= target_um
            };
            if crossed || (rising && edge >= FULL_SCALE_V) || (!rising && edge <= 0.0) {
                // Bisection inside [v, edge]: monotone in v.
                let (mut a_v, mut b_v) = if rising { (v, edge) } else { (edge, v) };
                for _ in 0..40 {
                    let m = 0.5 * (a_v + b_v);
                    let ym = self.cell_height(y, v, m, cell, rising);
                    // Height increases with v on both branches.
                    if ym < target_um {
                        a_v = m;
                    } else {
                        b_v = m;
                    }
                }
                return Ok(0.5 * (a_v + b_v));
            }
            y = y_edge;
            v = edge;
        }
    }

    /// Height when the input moves from `v` (height `y`) to `to`, both in
    /// cell `cell`. Only that cell's row (rising) or column (falling) can
    /// switch, and those hysterons are still in their current state, since
    /// motion in the cells passed before does not touch them.
    fn cell_height(&self, y: f64, v: f64, to: f64, cell: usize, rising: bool) -> f64 {
        let dv = self.cell_v();
        let u_to = ((to - cell as f64 * dv) / dv).clamp(0.0, 1.0);
        let u_v = ((v - cell as f64 * dv) / dv).clamp(0.0, 1.0);
        let mut dy = self.linear_um_per_v * (to - v);
        if rising {
            for j in 0..=cell {
                let idx = tri(cell, j);
                let f = self.state[idx];
                dy += self.weights_um[idx] * (f.max(u_to) - f.max(u_v));
            }
        } else {
            for i in cell..self.k {
                let idx = tri(i, cell);
                let f = self.state[idx];
                dy += self.weights_um[idx] * (f.min(u_to) - f.min(u_v));
            }
        }
        y + dy
    }

    /// Height at 10 V from any state, µm.
    pub fn stroke_um(&self) -> f64 {
        self.linear_um_per_v * FULL_SCALE_V + self.weights_um.iter().sum::<f64>()
    }
}
