//! The integrals over one cell that the controllers need (SPEC 1): mass, centroid,
//! cost, their time derivatives, and the `dc_i/dp_j` Jacobian blocks.
//!
//! Contract: everything is computed from one cell and one density, i.e. from what a
//! single agent knows. Both the area and the edge integrals split the density into
//! its floor, integrated exactly (Green's theorem, Simpson's rule on the quadratics
//! along an edge), and its Gaussian bump, in closed form in the whitened frame
//! `z = L^-1 (q - mu)`: the bump's moments up to degree 3 over the cell and its
//! moments up to degree 2 along an edge come from [`crate::gaussian`] (Owen's T,
//! erf and Mills' ratio; see there). Each closed form carries an error bound; where it
//! exceeds the tolerance (cells or edges so small or thin that the closed form's
//! terms cancel) that integral falls back to adaptive quadrature
//! ([`crate::quadrature`]). The tests check every quantity against a brute-force
//! iterated Gauss rule and against finite differences to 1e-9 relative (rates
//! relative to `int |phi_t|`, centroids to the cell size).
//!
//! Sign conventions: `dcdp[j] = d c_i / d p_j` with rows the components of `c_i` and
//! columns those of `p_j`; `dcdp_self = d c_i / d p_i`. Arena sides do not move and
//! contribute nothing; an edge with a coincident site has no defined derivative and is
//! skipped.

use crate::cell::{Cell, EdgeLabel};
use crate::density::Density;
use crate::gaussian::{
    EdgeLine, MOMENTS, SEGMENT_RTOL, closed_form_moments, moments_by_cubature, nearest_point,
    quadratic_moments, segment_moments,
};
use crate::geom::{Mat2, Vec2, cross};
use crate::quadrature::{Estimate, Tolerance, integrate_segment};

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
    /// Error bound (closed form) or estimate (adaptive fallback) of the area
    /// integrals, relative units.
    pub area_error: f64,
    /// Largest error bound or estimate of the edge integrals (relative units).
    pub edge_error: f64,
    /// Whether every integral met its tolerance.
    pub converged: bool,
    /// Special-function evaluations of the closed forms plus density evaluations of
    /// any fallback.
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

/// Where the bump's moments are taken, in the whitened frame `z = L^-1 (q - mu)`:
/// about a centre `c` near the cell's share of the bump (the cell's point nearest
/// the bump's centre), with `d = c - z_p` the centre seen from the site.
#[derive(Debug, Clone, Copy)]
struct BumpFrame {
    l: Mat2,
    c: Vec2,
    d: Vec2,
    /// `phi_t = e (z . w1 + z^T W2 z)`: `w1 = L^T drift`, `W2 = L^T K L`.
    w1: Vec2,
    w2: Mat2,
}

impl BumpFrame {
    /// Every coefficient by its absolute value: applied to absolute errors, the
    /// formulas below then bound the error of their results.
    fn magnitudes(&self) -> BumpFrame {
        BumpFrame {
            l: self.l.abs(),
            c: self.c.abs(),
            d: self.d.abs(),
            w1: self.w1.abs(),
            w2: self.w2.abs(),
        }
    }
}

/// The bump's part of the area integrals from its moments `m` about `c` (times
/// `a det L`). With `z = c + y`, `x = L (y + d)` and
/// `phi_t = e (P(c) + y . grad P(c) + y^T W2 y)`, `P(z) = z . w1 + z^T W2 z`.
fn bump_integrals(m: &[f64; MOMENTS], f: &BumpFrame) -> AreaParts {
    let e0 = m[0];
    let e1 = Vec2::new(m[1], m[2]);
    let e2 = Mat2::new(m[3], m[4], m[4], m[5]);
    // E3[a][b][c] = int y_a y_b y_c e: indexed by how many of a, b, c are x.
    let e3 = |a: usize, b: usize, c: usize| m[9 - [a, b, c].iter().filter(|&&i| i == 0).count()];
    let (l, w2) = (f.l, f.w2);
    let ld = l * f.d;
    let le1 = l * e1;
    let p_c = f.c.dot(&f.w1) + f.c.dot(&(w2 * f.c));
    let grad = f.w1 + 2.0 * w2 * f.c;
    let rate = p_c * e0 + grad.dot(&e1) + w2.component_mul(&e2).sum();
    let mut cubic = Vec2::zeros();
    for c in 0..2 {
        for a in 0..2 {
            for b in 0..2 {
                cubic[c] += w2[(a, b)] * e3(a, b, c);
            }
        }
    }
    AreaParts {
        mass: e0,
        first: le1 + ld * e0,
        cost: (l * e2 * l.transpose()).trace() + 2.0 * ld.dot(&le1) + ld.norm_squared() * e0,
        rate,
        rate_first: ld * rate + l * (p_c * e1 + e2 * grad + cubic),
    }
}

