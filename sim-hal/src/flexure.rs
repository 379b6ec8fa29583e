//! How blade forces reach the four bridges: per-flexure sensitivities that
//! vary smoothly with where the load sits along the blade, plus cross-talk.
//!
//! The HAMR calibration (thesis Tables 4.3 and 4.4) measured each bridge's
//! sensitivity, µV per N of calibration load, at three load positions: over
//! the left flexure (p = −1), at the blade centre (p = 0) and over the right
//! flexure (p = +1). Three points fix one parabola, so the simulated
//! sensitivity of a bridge at any p is the quadratic through them (Lagrange
//! form): it equals the table exactly at p = −1, 0, +1 and bends smoothly in
//! between, with no kink at the centre. The two flexures of an axis share
//! the load like a beam on two supports, so one bridge rises where the other
//! falls and their sum stays nearly constant over p, as measured.
//!
//! Real bridges are not perfectly aligned with their axis: a normal load
//! bends the shear flexures a little and a shear load the normal ones. The
//! simulation models this as each bridge also responding to the *other*
//! axis' load with a fixed fraction of its own sensitivity at that position
//! ([`FlexureResponse::cross_talk`]). By default the shear bridges see a
//! normal load at 3 % of their shear sensitivity and the normal bridges a
//! shear load at 2 % of their normal sensitivity, the same sign on both
//! flexures, so the cross-talk does not cancel in the sum of an axis's two
//! bridges. Outside −1 … +1 the response is held at its end values.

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
    /// Response of each bridge (in [`hal::bridge::Bridge`] order) to the
    /// load on the other axis, as a fraction of its own sensitivity at the
    /// load's position: a normal bridge reads `cross_talk[k] ·
    /// normal_k(p) · Fx`, a shear bridge `cross_talk[k] · shear_k(p) ·
    /// (downward load)`. Default 2 % for the normal bridges, 3 % for the
    /// shear bridges.
    #[serde(default = "default_cross_talk")]
    pub cross_talk: [f64; BRIDGES],
}

/// Default cross-talk fractions: normal bridges 2 %, shear bridges 3 %.
pub const DEFAULT_CROSS_TALK: [f64; BRIDGES] = [0.02, 0.02, 0.03, 0.03];

fn default_cross_talk() -> [f64; BRIDGES] {
    DEFAULT_CROSS_TALK
}

impl Default for FlexureResponse {
    fn default() -> Self {
        Self {
            normal_left: [-38.4, -16.2, 5.3],
            normal_right: [5.6, -16.3, -38.3],
            shear_left: [31.1, 10.2, -6.4],
            shear_right: [-10.7, 9.3, 29.1],
            cross_talk: DEFAULT_CROSS_TALK,
        }
    }
}

/// The quadratic through the curve's three points, as a Lagrange sum: each
/// basis polynomial is exactly 1 at its own point and 0 at the others, so
/// the table values come back unchanged at p = −1, 0, +1.
fn quadratic(c: &Curve, p: f64) -> f64 {
    let p = p.clamp(-1.0, 1.0);
    let at_left = 0.5 * p * (p - 1.0);
    let at_centre = (1.0 - p) * (1.0 + p);
    let at_right = 0.5 * p * (p + 1.0);
    c[0] * at_left + c[1] * at_centre + c[2] * at_right
}

impl FlexureResponse {
    /// Own-axis sensitivities of the four bridges at `p`, µV/N (normal per
    /// N of downward load, shear per N of shear load), in bridge order.
    pub fn sensitivities(&self, p: f64) -> [f64; BRIDGES] {
        [
            quadratic(&self.normal_left, p),
            quadratic(&self.normal_right, p),
            quadratic(&self.shear_left, p),
            quadratic(&self.shear_right, p),
        ]
    }

