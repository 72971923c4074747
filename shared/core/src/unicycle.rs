//! Robotarium-like unicycles (SPEC 4): forward-Euler motion with wheel-speed
//! saturation, and the near-identity diffeomorphism between a single-integrator
//! velocity for the coverage point and unicycle `(v, omega)`.
//!
//! Contract: the physics side owns [`Pose`] and [`step`]; an agent only sees the
//! pose it is given and turns its single-integrator command into `(v, omega)` with
//! [`si_to_uni`]. The coverage point sits `l` ahead of the axle centre.

use crate::geom::Vec2;
use std::f64::consts::PI;

/// Robotarium v1 values.
pub const WHEEL_RADIUS: f64 = 0.016;
pub const AXLE_LENGTH: f64 = 0.105;
pub const MAX_WHEEL_SPEED: f64 = 12.5;
/// `|v| <= r * wheel limit`.
pub const MAX_LINEAR_SPEED: f64 = WHEEL_RADIUS * MAX_WHEEL_SPEED;
/// The Robotarium's stated angular limit (from its 0.11 m robot diameter).
pub const MAX_ANGULAR_SPEED: f64 = 3.64;
/// Near-identity projection distance.
pub const PROJECTION_DISTANCE: f64 = 0.05;

/// A robot's pose: axle centre and heading (radians, in `(-pi, pi]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl Pose {
    /// The coverage point, `l` ahead of the axle centre.
    pub fn point(&self, l: f64) -> Vec2 {
        Vec2::new(self.x + l * self.theta.cos(), self.y + l * self.theta.sin())
    }

    /// The pose whose coverage point is `p` with heading `theta`.
    pub fn from_point(p: Vec2, theta: f64, l: f64) -> Pose {
        Pose {
            x: p.x - l * theta.cos(),
            y: p.y - l * theta.sin(),
            theta: wrap(theta),
        }
    }
}

/// Wraps an angle to `(-pi, pi]`.
pub fn wrap(a: f64) -> f64 {
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI { w + 2.0 * PI } else { w }
}

/// `v = cos(th) ux + sin(th) uy`, `omega = (-sin(th) ux + cos(th) uy) / l`.
pub fn si_to_uni(u: Vec2, theta: f64, l: f64) -> (f64, f64) {
    let (s, c) = theta.sin_cos();
    (c * u.x + s * u.y, (-s * u.x + c * u.y) / l)
}

/// The inverse map: the coverage point's velocity for `(v, omega)`.
pub fn uni_to_si(v: f64, omega: f64, theta: f64, l: f64) -> Vec2 {
    let (s, c) = theta.sin_cos();
    Vec2::new(c * v - l * s * omega, s * v + l * c * omega)
}

/// Wheel-speed saturation: both wheels scaled down together when either exceeds the
/// limit (the turn is kept), then `omega` clipped to the stated angular limit.
pub fn saturate(v: f64, omega: f64) -> (f64, f64) {
    let right = (v + 0.5 * AXLE_LENGTH * omega) / WHEEL_RADIUS;
    let left = (v - 0.5 * AXLE_LENGTH * omega) / WHEEL_RADIUS;
    let worst = right.abs().max(left.abs());
    let scale = if worst > MAX_WHEEL_SPEED {
        MAX_WHEEL_SPEED / worst
    } else {
        1.0
    };
    let (v, omega) = (v * scale, omega * scale);
    (v, omega.clamp(-MAX_ANGULAR_SPEED, MAX_ANGULAR_SPEED))
}

/// One forward-Euler step of `dt` with the saturated inputs; returns the new pose and
/// the inputs actually applied.
pub fn step(pose: Pose, v: f64, omega: f64, dt: f64) -> (Pose, (f64, f64)) {
    let (v, omega) = saturate(v, omega);
    let next = Pose {
        x: pose.x + dt * v * pose.theta.cos(),
        y: pose.y + dt * v * pose.theta.sin(),
        theta: wrap(pose.theta + dt * omega),
    };
    (next, (v, omega))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn the_near_identity_map_and_its_inverse_agree(
            ux in -1.0f64..1.0, uy in -1.0f64..1.0, theta in -10.0f64..10.0,
        ) {
            let u = Vec2::new(ux, uy);
            let (v, w) = si_to_uni(u, theta, PROJECTION_DISTANCE);
            prop_assert!((uni_to_si(v, w, theta, PROJECTION_DISTANCE) - u).norm() < 1e-12);
        }

        #[test]
        fn saturation_respects_the_wheel_and_turn_limits(v in -2.0f64..2.0, w in -50.0f64..50.0) {
            let (v2, w2) = saturate(v, w);
            let right = (v2 + 0.5 * AXLE_LENGTH * w2) / WHEEL_RADIUS;
            let left = (v2 - 0.5 * AXLE_LENGTH * w2) / WHEEL_RADIUS;
            prop_assert!(right.abs() <= MAX_WHEEL_SPEED + 1e-9 && left.abs() <= MAX_WHEEL_SPEED + 1e-9);
            prop_assert!(v2.abs() <= MAX_LINEAR_SPEED + 1e-12 && w2.abs() <= MAX_ANGULAR_SPEED);
        }

        #[test]
        fn wrap_lands_in_the_half_open_interval(a in -100.0f64..100.0) {
            let w = wrap(a);
            prop_assert!(w > -PI && w <= PI);
            prop_assert!(((w - a) / (2.0 * PI)).fract().abs() < 1e-9 || ((w - a) / (2.0 * PI)).fract().abs() > 1.0 - 1e-9);
        }
    }

    #[test]
    fn the_coverage_point_moves_as_commanded_for_small_steps() {
        let pose = Pose {
            x: 0.1,
            y: -0.2,
            theta: 0.7,
        };
        let u = Vec2::new(0.05, -0.03);
        let (v, w) = si_to_uni(u, pose.theta, PROJECTION_DISTANCE);
        let dt = 1e-4;
        let (next, applied) = step(pose, v, w, dt);
        assert_eq!(applied, (v, w), "small commands are not saturated");
        let moved = (next.point(PROJECTION_DISTANCE) - pose.point(PROJECTION_DISTANCE)) / dt;
        assert!((moved - u).norm() < 1e-4, "{moved:?}");
        let back = Pose::from_point(
            pose.point(PROJECTION_DISTANCE),
            pose.theta,
            PROJECTION_DISTANCE,
        );
        assert!((back.x - pose.x).abs() < 1e-15 && (back.y - pose.y).abs() < 1e-15);
    }
}
