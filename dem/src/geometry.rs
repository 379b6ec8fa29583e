//! Rigid walls as primitives: half-spaces and rounded rectangles in the
//! x–z plane extruded along y (plates, the blade, platform and column
//! walls), each translating at a constant velocity.

use serde::{Deserialize, Serialize};

/// The solid a wall occupies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// The half-space behind a plane: solid where (p − point)·normal < 0.
    Plane {
        /// A point of the plane, m.
        point: [f64; 3],
        /// Unit outward normal.
        normal: [f64; 3],
    },
    /// A rectangle [x_min, x_max] × [z_min, z_max] with rounded corners of
    /// radius `corner_m`, extruded along y without end.
    Slab {
        /// Left face, m.
        x_min: f64,
        /// Right face, m.
        x_max: f64,
        /// Bottom face, m.
        z_min: f64,
        /// Top face, m.
        z_max: f64,
        /// Corner radius, m (0: sharp).
        corner_m: f64,
    },
}

/// Friction of a wall whose surface is rougher than the smooth walls of
/// [`ContactParams`](super::ContactParams): it replaces their μ and μ_r
/// (adhesion stays the walls' γ).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Grip {
    /// Coulomb friction coefficient.
    pub friction: f64,
    /// Rolling resistance coefficient.
    pub rolling_friction: f64,
}

/// A rigid wall: a shape, its current translation and its velocity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Wall {
    /// The shape at zero translation.
    pub shape: Shape,
    /// Translation so far, m.
    pub offset_m: [f64; 3],
    /// Translation velocity, m/s.
    pub velocity_m_s: [f64; 3],
    /// Own friction coefficients (None: the walls' of the contact model).
    pub grip: Option<Grip>,
}

impl Wall {
    /// A wall at rest.
    pub fn fixed(shape: Shape) -> Self {
        Self {
            shape,
            offset_m: [0.0; 3],
            velocity_m_s: [0.0; 3],
            grip: None,
        }
    }

    /// The same wall with its own friction coefficients.
    pub fn with_grip(self, friction: f64, rolling_friction: f64) -> Self {
        Self {
            grip: Some(Grip {
                friction,
                rolling_friction,
            }),
            ..self
        }
    }

    /// A horizontal floor whose top surface is at `z_m`.
    pub fn floor(z_m: f64) -> Self {
        Self::fixed(Shape::Plane {
            point: [0.0, 0.0, z_m],
            normal: [0.0, 0.0, 1.0],
        })
    }

    /// Signed distance from `p` to the wall surface (negative inside) and
    /// the outward unit normal at the nearest surface point.
    #[inline]
    pub fn distance(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        let q = [
            p[0] - self.offset_m[0],
            p[1] - self.offset_m[1],
            p[2] - self.offset_m[2],
        ];
        match self.shape {
            Shape::Plane { point, normal } => {
                let d = (q[0] - point[0]) * normal[0]
                    + (q[1] - point[1]) * normal[1]
                    + (q[2] - point[2]) * normal[2];
                (d, normal)
            }
            Shape::Slab {
                x_min,
                x_max,
                z_min,
                z_max,
                corner_m,
            } => {
                let r = corner_m
                    .min(0.5 * (x_max - x_min))
                    .min(0.5 * (z_max - z_min));
                let cx = q[0].clamp(x_min + r, x_max - r);
                let cz = q[2].clamp(z_min + r, z_max - r);
                let (dx, dz) = (q[0] - cx, q[2] - cz);
                let len = (dx * dx + dz * dz).sqrt();
                if len > 0.0 {
                    (len - r, [dx / len, 0.0, dz / len])
                } else {
                    // Inside the core: leave by the nearest face.
                    let faces = [
                        (q[0] - x_min, [-1.0, 0.0, 0.0]),
                        (x_max - q[0], [1.0, 0.0, 0.0]),
                        (q[2] - z_min, [0.0, 0.0, -1.0]),
                        (z_max - q[2], [0.0, 0.0, 1.0]),
                    ];
                    let (d, n) = faces
                        .into_iter()
                        .min_by(|a, b| a.0.total_cmp(&b.0))
                        .expect("four faces");
                    (-d, n)
                }
            }
        }
    }

    /// Advances the translation by one step.
    pub fn advance(&mut self, dt_s: f64) {
        for k in 0..3 {
            self.offset_m[k] += self.velocity_m_s[k] * dt_s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slab_distances_and_normals() {
        let w = Wall::fixed(Shape::Slab {
            x_min: 0.0,
            x_max: 1.0,
            z_min: 0.0,
            z_max: 1.0,
            corner_m: 0.1,
        });
        let (d, n) = w.distance([2.0, 5.0, 0.5]);
        assert!((d - 1.0).abs() < 1e-12 && n == [1.0, 0.0, 0.0]);
        let (d, _) = w.distance([0.5, 0.0, 1.5]);
        assert!((d - 0.5).abs() < 1e-12);
        // Rounded corner: distance to the arc centred at (0.9, 0.9).
        let (d, n) = w.distance([1.9, 0.0, 1.9]);
        assert!((d - (2f64.sqrt() - 0.1)).abs() < 1e-12);
        assert!((n[0] - n[2]).abs() < 1e-12);
        let (d, n) = w.distance([0.5, 0.0, 0.95]);
        assert!((d + 0.05).abs() < 1e-12 && n == [0.0, 0.0, 1.0]);
        let mut m = w;
        m.velocity_m_s = [1.0, 0.0, 0.0];
        m.advance(0.5);
        assert!((m.distance([2.0, 0.0, 0.5]).0 - 0.5).abs() < 1e-12);
    }
}
