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
//!
//! Under a communication radius the two ends of a pair hear different sites, so
//! [`round_peers_within`] takes the same test over the sites both hear (each end
//! holds them all, with the same numbers): a superset of each end's cell neighbours,
//! decided alike at both ends.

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
    let others = sites
        .iter()
        .filter(|&&(k, _)| k != a && k != b)
        .map(|&(_, p)| p);
    bisector_within(pa, pb, others, arena)
}

/// The length of the bisector of `pa` and `pb` within `arena` that is closer to `pa`
/// than to every one of `others`; `pa` is the lower id's. It stops at the first site
/// that leaves nothing, and its answer does not depend on the order of `others` (the
/// ends of the segment are a maximum and a minimum).
fn bisector_within(pa: Vec2, pb: Vec2, others: impl Iterator<Item = Vec2>, arena: &Arena) -> f64 {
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
    for pk in others {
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

/// Under a communication radius `r`, the agents the owner `me` exchanges round values
/// with, among `sites` (the owner and every agent it heard, each within `r` of it,
/// ascending by id): each `j` whose bisector with the owner keeps a segment of positive
/// length among the sites both of them hear (the test of [`shares_edge`] over the
/// owner, `j`, and every other site within `r` of `j` too, by the radio's own test
/// `|p_k - p_j| <= r`), and each `j` two of whose common sites coincide (the pair
/// exchanges anyway).
///
/// Both ends of a pair compute this from the same numbers (each heard the other and
/// every common site), so `i` sends to `j` exactly when `j` waits for `i`. Each end's
/// cell is clipped by every common site and more, so an edge it has with the other is
/// on that bisector within the common sites: the pairs include every pair of cell
/// neighbours (but for edges of a few ulps, as with [`round_peers`]), and a pair they
/// add only sends a value its receiver leaves out (it has no dc/dp block for it).
pub fn round_peers_within(me: usize, sites: &[(usize, Vec2)], r: f64, arena: &Arena) -> Vec<usize> {
    let Some(&(_, own)) = sites.iter().find(|(k, _)| *k == me) else {
        debug_assert!(false, "the owner {me} is among its sites");
        return Vec::new();
    };
    let tolerance = COINCIDENT_TOLERANCE * arena.diameter();
    // The common sites are some of these: if none of these coincide, none of theirs do.
    let may_coincide = any_coincide(sites, tolerance);
    // Nearest the owner first: what cuts a pair's bisector off lies mostly between
    // them, so the test mostly stops after a few sites.
    let mut near: Vec<(usize, Vec2)> = sites.to_vec();
    near.sort_by(|x, y| {
        (x.1 - own)
            .norm_squared()
            .total_cmp(&(y.1 - own).norm_squared())
    });
    let mut common = Vec::new();
    sites
        .iter()
        .filter(|&&(j, _)| j != me)
        .filter(|&&(j, pj)| {
            let shared = |&&(k, pk): &&(usize, Vec2)| k != me && k != j && (pk - pj).norm() <= r;
            if may_coincide {
                common.clear();
                common.extend(near.iter().filter(shared).copied());
                common.extend([(me, own), (j, pj)]);
                if any_coincide(&common, tolerance) {
                    return true;
                }
            }
            let others = near.iter().filter(shared).map(|&(_, p)| p);
            let length = if me < j {
                bisector_within(own, pj, others, arena)
            } else {
                bisector_within(pj, own, others, arena)
            };
            length > 0.0
        })
        .map(|&(j, _)| j)
        .collect()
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
        let own = sites.iter().find(|(k, _)| *k == me).unwrap().1;
        Cell::build_canonical(me, own, &known, arena).unwrap()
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

    /// The sites agent `me` hears within `r` (itself included), ascending by id.
    fn heard_within(me: usize, sites: &[(usize, Vec2)], r: f64) -> Vec<(usize, Vec2)> {
        let pm = sites[me].1;
        sites
            .iter()
            .copied()
            .filter(|&(k, pk)| k == me || (pk - pm).norm() <= r)
            .collect()
    }

    #[test]
    fn under_a_radius_a_far_site_one_end_hears_does_not_cut_the_pair_off() {
        let arena = Arena::ROBOTARIUM;
        // On their bisector x = 0, agent 3 (heard by both) takes y < 0.9625 from 0 and
        // 1, and agent 2, heard by 0 (0.30 m away, radius 0.95) but not by 1 (0.996 m
        // away), takes y > 0.229: 0's cell does not border 1, but 1's, without 2, borders
        // 0 along y > 0.9625. So 0 sends to 1 and 1 waits for it: the pair is decided on
        // the sites both hear, not on 0's cell. Agent 4 is heard by 3 alone.
        let sites = sites_of(&[
            (-0.45, 0.0),
            (0.45, 0.0),
            (-0.5, 0.3),
            (0.0, -0.1),
            (0.0, -0.9),
        ]);
        let r = 0.95;
        let zero = cell_of(0, &heard_within(0, &sites, r), &arena);
        let one = cell_of(1, &heard_within(1, &sites, r), &arena);
        assert!(zero.edge_with(1).is_none());
        assert!(one.edge_with(0).is_some());
        let of = |me| round_peers_within(me, &heard_within(me, &sites, r), r, &arena);
        assert_eq!(of(0), vec![1, 2, 3]);
        assert_eq!(of(1), vec![0, 3]);
        assert_eq!(of(2), vec![0, 3]);
        assert_eq!(of(3), vec![0, 1, 2, 4]);
        assert_eq!(of(4), vec![3]);
    }

    #[test]
    fn under_a_radius_a_pair_whose_common_sites_coincide_exchanges() {
        let arena = Arena::ROBOTARIUM;
        // 2 and 3 coincide between 0 and 1, cutting them apart: the pair exchanges anyway.
        let sites = sites_of(&[(-0.5, 0.0), (0.5, 0.0), (0.0, 0.0), (0.0, 0.0)]);
        let r = 1.5;
        let of = |me| round_peers_within(me, &heard_within(me, &sites, r), r, &arena);
        assert!(of(0).contains(&1));
        assert!(of(1).contains(&0));
        // Apart, 2 alone cuts them off.
        let sites = sites_of(&[(-0.5, 0.0), (0.5, 0.0), (0.0, 0.0), (0.0, 0.9)]);
        let of = |me| round_peers_within(me, &heard_within(me, &sites, r), r, &arena);
        assert!(!of(0).contains(&1));
        assert!(!of(1).contains(&0));
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

        /// Under a radius: symmetric to the bit between the agents linked, and every
        /// edge of each agent's own cell (built from what it hears) is a pair, for
        /// random swarms and radii.
        #[test]
        fn under_a_radius_both_ends_agree_and_every_cell_edge_is_a_pair(
            points in prop::collection::vec((-1.59f64..1.59, -0.99f64..0.99), 2..60),
            r in 0.2f64..2.0,
        ) {
            pairs_agree_and_cover_the_cells(&points, r)?;
        }

        /// The same on a coarse lattice with radii of whole lattice steps: sites that
        /// coincide, and sites exactly at the radius of one end (by the same numbers
        /// at both).
        #[test]
        fn under_a_radius_on_a_lattice_both_ends_agree_and_every_cell_edge_is_a_pair(
            cells in prop::collection::vec((-7i32..=7, -4i32..=4), 2..50),
            steps in 1u32..8,
        ) {
            let points: Vec<(f64, f64)> =
                cells.iter().map(|&(x, y)| (0.2 * x as f64, 0.2 * y as f64)).collect();
            pairs_agree_and_cover_the_cells(&points, 0.2 * steps as f64)?;
        }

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

    /// Every agent's pairs (from what it hears within `r`) are symmetric, and hold
    /// every edge of its own cell longer than a nanometre.
    fn pairs_agree_and_cover_the_cells(points: &[(f64, f64)], r: f64) -> Result<(), TestCaseError> {
        let arena = Arena::ROBOTARIUM;
        let sites = sites_of(points);
        let n = sites.len();
        let heard: Vec<Vec<(usize, Vec2)>> = (0..n).map(|i| heard_within(i, &sites, r)).collect();
        let peers: Vec<Vec<usize>> = (0..n)
            .map(|i| round_peers_within(i, &heard[i], r, &arena))
            .collect();
        for i in 0..n {
            for &j in &peers[i] {
                prop_assert!(
                    heard[i].iter().any(|&(k, _)| k == j),
                    "{i} sends to {j}, whom it does not hear"
                );
                prop_assert!(peers[j].contains(&i), "{i} sends to {j}, who does not wait");
            }
            let cell = cell_of(i, &heard[i], &arena);
            for j in cell.neighbours() {
                let own = cell.edge_with(j).map_or(0.0, |e| (e.b - e.a).norm());
                if own > 1e-9 {
                    prop_assert!(
                        peers[i].contains(&j),
                        "{i} borders {j} ({own:e}) but does not send to it"
                    );
                }
            }
        }
        Ok(())
    }
}
