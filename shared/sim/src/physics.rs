//! The physics side of a run, owned by the reference engine or the coordinator and
//! never by an agent: where every robot truly is, what pose each is told (with
//! localisation noise), and how commands move the robots (with actuator noise).
//! Both the engine and the coordinator step the same [`World`], so a distributed run
//! moves its robots exactly as the reference does.
//!
//! Single integrator: `p += dt u`, clipped to the arena (SPEC 2). Unicycle (SPEC 4):
//! the command is `(v, omega)`, wheel-saturated, forward Euler; the arena's walls stop
//! a robot whose coverage point would leave it. Noise is seeded per (seed, step, robot).

use coverage_core::agent::{Command, OwnPose};
use coverage_core::geom::{Arena, Vec2};
use coverage_core::unicycle::{self, Pose};
use rand::{SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, StandardNormal};

/// Single integrator: `p += dt u`, then clipped to the arena (SPEC 2).
pub fn single_integrator(p: Vec2, u: Vec2, dt: f64, arena: &Arena) -> Vec2 {
    arena.clamp(p + dt * u)
}

/// The smallest pairwise distance among `points` (infinite for fewer than two).
pub fn min_separation(points: &[Vec2]) -> f64 {
    let mut best = f64::INFINITY;
    for (k, a) in points.iter().enumerate() {
        for b in &points[k + 1..] {
            best = best.min((a - b).norm());
        }
    }
    best
}

/// The robots' motion model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Dynamics {
    /// `p += dt * u_cmd`, then clipped to the arena.
    SingleIntegrator,
    /// Robotarium unicycles driven through the near-identity map.
    Unicycle {
        /// Projection distance `l` of the coverage point (m).
        projection: f64,
        /// Standard deviation of the relative error on each applied `(v, omega)`.
        actuator_noise: f64,
        /// Standard deviation of the error on the position each robot is told (m).
        localisation_noise: f64,
    },
}

/// Every robot's true state.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    dynamics: Dynamics,
    arena: Arena,
    dt: f64,
    seed: u64,
    /// Axle centre and heading per robot (the heading is unused for a single integrator).
    poses: Vec<Pose>,
}

