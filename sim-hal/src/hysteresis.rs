//! The simulated piezo-and-lever plant: blade-mount displacement from the
//! DAQ voltage, with rate-independent hysteresis.
//!
//! The displacement is a reversible linear part plus a discrete Preisach
//! model: a triangle of relays with up-threshold α and down-threshold β ≤ α
//! on a regular grid over the input range, all of equal weight. At 0 V every
//! relay is off and at full scale every relay is on, so the major loop is
//! closed and ends at the measured stroke; in between, rising and falling
//! paths differ and minor loops are remembered.

/// One side's plant.
#[derive(Debug, Clone)]
pub struct PreisachPlant {
    stroke_um: f64,
    hysteretic_fraction: f64,
    full_scale_v: f64,
    /// (α, β, state) for every relay.
    relays: Vec<(f64, f64, bool)>,
    input_v: f64,
}

impl PreisachPlant {
    /// A plant with displacement `stroke_um` at `full_scale_v`, of which the
    /// share `hysteretic_fraction` (0..=1) comes from the relays, using an
    /// `n`-by-`n` threshold grid; starts at 0 V with every relay off.
    pub fn new(stroke_um: f64, hysteretic_fraction: f64, full_scale_v: f64, n: usize) -> Self {
        let n = n.max(1);
        let step = full_scale_v / n as f64;
        let mut relays = Vec::with_capacity(n * (n + 1) / 2);
        for i in 0..n {
            for j in 0..=i {
                relays.push(((i as f64 + 0.5) * step, (j as f64 + 0.5) * step, false));
            }
        }
        Self {
            stroke_um,
            hysteretic_fraction: hysteretic_fraction.clamp(0.0, 1.0),
            full_scale_v,
            relays,
            input_v: 0.0,
        }
    }

    /// Applies input `v` (V at the DAQ) and returns the displacement, µm
    /// (positive = blade down).
    pub fn apply(&mut self, v: f64) -> f64 {
        for (alpha, beta, on) in &mut self.relays {
            if v >= *alpha {
                *on = true;
            } else if v <= *beta {
                *on = false;
            }
        }
        self.input_v = v;
        self.displacement_um()
    }

    /// The displacement for the current input and relay states, µm.
    pub fn displacement_um(&self) -> f64 {
        let on = self.relays.iter().filter(|r| r.2).count() as f64;
        let frac = on / self.relays.len() as f64;
        let h = self.hysteretic_fraction;
        self.stroke_um * ((1.0 - h) * self.input_v / self.full_scale_v + h * frac)
    }

    /// The last applied input, V.
    pub fn input_v(&self) -> f64 {
        self.input_v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn major_loop_is_closed_and_reaches_the_stroke() {
        let mut p = PreisachPlant::new(63.8, 0.15, 10.0, 40);
        assert_eq!(p.apply(0.0), 0.0);
        assert!((p.apply(10.0) - 63.8).abs() < 1e-9);
        assert!(p.apply(0.0).abs() < 1e-9);
    }

    #[test]
    fn falling_branch_lies_above_rising_branch() {
        let mut p = PreisachPlant::new(72.5, 0.15, 10.0, 40);
        let up = p.apply(5.0);
        p.apply(10.0);
        let down = p.apply(5.0);
        // Uniform relay density: the loop width at mid-range is half the
        // hysteretic share, 0.5 · 0.15 · 72.5 = 5.44 µm (grid error < 0.2 µm).
        let width = down - up;
        assert!((width - 0.5 * 0.15 * 72.5).abs() < 0.2, "width {width}");
    }

    #[test]
    fn minor_loops_return_to_their_start() {
        let mut p = PreisachPlant::new(70.0, 0.2, 10.0, 40);
        p.apply(8.0);
        let a = p.apply(4.0);
        p.apply(6.0);
        let b = p.apply(4.0);
        assert!((a - b).abs() < 1e-9, "wiping-out property: {a} vs {b}");
    }
}
