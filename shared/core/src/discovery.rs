//! Whom an agent hears: everyone (the paper), a radio of fixed range, or the range
//! each agent asks for so that its cell is certain (adaptive discovery).
//!
//! Contract. A cell built from the agents within range `R` of its site is the true
//! Voronoi cell when `R >= 2 r`, `r` its farthest vertex from the site (Cortes,
//! Martinez, Karatas and Bullo 2004: any agent that could cut the cell is within twice
//! the distance of some point of it). [`certain`] is that test.
//!
//! Under [`Discovery::Adaptive`] an agent asks, at the end of each step, for the range
//! of the next one ([`next_range`]): twice its farthest vertex, widened by the
//! `margin` and by the distance two robots can close in a step (`2 v_max dt` each way,
//! `4 v_max dt` on the diameter). The radio (the world side) then links two agents
//! when they are within the larger of their two ranges, so each hears at least
//! everyone within its own. Step 0 uses the ranges of the deployment plan
//! ([`deployment_ranges`]); a restarted agent's first step uses none (everyone hears
//! it, and it hears everyone); an agent whose neighbour left widens to take in the
//! departed cell ([`range_after_departure`]). A cell that is uncertain anyway (a vertex
//! moved faster than the margin allowed) is reported; its own too-large polygon then
//! bounds the next range, so the next step is certain.

use crate::cell::Cell;
use crate::geom::{Arena, Vec2};

/// How agents find whom to hear.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Discovery {
    /// Everyone hears everyone.
    Everyone,
    /// A radio of this range (m): cells may be uncertain, as the radio makes them.
    Radius(f64),
    /// Each agent asks for the range that makes its cell certain; `margin` widens it
    /// (relative, `>= 0`).
    Adaptive { margin: f64 },
}

impl Discovery {
    /// The range an agent hears within this step: the fixed radius, or under adaptive
    /// discovery the one the radio applied (`radio`, normally what the agent asked
    /// for; `None`: everyone).
    pub fn range(&self, radio: Option<f64>) -> Option<f64> {
        match *self {
            Discovery::Everyone => None,
            Discovery::Radius(r) => Some(r),
            Discovery::Adaptive { .. } => radio,
        }
    }

    /// Whether agents choose their range (and the world must read it from them).
    pub fn is_adaptive(&self) -> bool {
        matches!(self, Discovery::Adaptive { .. })
    }

    /// The scenario's name for this mode.
    pub fn name(&self) -> &'static str {
        match self {
            Discovery::Everyone => "everyone",
            Discovery::Radius(_) => "radius",
            Discovery::Adaptive { .. } => "adaptive",
        }
    }
}

/// A range as a number read from elsewhere (a message, a report): a positive finite
/// number is that range, anything else means everyone.
pub fn range_from(value: f64) -> Option<f64> {
    (value.is_finite() && value > 0.0).then_some(value)
}

/// Whether `cell`, built from everyone within `range` of its site, is the true Voronoi
/// cell (no range: everyone was heard).
pub fn certain(cell: &Cell, range: Option<f64>) -> bool {
    range.is_none_or(|r| r >= 2.0 * cell.max_vertex_distance())
}

/// The range to ask for at the next step under adaptive discovery, from this step's
/// cell: `2 (1 + margin) r + 4 v_max dt`, or `None` (everyone) when that reaches across
/// the arena (`diameter`).
pub fn next_range(cell: &Cell, margin: f64, step_reach: f64, diameter: f64) -> Option<f64> {
    let r = 2.0 * (1.0 + margin) * cell.max_vertex_distance() + 4.0 * step_reach;
    (r.is_finite() && r < diameter).then_some(r)
}

/// The ranges of the first step under adaptive discovery, from the deployment plan
/// (every robot's starting point, as the scenario places them): what each agent would
/// ask for had it heard everyone at a step before. Computed by the radio, like tuning
/// radios before a deployment; the agents still build their cells from what they hear,
/// and check them. `None` for a site the cell cannot be built for.
pub fn deployment_ranges(
    sites: &[Vec2],
    arena: &Arena,
    margin: f64,
    step_reach: f64,
) -> Vec<Option<f64>> {
    let known: Vec<(usize, Vec2)> = sites.iter().copied().enumerate().collect();
    known
        .iter()
        .map(|&(i, p)| {
            let cell = Cell::build(i, p, &known, arena).ok()?;
            next_range(&cell, margin, step_reach, arena.diameter())
        })
        .collect()
}

/// The range an agent needs once agent `k` (at `p_k`, which heard within `range_k`)
/// has left: its cell may now take in `k`'s, which lay within `range_k / 2` of `p_k`,
/// so twice the distance to there (`None`, everyone, if either range is).
pub fn range_after_departure(
    p: Vec2,
    range: Option<f64>,
    p_k: Vec2,
    range_k: Option<f64>,
) -> Option<f64> {
    Some(range?.max(2.0 * (p - p_k).norm() + range_k?))
}