fn normal(seed: u64, step: usize, robot: usize, salt: u64) -> StdRng {
    let z = seed
        ^ salt
        ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (robot as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    StdRng::seed_from_u64(crate::seed::splitmix64(z))
}

impl World {
    /// Robots with coverage points at `starts` facing `headings` (radians).
    pub fn new(
        dynamics: Dynamics,
        arena: Arena,
        dt: f64,
        seed: u64,
        starts: &[Vec2],
        headings: &[f64],
    ) -> World {
        let l = match dynamics {
            Dynamics::Unicycle { projection, .. } => projection,
            Dynamics::SingleIntegrator => 0.0,
        };
        let poses = starts
            .iter()
            .enumerate()
            .map(|(i, &p)| Pose::from_point(p, headings.get(i).copied().unwrap_or(0.0), l))
            .collect();
        World {
            dynamics,
            arena,
            dt,
            seed,
            poses,
        }
    }

    fn projection(&self) -> f64 {
        match self.dynamics {
            Dynamics::Unicycle { projection, .. } => projection,
            Dynamics::SingleIntegrator => 0.0,
        }
    }

    pub fn dynamics(&self) -> Dynamics {
        self.dynamics
    }

    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// True coverage points, by robot.
    pub fn points(&self) -> Vec<Vec2> {
        let l = self.projection();
        self.poses.iter().map(|p| p.point(l)).collect()
    }

    /// What robot `i` is told about itself at step `step`: its point (with
    /// localisation noise, kept inside the arena) and heading.
    pub fn own_pose(&self, step: usize, i: usize) -> OwnPose {
        let pose = self.poses[i];
        let mut point = pose.point(self.projection());
        if let Dynamics::Unicycle {
            localisation_noise, ..
        } = self.dynamics
            && localisation_noise > 0.0
        {
            let mut rng = normal(self.seed, step, i, 0x10C);
            let (nx, ny): (f64, f64) = (
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
            );
            point = self
                .arena
                .clamp(point + localisation_noise * Vec2::new(nx, ny));
        }
        OwnPose {
            point,
            heading: pose.theta,
        }
    }

    /// Applies step `step`'s commands; `None` (a silent robot) stops where it is.
    pub fn apply(&mut self, step: usize, commands: &[Option<Command>]) {
        let l = self.projection();
        for (i, (pose, cmd)) in self.poses.iter_mut().zip(commands).enumerate() {
            let Some(cmd) = cmd else { continue };
            match self.dynamics {
                Dynamics::SingleIntegrator => {
                    let p = single_integrator(pose.point(0.0), cmd.velocity, self.dt, &self.arena);
                    *pose = Pose::from_point(p, pose.theta, 0.0);
                }
                Dynamics::Unicycle { actuator_noise, .. } => {
                    let (mut v, mut w) = cmd
                        .unicycle
                        .unwrap_or_else(|| unicycle::si_to_uni(cmd.velocity, pose.theta, l));
                    if actuator_noise > 0.0 {
                        let mut rng = normal(self.seed, step, i, 0xAC7);
                        let (a, b): (f64, f64) = (
                            StandardNormal.sample(&mut rng),
                            StandardNormal.sample(&mut rng),
                        );
                        v *= 1.0 + actuator_noise * a;
                        w *= 1.0 + actuator_noise * b;
                    }
                    let (next, _) = unicycle::step(*pose, v, w, self.dt);
                    // The walls stop a robot whose point would leave the arena.
                    let point = next.point(l);
                    *pose = if self.arena.contains(point, 0.0) {
                        next
                    } else {
                        Pose::from_point(self.arena.clamp(point), next.theta, l)
                    };
                }
            }
        }
    }

    /// The smallest distance between two robots' coverage points.
    pub fn min_separation(&self) -> f64 {
        min_separation(&self.points())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moves_and_stays_inside() {
        let a = Arena::ROBOTARIUM;
        assert_eq!(
            single_integrator(Vec2::zeros(), Vec2::new(0.1, 0.0), 0.5, &a),
            Vec2::new(0.05, 0.0)
        );
        assert_eq!(
            single_integrator(Vec2::new(1.59, 0.0), Vec2::new(1.0, 0.0), 0.5, &a),
            Vec2::new(1.6, 0.0)
        );
    }

    #[test]
    fn a_unicycle_world_moves_points_as_commanded_and_repeats_its_noise() {
        let dynamics = Dynamics::Unicycle {
            projection: 0.05,
            actuator_noise: 0.05,
            localisation_noise: 0.01,
        };
        let starts = [Vec2::new(0.0, 0.0), Vec2::new(0.5, 0.0)];
        let mut a = World::new(dynamics, Arena::ROBOTARIUM, 0.033, 3, &starts, &[0.0, 1.0]);
        let mut b = a.clone();
        assert!((a.points()[1] - starts[1]).norm() < 1e-15);
        let cmd = |w: &World, i: usize| {
            let own = w.own_pose(0, i);
            let (v, om) = unicycle::si_to_uni(Vec2::new(0.1, 0.05), own.heading, 0.05);
            Some(Command {
                velocity: Vec2::new(0.1, 0.05),
                unicycle: Some((v, om)),
            })
        };
        for step in 0..20 {
            let ca = [cmd(&a, 0), cmd(&a, 1)];
            a.apply(step, &ca);
            let cb = [cmd(&b, 0), cmd(&b, 1)];
            b.apply(step, &cb);
        }
        assert_eq!(a, b, "seeded noise repeats");
        let moved = a.points()[0] - starts[0];
        assert!(
            (moved - 20.0 * 0.033 * Vec2::new(0.1, 0.05)).norm() < 0.01,
            "{moved:?}"
        );
        assert_ne!(
            a.own_pose(5, 0).point,
            a.points()[0],
            "localisation noise applies"
        );
    }

    /// Two unicycles driven straight at each other's start: the barrier certificates
    /// keep them at least the safety radius apart (less a stated 5 mm tolerance for
    /// the discrete step and the projection); without them they pass within 5 cm.
    #[test]
    fn barrier_certificates_keep_swapping_unicycles_apart() {
        use coverage_core::barrier::{BarrierParams, constraints, filter};
        let dynamics = Dynamics::Unicycle {
            projection: 0.05,
            actuator_noise: 0.0,
            localisation_noise: 0.0,
        };
        let starts = [Vec2::new(-0.6, 0.01), Vec2::new(0.6, -0.01)];
        let closest = |safe: bool| {
            let mut w = World::new(
                dynamics,
                Arena::ROBOTARIUM,
                0.033,
                0,
                &starts,
                &[0.0, std::f64::consts::PI],
            );
            let mut closest = f64::INFINITY;
            for step in 0..600 {
                let pts = w.points();
                let cmds: Vec<Option<Command>> = (0..2)
                    .map(|i| {
                        let own = w.own_pose(step, i);
                        let goal = starts[1 - i];
                        let mut u = (goal - own.point) * 0.5;
                        if u.norm() > 0.2 {
                            u *= 0.2 / u.norm();
                        }
                        if safe {
                            let cons = constraints(
                                own.point,
                                &[pts[1 - i]],
                                &Arena::ROBOTARIUM,
                                &BarrierParams::default(),
                            );
                            u = filter(u, &cons).velocity();
                        }
                        Some(Command {
                            velocity: u,
                            unicycle: Some(unicycle::si_to_uni(u, own.heading, 0.05)),
                        })
                    })
                    .collect();
                w.apply(step, &cmds);
                closest = closest.min(w.min_separation());
            }
            closest
        };
        let (with, without) = (closest(true), closest(false));
        assert!(
            with >= 0.17 - 0.005,
            "closest approach with barriers {with}"
        );
        assert!(
            without < 0.05,
            "closest approach without barriers {without}"
        );
    }

    #[test]
    fn a_silent_robot_stops() {
        let mut w = World::new(
            Dynamics::SingleIntegrator,
            Arena::ROBOTARIUM,
            0.1,
            0,
            &[Vec2::new(0.2, 0.2)],
            &[],
        );
        w.apply(0, &[None]);
        assert_eq!(w.points()[0], Vec2::new(0.2, 0.2));
    }
}
