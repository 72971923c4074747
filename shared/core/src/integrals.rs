//! The integrals over one cell that the controllers need (SPEC 1): mass, centroid,
//! cost, their time derivatives, and the `dc_i/dp_j` Jacobian blocks.
//!
//! Contract: everything is computed from one cell and one density, i.e. from what a
//! single agent knows. Area integrals split the density into its floor, integrated
//! exactly over the polygon, and its Gaussian bump, whose moments up to degree 3 come
//! from [`crate::gaussian`] in the whitened frame; edge integrals use adaptive
//! Gauss-Legendre (see [`crate::quadrature`]). The tests check every quantity against
//! a brute-force iterated Gauss rule and against finite differences to 1e-9 relative
//! (rates relative to `int |phi_t|`, centroids to the cell size).
//!
//! Sign conventions: `dcdp[j] = d c_i / d p_j` with rows the components of `c_i` and
//! columns those of `p_j`; `dcdp_self = d c_i / d p_i`. Arena sides do not move and
//! contribute nothing; an edge with a coincident site has no defined derivative and is
//! skipped.

use crate::cell::{Cell, EdgeLabel};
use crate::density::Density;
use crate::gaussian::polygon_moments;
use crate::geom::{Mat2, Vec2, cross};
use crate::quadrature::{Tolerance, integrate_segment};

/// Everything one agent integrates over its own cell.
#[derive(Debug, Clone, PartialEq)]
pub struct CellIntegrals {
    /// `m_i = int phi`.
    pub mass: f64,
    /// `c_i = int q phi / m_i`.
    pub centroid: Vec2,
    /// `H_i = int |q - p_i|^2 phi`.
    pub cost: f64,
    /// `m_i,t = int phi_t`.
    pub mass_rate: f64,
    /// `c_i,t = (1/m_i) int (q - c_i) phi_t`.
    pub centroid_rate: Vec2,
    /// `d c_i / d p_i`.
    pub dcdp_self: Mat2,
    /// `(j, d c_i / d p_j)` for every neighbour `j` across an edge of positive length.
    pub dcdp: Vec<(usize, Mat2)>,
    /// Error estimate of the area integrals (relative units).
    pub area_error: f64,
    /// Largest error estimate of the edge integrals (relative units).
    pub edge_error: f64,
    /// Whether every integral met its tolerance.
    pub converged: bool,
    /// Density evaluations spent.
    pub evaluations: usize,
}

impl CellIntegrals {
    /// `d c_i / d p_j` for `j` (the diagonal block when `j` is the owner), or zero.
    pub fn block(&self, owner: usize, j: usize) -> Mat2 {
        if j == owner {
            return self.dcdp_self;
        }
        self.dcdp
            .iter()
            .find(|(k, _)| *k == j)
            .map(|(_, m)| *m)
            .unwrap_or_else(Mat2::zeros)
    }
}

/// A length that sets the scale of first moments: the site's farthest vertex.
fn cell_scale(cell: &Cell) -> f64 {
    cell.max_vertex_distance().max(f64::MIN_POSITIVE)
}

/// The area integrals of one cell, moments taken about the site `p` (`x = q - p`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct AreaIntegrals {
    /// `int phi`
    mass: f64,
    /// `int phi x`
    first: Vec2,
    /// `int phi |x|^2`
    cost: f64,
    /// `int phi_t`
    rate: f64,
    /// `int phi_t x`
    rate_first: Vec2,
    error: f64,
    evaluations: usize,
    converged: bool,
}

