//! Plane geometry shared by every module: the vector types, the arena rectangle and
//! the conversion to parry2d's glam types, which happens here and nowhere else.
//!
//! All coordinates are metres in the arena's world frame, x to the right, y up.

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

/// A point or vector in the plane (metres, world frame).
pub type Vec2 = Vector2<f64>;
/// A 2x2 matrix, e.g. a Jacobian block `d c_i / d p_j` or a covariance.
pub type Mat2 = Matrix2<f64>;

/// nalgebra -> parry2d (glam) conversion. The one place the two types meet.
pub fn to_parry(v: Vec2) -> parry2d::math::Vector {
    parry2d::math::Vector::new(v.x, v.y)
}

/// parry2d (glam) -> nalgebra conversion. The one place the two types meet.
pub fn from_parry(v: parry2d::math::Vector) -> Vec2 {
    Vec2::new(v.x, v.y)
}

/// One of the four sides of the rectangular arena.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Bottom,
    Right,
    Top,
    Left,
}

/// The axis-aligned rectangle `[xmin, xmax] x [ymin, ymax]` the robots live in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Arena {
    pub xmin: f64,
    pub xmax: f64,
    pub ymin: f64,
    pub ymax: f64,
}

/// Why an arena cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArenaError {
    #[error("arena bounds must be finite, got [{0}, {1}] x [{2}, {3}]")]
    NonFinite(f64, f64, f64, f64),
    #[error("arena must have positive width and height, got [{0}, {1}] x [{2}, {3}]")]
    Empty(f64, f64, f64, f64),
}

impl Arena {
    /// The Robotarium arena `[-1.6, 1.6] x [-1, 1]`.
    pub const ROBOTARIUM: Arena = Arena {
        xmin: -1.6,
        xmax: 1.6,
        ymin: -1.0,
        ymax: 1.0,
    };

    /// A validated arena; width and height must be positive and finite.
    pub fn new(xmin: f64, xmax: f64, ymin: f64, ymax: f64) -> Result<Self, ArenaError> {
        if ![xmin, xmax, ymin, ymax].iter().all(|v| v.is_finite()) {
            return Err(ArenaError::NonFinite(xmin, xmax, ymin, ymax));
        }
        if xmax <= xmin || ymax <= ymin {
            return Err(ArenaError::Empty(xmin, xmax, ymin, ymax));
        }
        Ok(Arena {
            xmin,
            xmax,
            ymin,
            ymax,
        })
    }

    /// Corners counter-clockwise from the bottom-left, each paired with the side that
    /// starts at it (so edge `k` runs from corner `k` to corner `k + 1`).
    pub fn corners(&self) -> [(Vec2, Side); 4] {
        [
            (Vec2::new(self.xmin, self.ymin), Side::Bottom),
            (Vec2::new(self.xmax, self.ymin), Side::Right),
            (Vec2::new(self.xmax, self.ymax), Side::Top),
            (Vec2::new(self.xmin, self.ymax), Side::Left),
        ]
    }

    pub fn width(&self) -> f64 {
        self.xmax - self.xmin
    }

    pub fn height(&self) -> f64 {
        self.ymax - self.ymin
    }

    /// Length of the diagonal: the largest distance inside the arena.
    pub fn diameter(&self) -> f64 {
        self.width().hypot(self.height())
    }

    /// Whether `p` is inside or on the boundary, allowing `tol` metres outside.
    pub fn contains(&self, p: Vec2, tol: f64) -> bool {
        p.x >= self.xmin - tol
            && p.x <= self.xmax + tol
            && p.y >= self.ymin - tol
            && p.y <= self.ymax + tol
    }

    /// The nearest point of the arena to `p` (the identity inside).
    pub fn clamp(&self, p: Vec2) -> Vec2 {
        Vec2::new(
            p.x.clamp(self.xmin, self.xmax),
            p.y.clamp(self.ymin, self.ymax),
        )
    }

    /// As `[xmin, xmax, ymin, ymax]`, the order the CLI and JSON use.
    pub fn as_array(&self) -> [f64; 4] {
        [self.xmin, self.xmax, self.ymin, self.ymax]
    }
}

impl Default for Arena {
    fn default() -> Self {
        Arena::ROBOTARIUM
    }
}

/// The 2D cross product `a.x b.y - a.y b.x`.
pub fn cross(a: Vec2, b: Vec2) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Rotation of `v` by `angle` radians counter-clockwise.
pub fn rotate(v: Vec2, angle: f64) -> Vec2 {
    let (s, c) = angle.sin_cos();
    Vec2::new(c * v.x - s * v.y, s * v.x + c * v.y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversion_round_trips() {
        let v = Vec2::new(0.25, -1.5);
        assert_eq!(from_parry(to_parry(v)), v);
    }

    #[test]
    fn bad_arenas_are_refused() {
        assert!(matches!(
            Arena::new(1.0, 0.0, 0.0, 1.0),
            Err(ArenaError::Empty(..))
        ));
        assert!(matches!(
            Arena::new(f64::NAN, 0.0, 0.0, 1.0),
            Err(ArenaError::NonFinite(..))
        ));
        assert!(Arena::new(-1.0, 1.0, -2.0, 2.0).is_ok());
    }

    #[test]
    fn clamp_and_contains() {
        let a = Arena::ROBOTARIUM;
        assert_eq!(a.clamp(Vec2::new(3.0, -3.0)), Vec2::new(1.6, -1.0));
        assert!(a.contains(Vec2::new(1.6, 1.0), 0.0));
        assert!(!a.contains(Vec2::new(1.6 + 1e-6, 0.0), 1e-9));
    }
}
