//! The time-varying density an agent covers: a Gaussian bump around where the target
//! is believed to be, plus a floor (SPEC 1),
//! `phi(q, t) = a exp(-0.5 (q - mu)^T S^-1 (q - mu)) + b`,
//! and its time derivative for a moving mean and a changing spread,
//! `phi_t = e(q) (d^T S^-1 mu_dot + 0.5 d^T S^-1 S_dot S^-1 d)`, `d = q - mu`.
//!
//! A [`Density`] is a snapshot at one instant: mean, mean rate, spread, spread rate.
//! It is validated once on construction; evaluation never fails.

use crate::geom::{Mat2, Vec2};

/// Why a density cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DensityError {
    #[error("density parameter `{0}` is not finite")]
    NonFinite(&'static str),
    #[error("density height `a` and floor `b` must be >= 0 with b > 0, got a = {a}, b = {b}")]
    BadHeight { a: f64, b: f64 },
    #[error("spread must be symmetric positive definite, got {0:?}")]
    NotPositiveDefinite([f64; 4]),
    #[error("gamma must be positive, got {0}")]
    BadGamma(f64),
}

/// Gaussian-plus-floor density and its rate at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Density {
    a: f64,
    b: f64,
    mean: Vec2,
    mean_rate: Vec2,
    cov: Mat2,
    cov_rate: Mat2,
    // Derived once: S^-1, S^-1 mu_dot, 0.5 S^-1 S_dot S^-1.
    cov_inv: Mat2,
    drift: Vec2,
    spread_term: Mat2,
}

impl Density {
    /// Full-covariance density. `cov` must be symmetric positive definite, `cov_rate`
    /// symmetric; `a >= 0`, `b > 0` (the floor keeps every cell's mass positive).
    pub fn new(
        a: f64,
        b: f64,
        mean: Vec2,
        mean_rate: Vec2,
        cov: Mat2,
        cov_rate: Mat2,
    ) -> Result<Self, DensityError> {
        let finite = |name, ok: bool| {
            if ok {
                Ok(())
            } else {
                Err(DensityError::NonFinite(name))
            }
        };
        finite("a", a.is_finite())?;
        finite("b", b.is_finite())?;
        finite("mean", mean.iter().all(|v| v.is_finite()))?;
        finite("mean_rate", mean_rate.iter().all(|v| v.is_finite()))?;
        finite("cov", cov.iter().all(|v| v.is_finite()))?;
        finite("cov_rate", cov_rate.iter().all(|v| v.is_finite()))?;
        if a < 0.0 || b <= 0.0 {
            return Err(DensityError::BadHeight { a, b });
        }
        let sym = (cov[(0, 1)] - cov[(1, 0)]).abs() <= 1e-12 * cov.norm();
        let det = cov.determinant();
        if !sym || cov[(0, 0)] <= 0.0 || det <= 0.0 {
            return Err(DensityError::NotPositiveDefinite([
                cov[(0, 0)],
                cov[(0, 1)],
                cov[(1, 0)],
                cov[(1, 1)],
            ]));
        }
        let cov_inv = Mat2::new(cov[(1, 1)], -cov[(0, 1)], -cov[(1, 0)], cov[(0, 0)]) / det;
        Ok(Density {
            a,
            b,
            mean,
            mean_rate,
            cov,
            cov_rate,
            cov_inv,
            drift: cov_inv * mean_rate,
            spread_term: 0.5 * cov_inv * cov_rate * cov_inv,
        })
    }

    /// The paper's isotropic density, `S = sigma^2 I` with `gamma = 1 / (2 sigma^2)`;
    /// `gamma_rate` is `d gamma / dt`.
    pub fn isotropic(
        a: f64,
        b: f64,
        mean: Vec2,
        mean_rate: Vec2,
        gamma: f64,
        gamma_rate: f64,
    ) -> Result<Self, DensityError> {
        if !gamma.is_finite() || gamma <= 0.0 {
            return Err(DensityError::BadGamma(gamma));
        }
        if !gamma_rate.is_finite() {
            return Err(DensityError::NonFinite("gamma_dot"));
        }
        let var = 0.5 / gamma;
        // d(1 / (2 gamma)) / dt
        let var_rate = -0.5 * gamma_rate / (gamma * gamma);
        Density::new(
            a,
            b,
            mean,
            mean_rate,
            Mat2::identity() * var,
            Mat2::identity() * var_rate,
        )
    }

    /// `phi(q)`.
    pub fn value(&self, q: Vec2) -> f64 {
        self.bump(q - self.mean) + self.b
    }

    /// `phi_t(q)`.
    pub fn rate(&self, q: Vec2) -> f64 {
        self.value_and_rate(q).1
    }

    /// `(phi(q), phi_t(q))` sharing one exponential.
    pub fn value_and_rate(&self, q: Vec2) -> (f64, f64) {
        let d = q - self.mean;
        let e = self.bump(d);
        (
            e + self.b,
            e * (d.dot(&self.drift) + d.dot(&(self.spread_term * d))),
        )
    }

    fn bump(&self, d: Vec2) -> f64 {
        self.a * (-0.5 * d.dot(&(self.cov_inv * d))).exp()
    }