/// Exact moments of the constant 1 over the polygon, about `p`: area, `int x`,
/// `int |x|^2` (Green's theorem).
fn polygon_moments_about(cell: &Cell, p: Vec2) -> (f64, Vec2, f64) {
    let (mut a, mut sx, mut sy, mut sxx, mut syy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for e in cell.edges() {
        let (u, v) = (e.a - p, e.b - p);
        let c = cross(u, v);
        a += c;
        sx += (u.x + v.x) * c;
        sy += (u.y + v.y) * c;
        sxx += (u.x * u.x + u.x * v.x + v.x * v.x) * c;
        syy += (u.y * u.y + u.y * v.y + v.y * v.y) * c;
    }
    (a / 2.0, Vec2::new(sx, sy) / 6.0, (sxx + syy) / 12.0)
}

/// Floor part exactly, bump part from the standard Gaussian's moments over the cell
/// in the whitened frame `z = L^-1 (q - mu)`, where `q - p = m0 + L z`, `m0 = mu - p`
/// and `phi_t = e (z . L^T drift + z^T L^T K L z)` (see [`Density`]).
fn area_integrals(cell: &Cell, density: &Density, tol: Tolerance) -> AreaIntegrals {
    let p = cell.site;
    let (area, first_1, second_1) = polygon_moments_about(cell, p);
    let b = density.floor();
    let l = density.whitening();
    let l_inv = l.try_inverse().unwrap_or_else(Mat2::zeros);
    let mu = density.mean();
    let z: Vec<Vec2> = cell.vertices.iter().map(|v| l_inv * (v - mu)).collect();
    let g = polygon_moments(&z, tol);
    let scale = density.height() * l.determinant();
    let gv = g.value.map(|v| v * scale);
    let e0 = gv[0];
    let e1 = Vec2::new(gv[1], gv[2]);
    let e2 = Mat2::new(gv[3], gv[4], gv[4], gv[5]);
    // E3[a][b][c] = int z_a z_b z_c e: indexed by how many of a, b, c are x.
    let e3 = |a: usize, b: usize, c: usize| gv[9 - [a, b, c].iter().filter(|&&i| i == 0).count()];
    let m0 = mu - p;
    let le1 = l * e1;
    let mass = b * area + e0;
    let first = b * first_1 + m0 * e0 + le1;
    let cost = b * second_1
        + m0.norm_squared() * e0
        + 2.0 * m0.dot(&le1)
        + (l * e2 * l.transpose()).trace();
    let w1 = l.transpose() * density.drift();
    let w2 = l.transpose() * density.spread_term() * l;
    let rate = w1.dot(&e1) + w2.component_mul(&e2).sum();
    let mut cubic = Vec2::zeros();
    for c in 0..2 {
        for a in 0..2 {
            for bb in 0..2 {
                cubic[c] += w2[(a, bb)] * e3(a, bb, c);
            }
        }
    }
    let rate_first = m0 * rate + l * (e2 * w1 + cubic);
    AreaIntegrals {
        mass,
        first,
        cost,
        rate,
        rate_first,
        error: g.error,
        evaluations: g.evaluations,
        converged: g.converged,
    }
}

/// Integrates everything the controllers need over `cell` for `density`.
pub fn integrate_cell(cell: &Cell, density: &Density, tol: Tolerance) -> CellIntegrals {
    let p = cell.site;
    let d = cell_scale(cell);
    if cell.is_degenerate() {
        return CellIntegrals {
            mass: 0.0,
            centroid: p,
            cost: 0.0,
            mass_rate: 0.0,
            centroid_rate: Vec2::zeros(),
            dcdp_self: Mat2::zeros(),
            dcdp: Vec::new(),
            area_error: 0.0,
            edge_error: 0.0,
            converged: true,
            evaluations: 0,
        };
    }
    let area = area_integrals(cell, density, tol);
    let mass = area.mass;
    let xc = area.first / mass;
    let mass_rate = area.rate;
    let centroid_rate = (area.rate_first - mass_rate * xc) / mass;

    let mut evaluations = area.evaluations;
    let mut converged = area.converged;
    let mut edge_error: f64 = 0.0;
    let mut dcdp = Vec::new();
    let mut dcdp_self = Mat2::zeros();
    for edge in cell.edges() {
        let EdgeLabel::Neighbour(j) = edge.label else {
            continue;
        };
        if cell.coincident.contains(&j) {
            continue;
        }
        let Some(pj) = cell.neighbour_site(j) else {
            continue;
        };
        let xj = pj - p;
        let l = xj.norm();
        let e = integrate_segment(
            edge.a,
            edge.b,
            tol,
            |q| {
                let phi = density.value(q);
                let x = q - p;
                [
                    phi,
                    phi * x.x,
                    phi * x.y,
                    phi * x.x * x.x,
                    phi * x.x * x.y,
                    phi * x.y * x.y,
                ]
            },
            |t| {
                let m = t[0].abs();
                [m, m * d, m * d, m * d * d, m * d * d, m * d * d]
            },
        );
        evaluations += e.evaluations;
        converged &= e.converged;
        edge_error = edge_error.max(e.error);
        let [i0, i1x, i1y, ixx, ixy, iyy] = e.value;
        let i1 = Vec2::new(i1x, i1y);
        let i2 = Mat2::new(ixx, ixy, ixy, iyy);
        let k = 1.0 / (mass * l);
        let across =
            (i1 * xj.transpose() - i2 - i0 * xc * xj.transpose() + xc * i1.transpose()) * k;
        let own = (i2 - xc * i1.transpose()) * k;
        dcdp.push((j, across));
        dcdp_self += own;
    }
    CellIntegrals {
        mass,
        centroid: p + xc,
        cost: area.cost,
        mass_rate,
        centroid_rate,
        dcdp_self,
        dcdp,
        area_error: area.error,
        edge_error,
        converged,
        evaluations,
    }
}

/// Only `H_i = int |q - p_i|^2 phi` over the cell, for the cost metric.
pub fn cell_cost(cell: &Cell, density: &Density, tol: Tolerance) -> f64 {
    if cell.is_degenerate() {
        return 0.0;
    }
    area_integrals(cell, density, tol).cost
}

#[cfg(test)]
mod tests;
