//! Kalman consensus filter (Olfati-Saber 2007) for a constant-velocity target, as
//! per-agent code (SPEC 3), and the centralised Kalman filter it is judged against.
//!
//! Contract: an agent holds its prior `(xbar_i, P_i)` for the current step. It turns
//! its own measurement (if any) into information `(u_i, U_i)` and sends
//! `(u_i, U_i, xbar_i)` to its neighbours ([`FilterInfo`]); with its own and its
//! neighbours' information it computes the posterior and the next prior
//! ([`KcfState::update`]):
//! `y = sum u_j`, `S = sum U_j` over `J_i = N_i + i`, `M = (P^-1 + S)^-1`,
//! `xhat = xbar + M (y - S xbar) + g M sum_{N_i} (xbar_j - xbar)`, `g = eps / (1 + |M|_F)`,
//! `P' = A M A^T + B Q B^T`, `xbar' = A xhat`.
//! With no neighbours this is exactly the Kalman filter in information form; the
//! centralised filter is the same update with everyone's information and no consensus.
//!
//! State `x = (px, py, vx, vy)`; measurements are positions, `z = H x + v`, `H = [I 0]`.

use crate::geom::{Mat2, Vec2};
use nalgebra::{Matrix2x4, Matrix4, Vector4};

pub type Vec4 = Vector4<f64>;
pub type Mat4 = Matrix4<f64>;

/// The constant-velocity motion model over one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CvModel {
    /// Step length (s).
    pub dt: f64,
    /// White-acceleration noise intensity `q` (m^2/s^3): `Q = q I` on the
    /// acceleration, entering through `B = [dt^2/2 I; dt I]`.
    pub accel_noise: f64,
}

impl CvModel {
    /// `A = [I dt I; 0 I]`.
    pub fn transition(&self) -> Mat4 {
        let mut a = Mat4::identity();
        a[(0, 2)] = self.dt;
        a[(1, 3)] = self.dt;
        a
    }

    /// `B Q B^T` with `B = [dt^2/2 I; dt I]`, `Q = q I`.
    pub fn process_noise(&self) -> Mat4 {
        let (dt, q) = (self.dt, self.accel_noise);
        let (a, b, c) = (dt.powi(4) / 4.0 * q, dt.powi(3) / 2.0 * q, dt * dt * q);
        Mat4::new(
            a, 0.0, b, 0.0, //
            0.0, a, 0.0, b, //
            b, 0.0, c, 0.0, //
            0.0, b, 0.0, c,
        )
    }
}

fn h() -> Matrix2x4<f64> {
    Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)
}

/// A position measurement with its noise covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub z: Vec2,
    pub r: Mat2,
}

/// What an agent sends its neighbours: `(u_i, U_i, xbar_i)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterInfo {
    pub u: Vec4,
    pub big_u: Mat4,
    pub xbar: Vec4,
}

impl FilterInfo {
    /// `u`, `U` (row-major), `xbar`, as carried on the bus.
    pub fn to_array(&self) -> [f64; 24] {
        let mut out = [0.0; 24];
        out[..4].copy_from_slice(self.u.as_slice());
        for r in 0..4 {
            for c in 0..4 {
                out[4 + 4 * r + c] = self.big_u[(r, c)];
            }
        }
        out[20..].copy_from_slice(self.xbar.as_slice());
        out
    }

    /// The inverse of [`FilterInfo::to_array`].
    pub fn from_array(a: &[f64; 24]) -> FilterInfo {
        FilterInfo {
            u: Vec4::from_column_slice(&a[..4]),
            big_u: Mat4::from_fn(|r, c| a[4 + 4 * r + c]),
            xbar: Vec4::from_column_slice(&a[20..]),
        }
    }

    /// Whether every number is finite (messages that are not are dropped).
    pub fn is_finite(&self) -> bool {
        self.u
            .iter()
            .chain(self.big_u.iter())
            .chain(self.xbar.iter())
            .all(|v| v.is_finite())
    }
}

/// `u = H^T R^-1 z`, `U = H^T R^-1 H`; zero without a measurement (or with a
/// singular `R`, which carries no usable information).
pub fn information(m: Option<&Measurement>) -> (Vec4, Mat4) {
    match m.and_then(|m| m.r.try_inverse().map(|ri| (m, ri))) {
        None => (Vec4::zeros(), Mat4::zeros()),
        Some((m, ri)) => (h().transpose() * ri * m.z, h().transpose() * ri * h()),
    }
}

/// Why the filter cannot update.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FilterError {
    #[error("filter covariance became singular or non-finite")]
    Singular,
}

/// One agent's filter: its prior for the current step.
#[derive(Debug, Clone, PartialEq)]
pub struct KcfState {
    pub xbar: Vec4,
    pub p: Mat4,
}