    /// Bridge outputs (µV, in [`hal::bridge::Bridge`] order) for a shear
    /// force `fx_n` (positive against the travel), a normal force `fz_n`
    /// (positive pushing the blade up) and load position `p`.
    pub fn bridges_uv(&self, fx_n: f64, fz_n: f64, p: f64) -> [f64; BRIDGES] {
        // The calibration loads pressed down; an upward push is a negative load.
        let down = -fz_n;
        let s = self.sensitivities(p);
        let x = &self.cross_talk;
        [
            s[0] * (down + x[0] * fx_n),
            s[1] * (down + x[1] * fx_n),
            s[2] * (fx_n + x[2] * down),
            s[3] * (fx_n + x[3] * down),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_values_are_reproduced_at_the_calibration_points() {
        let r = FlexureResponse::default();
        let tables = [r.normal_left, r.normal_right, r.shear_left, r.shear_right];
        for (i, p) in [-1.0, 0.0, 1.0].into_iter().enumerate() {
            // 1 N downward load (fz = −1 N up), then 1 N of shear.
            let normal = r.bridges_uv(0.0, -1.0, p);
            let shear = r.bridges_uv(1.0, 0.0, p);
            assert_eq!([normal[0], normal[1]], [tables[0][i], tables[1][i]]);
            assert_eq!([shear[2], shear[3]], [tables[2][i], tables[3][i]]);
        }
        // Without cross-talk, the other axis's bridges read nothing.
        let clean = FlexureResponse {
            cross_talk: [0.0; BRIDGES],
            ..r
        };
        for p in [-1.0, 0.0, 1.0] {
            let normal = clean.bridges_uv(0.0, -1.0, p);
            let shear = clean.bridges_uv(1.0, 0.0, p);
            assert_eq!([normal[2], normal[3], shear[0], shear[1]], [0.0; 4]);
        }
    }

    #[test]
    fn the_response_is_smooth_between_the_calibration_points() {
        // The quadratic has one second derivative everywhere: the slopes just
        // left and right of the centre agree (the old interpolation had a
        // kink there of (31.1 − 10.2) − (10.2 + 6.4) = 4.3 µV/N per unit p on
        // the left shear bridge).
        let r = FlexureResponse::default();
        let h = 1e-4;
        let s = |p: f64| r.sensitivities(p)[2];
        let left = (s(0.0) - s(-h)) / h;
        let right = (s(h) - s(0.0)) / h;
        assert!((left - right).abs() < 1e-3, "{left} vs {right}");
        // Centre slope of the parabola: (c₂ − c₀)/2.
        assert!((left - (-6.4 - 31.1) / 2.0).abs() < 1e-3, "{left}");
    }

    #[test]
    fn combined_normal_response_barely_depends_on_position() {
        // Thesis Table 4.3: combined −32.8, −32.5, −32.9 µV/N (the
        // per-flexure columns sum to −32.8, −32.5, −33.0); the parabolas
        // through them keep the sum within −32.49 … −33.0.
        let r = FlexureResponse::default();
        for p in [-1.0, -0.5, 0.0, 0.3, 0.7, 1.0] {
            let uv = r.bridges_uv(0.0, -1.0, p);
            let sum = uv[0] + uv[1];
            assert!((-33.0 - 1e-12..=-32.49).contains(&sum), "p={p}: {sum}");
        }
    }

    #[test]
    fn each_bridge_sees_the_other_axis_at_its_cross_talk_fraction() {
        let r = FlexureResponse::default();
        for p in [-0.8, -0.2, 0.45, 1.0] {
            let s = r.sensitivities(p);
            // A pure shear load: the normal bridges read 2 % of their
            // normal sensitivity per N.
            let uv = r.bridges_uv(0.7, 0.0, p);
            for k in 0..2 {
                let want = 0.02 * s[k] * 0.7;
                assert!((uv[k] - want).abs() < 1e-12, "p={p} bridge {k}: {uv:?}");
            }
            // A pure downward load: the shear bridges read 3 % of their
            // shear sensitivity per N.
            let uv = r.bridges_uv(0.0, -1.2, p);
            for k in 2..4 {
                let want = 0.03 * s[k] * 1.2;
                assert!((uv[k] - want).abs() < 1e-12, "p={p} bridge {k}: {uv:?}");
            }
        }
        // Old configurations without the field still parse, with the
        // default cross-talk.
        let old = r#"{"normal_left":[-38.4,-16.2,5.3],"normal_right":[5.6,-16.3,-38.3],
            "shear_left":[31.1,10.2,-6.4],"shear_right":[-10.7,9.3,29.1]}"#;
        let parsed: FlexureResponse = serde_json::from_str(old).unwrap();
        assert_eq!(parsed, r);
    }
}
