//! An agent's Voronoi cell, built from its own position and the positions it has
//! heard: the arena rectangle clipped by one half-plane per known agent.
//!
//! Contract: the vertices are counter-clockwise and every edge carries a label naming
//! what lies across it, the neighbour whose bisector it is or the arena side. A
//! neighbour is an agent sharing an edge of positive length. The result is defined for
//! every finite input inside the arena: collinear sites, a lone agent (its cell is the
//! arena) and coincident sites (split by a vertical line, lower id on the left, see
//! [`COINCIDENT_TOLERANCE`]). Non-finite or out-of-arena positions are errors.
//!
//! parry2d's polygon intersection returns vertices without saying which input edge
//! each output edge came from; the controllers need exactly that (the dc/dp blocks
//! are integrals over the edge shared with each neighbour), so the clip is a labelled
//! half-plane clip here, and the result converts to a parry2d [`ConvexPolygon`] for
//! queries. The tests check the clip against parry's intersection and against a
//! nearest-site classification of random points.

use crate::geom::{Arena, Side, Vec2, cross, to_parry};
use parry2d::shape::ConvexPolygon;
use serde::Serialize;

/// Two sites closer than this fraction of the arena diameter count as coincident:
/// their bisector is undefined, so the pair is split by the vertical line through the
/// site, the lower id taking the left half. No dc/dp is defined across that edge.
pub const COINCIDENT_TOLERANCE: f64 = 1e-12;

/// Relative length (to the arena diameter) under which an edge or a gap between two
/// vertices is treated as zero.
const LENGTH_TOLERANCE: f64 = 1e-12;

/// What lies across one edge of a cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EdgeLabel {
    /// The bisector with this agent (its id).
    Neighbour(usize),
    /// A side of the arena.
    Wall(Side),
}

/// Why a cell cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CellError {
    #[error("agent {agent}: position ({x}, {y}) is not finite")]
    NonFinite { agent: usize, x: f64, y: f64 },
    #[error("agent {agent}: position ({x}, {y}) is outside the arena")]
    OutsideArena { agent: usize, x: f64, y: f64 },
    #[error("agent {agent}: heard its own id from another position")]
    OwnIdHeard { agent: usize },
}

/// A convex cell with labelled edges. Edge `k` runs from `vertices[k]` to
/// `vertices[(k + 1) % n]` and `labels[k]` says what lies across it.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    pub owner: usize,
    pub site: Vec2,
    pub vertices: Vec<Vec2>,
    pub labels: Vec<EdgeLabel>,
    /// Ids of known agents at the owner's own position (see [`COINCIDENT_TOLERANCE`]).
    pub coincident: Vec<usize>,
    /// Position of every neighbour that labels an edge, in edge order.
    pub neighbour_sites: Vec<(usize, Vec2)>,
}

/// One edge of a cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    pub a: Vec2,
    pub b: Vec2,
    pub label: EdgeLabel,
}

impl Edge {
    pub fn length(&self) -> f64 {
        (self.b - self.a).norm()
    }
}

impl Cell {
    /// The cell of agent `owner` at `site` given the agents it knows (`(id, position)`,
    /// its own id excluded or at its own position), clipped to `arena`.
    ///
    /// Cost: O(n k) for `n` known agents and `k` cell vertices.
    pub fn build(
        owner: usize,
        site: Vec2,
        known: &[(usize, Vec2)],
        arena: &Arena,
    ) -> Result<Cell, CellError> {
        check_position(owner, site, arena)?;
        let scale = arena.diameter();
        let coincident_dist = COINCIDENT_TOLERANCE * scale;
        let (mut vertices, mut labels) = arena_polygon(arena);
        let mut coincident = Vec::new();
        let mut scratch = Scratch::default();
        for &(id, p) in known {
            if !(p.x.is_finite() && p.y.is_finite()) {
                return Err(CellError::NonFinite {
                    agent: id,
                    x: p.x,
                    y: p.y,
                });
            }
            let gap = p - site;
            if id == owner {
                if gap.norm() <= coincident_dist {
                    continue;
                }
                return Err(CellError::OwnIdHeard { agent: owner });
            }
            // Keep { q : (q - origin) . normal <= 0 }.
            let (origin, normal) = if gap.norm() <= coincident_dist {
                coincident.push(id);
                let side = if owner < id { 1.0 } else { -1.0 };
                (site, Vec2::new(side, 0.0))
            } else {
                (site + 0.5 * gap, gap)
            };
            clip(
                &mut vertices,
                &mut labels,
                &mut scratch,
                origin,
                normal,
                EdgeLabel::Neighbour(id),
                scale,
            );
        }
        let neighbour_sites = labels
            .iter()
            .filter_map(|l| match l {
                EdgeLabel::Neighbour(j) => known.iter().find(|(id, _)| id == j).copied(),
                EdgeLabel::Wall(_) => None,
            })
            .collect();
        Ok(Cell {
            owner,
            site,
            vertices,
            labels,
            coincident,
            neighbour_sites,
        })
    }

