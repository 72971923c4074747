//! The target: where it truly is (its path and spread schedule), and what an agent is
//! told about it (a [`TargetBelief`]), from which the agent builds its density.
//!
//! Contract: the truth is a pure function of time. What the controllers are told is
//! the truth transformed as the scenario says (velocity scaled and rotated; the
//! spread's rate known or not); the true cost always uses the truth.

use crate::density::{Density, DensityError};
use crate::geom::{Mat2, Vec2, rotate};

/// How the target moves.
#[derive(Debug, Clone, PartialEq)]
pub enum TargetPath {
    /// Stays at one point.
    Static { position: Vec2 },
    /// Bernoulli lemniscate `x = A cos s / (1 + sin^2 s)`, `y = A sin s cos s / (1 +
    /// sin^2 s)` about `centre`, with `s = s0 + omega t` and `omega = peak_speed / A`
    /// (the speed peaks at `A omega` where the path crosses the x axis).
    Lemniscate {
        centre: Vec2,
        amplitude: f64,
        peak_speed: f64,
        phase: f64,
    },
}

impl TargetPath {
    /// Position and velocity at time `t`.
    pub fn state(&self, t: f64) -> (Vec2, Vec2) {
        match *self {
            TargetPath::Static { position } => (position, Vec2::zeros()),
            TargetPath::Lemniscate {
                centre,
                amplitude: a,
                peak_speed,
                phase,
            } => {
                let omega = if a > 0.0 { peak_speed / a } else { 0.0 };
                let s = phase + omega * t;
                let (sn, cs) = s.sin_cos();
                let den = 1.0 + sn * sn;
                let pos = Vec2::new(a * cs / den, a * sn * cs / den);
                // d/ds of the two coordinates.
                let dxs = -a * sn * (2.0 + cs * cs) / (den * den);
                let dys = a * (1.0 - 3.0 * sn * sn) / (den * den);
                (centre + pos, Vec2::new(dxs, dys) * omega)
            }
        }
    }
}

/// How the spread `sigma` of the density evolves (isotropic, `S = sigma^2 I`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SpreadSchedule {
    Constant {
        sigma: f64,
    },
    /// `sigma` rises (or falls) linearly from `start` to `end` over `duration`
    /// seconds, then holds.
    Linear {
        start: f64,
        end: f64,
        duration: f64,
    },
}

impl SpreadSchedule {
    /// `(sigma, d sigma / dt)` at time `t`.
    pub fn sigma(&self, t: f64) -> (f64, f64) {
        match *self {
            SpreadSchedule::Constant { sigma } => (sigma, 0.0),
            SpreadSchedule::Linear {
                start,
                end,
                duration,
            } => {
                if t >= duration {
                    (end, 0.0)
                } else {
                    let rate = (end - start) / duration;
                    (start + rate * t.max(0.0), rate)
                }
            }
        }
    }

    /// `(S, S_dot)` at time `t`.
    pub fn covariance(&self, t: f64) -> (Mat2, Mat2) {
        let (s, ds) = self.sigma(t);
        (Mat2::identity() * s * s, Mat2::identity() * 2.0 * s * ds)
    }
}

/// What an agent knows or believes about the target at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetBelief {
    pub position: Vec2,
    pub velocity: Vec2,
    pub cov: Mat2,
    pub cov_rate: Mat2,
}

impl TargetBelief {
    /// The density this belief induces, with height `a` and floor `b`.
    pub fn density(&self, a: f64, b: f64) -> Result<Density, DensityError> {
        Density::new(a, b, self.position, self.velocity, self.cov, self.cov_rate)
    }
}

/// How what the controllers are told differs from the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Told {
    /// The told velocity is `velocity_scale * R(velocity_rotation) * v_true`.
    pub velocity_scale: f64,
    /// Radians, counter-clockwise.
    pub velocity_rotation: f64,
    /// Whether the spread's rate of change is told (else it is told as zero).
    pub spread_rate: bool,
}

impl Default for Told {
    fn default() -> Self {
        Told {
            velocity_scale: 1.0,
            velocity_rotation: 0.0,
            spread_rate: true,
        }
    }
}

/// The target's truth over time: path and spread.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    pub path: TargetPath,
    pub spread: SpreadSchedule,
}

impl Target {
    /// The truth at time `t`.
    pub fn truth(&self, t: f64) -> TargetBelief {
        let (position, velocity) = self.path.state(t);
        let (cov, cov_rate) = self.spread.covariance(t);
        TargetBelief {
            position,
            velocity,
            cov,
            cov_rate,
        }
    }

    /// What the controllers are told at time `t`.
    pub fn told(&self, t: f64, told: &Told) -> TargetBelief {
        let mut b = self.truth(t);
        b.velocity = told.velocity_scale * rotate(b.velocity, told.velocity_rotation);
        if !told.spread_rate {
            b.cov_rate = Mat2::zeros();
        }
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lemniscate(v: f64) -> TargetPath {
        TargetPath::Lemniscate {
            centre: Vec2::zeros(),
            amplitude: 1.2,
            peak_speed: v,
            phase: 0.0,
        }
    }

    #[test]
    fn lemniscate_starts_at_its_tip_with_peak_speed() {
        let (p, v) = lemniscate(0.1).state(0.0);
        assert!((p - Vec2::new(1.2, 0.0)).norm() < 1e-15);
        assert!((v.norm() - 0.1).abs() < 1e-15);
        // the speed never exceeds the peak
        for k in 0..1000 {
            let (_, v) = lemniscate(0.1).state(k as f64 * 0.1);
            assert!(v.norm() <= 0.1 + 1e-12);
        }
    }

    #[test]
    fn lemniscate_velocity_is_the_derivative_of_position() {
        let path = lemniscate(0.18);
        for t in [0.0, 3.3, 10.0, 27.1, 40.0] {
            let h = 1e-5;
            let fd = (path.state(t + h).0 - path.state(t - h).0) / (2.0 * h);
            assert!((fd - path.state(t).1).norm() < 1e-9, "t = {t}");
        }
    }

    #[test]
    fn linear_spread_holds_after_its_duration() {
        let s = SpreadSchedule::Linear {
            start: 0.2,
            end: 0.7,
            duration: 10.0,
        };
        let (s0, r0) = s.sigma(0.0);
        assert!(s0 == 0.2 && (r0 - 0.05).abs() < 1e-15);
        assert!((s.sigma(5.0).0 - 0.45).abs() < 1e-15);
        assert_eq!(s.sigma(11.0), (0.7, 0.0));
        let (c, dc) = s.covariance(5.0);
        let h = 1e-6;
        let fd = (s.covariance(5.0 + h).0 - s.covariance(5.0 - h).0) / (2.0 * h);
        assert!((fd - dc).norm() < 1e-8 && c[(0, 0)] > 0.0);
    }

    #[test]
    fn told_velocity_is_scaled_and_rotated() {
        let target = Target {
            path: lemniscate(0.1),
            spread: SpreadSchedule::Constant { sigma: 0.2 },
        };
        let told = Told {
            velocity_scale: 0.5,
            velocity_rotation: 30f64.to_radians(),
            spread_rate: true,
        };
        let b = target.told(0.0, &told);
        let truth = target.truth(0.0);
        assert!((b.velocity.norm() - 0.05).abs() < 1e-15);
        let angle = truth.velocity.angle(&b.velocity);
        assert!((angle - 30f64.to_radians()).abs() < 1e-12);
        assert_eq!(b.position, truth.position);
    }
}
