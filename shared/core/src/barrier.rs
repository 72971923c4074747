//! Decentralised single-integrator barrier certificates (SPEC 4): each agent solves
//! its own small QP, `min |u - u_hat|^2` subject to half of each pairwise constraint
//! with the agents it knows and one constraint per arena wall.
//!
//! Pairwise, with `dx = p_i - p_j` and `h = |dx|^2 - r_s^2`:
//! `-2 dx^T (u_i - u_j) <= gamma h^3`; agent `i` takes `-2 dx^T u_i <= gamma h^3 / 2`
//! and trusts `j` with the other half. Walls, with `h = distance - r_s / 2`:
//! `-n^T u <= gamma h^3` for the wall's inward normal `n`.
//!
//! The QP has two unknowns, so it is solved exactly: the optimum has at most two
//! active constraints, so it is the nearest feasible point among `u_hat`, its
//! projections on each constraint line and the intersections of each pair. No
//! feasible point means the constraints conflict: the fallback is to stop (`u = 0`),
//! and the caller counts it. O(m^2) checks of m constraints for m up to a few dozen.

use crate::geom::{Arena, Vec2};

/// Barrier parameters (Robotarium values by default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BarrierParams {
    pub gamma: f64,
    pub safety_radius: f64,
}

impl Default for BarrierParams {
    fn default() -> Self {
        BarrierParams {
            gamma: 100.0,
            safety_radius: 0.17,
        }
    }
}

/// `a . u <= b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Constraint {
    pub a: Vec2,
    pub b: f64,
}

/// What the safety filter did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Safety {
    /// `u_hat` was already safe.
    Unchanged(Vec2),
    /// The command was changed to this.
    Filtered(Vec2),
    /// The constraints conflict: stop.
    Fallback,
}

impl Safety {
    pub fn velocity(&self) -> Vec2 {
        match *self {
            Safety::Unchanged(u) | Safety::Filtered(u) => u,
            Safety::Fallback => Vec2::zeros(),
        }
    }
}

/// The constraints agent at `p` takes for the agents at `others` and the walls.
pub fn constraints(
    p: Vec2,
    others: &[Vec2],
    arena: &Arena,
    params: &BarrierParams,
) -> Vec<Constraint> {
    let (g, rs) = (params.gamma, params.safety_radius);
    let mut out: Vec<Constraint> = others
        .iter()
        .map(|&q| {
            let dx = p - q;
            let h = dx.norm_squared() - rs * rs;
            Constraint {
                a: -2.0 * dx,
                b: 0.5 * g * h.powi(3),
            }
        })
        .collect();
    let walls = [
        (Vec2::new(1.0, 0.0), p.x - arena.xmin),
        (Vec2::new(-1.0, 0.0), arena.xmax - p.x),
        (Vec2::new(0.0, 1.0), p.y - arena.ymin),
        (Vec2::new(0.0, -1.0), arena.ymax - p.y),
    ];
    for (n, d) in walls {
        let h = d - 0.5 * rs;
        out.push(Constraint {
            a: -n,
            b: g * h.powi(3),
        });
    }
    out
}