    /// [`Cell::build`], then built again from its own Voronoi neighbours only: the same
    /// polygon, but its vertices no longer depend on which non-neighbours were known,
    /// so two agents that know different supersets of the neighbours get the same
    /// cell to the bit. The cell every agent uses, and every tool that redraws one.
    pub fn build_canonical(
        owner: usize,
        site: Vec2,
        known: &[(usize, Vec2)],
        arena: &Arena,
    ) -> Result<Cell, CellError> {
        let first = Cell::build(owner, site, known, arena)?;
        Cell::build(owner, site, &first.neighbour_sites, arena)
    }

    /// The edges in counter-clockwise order.
    pub fn edges(&self) -> impl Iterator<Item = Edge> + '_ {
        let n = self.vertices.len();
        (0..n).map(move |k| Edge {
            a: self.vertices[k],
            b: self.vertices[(k + 1) % n],
            label: self.labels[k],
        })
    }

    /// Ids of the agents sharing an edge of positive length, in edge order.
    pub fn neighbours(&self) -> Vec<usize> {
        self.neighbour_sites.iter().map(|&(j, _)| j).collect()
    }

    /// Position of neighbour `j` as the owner heard it.
    pub fn neighbour_site(&self, j: usize) -> Option<Vec2> {
        self.neighbour_sites
            .iter()
            .find(|(k, _)| *k == j)
            .map(|&(_, p)| p)
    }

    /// The edge shared with agent `j`, if any.
    pub fn edge_with(&self, j: usize) -> Option<Edge> {
        self.edges().find(|e| e.label == EdgeLabel::Neighbour(j))
    }

    /// Area by the shoelace formula (zero for a degenerate cell).
    pub fn area(&self) -> f64 {
        self.edges().map(|e| cross(e.a, e.b)).sum::<f64>() * 0.5
    }

    /// Whether the cell has no interior (fewer than three vertices), which happens only
    /// with coincident sites on the arena boundary.
    pub fn is_degenerate(&self) -> bool {
        self.vertices.len() < 3
    }

    /// The largest distance from the site to a vertex. A communication radius of at
    /// least twice this guarantees the cell is the true Voronoi cell.
    pub fn max_vertex_distance(&self) -> f64 {
        self.vertices
            .iter()
            .map(|v| (v - self.site).norm())
            .fold(0.0, f64::max)
    }

    /// The cell as a parry2d convex polygon, for point and distance queries; `None`
    /// for a degenerate cell.
    pub fn to_parry(&self) -> Option<ConvexPolygon> {
        ConvexPolygon::from_convex_polyline_unmodified(
            self.vertices.iter().map(|&v| to_parry(v)).collect(),
        )
    }
}

/// The arena as a labelled polygon, every edge a wall: what a cell's clips start from.
fn arena_polygon(arena: &Arena) -> (Vec<Vec2>, Vec<EdgeLabel>) {
    arena
        .corners()
        .iter()
        .map(|&(v, s)| (v, EdgeLabel::Wall(s)))
        .unzip()
}

fn check_position(agent: usize, p: Vec2, arena: &Arena) -> Result<(), CellError> {
    if !(p.x.is_finite() && p.y.is_finite()) {
        return Err(CellError::NonFinite {
            agent,
            x: p.x,
            y: p.y,
        });
    }
    if !arena.contains(p, LENGTH_TOLERANCE * arena.diameter()) {
        return Err(CellError::OutsideArena {
            agent,
            x: p.x,
            y: p.y,
        });
    }
    Ok(())
}

/// The polygon a clip builds, kept from one clip to the next of a cell: a cell is
/// clipped once per known agent, and two fresh vectors each time were most of the
/// allocations of an agent's step and of the true cost (64 cells of 64 sites: about
/// 8000 a step).
#[derive(Default)]
struct Scratch {
    vertices: Vec<Vec2>,
    labels: Vec<EdgeLabel>,
}

