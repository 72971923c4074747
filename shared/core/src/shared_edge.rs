//! Whether two agents share a Voronoi edge, decided so that both agree bit for bit.
//!
//! Contract: [`shares_edge`] is a function of the two agents' ids and positions and of
//! the positions of every other site, taken in id order, and it is evaluated with the
//! lower id first whoever asks: two agents holding the same sites (every live agent's
//! position, as everyone hearing everyone gives them) get the same answer to the bit.
//! That is what a round of TVD-Dk needs to go only to the agents that use it: agent
//! `i` sends its round value to `j` exactly when `j` waits for it.
//!
//! The answer is the exact one up to rounding: the bisector of the two sites, within
//! the arena, clipped by the half-plane "closer to the lower id than to `k`" of every
//! other site `k`, keeps a segment of positive length. An agent's own cell (built by
//! [`crate::cell::Cell`] in its own arithmetic) may differ from it in the last bits, so
//! a neighbour across an edge of a few ulps may be missing from one and present in
//! the other; such an edge's dc/dp block is as small, and both the reference and the
//! distributed run use the same answer.
//!
//! [`round_peers`] applies it to the agents a cell could share an edge with (those
//! whose bisector passes within [`CANDIDATE_MARGIN`] of the cell; every other pair is
//! apart by far more than rounding), and says `None` when two sites coincide (their
//! cells are split by a convention, not a bisector: everyone then sends to everyone).

use crate::cell::{COINCIDENT_TOLERANCE, Cell};
use crate::geom::{Arena, Vec2};

/// Relative (to the arena's diameter) distance from a cell within which a bisector
/// makes its agent a candidate: a million times the rounding of a cell's vertices.
pub const CANDIDATE_MARGIN: f64 = 1e-7;

/// Whether agents `a` and `b` share a Voronoi edge of positive length among `sites`
/// (every site, `a` and `b` included, ascending by id), in `arena`. Symmetric to the
/// bit: the pair is taken lower id first.
pub fn shares_edge(a: usize, b: usize, sites: &[(usize, Vec2)], arena: &Arena) -> bool {
    edge_length(a, b, sites, arena) > 0.0
}

/// The length of the Voronoi edge agents `a` and `b` share among `sites` (see
/// [`shares_edge`]; 0 when none), computed lower id first.
pub fn edge_length(a: usize, b: usize, sites: &[(usize, Vec2)], arena: &Arena) -> f64 {
    let (a, b) = (a.min(b), a.max(b));
    let find = |id: usize| sites.iter().find(|(k, _)| *k == id).map(|&(_, p)| p);
    let (Some(pa), Some(pb)) = (find(a), find(b)) else {
        return 0.0;
    };
    let normal = pb - pa;
    let mid = (pa + pb) * 0.5;
    // q(t) = mid + t dir runs along the bisector.
    let dir = Vec2::new(-normal.y, normal.x);
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    // Keeps { t : s t <= r }; false once nothing is left.
    let mut keep = |s: f64, r: f64| -> bool {
        if s > 0.0 {
            hi = hi.min(r / s);
        } else if s < 0.0 {
            lo = lo.max(r / s);
        } else if r < 0.0 {
            return false;
        }
        lo < hi
    };
    let walls = [
        (-dir.x, mid.x - arena.xmin),
        (dir.x, arena.xmax - mid.x),
        (-dir.y, mid.y - arena.ymin),
        (dir.y, arena.ymax - mid.y),
    ];
    for (s, r) in walls {
        if !keep(s, r) {
            return 0.0;
        }
    }
    let base = pa.norm_squared();
    for &(k, pk) in sites {
        if k == a || k == b {
            continue;
        }
        // |q - pa| <= |q - pk|  <=>  q . (pk - pa) <= (|pk|^2 - |pa|^2) / 2.
        let n = pk - pa;
        let c = 0.5 * (pk.norm_squared() - base);
        if !keep(dir.dot(&n), c - mid.dot(&n)) {
            return 0.0;
        }
    }
    if lo < hi { (hi - lo) * dir.norm() } else { 0.0 }
}

/// The agents `cell`'s owner exchanges round values with: those among `sites` (every
/// live agent, the owner included, ascending by id) it shares an edge with by
/// [`shares_edge`]; `None` if two sites coincide.
pub fn round_peers(cell: &Cell, sites: &[(usize, Vec2)], arena: &Arena) -> Option<Vec<usize>> {
    let scale = arena.diameter();
    if any_coincide(sites, COINCIDENT_TOLERANCE * scale) {
        return None;
    }
    let me = cell.owner;
    let margin = CANDIDATE_MARGIN * scale;
    let peers = sites
        .iter()
        .filter(|&&(j, pj)| {
            if j == me {
                return false;
            }
            // Signed distance of the cell's farthest vertex past the bisector.
            let gap = pj - cell.site;
            let mid = cell.site + 0.5 * gap;
            let reach = cell
                .vertices
                .iter()
                .map(|v| (v - mid).dot(&gap))
                .fold(f64::NEG_INFINITY, f64::max);
            reach >= -margin * gap.norm()
        })
        .map(|&(j, _)| j)
        .filter(|&j| shares_edge(me, j, sites, arena))
        .collect();
    Some(peers)
}