/// Whether two agents at `a` and `b` are linked when they hear within `range_a` and
/// `range_b` (`None`: everyone): each hears at least everyone within its own range.
pub fn linked(a: Vec2, range_a: Option<f64>, b: Vec2, range_b: Option<f64>) -> bool {
    match (range_a, range_b) {
        (None, _) | (_, None) => true,
        (Some(ra), Some(rb)) => (a - b).norm() <= ra.max(rb),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arena() -> Arena {
        Arena::new(-1.6, 1.6, -1.0, 1.0).unwrap()
    }

    /// 35 scattered sites (a fixed low-discrepancy pattern: no four on a circle).
    fn sites() -> Vec<(usize, Vec2)> {
        (0..35)
            .map(|k| {
                let (u, v) = (
                    (k as f64 * 0.618_034).fract(),
                    (k as f64 * 0.754_878).fract(),
                );
                (
                    k,
                    Vec2::new(-1.5 + 3.0 * u, -0.9 + 1.8 * (v + 0.5 * u).fract()),
                )
            })
            .collect()
    }

    fn sorted(mut v: Vec<usize>) -> Vec<usize> {
        v.sort_unstable();
        v
    }

    /// The cell of agent `i` at `p` built from the agents of `all` within `r` of it.
    fn cell_within(all: &[(usize, Vec2)], (i, p): (usize, Vec2), r: f64, arena: &Arena) -> Cell {
        let near: Vec<_> = all
            .iter()
            .copied()
            .filter(|(_, q)| (q - p).norm() <= r)
            .collect();
        Cell::build(i, p, &near, arena).unwrap()
    }

    #[test]
    fn a_cell_from_the_agents_within_twice_its_farthest_vertex_is_the_true_cell() {
        let (all, arena) = (sites(), arena());
        for &(i, p) in &all {
            let truth = Cell::build(i, p, &all, &arena).unwrap();
            // A hair over the bound: the cell built from fewer agents rounds apart.
            let r = 2.0 * truth.max_vertex_distance() * (1.0 + 1e-12);
            let cell = cell_within(&all, (i, p), r, &arena);
            assert!(certain(&cell, Some(r)), "agent {i}");
            assert_eq!(
                sorted(cell.neighbours()),
                sorted(truth.neighbours()),
                "agent {i}"
            );
            assert_eq!(cell.vertices.len(), truth.vertices.len(), "agent {i}");
            for a in &cell.vertices {
                let nearest = truth
                    .vertices
                    .iter()
                    .map(|b| (a - b).norm())
                    .fold(1.0, f64::min);
                assert!(nearest < 1e-12, "agent {i}: vertex {a} is {nearest:e} off");
            }
        }
    }

    #[test]
    fn too_small_a_range_is_never_called_certain_when_the_cell_is_wrong() {
        let (all, arena) = (sites(), arena());
        let mut wrong = 0;
        for &(i, p) in &all {
            let truth = Cell::build(i, p, &all, &arena).unwrap();
            for r in [0.3, 0.45, 0.6, 0.9] {
                let cell = cell_within(&all, (i, p), r, &arena);
                if sorted(cell.neighbours()) != sorted(truth.neighbours()) {
                    wrong += 1;
                    assert!(!certain(&cell, Some(r)), "agent {i}, range {r}");
                }
            }
        }
        assert!(
            wrong > 10,
            "the small ranges must miss neighbours ({wrong})"
        );
    }

    #[test]
    fn the_next_range_covers_the_cell_and_the_motion_and_saturates_at_everyone() {
        let (all, arena) = (sites(), arena());
        let cell = Cell::build(17, all[17].1, &all, &arena).unwrap();
        let r = cell.max_vertex_distance();
        let next = next_range(&cell, 0.1, 0.01, arena.diameter()).unwrap();
        assert!((next - (2.2 * r + 0.04)).abs() < 1e-15);
        assert_eq!(next_range(&cell, 100.0, 0.01, arena.diameter()), None);
        let lone = Cell::build(0, Vec2::zeros(), &[], &arena).unwrap();
        assert_eq!(next_range(&lone, 0.0, 0.0, arena.diameter()), None);
    }

    #[test]
    fn deployment_ranges_make_the_first_cells_certain_and_a_departure_is_covered() {
        let (all, arena) = (sites(), arena());
        let points: Vec<Vec2> = all.iter().map(|&(_, p)| p).collect();
        let ranges = deployment_ranges(&points, &arena, 0.0, 0.0);
        for &(i, p) in &all {
            let r = ranges[i].expect("35 agents: no cell spans the arena");
            let cell = cell_within(&all, (i, p), r * (1.0 + 1e-12), &arena);
            assert!(certain(&cell, Some(r * (1.0 + 1e-12))), "agent {i}");
        }
        // Agent 17 leaves: every agent that was linked to it, widened, is certain again.
        let rest: Vec<(usize, Vec2)> = all.iter().copied().filter(|&(k, _)| k != 17).collect();
        for &(j, p) in &rest {
            let (pk, rk) = (all[17].1, ranges[17]);
            if !linked(p, ranges[j], pk, rk) {
                continue;
            }
            let r = range_after_departure(p, ranges[j], pk, rk).unwrap() * (1.0 + 1e-12);
            let cell = cell_within(&rest, (j, p), r, &arena);
            assert!(certain(&cell, Some(r)), "agent {j} after 17 left");
        }
        assert_eq!(
            range_after_departure(Vec2::zeros(), None, Vec2::zeros(), Some(1.0)),
            None
        );
    }

    #[test]
    fn links_follow_the_larger_range_and_everyone_links_to_all() {
        let (a, b) = (Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0));
        assert!(linked(a, Some(0.5), b, Some(1.0)));
        assert!(linked(a, Some(1.0), b, Some(0.5)));
        assert!(!linked(a, Some(0.5), b, Some(0.9)));
        assert!(linked(a, None, b, Some(0.1)));
        assert_eq!(
            Discovery::Adaptive { margin: 0.1 }.range(Some(0.7)),
            Some(0.7)
        );
        assert_eq!(Discovery::Radius(0.6).range(Some(0.7)), Some(0.6));
        assert_eq!(Discovery::Everyone.range(Some(0.7)), None);
        assert_eq!(range_from(0.7), Some(0.7));
        for v in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert_eq!(range_from(v), None, "{v}");
        }
    }
}
