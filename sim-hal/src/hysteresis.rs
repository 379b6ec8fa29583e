//! The simulated piezo-and-lever plant of one side: blade-mount displacement
//! from the DAQ voltage, with rate-independent hysteresis, creep, and a
//! profilometer-like sensor.
//!
//! The displacement is a reversible linear part plus a Preisach model of
//! hard relays (up-threshold α, down-threshold β ≤ α) on a fine regular
//! grid over the input range. The relay density is not uniform: it peaks at
//! a loop width α − β of about 3 V and grows with α, and its total is set so
//! that the major loop is `width_fraction` of the stroke wide at mid-range.
//! At 0 V every relay is off and at full scale every relay is on, so the
//! major loop is closed; minor loops are remembered and wiped out as in a
//! real stack. After every change of input the displacement creeps on,
//! about logarithmically in time from 0.1 s to 10 s: three first-order lags
//! with time constants a decade apart, one per decade. Creep follows the
//! static displacement both ways, so reversals do not make it drift.

/// One side's plant.
#[derive(Debug, Clone)]
pub struct PreisachPlant {
    stroke_um: f64,
    hysteretic_share: f64,
    full_scale_v: f64,
    /// (α, β, weight, state) for every relay; weights sum to 1.
    relays: Vec<(f64, f64, f64, bool)>,
    input_v: f64,
    creep_per_decade: f64,
    /// States of the creep lags (they follow the static displacement), µm.
    creep_lags_um: [f64; CREEP_TAUS_S.len()],
    /// Time of the last input change, s.
    last_step_s: f64,
}

/// Time constants of the creep lags, s.
const CREEP_TAUS_S: [f64; 3] = [0.1, 1.0, 10.0];

fn density(alpha: f64, beta: f64, fs: f64) -> f64 {
    let w = (alpha - beta) / fs * 10.0;
    (-(w - 3.0).powi(2) / (2.0 * 2.0f64.powi(2))).exp() * (1.0 + 0.3 * alpha / fs)
}

impl PreisachPlant {
    /// A plant with displacement `stroke_um` at `full_scale_v`, a major
    /// loop `width_fraction` of the stroke wide at mid-range, on an
    /// `n`-by-`n` relay grid; starts at 0 V, every relay off, no creep.
    pub fn new(stroke_um: f64, width_fraction: f64, full_scale_v: f64, n: usize) -> Self {
        let n = n.max(1);
        let step = full_scale_v / n as f64;
        let mut relays = Vec::with_capacity(n * (n + 1) / 2);
        for i in 0..n {
            for j in 0..=i {
                let (a, b) = ((i as f64 + 0.5) * step, (j as f64 + 0.5) * step);
                relays.push((a, b, density(a, b, full_scale_v), false));
            }
        }
        let total: f64 = relays.iter().map(|r| r.2).sum();
        relays.iter_mut().for_each(|r| r.2 /= total);
        let mut p = Self {
            stroke_um,
            hysteretic_share: 0.0,
            full_scale_v,
            relays,
            input_v: 0.0,
            creep_per_decade: 0.0,
            creep_lags_um: [0.0; CREEP_TAUS_S.len()],
            last_step_s: 0.0,
        };
        // Loop width of the relays alone at mid-range, as a share of their
        // weight; scale the hysteretic share to the width wanted.
        let mid = 0.5 * full_scale_v;
        p.set_relays(mid);
        let up = p.relay_fraction();
        p.set_relays(full_scale_v);
        p.set_relays(mid);
        let down = p.relay_fraction();
        p.set_relays(0.0);
        p.hysteretic_share = (width_fraction / (down - up).max(1e-9)).clamp(0.0, 1.0);
        p
    }

    /// Adds creep of about `per_decade` of a step per decade of time after
    /// it (0.1 s to 10 s).
    pub fn with_creep(mut self, per_decade: f64) -> Self {
        self.creep_per_decade = per_decade.max(0.0);
        self
    }

    fn set_relays(&mut self, v: f64) {
        for (alpha, beta, _, on) in &mut self.relays {
            if v >= *alpha {
                *on = true;
            } else if v <= *beta {
                *on = false;
            }
        }
    }