/// Whether two of `sites` are within `dist` of each other (a sweep over x).
fn any_coincide(sites: &[(usize, Vec2)], dist: f64) -> bool {
    let mut xs: Vec<Vec2> = sites.iter().map(|&(_, p)| p).collect();
    xs.sort_by(|p, q| p.x.total_cmp(&q.x));
    for (k, p) in xs.iter().enumerate() {
        for q in &xs[k + 1..] {
            if q.x - p.x > dist {
                break;
            }
            if (q - p).norm() <= dist {
                return true;
            }
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sites_of(points: &[(f64, f64)]) -> Vec<(usize, Vec2)> {
        points
            .iter()
            .enumerate()
            .map(|(k, &(x, y))| (k, Vec2::new(x, y)))
            .collect()
    }

    fn cell_of(me: usize, sites: &[(usize, Vec2)], arena: &Arena) -> Cell {
        let known: Vec<(usize, Vec2)> = sites.iter().copied().filter(|(k, _)| *k != me).collect();
        Cell::build_canonical(me, sites[me].1, &known, arena).unwrap()
    }

    #[test]
    fn a_row_of_three_pairs_only_next_neighbours() {
        let arena = Arena::ROBOTARIUM;
        let sites = sites_of(&[(-1.0, 0.0), (0.0, 0.0), (1.0, 0.0)]);
        assert!(shares_edge(0, 1, &sites, &arena));
        assert!(shares_edge(1, 2, &sites, &arena));
        assert!(!shares_edge(0, 2, &sites, &arena));
        assert_eq!(
            round_peers(&cell_of(1, &sites, &arena), &sites, &arena),
            Some(vec![0, 2])
        );
        assert_eq!(
            round_peers(&cell_of(0, &sites, &arena), &sites, &arena),
            Some(vec![1])
        );
    }

    #[test]
    fn a_bisector_met_only_beyond_the_arena_is_no_edge() {
        // 0 and 1 are closer to each other than to 2 on their bisector x = 0 only
        // above y = 1.9; the arena ends at y = 1. Without 2 they share the whole line.
        let arena = Arena::ROBOTARIUM;
        let sites = sites_of(&[(-1.0, -0.5), (1.0, -0.5), (0.0, -0.7)]);
        assert!(!shares_edge(0, 1, &sites, &arena));
        assert!(!shares_edge(1, 0, &sites, &arena));
        assert!(shares_edge(0, 2, &sites, &arena));
        assert!(shares_edge(0, 1, &sites[..2], &arena));
        let tall = Arena {
            ymax: 2.5,
            ..Arena::ROBOTARIUM
        };
        assert!(shares_edge(0, 1, &sites, &tall));
    }

    #[test]
    fn coincident_sites_leave_it_to_everyone() {
        let arena = Arena::ROBOTARIUM;
        let sites = sites_of(&[(0.0, 0.0), (0.0, 0.0), (1.0, 0.0)]);
        assert_eq!(
            round_peers(&cell_of(2, &sites, &arena), &sites, &arena),
            None
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

        /// Symmetric to the bit, and the same pairs as the cells' own edges but for
        /// edges shorter than a nanometre, for random swarms.
        #[test]
        fn both_ends_agree_and_match_the_cells(
            points in prop::collection::vec((-1.59f64..1.59, -0.99f64..0.99), 2..40),
        ) {
            let arena = Arena::ROBOTARIUM;
            let sites = sites_of(&points);
            let n = sites.len();
            let cells: Vec<Cell> = (0..n).map(|i| cell_of(i, &sites, &arena)).collect();
            let peers: Vec<Option<Vec<usize>>> =
                cells.iter().map(|c| round_peers(c, &sites, &arena)).collect();
            prop_assume!(peers.iter().all(Option::is_some));
            for i in 0..n {
                let mine = peers[i].as_ref().unwrap();
                for &j in mine {
                    prop_assert!(peers[j].as_ref().unwrap().contains(&i), "{i} sends to {j}, who does not wait");
                }
                for j in (0..n).filter(|&j| j != i) {
                    let shared = edge_length(i, j, &sites, &arena);
                    let own = cells[i].edge_with(j).map_or(0.0, |e| (e.b - e.a).norm());
                    if shared > 1e-9 || own > 1e-9 {
                        prop_assert!(mine.contains(&j), "{i} and {j}: shared {shared:e}, own edge {own:e}");
                        prop_assert!((shared - own).abs() < 1e-9, "{i} and {j}: shared {shared:e}, own edge {own:e}");
                    }
                }
            }
        }
    }
}