/// The five area integrals of a density part.
#[derive(Debug, Clone, Copy, PartialEq)]
struct AreaParts {
    mass: f64,
    first: Vec2,
    cost: f64,
    rate: f64,
    rate_first: Vec2,
}

/// The largest relative error of the area integrals given the bump part's absolute
/// error bounds `err`: mass and cost against themselves, the centroid against the
/// cell size `size`, the rates against `rate_size` (the magnitude of the rate's
/// terms, standing for `int |phi_t|`).
fn area_relative_error(total: &AreaParts, err: &AreaParts, rate_size: f64, size: f64) -> f64 {
    let ratio = |e: f64, s: f64| if e == 0.0 { 0.0 } else { e / s };
    let xc = total.first.norm() / total.mass.abs();
    [
        ratio(err.mass, total.mass.abs()),
        ratio(err.first.norm() + xc * err.mass, total.mass.abs() * size),
        ratio(err.cost, total.cost.abs()),
        ratio(err.rate, rate_size),
        ratio(err.rate_first.norm(), rate_size * size),
    ]
    .into_iter()
    .fold(0.0, f64::max)
}

/// Floor part exactly, bump part from the standard Gaussian's moments over the cell
/// in the whitened frame, in closed form; by adaptive cubature where the closed
/// form's error bound, carried through to these integrals, exceeds `tol.rtol`.
fn area_integrals(cell: &Cell, density: &Density, tol: Tolerance) -> AreaIntegrals {
    let p = cell.site;
    let (area, first_1, second_1) = polygon_moments_about(cell, p);
    let b = density.floor();
    let floor = AreaParts {
        mass: b * area,
        first: b * first_1,
        cost: b * second_1,
        rate: 0.0,
        rate_first: Vec2::zeros(),
    };
    let l = density.whitening();
    let l_inv = l.try_inverse().unwrap_or_else(Mat2::zeros);
    let mu = density.mean();
    let z: Vec<Vec2> = cell.vertices.iter().map(|v| l_inv * (v - mu)).collect();
    let c = nearest_point(&z);
    let frame = BumpFrame {
        l,
        c,
        d: c - l_inv * (p - mu),
        w1: l.transpose() * density.drift(),
        w2: l.transpose() * density.spread_term() * l,
    };
    let scale = density.height() * l.determinant();
    let total = |m: &[f64; MOMENTS]| {
        let bump = bump_integrals(&m.map(|v| v * scale), &frame);
        AreaParts {
            mass: floor.mass + bump.mass,
            first: floor.first + bump.first,
            cost: floor.cost + bump.cost,
            rate: bump.rate,
            rate_first: bump.rate_first,
        }
    };
    let closed = closed_form_moments(&z, c);
    let parts = total(&closed.value);
    let magnitudes = frame.magnitudes();
    let err = bump_integrals(
        &std::array::from_fn(|k| {
            scale * (closed.bound[k] + 8.0 * f64::EPSILON * closed.value[k].abs())
        }),
        &magnitudes,
    );
    let rate_size = bump_integrals(&closed.value.map(|v| scale * v.abs()), &magnitudes).rate;
    let error = area_relative_error(&parts, &err, rate_size, cell_scale(cell));
    let (parts, error, evaluations, converged) = if error <= tol.rtol {
        (parts, error, closed.evaluations, true)
    } else {
        let g = moments_by_cubature(&z, c, tol);
        (
            total(&g.value),
            g.error,
            closed.evaluations + g.evaluations,
            g.converged,
        )
    };
    AreaIntegrals {
        mass: parts.mass,
        first: parts.first,
        cost: parts.cost,
        rate: parts.rate,
        rate_first: parts.rate_first,
        error,
        evaluations,
        converged,
    }
}