    fn relay_fraction(&self) -> f64 {
        self.relays.iter().filter(|r| r.3).map(|r| r.2).sum()
    }

    fn static_um(&self) -> f64 {
        let h = self.hysteretic_share;
        self.stroke_um * ((1.0 - h) * self.input_v / self.full_scale_v + h * self.relay_fraction())
    }

    fn lags_at(&self, t_s: f64) -> [f64; CREEP_TAUS_S.len()] {
        let y = self.static_um();
        let dt = (t_s - self.last_step_s).max(0.0);
        let mut z = self.creep_lags_um;
        for (zk, tau) in z.iter_mut().zip(CREEP_TAUS_S) {
            *zk = y + (*zk - y) * (-dt / tau).exp();
        }
        z
    }

    /// Applies input `v` (V at the DAQ) at time `t_s` and returns the
    /// displacement, µm (positive = blade down).
    pub fn apply_at(&mut self, v: f64, t_s: f64) -> f64 {
        if v != self.input_v {
            self.creep_lags_um = self.lags_at(t_s);
            self.last_step_s = t_s;
            self.set_relays(v);
            self.input_v = v;
        }
        self.displacement_at(t_s)
    }

    /// Applies input `v` at the time of the last change (no creep time).
    pub fn apply(&mut self, v: f64) -> f64 {
        self.apply_at(v, self.last_step_s)
    }

    /// The displacement at time `t_s`, µm.
    pub fn displacement_at(&self, t_s: f64) -> f64 {
        let creep: f64 = self.lags_at(t_s).iter().sum();
        self.static_um() + self.creep_per_decade * creep
    }

    /// The displacement at the time of the last change, µm.
    pub fn displacement_um(&self) -> f64 {
        self.displacement_at(self.last_step_s)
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
        let mut p = PreisachPlant::new(63.8, 0.10, 10.0, 60);
        assert_eq!(p.apply(0.0), 0.0);
        assert!((p.apply(10.0) - 63.8).abs() < 1e-9);
        assert!(p.apply(0.0).abs() < 1e-9);
    }

    #[test]
    fn the_loop_is_the_width_asked_for_at_mid_range() {
        let mut p = PreisachPlant::new(72.5, 0.10, 10.0, 60);
        let up = p.apply(5.0);
        p.apply(10.0);
        let down = p.apply(5.0);
        // 10 % of 72.5 µm.
        assert!((down - up - 7.25).abs() < 1e-6, "width {}", down - up);
    }

    #[test]
    fn minor_loops_return_to_their_start() {
        let mut p = PreisachPlant::new(70.0, 0.10, 10.0, 60);
        p.apply(8.0);
        let a = p.apply(4.0);
        p.apply(6.0);
        let b = p.apply(4.0);
        assert!((a - b).abs() < 1e-9, "wiping-out property: {a} vs {b}");
    }

    #[test]
    fn creep_is_about_logarithmic_and_does_not_drift() {
        let mut p = PreisachPlant::new(70.0, 0.10, 10.0, 60).with_creep(0.01);
        let y0 = p.apply_at(5.0, 0.0);
        let c = |t: f64| (p.displacement_at(t) - y0) / y0;
        // Each decade from 0.3 s to 30 s adds a similar share (1 % per
        // decade, within a factor of two).
        for (a, b) in [(0.3, 3.0), (3.0, 30.0)] {
            let d = c(b) - c(a);
            assert!(d > 0.005 && d < 0.02, "{a}..{b}: {d}");
        }
        // Many reversals, then 0 V: the creep relaxes with the
        // displacement, back to 0, with no drift left.
        for k in 0..200 {
            p.apply_at(if k % 2 == 0 { 5.0 } else { 0.0 }, 1.0 + f64::from(k));
        }
        p.apply_at(0.0, 300.0);
        assert!(
            p.displacement_at(5000.0).abs() < 1e-6,
            "{}",
            p.displacement_at(5000.0)
        );
    }
}