/// Solves `min |u - u_hat|^2 s.t. a_k . u <= b_k` exactly.
///
/// When `u = 0` is feasible (every `b_k >= 0`, i.e. nobody inside the safety radius)
/// the optimum is within `|u_hat|` of `u_hat`, so `|u*| <= 2 |u_hat|`, and a constraint
/// with `2 |a_k| |u_hat| < b_k` cannot be active there: it is dropped before the
/// enumeration, which leaves the optimum unchanged (the problem is convex) and keeps
/// the work to the few agents close enough to matter.
pub fn filter(u_hat: Vec2, cons: &[Constraint]) -> Safety {
    let reach = 2.0 * u_hat.norm();
    let pruned: Vec<Constraint>;
    let cons = if cons.iter().all(|c| c.b >= 0.0) {
        pruned = cons
            .iter()
            .copied()
            .filter(|c| c.a.norm() * reach >= c.b)
            .collect();
        &pruned[..]
    } else {
        cons
    };
    let scale = 1.0 + u_hat.norm();
    let feasible = |u: Vec2| {
        cons.iter()
            .all(|c| c.a.dot(&u) <= c.b + 1e-10 * (scale * c.a.norm() + c.b.abs()))
    };
    if feasible(u_hat) {
        return Safety::Unchanged(u_hat);
    }
    let mut best: Option<(f64, Vec2)> = None;
    let mut consider = |u: Vec2| {
        if u.iter().all(|v| v.is_finite()) && feasible(u) {
            let d = (u - u_hat).norm_squared();
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, u));
            }
        }
    };
    for c in cons {
        let n2 = c.a.norm_squared();
        if n2 > 0.0 {
            consider(u_hat - c.a * ((c.a.dot(&u_hat) - c.b) / n2));
        }
    }
    for (k, c) in cons.iter().enumerate() {
        for d in &cons[k + 1..] {
            let det = c.a.x * d.a.y - c.a.y * d.a.x;
            if det.abs() <= 1e-14 * c.a.norm() * d.a.norm() {
                continue;
            }
            consider(Vec2::new(
                (c.b * d.a.y - c.a.y * d.b) / det,
                (c.a.x * d.b - c.b * d.a.x) / det,
            ));
        }
    }
    match best {
        Some((_, u)) => Safety::Filtered(u),
        None => Safety::Fallback,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_safe_command_is_left_alone() {
        let p = Vec2::zeros();
        let cons = constraints(
            p,
            &[Vec2::new(1.0, 0.0)],
            &Arena::ROBOTARIUM,
            &BarrierParams::default(),
        );
        assert_eq!(
            filter(Vec2::new(-0.1, 0.0), &cons),
            Safety::Unchanged(Vec2::new(-0.1, 0.0))
        );
    }

    #[test]
    fn heading_into_a_close_neighbour_is_slowed_to_the_boundary() {
        let p = Vec2::zeros();
        let q = Vec2::new(0.18, 0.0);
        let cons = constraints(p, &[q], &Arena::ROBOTARIUM, &BarrierParams::default());
        let s = filter(Vec2::new(0.2, 0.05), &cons);
        let u = s.velocity();
        assert!(matches!(s, Safety::Filtered(_)));
        // On the pairwise constraint line, and the sideways part kept.
        assert!((cons[0].a.dot(&u) - cons[0].b).abs() < 1e-12);
        assert!((u.y - 0.05).abs() < 1e-12);
    }

    #[test]
    fn conflicting_constraints_fall_back_to_stopping() {
        let cons = [
            Constraint {
                a: Vec2::new(1.0, 0.0),
                b: -1.0,
            },
            Constraint {
                a: Vec2::new(-1.0, 0.0),
                b: -1.0,
            },
        ];
        assert_eq!(filter(Vec2::new(0.3, 0.0), &cons), Safety::Fallback);
        assert_eq!(Safety::Fallback.velocity(), Vec2::zeros());
    }

    proptest! {
        /// The exact solution is feasible and no feasible point on a fine grid is
        /// closer to u_hat (a brute-force check of optimality).
        #[test]
        fn the_solution_is_feasible_and_optimal(
            others in prop::collection::vec((-0.6f64..0.6, -0.6f64..0.6), 0..6),
            ux in -0.3f64..0.3, uy in -0.3f64..0.3,
        ) {
            let p = Vec2::new(0.0, 0.0);
            let others: Vec<Vec2> = others.iter().map(|&(x, y)| Vec2::new(x, y)).filter(|q| q.norm() > 0.18).collect();
            let cons = constraints(p, &others, &Arena::ROBOTARIUM, &BarrierParams::default());
            let u_hat = Vec2::new(ux, uy);
            match filter(u_hat, &cons) {
                Safety::Fallback => {}
                s => {
                    let u = s.velocity();
                    for c in &cons {
                        prop_assert!(c.a.dot(&u) <= c.b + 1e-8 * (1.0 + c.b.abs()));
                    }
                    let d = (u - u_hat).norm();
                    for i in -60..=60 {
                        for j in -60..=60 {
                            let v = Vec2::new(i as f64 * 0.01, j as f64 * 0.01);
                            if cons.iter().all(|c| c.a.dot(&v) <= c.b) {
                                prop_assert!((v - u_hat).norm() >= d - 1e-9);
                            }
                        }
                    }
                }
            }
        }
    }
}