    pub fn mean(&self) -> Vec2 {
        self.mean
    }
    pub fn mean_rate(&self) -> Vec2 {
        self.mean_rate
    }
    pub fn cov(&self) -> Mat2 {
        self.cov
    }
    pub fn cov_rate(&self) -> Mat2 {
        self.cov_rate
    }
    pub fn height(&self) -> f64 {
        self.a
    }
    pub fn floor(&self) -> f64 {
        self.b
    }

    /// Whether the density does not change in time (`phi_t == 0` everywhere).
    pub fn is_static(&self) -> bool {
        self.mean_rate == Vec2::zeros() && self.cov_rate == Mat2::zeros()
    }

    /// The largest standard deviation of the bump (metres).
    pub fn max_sigma(&self) -> f64 {
        let tr = self.cov.trace();
        let det = self.cov.determinant();
        let disc = (0.25 * tr * tr - det).max(0.0).sqrt();
        (0.5 * tr + disc).sqrt()
    }

    /// The smallest standard deviation of the bump (metres).
    pub fn min_sigma(&self) -> f64 {
        let tr = self.cov.trace();
        let det = self.cov.determinant();
        let disc = (0.25 * tr * tr - det).max(0.0).sqrt();
        (0.5 * tr - disc).max(0.0).sqrt()
    }

    /// `L` with `L L^T = S` (lower-triangular Cholesky factor): `z = L^-1 (q - mu)`
    /// turns the bump into the standard Gaussian `a exp(-|z|^2/2)`.
    pub fn whitening(&self) -> Mat2 {
        let l11 = self.cov[(0, 0)].sqrt();
        let l21 = self.cov[(1, 0)] / l11;
        let l22 = (self.cov[(1, 1)] - l21 * l21).max(0.0).sqrt();
        Mat2::new(l11, 0.0, l21, l22)
    }

    /// `S^-1 mu_dot`: `phi_t = e(q) (d . drift + d^T spread_term d)`.
    pub fn drift(&self) -> Vec2 {
        self.drift
    }

    /// `0.5 S^-1 S_dot S^-1`.
    pub fn spread_term(&self) -> Mat2 {
        self.spread_term
    }

    /// The same density with the mean moved by `dt * mean_rate` and the spread by
    /// `dt * cov_rate`: the state a short time later, for finite-difference checks.
    pub fn advanced(&self, dt: f64) -> Result<Density, DensityError> {
        Density::new(
            self.a,
            self.b,
            self.mean + dt * self.mean_rate,
            self.mean_rate,
            self.cov + dt * self.cov_rate,
            self.cov_rate,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Density {
        Density::new(
            1.0,
            1e-5,
            Vec2::new(0.3, -0.2),
            Vec2::new(0.1, 0.05),
            Mat2::new(0.05, 0.01, 0.01, 0.03),
            Mat2::new(0.004, -0.001, -0.001, 0.002),
        )
        .unwrap()
    }

    #[test]
    fn isotropic_matches_the_papers_form() {
        let g = 10.0;
        let d = Density::isotropic(1.0, 1e-5, Vec2::new(1.2, 0.0), Vec2::new(0.0, 0.1), g, -0.5)
            .unwrap();
        let q = Vec2::new(0.9, 0.3);
        let dq = q - Vec2::new(1.2, 0.0);
        let e = (-g * dq.norm_squared()).exp();
        assert!((d.value(q) - (e + 1e-5)).abs() < 1e-15);
        let rate = e * (2.0 * g * dq.dot(&Vec2::new(0.0, 0.1)) - (-0.5) * dq.norm_squared());
        assert!((d.rate(q) - rate).abs() < 1e-14);
    }

    #[test]
    fn rate_matches_a_finite_difference_in_time() {
        let d = sample();
        for q in [
            Vec2::new(0.0, 0.0),
            Vec2::new(0.5, -0.1),
            Vec2::new(0.25, -0.3),
        ] {
            let h = 1e-4;
            let fd =
                (d.advanced(h).unwrap().value(q) - d.advanced(-h).unwrap().value(q)) / (2.0 * h);
            assert!(
                (fd - d.rate(q)).abs() < 1e-8 * (1.0 + d.rate(q).abs()),
                "{fd} vs {}",
                d.rate(q)
            );
        }
    }

    #[test]
    fn bad_parameters_are_refused() {
        let z = Vec2::zeros();
        assert!(matches!(
            Density::isotropic(1.0, 1e-5, z, z, -1.0, 0.0),
            Err(DensityError::BadGamma(_))
        ));
        assert!(matches!(
            Density::isotropic(1.0, 0.0, z, z, 10.0, 0.0),
            Err(DensityError::BadHeight { .. })
        ));
        assert!(matches!(
            Density::new(
                1.0,
                1e-5,
                z,
                z,
                Mat2::new(1.0, 2.0, 2.0, 1.0),
                Mat2::zeros()
            ),
            Err(DensityError::NotPositiveDefinite(_))
        ));
        assert!(matches!(
            Density::isotropic(1.0, 1e-5, Vec2::new(f64::NAN, 0.0), z, 10.0, 0.0),
            Err(DensityError::NonFinite("mean"))
        ));
    }

    #[test]
    fn sigmas_of_an_isotropic_density() {
        let d = Density::isotropic(1.0, 1e-5, Vec2::zeros(), Vec2::zeros(), 10.0, 0.0).unwrap();
        let s = (0.05f64).sqrt();
        assert!((d.max_sigma() - s).abs() < 1e-14 && (d.min_sigma() - s).abs() < 1e-14);
        assert!(d.is_static());
    }
}