/// The result of one update: the posterior for this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Posterior {
    pub xhat: Vec4,
    pub m: Mat4,
}

impl Posterior {
    pub fn position(&self) -> Vec2 {
        Vec2::new(self.xhat[0], self.xhat[1])
    }
    pub fn velocity(&self) -> Vec2 {
        Vec2::new(self.xhat[2], self.xhat[3])
    }
    /// The position block of the posterior covariance.
    pub fn position_cov(&self) -> Mat2 {
        self.m.fixed_view::<2, 2>(0, 0).into_owned()
    }
}

impl KcfState {
    /// A prior centred at `mean` with covariance `p`.
    pub fn new(mean: Vec4, p: Mat4) -> Self {
        KcfState { xbar: mean, p }
    }

    /// The message for this step, with the agent's own measurement.
    pub fn info(&self, m: Option<&Measurement>) -> FilterInfo {
        let (u, big_u) = information(m);
        FilterInfo {
            u,
            big_u,
            xbar: self.xbar,
        }
    }

    /// Fuses the own and neighbours' information with consensus gain `eps`, advances
    /// the prior to the next step, and returns this step's posterior.
    pub fn update(
        &mut self,
        own: &FilterInfo,
        neighbours: &[FilterInfo],
        eps: f64,
        model: &CvModel,
    ) -> Result<Posterior, FilterError> {
        let mut y = own.u;
        let mut s = own.big_u;
        let mut disagreement = Vec4::zeros();
        for n in neighbours {
            y += n.u;
            s += n.big_u;
            disagreement += n.xbar - self.xbar;
        }
        let p_inv = self.p.try_inverse().ok_or(FilterError::Singular)?;
        let m = (p_inv + s).try_inverse().ok_or(FilterError::Singular)?;
        let m = 0.5 * (m + m.transpose());
        let g = eps / (1.0 + m.norm());
        let xhat = self.xbar + m * (y - s * self.xbar) + g * m * disagreement;
        let a = model.transition();
        let p_next = a * m * a.transpose() + model.process_noise();
        if !(xhat.iter().all(|v| v.is_finite()) && p_next.iter().all(|v| v.is_finite())) {
            return Err(FilterError::Singular);
        }
        self.xbar = a * xhat;
        self.p = 0.5 * (p_next + p_next.transpose());
        Ok(Posterior { xhat, m })
    }
}

/// The centralised Kalman filter fed every agent's measurement: the reference.
#[derive(Debug, Clone, PartialEq)]
pub struct CentralKf {
    pub state: KcfState,
}

impl CentralKf {
    pub fn new(mean: Vec4, p: Mat4) -> Self {
        CentralKf {
            state: KcfState::new(mean, p),
        }
    }

