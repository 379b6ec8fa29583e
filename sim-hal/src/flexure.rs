//! How blade forces reach the four bridges: per-flexure transfer functions
//! that depend on where the load sits along the blade.
//!
//! The responses at the left flexure, the blade centre and the right flexure
//! are the calibration results of the HAMR recoater (thesis Tables 4.3 and
//! 4.4, µV per N of calibration load); between those points the response is
//! interpolated linearly in the load position p (−1 left … +1 right). The
//! sums of the two flexures are then nearly independent of p, as measured.

use hal::bridge::BRIDGES;

/// µV per N at p = −1, 0, +1.
type Curve = [f64; 3];

/// Bridge responses of the blade mount.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct FlexureResponse {
    /// Left half bridge per N of downward load.
    pub normal_left: Curve,
    /// Right half bridge per N of downward load.
    pub normal_right: Curve,
    /// Left full bridge per N of shear load (against the travel).
    pub shear_left: Curve,
    /// Right full bridge per N of shear load.
    pub shear_right: Curve,
}

impl Default for FlexureResponse {
    fn default() -> Self {
        Self {
            normal_left: [-38.4, -16.2, 5.3],
            normal_right: [5.6, -16.3, -38.3],
            shear_left: [31.1, 10.2, -6.4],
            shear_right: [-10.7, 9.3, 29.1],
        }
    }
}

fn interp(c: &Curve, p: f64) -> f64 {
    let p = p.clamp(-1.0, 1.0);
    if p < 0.0 {
        c[0] * -p + c[1] * (1.0 + p)
    } else {
        c[1] * (1.0 - p) + c[2] * p
    }
}

impl FlexureResponse {
    /// Bridge outputs (µV, in [`hal::bridge::Bridge`] order) for a shear
    /// force `fx_n` (positive against the travel), a normal force `fz_n`
    /// (positive pushing the blade up) and load position `p`.
    pub fn bridges_uv(&self, fx_n: f64, fz_n: f64, p: f64) -> [f64; BRIDGES] {
        // The calibration loads pressed down; an upward push is a negative load.
        let down = -fz_n;
        [
            interp(&self.normal_left, p) * down,
            interp(&self.normal_right, p) * down,
            interp(&self.shear_left, p) * fx_n,
            interp(&self.shear_right, p) * fx_n,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_values_are_reproduced_at_the_calibration_points() {
        let r = FlexureResponse::default();
        // 1 N downward load (fz = −1 N up) at the left flexure.
        let uv = r.bridges_uv(0.0, -1.0, -1.0);
        assert_eq!(uv[0], -38.4);
        assert_eq!(uv[1], 5.6);
        let uv = r.bridges_uv(1.0, 0.0, 1.0);
        assert_eq!(uv[2], -6.4);
        assert_eq!(uv[3], 29.1);
    }

    #[test]
    fn combined_normal_response_barely_depends_on_position() {
        // Thesis Table 4.3: combined −32.8, −32.5, −32.9 µV/N.
        let r = FlexureResponse::default();
        for p in [-1.0, -0.5, 0.0, 0.3, 1.0] {
            let uv = r.bridges_uv(0.0, -1.0, p);
            let sum = uv[0] + uv[1];
            assert!((sum + 32.7).abs() < 0.3, "p={p}: {sum}");
        }
    }
}
