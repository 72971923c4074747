//! The integrals over one cell that the controllers need (SPEC 1): mass, centroid,
//! cost, their time derivatives, and the `dc_i/dp_j` Jacobian blocks.
//!
//! Contract: everything is computed from one cell and one density, i.e. from what a
//! single agent knows. Area integrals use an adaptive triangle fan, edge integrals
//! adaptive Gauss-Legendre (see [`crate::quadrature`]); the error estimate is measured
//! against each quantity's natural scale (the mass for masses, mass times the cell
//! size for first moments, and the same with `|phi_t|` for the rates), and the tests
//! check the results against brute-force references and finite differences to 1e-9.
//!
//! Sign conventions: `dcdp[j] = d c_i / d p_j` with rows the components of `c_i` and
//! columns those of `p_j`; `dcdp_self = d c_i / d p_i`. Arena sides do not move and
//! contribute nothing; an edge with a coincident site has no defined derivative and is
//! skipped.

use crate::cell::{Cell, EdgeLabel};
use crate::density::Density;
use crate::geom::{Mat2, Vec2};
use crate::quadrature::{Tolerance, integrate_segment, integrate_triangles};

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

/// The fan of triangles from an interior point to each edge.
///
/// The apex is the vertex mean. Putting it at the density's peak when the peak is
/// inside was tried and costs about 10% more evaluations for the same error.
fn fan(cell: &Cell) -> Vec<[Vec2; 3]> {
    let apex = cell.vertex_mean();
    cell.edges().map(|e| [apex, e.a, e.b]).collect()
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
    let moving = !density.is_static();
    let area = cell.area();
    let rate_factor = density.rate_factor();
    let area = integrate_triangles(
        &fan(cell),
        tol,
        |q| {
            let (phi, phi_t) = if moving {
                density.value_and_rate(q)
            } else {
                (density.value(q), 0.0)
            };
            let x = q - p;
            [
                phi,
                phi * x.x,
                phi * x.y,
                phi * x.norm_squared(),
                phi_t,
                phi_t * x.x,
                phi_t * x.y,
                phi - density.floor(),
            ]
        },
        |t| {
            let (m, c) = (t[0].abs(), t[3].abs());
            let r = rate_scale(t[7].abs(), rate_factor, density.height(), area);
            [m, m * d, m * d, c, r, r * d, r * d, m]
        },
    );
    let v = area.value;
    let mass = v[0];
    let xc = Vec2::new(v[1], v[2]) / mass;
    let mass_rate = v[4];
    let centroid_rate = (Vec2::new(v[5], v[6]) - mass_rate * xc) / mass;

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
        cost: v[3],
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

/// Absolute size, per unit area and unit bump height, below which errors in the rate
/// integrals are not resolved: far from the bump `phi_t ~ e^-100` and resolving it to
/// relative precision buys nothing.
pub const RATE_ABSOLUTE_FLOOR: f64 = 1e-12;

/// The scale the rate integrals' errors are measured against: a smooth bound on
/// `int |phi_t|` (the bump's mass times [`Density::rate_factor`]; the integrand
/// `|phi_t|` itself has a kink that Gauss rules resolve slowly), with an absolute floor.
pub fn rate_scale(bump_mass: f64, rate_factor: f64, height: f64, area: f64) -> f64 {
    (bump_mass + RATE_ABSOLUTE_FLOOR * height * area) * rate_factor
}

/// Only `H_i = int |q - p_i|^2 phi` over the cell, for the cost metric.
pub fn cell_cost(cell: &Cell, density: &Density, tol: Tolerance) -> f64 {
    if cell.is_degenerate() {
        return 0.0;
    }
    let p = cell.site;
    integrate_triangles(
        &fan(cell),
        tol,
        |q| [density.value(q) * (q - p).norm_squared()],
        |t| [t[0].abs()],
    )
    .value[0]
}

#[cfg(test)]
mod tests;