/// What the edge integrals integrate at `q`: `phi [1, x, y, xx, xy, yy]`, `x = q - p`.
pub(crate) fn edge_integrand(density: &Density, p: Vec2, q: Vec2) -> [f64; 6] {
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
}

/// `int_edge phi [1, x, y, xx, xy, yy] ds` with `x = q - p`, measured against
/// `[m, m d, m d, m d^2, m d^2, m d^2]` (`m = |int phi|`, `d` the cell's size): in
/// closed form, or by adaptive Gauss-Legendre where the closed form's bound exceeds
/// `tol.rtol`.
fn edge_integrals(
    a: Vec2,
    b: Vec2,
    p: Vec2,
    density: &Density,
    d: f64,
    tol: Tolerance,
) -> Estimate<6> {
    let closed = edge_closed_form(a, b, p, density, d);
    if closed.error <= tol.rtol {
        return closed;
    }
    let mut fallback = integrate_segment(
        a,
        b,
        tol,
        |q| edge_integrand(density, p, q),
        |t| {
            let m = t[0].abs();
            [m, m * d, m * d, m * d * d, m * d * d, m * d * d]
        },
    );
    fallback.evaluations += closed.evaluations;
    fallback
}

/// The floor's part of the edge integrals per unit floor, exactly: `x` is linear
/// along the edge, so Simpson's rule is exact on the quadratics.
fn floor_edge_moments(xa: Vec2, xb: Vec2, len: f64) -> [f64; 6] {
    let xm = 0.5 * (xa + xb);
    let simpson = |f: fn(Vec2) -> f64| len * (f(xa) + 4.0 * f(xm) + f(xb)) / 6.0;
    [
        len,
        len * xm.x,
        len * xm.y,
        simpson(|x| x.x * x.x),
        simpson(|x| x.x * x.y),
        simpson(|x| x.y * x.y),
    ]
}

/// The edge integrals in closed form with their error bound. The bump is
/// `exp(-|z|^2/2)` with `z = L^-1 (q - mu)`; along the edge's whitened segment, at
/// whitened distance `r` from its start, `q = a + (r / nu) u` with `u` the edge's
/// unit direction and `nu = |L^-1 u|`, so `x = (a - p) + (r / nu) u` and
/// `ds_q = dr / nu`: the integrals are quadratics over the segment moments about the
/// start, `M_k`, with no large shift.
fn edge_closed_form(a: Vec2, b: Vec2, p: Vec2, density: &Density, d: f64) -> Estimate<6> {
    let len = (b - a).norm();
    let mut value = floor_edge_moments(a - p, b - p, len).map(|v| v * density.floor());
    let l_inv = density
        .whitening()
        .try_inverse()
        .unwrap_or_else(Mat2::zeros);
    let mu = density.mean();
    let Some(line) = EdgeLine::new(l_inv * (a - mu), l_inv * (b - mu)) else {
        return Estimate {
            value,
            error: 0.0,
            evaluations: 0,
            regions: 0,
            converged: true,
        };
    };
    let m = segment_moments(&line);
    let nu = line.length() / len;
    let (xa, u) = (a - p, (b - a) / len);
    let height = density.height();
    let bump = quadratic_moments(xa, u / nu, &m.about_start);
    for (v, w) in value.iter_mut().zip(bump) {
        *v += height * w / nu;
    }
    // Each term of degree k is at most M_0 (|a - p| + len)^k / nu; relative to m d^k.
    let reach = (xa.norm() + len) / d;
    let bound = SEGMENT_RTOL * height * m.about_start[0] / nu * reach.max(1.0).powi(2);
    let error = if bound == 0.0 {
        0.0
    } else {
        bound / value[0].abs()
    };
    Estimate {
        value,
        error,
        evaluations: m.evaluations,
        regions: 0,
        converged: true,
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
        let e = edge_integrals(edge.a, edge.b, p, density, d, tol);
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