    /// Fuses all measurements of this step and advances.
    pub fn update(
        &mut self,
        measurements: &[Measurement],
        model: &CvModel,
    ) -> Result<Posterior, FilterError> {
        let mut all = FilterInfo {
            u: Vec4::zeros(),
            big_u: Mat4::zeros(),
            xbar: self.state.xbar,
        };
        for m in measurements {
            let (u, big_u) = information(Some(m));
            all.u += u;
            all.big_u += big_u;
        }
        self.state.update(&all, &[], 0.0, model)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{SeedableRng, rngs::StdRng};
    use rand_distr::{Distribution, Normal};

    const MODEL: CvModel = CvModel {
        dt: 0.033,
        accel_noise: 0.05,
    };

    fn prior() -> KcfState {
        KcfState::new(Vec4::new(0.0, 0.0, 0.0, 0.0), Mat4::identity() * 0.5)
    }

    #[test]
    fn without_neighbours_it_is_the_plain_kalman_filter() {
        let mut kcf = prior();
        let (mut x, mut p) = (prior().xbar, prior().p);
        let a = MODEL.transition();
        let hm = h();
        for k in 0..50 {
            let z = Measurement {
                z: Vec2::new(1.0 + 0.01 * k as f64, -0.5),
                r: Mat2::new(0.02, 0.005, 0.005, 0.03),
            };
            let m = if k % 7 == 3 { None } else { Some(&z) };
            let post = kcf.update(&kcf.info(m), &[], 0.3, &MODEL).unwrap();
            // Covariance form: K = P H^T (H P H^T + R)^-1.
            let (xh, mh) = match m {
                Some(z) => {
                    let k_gain =
                        p * hm.transpose() * (hm * p * hm.transpose() + z.r).try_inverse().unwrap();
                    (
                        x + k_gain * (z.z - hm * x),
                        (Mat4::identity() - k_gain * hm) * p,
                    )
                }
                None => (x, p),
            };
            assert!((post.xhat - xh).norm() < 1e-10, "step {k}");
            assert!((post.m - mh).norm() < 1e-10, "step {k}");
            x = a * xh;
            p = a * mh * a.transpose() + MODEL.process_noise();
        }
    }

    #[test]
    fn filter_information_round_trips_through_its_wire_form() {
        let info = FilterInfo {
            u: Vec4::new(1.0, 2.0, 3.0, 4.0),
            big_u: Mat4::from_fn(|r, c| (10 * r + c) as f64),
            xbar: Vec4::new(-1.0, -2.0, -3.0, -4.0),
        };
        assert_eq!(FilterInfo::from_array(&info.to_array()), info);
    }

    #[test]
    fn a_blackout_grows_the_covariance_and_a_sighting_shrinks_it() {
        let mut kcf = prior();
        let z = Measurement {
            z: Vec2::new(0.3, 0.1),
            r: Mat2::identity() * 0.01,
        };
        for _ in 0..30 {
            kcf.update(&kcf.info(Some(&z)), &[], 0.0, &MODEL).unwrap();
        }
        let seen = kcf.p.fixed_view::<2, 2>(0, 0).trace();
        let mut last = seen;
        for _ in 0..100 {
            let post = kcf.update(&kcf.info(None), &[], 0.0, &MODEL).unwrap();
            let now = post.position_cov().trace();
            assert!(now >= last * (1.0 - 1e-12));
            last = now;
        }
        assert!(last > 2.0 * seen, "{last} vs {seen}");
        let post = kcf.update(&kcf.info(Some(&z)), &[], 0.0, &MODEL).unwrap();
        assert!(post.position_cov().trace() < 0.5 * last);
    }

    /// Five agents on a ring, each seeing the target with its own noise, some
    /// blind: the consensus estimates converge to each other and stay within a
    /// stated factor of the centralised filter's error.
    #[test]
    fn consensus_tracks_close_to_the_centralised_filter() {
        let mut rng = StdRng::seed_from_u64(7);
        let n = 5;
        let sigmas = [0.02, 0.05, 0.1, 0.0, 0.0]; // the last two never see the target
        let mut agents: Vec<KcfState> = (0..n)
            .map(|i| KcfState::new(Vec4::new(0.2 * i as f64, -0.1, 0.0, 0.0), Mat4::identity()))
            .collect();
        let mut central = CentralKf::new(Vec4::zeros(), Mat4::identity());
        let (mut err_kcf, mut err_central, mut spread) = (0.0, 0.0, 0.0);
        let steps = 600;
        for k in 0..steps {
            let t = k as f64 * MODEL.dt;
            let truth = Vec2::new((0.1 * t).cos(), 0.5 * (0.1 * t).sin());
            let meas: Vec<Option<Measurement>> = sigmas
                .iter()
                .map(|&s| {
                    (s > 0.0).then(|| {
                        let d = Normal::new(0.0, s).unwrap();
                        Measurement {
                            z: truth + Vec2::new(d.sample(&mut rng), d.sample(&mut rng)),
                            r: Mat2::identity() * s * s,
                        }
                    })
                })
                .collect();
            let infos: Vec<FilterInfo> = agents
                .iter()
                .zip(&meas)
                .map(|(a, m)| a.info(m.as_ref()))
                .collect();
            let posts: Vec<Posterior> = (0..n)
                .map(|i| {
                    let nb = [infos[(i + 1) % n], infos[(i + n - 1) % n]];
                    agents[i].update(&infos[i], &nb, 0.5, &MODEL).unwrap()
                })
                .collect();
            let all: Vec<Measurement> = meas.iter().flatten().copied().collect();
            let c = central.update(&all, &MODEL).unwrap();
            if k >= steps / 2 {
                err_kcf += posts
                    .iter()
                    .map(|p| (p.position() - truth).norm())
                    .sum::<f64>()
                    / n as f64;
                err_central += (c.position() - truth).norm();
                let mean: Vec2 = posts.iter().map(Posterior::position).sum::<Vec2>() / n as f64;
                spread += posts
                    .iter()
                    .map(|p| (p.position() - mean).norm())
                    .fold(0.0, f64::max);
            }
        }
        let m = (steps - steps / 2) as f64;
        let (e, c, s) = (err_kcf / m, err_central / m, spread / m);
        eprintln!(
            "mean position error: consensus {e:.5} m, central {c:.5} m; disagreement {s:.5} m"
        );
        // Stated factor: the consensus filter's mean error is within 3x the central one.
        assert!(e < 3.0 * c, "consensus {e} vs central {c}");
        assert!(e < 0.05, "consensus error {e}");
        assert!(s < 0.05, "estimates disagree by {s}");
    }
}
