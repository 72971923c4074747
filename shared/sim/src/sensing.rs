//! The target sensor each robot carries, owned by the physics side: every step each
//! agent may get a noisy position measurement of the target. Noise grows with
//! distance (`sigma_0 + kappa d`), nothing is seen beyond the sensing range or during a
//! scheduled blackout. Seeded per (run seed, step, agent), so a run repeats exactly
//! whatever order agents are served in.

use coverage_core::geom::{Mat2, Vec2};
use coverage_core::kcf::Measurement;
use rand::{SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, StandardNormal};

/// A stretch of steps `[start, end)` during which the target is unseen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Blackout {
    pub start: usize,
    pub end: usize,
}

/// The sensing model of a scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorModel {
    /// Noise standard deviation at zero distance (m).
    pub sigma0: f64,
    /// Growth of the standard deviation per metre of distance.
    pub kappa: f64,
    /// No measurement beyond this distance (`None`: unlimited).
    pub range: Option<f64>,
    pub blackouts: Vec<Blackout>,
    pub seed: u64,
}

impl SensorModel {
    /// Whether step `step` is inside a blackout.
    pub fn blacked_out(&self, step: usize) -> bool {
        self.blackouts
            .iter()
            .any(|b| (b.start..b.end).contains(&step))
    }

    /// Agent `agent` at `sensor` looks at the target at `target` during step `step`.
    pub fn measure(
        &self,
        step: usize,
        agent: usize,
        sensor: Vec2,
        target: Vec2,
    ) -> Option<Measurement> {
        let d = (target - sensor).norm();
        if self.blacked_out(step) || self.range.is_some_and(|r| d > r) {
            return None;
        }
        let sigma = self.sigma0 + self.kappa * d;
        let mut rng = StdRng::seed_from_u64(mix(self.seed, step as u64, agent as u64));
        let (nx, ny): (f64, f64) = (
            StandardNormal.sample(&mut rng),
            StandardNormal.sample(&mut rng),
        );
        Some(Measurement {
            z: target + sigma * Vec2::new(nx, ny),
            r: Mat2::identity() * sigma * sigma,
        })
    }
}

/// SplitMix64-style mixing of the three seeds into one.
fn mix(seed: u64, step: u64, agent: u64) -> u64 {
    crate::seed::splitmix64(
        seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ agent.wrapping_mul(0xC2B2_AE3D_27D4_EB4F),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> SensorModel {
        SensorModel {
            sigma0: 0.01,
            kappa: 0.05,
            range: Some(1.5),
            blackouts: vec![Blackout {
                start: 100,
                end: 200,
            }],
            seed: 42,
        }
    }

    #[test]
    fn repeats_for_the_same_seed_step_and_agent() {
        let m = model();
        let (s, t) = (Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0));
        assert_eq!(m.measure(5, 2, s, t), m.measure(5, 2, s, t));
        assert_ne!(m.measure(5, 2, s, t), m.measure(5, 3, s, t));
        assert_ne!(m.measure(5, 2, s, t), m.measure(6, 2, s, t));
    }

    #[test]
    fn range_and_blackouts_hide_the_target() {
        let m = model();
        assert!(
            m.measure(0, 0, Vec2::zeros(), Vec2::new(1.6, 0.0))
                .is_none()
        );
        assert!(
            m.measure(150, 0, Vec2::zeros(), Vec2::new(0.5, 0.0))
                .is_none()
        );
        assert!(
            m.measure(200, 0, Vec2::zeros(), Vec2::new(0.5, 0.0))
                .is_some()
        );
    }

    #[test]
    fn noise_grows_with_distance_as_stated() {
        let m = SensorModel {
            range: None,
            blackouts: vec![],
            ..model()
        };
        for d in [0.2, 1.0, 2.0] {
            let target = Vec2::new(d, 0.0);
            let n = 4000;
            let var: f64 = (0..n)
                .map(|k| {
                    (m.measure(k, 0, Vec2::zeros(), target).unwrap().z - target).norm_squared()
                })
                .sum::<f64>()
                / (2 * n) as f64;
            let sigma = 0.01 + 0.05 * d;
            assert!(
                (var.sqrt() / sigma - 1.0).abs() < 0.05,
                "d = {d}: {} vs {sigma}",
                var.sqrt()
            );
            let r = m.measure(0, 0, Vec2::zeros(), target).unwrap().r;
            assert!((r[(0, 0)] - sigma * sigma).abs() < 1e-15);
        }
    }
}