/// Clips the labelled convex polygon to `{ q : (q - origin) . normal <= 0 }`; the new
/// edge along the line gets `label`. Vertices within rounding of the line count as on
/// it; zero-length edges are removed so every remaining edge has positive length.
///
/// A half-plane holding every vertex (most of the sites a cell is clipped by) leaves
/// the polygon as it is, and only the zero-length edges are looked for again, in
/// place: the same polygon, to the bit, as copying it through the loop below.
fn clip(
    vertices: &mut Vec<Vec2>,
    labels: &mut Vec<EdgeLabel>,
    scratch: &mut Scratch,
    origin: Vec2,
    normal: Vec2,
    label: EdgeLabel,
    scale: f64,
) {
    if vertices.is_empty() {
        return;
    }
    let side = side_of(origin, normal, scale);
    let tol = LENGTH_TOLERANCE * scale;
    if vertices.iter().all(|&q| side(q) <= 0.0) {
        remove_short_edges(vertices, labels, tol);
        return;
    }
    let (out_v, out_l) = (&mut scratch.vertices, &mut scratch.labels);
    clip_into(vertices, labels, side, label, out_v, out_l);
    remove_short_edges(out_v, out_l, tol);
    std::mem::swap(vertices, out_v);
    std::mem::swap(labels, out_l);
}

/// Which side of the line through `origin` with `normal` a point is on (positive:
/// outside the kept half-plane); within rounding of the line, zero.
fn side_of(origin: Vec2, normal: Vec2, scale: f64) -> impl Fn(Vec2) -> f64 {
    let snap = 1e-14 * normal.norm() * scale;
    move |q: Vec2| {
        let s = (q - origin).dot(&normal);
        if s.abs() <= snap { 0.0 } else { s }
    }
}

/// The clip's loop: the polygon `vertices`/`labels` clipped to `side(q) <= 0` into
/// `out_v`/`out_l` (cleared first), the new edge labelled `label`.
fn clip_into(
    vertices: &[Vec2],
    labels: &[EdgeLabel],
    side: impl Fn(Vec2) -> f64,
    label: EdgeLabel,
    out_v: &mut Vec<Vec2>,
    out_l: &mut Vec<EdgeLabel>,
) {
    out_v.clear();
    out_l.clear();
    let n = vertices.len();
    for k in 0..n {
        let (a, b) = (vertices[k], vertices[(k + 1) % n]);
        let (sa, sb) = (side(a), side(b));
        let crossing = |sa: f64, sb: f64| a + (b - a) * (sa / (sa - sb));
        if sa <= 0.0 {
            out_v.push(a);
            out_l.push(labels[k]);
            if sb > 0.0 {
                out_v.push(crossing(sa, sb));
                out_l.push(label);
            }
        } else if sb <= 0.0 {
            out_v.push(crossing(sa, sb));
            out_l.push(labels[k]);
        }
    }
}

/// Drops vertex `k` when it coincides with vertex `k + 1`: its zero-length edge goes
/// and the edge into it now ends at the survivor, which keeps its own outgoing label.
fn remove_short_edges(vertices: &mut Vec<Vec2>, labels: &mut Vec<EdgeLabel>, tol: f64) {
    let mut k = 0;
    while vertices.len() > 1 && k < vertices.len() {
        let next = (k + 1) % vertices.len();
        if (vertices[next] - vertices[k]).norm() <= tol {
            vertices.remove(k);
            labels.remove(k);
        } else {
            k += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::from_parry;
    use parry2d::transformation::convex_polygons_intersection_points;
    use proptest::prelude::*;

    fn arena() -> Arena {
        Arena::ROBOTARIUM
    }

    fn cells(sites: &[Vec2]) -> Vec<Cell> {
        let known: Vec<(usize, Vec2)> = sites.iter().copied().enumerate().collect();
        sites
            .iter()
            .enumerate()
            .map(|(i, &p)| Cell::build(i, p, &known, &arena()).unwrap())
            .collect()
    }

    fn nearest(sites: &[Vec2], q: Vec2) -> (usize, f64) {
        let mut d: Vec<(usize, f64)> = sites
            .iter()
            .enumerate()
            .map(|(i, p)| (i, (q - p).norm()))
            .collect();
        d.sort_by(|a, b| a.1.total_cmp(&b.1));
        (d[0].0, d[1].1 - d[0].1)
    }

    fn contains(cell: &Cell, q: Vec2) -> bool {
        cell.edges().all(|e| cross(e.b - e.a, q - e.a) >= -1e-12)
    }

    #[test]
    fn lone_agent_owns_the_arena() {
        let c = Cell::build(3, Vec2::new(0.2, 0.1), &[], &arena()).unwrap();
        assert_eq!(c.vertices.len(), 4);
        assert!((c.area() - 3.2 * 2.0).abs() < 1e-12);
        assert!(c.neighbours().is_empty());
    }

    #[test]
    fn two_agents_split_by_the_bisector_with_labels() {
        let cs = cells(&[Vec2::new(-0.5, 0.0), Vec2::new(0.5, 0.0)]);
        assert!((cs[0].area() - 1.6 * 2.0).abs() < 1e-12);
        assert_eq!(cs[0].neighbours(), vec![1]);
        assert_eq!(cs[1].neighbours(), vec![0]);
        let e = cs[0].edge_with(1).unwrap();
        assert!(e.a.x.abs() < 1e-15 && e.b.x.abs() < 1e-15);
        assert!((e.length() - 2.0).abs() < 1e-12);
        // counter-clockwise: positive area
        assert!(cs[1].area() > 0.0);
    }

    #[test]
    fn collinear_agents_make_strips() {
        let sites: Vec<Vec2> = (0..5)
            .map(|i| Vec2::new(-1.2 + 0.6 * i as f64, 0.3))
            .collect();
        let cs = cells(&sites);
        let total: f64 = cs.iter().map(Cell::area).sum();
        assert!((total - 6.4).abs() < 1e-12);
        assert_eq!(cs[2].neighbours().len(), 2);
        assert_eq!(cs[0].neighbours(), vec![1]);
    }

    #[test]
    fn agent_on_the_arena_edge_and_corner() {
        let cs = cells(&[
            Vec2::new(1.6, 1.0),
            Vec2::new(-1.6, 0.0),
            Vec2::new(0.0, -1.0),
        ]);
        let total: f64 = cs.iter().map(Cell::area).sum();
        assert!((total - 6.4).abs() < 1e-12);
        assert!(cs.iter().all(|c| c.area() > 0.0));
    }

    #[test]
    fn outside_or_non_finite_is_an_error_naming_the_agent() {
        let e = Cell::build(2, Vec2::new(1.7, 0.0), &[], &arena()).unwrap_err();
        assert_eq!(
            e,
            CellError::OutsideArena {
                agent: 2,
                x: 1.7,
                y: 0.0
            }
        );
        assert!(e.to_string().contains("agent 2"));
        let e =
            Cell::build(0, Vec2::zeros(), &[(5, Vec2::new(f64::NAN, 0.0))], &arena()).unwrap_err();
        assert!(matches!(e, CellError::NonFinite { agent: 5, .. }));
    }

    #[test]
    fn coincident_agents_split_deterministically() {
        let p = Vec2::new(0.3, 0.2);
        let cs = cells(&[p, p]);
        assert_eq!(cs[0].coincident, vec![1]);
        assert_eq!(cs[1].coincident, vec![0]);
        let total = cs[0].area() + cs[1].area();
        assert!((total - 6.4).abs() < 1e-12);
        assert!((cs[0].area() - (0.3 + 1.6) * 2.0).abs() < 1e-12);
        assert!(
            cs.iter()
                .all(|c| c.vertices.iter().all(|v| v.x.is_finite()))
        );
    }

    #[test]
    fn coincident_in_a_corner_is_degenerate_but_defined() {
        let p = Vec2::new(-1.6, -1.0);
        let cs = cells(&[p, p, Vec2::new(0.5, 0.5)]);
        assert!(cs[0].is_degenerate() || cs[0].area().abs() < 1e-12);
        assert!(cs[1].area() > 0.0);
    }

    #[test]
    fn agrees_with_parry_intersection() {
        let sites = [
            Vec2::new(-1.2, -0.6),
            Vec2::new(1.1, -0.7),
            Vec2::new(1.0, 0.7),
            Vec2::new(-1.0, 0.8),
            Vec2::new(0.1, 0.05),
        ];
        let cs = cells(&sites);
        // Build cell 4 with parry by intersecting the arena with large quads, one per
        // neighbour half-plane.
        let mut poly: Vec<_> = arena().corners().iter().map(|c| to_parry(c.0)).collect();
        for (j, &pj) in sites.iter().enumerate().take(4) {
            let n = (pj - sites[4]).normalize();
            let m = 0.5 * (pj + sites[4]);
            let t = Vec2::new(-n.y, n.x);
            let quad = [
                m - 10.0 * t,
                m - 10.0 * t - 10.0 * n,
                m + 10.0 * t - 10.0 * n,
                m + 10.0 * t,
            ];
            let quad: Vec<_> = quad.iter().map(|&v| to_parry(v)).collect();
            let mut out = Vec::new();
            convex_polygons_intersection_points(&poly, &quad, &mut out);
            poly = out;
            let _ = j;
        }
        let ours = &cs[4];
        assert_eq!(poly.len(), ours.vertices.len());
        for v in &poly {
            let v = from_parry(*v);
            let best = ours
                .vertices
                .iter()
                .map(|w| (w - v).norm())
                .fold(f64::MAX, f64::min);
            assert!(best < 1e-9, "parry vertex {v:?} not in our cell");
        }
        let parry_cell = ours.to_parry().unwrap();
        assert_eq!(parry_cell.points().len(), ours.vertices.len());
    }

    /// The clip as it was before [`Scratch`] and the early return: every clip copies
    /// the polygon through the loop into two new vectors.
    fn clip_by_copy(
        vertices: &mut Vec<Vec2>,
        labels: &mut Vec<EdgeLabel>,
        origin: Vec2,
        normal: Vec2,
        label: EdgeLabel,
        scale: f64,
    ) {
        if vertices.is_empty() {
            return;
        }
        let side = side_of(origin, normal, scale);
        let (mut out_v, mut out_l) = (Vec::new(), Vec::new());
        clip_into(vertices, labels, side, label, &mut out_v, &mut out_l);
        remove_short_edges(&mut out_v, &mut out_l, LENGTH_TOLERANCE * scale);
        *vertices = out_v;
        *labels = out_l;
    }

    /// Clips the arena by the bisectors of `sites` (from the first) both ways and
    /// asserts the same polygon to the bit after every clip.
    fn assert_clips_equal(sites: &[Vec2]) {
        let arena = arena();
        let scale = arena.diameter();
        let (mut v, mut l) = arena_polygon(&arena);
        let (mut rv, mut rl) = arena_polygon(&arena);
        let mut scratch = Scratch::default();
        for (j, &p) in sites.iter().enumerate().skip(1) {
            let gap = p - sites[0];
            let (origin, normal) = (sites[0] + 0.5 * gap, gap);
            let label = EdgeLabel::Neighbour(j);
            clip(&mut v, &mut l, &mut scratch, origin, normal, label, scale);
            clip_by_copy(&mut rv, &mut rl, origin, normal, label, scale);
            let bits = |v: &[Vec2]| -> Vec<(u64, u64)> {
                v.iter().map(|q| (q.x.to_bits(), q.y.to_bits())).collect()
            };
            assert_eq!(bits(&v), bits(&rv), "after the clip by site {j}");
            assert_eq!(l, rl, "labels after the clip by site {j}");
        }
    }

    #[test]
    fn a_clip_in_place_is_the_clip_by_copy_to_the_bit() {
        // Sites on a line through a corner and through an earlier crossing, and one a
        // hair outside the cell: the snap and the short-edge removal both act.
        assert_clips_equal(&[
            Vec2::new(0.0, 0.0),
            Vec2::new(0.8, 0.0),
            Vec2::new(0.0, 0.6),
            Vec2::new(0.8, 0.6),
            Vec2::new(1.6, 1.2),
            Vec2::new(0.8 + 1e-13, 0.0),
            Vec2::new(-0.8, -0.6),
            Vec2::new(3.0, 0.0),
        ]);
    }

    proptest! {
        #[test]
        fn clips_in_place_match_clips_by_copy(
            raw in prop::collection::vec((-1.6f64..1.6, -1.0f64..1.0), 2..40),
        ) {
            let sites: Vec<Vec2> = raw.iter().map(|&(x, y)| Vec2::new(x, y)).collect();
            assert_clips_equal(&sites);
        }

        #[test]
        fn cells_partition_the_arena_like_nearest_site(
            raw in prop::collection::vec((-1.6f64..1.6, -1.0f64..1.0), 1..12),
            probes in prop::collection::vec((-1.6f64..1.6, -1.0f64..1.0), 50),
        ) {
            let sites: Vec<Vec2> = raw.iter().map(|&(x, y)| Vec2::new(x, y)).collect();
            let cs = cells(&sites);
            let total: f64 = cs.iter().map(Cell::area).sum();
            prop_assert!((total - 6.4).abs() < 1e-9);
            for c in &cs {
                prop_assert!(c.area() >= 0.0);
                // neighbour relation is symmetric
                for j in c.neighbours() {
                    prop_assert!(cs[j].neighbours().contains(&c.owner));
                }
            }
            if sites.len() > 1 {
                for &(x, y) in &probes {
                    let q = Vec2::new(x, y);
                    let (i, margin) = nearest(&sites, q);
                    if margin > 1e-9 {
                        prop_assert!(contains(&cs[i], q));
                    }
                }
            }
        }
    }
}
