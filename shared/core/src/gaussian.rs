//! Moments of the standard bivariate Gaussian `e(z) = exp(-|z|^2 / 2)` over a polygon,
//! `M_ij = int_P (z - c)_x^i (z - c)_y^j e dz` for `i + j <= 3` about a centre `c`,
//! and of `e` times a quadratic along a segment, in closed form.
//!
//! Contract: [`closed_form_moments`] takes a simple polygon (whitened frame; clockwise
//! gives the negated moments) and a centre, and returns the ten moments with a bound
//! on each one's absolute error. [`polygon_moments`] turns that into an estimate
//! measured against `max(|M_ij|, |M_00| s^(i+j))`, `s` the polygon's size about the
//! centre (so a polygon far out in the tail is measured against its own tiny mass and
//! size), and where the bound exceeds the tolerance (a polygon so thin or small that
//! its edge terms cancel) falls back to [`moments_by_cubature`]: adaptive cubature
//! over the polygon's own triangles with the integrand taken about the centre, which
//! does not cancel. [`crate::integrals`] uses the same two parts with its own
//! criterion, and [`segment_moments`] for its edge integrals. Everything is a pure
//! function of its arguments; no input panics or gives NaN (degenerate polygons and
//! zero-length edges give zeros).
//!
//! Method. On the line of an edge `a -> b` let `f` be the foot of the perpendicular
//! from the origin, `h` the origin's signed distance and `s` the arc length from `f`,
//! so `|z|^2 = h^2 + s^2`, `E(s) = exp(-(h^2 + s^2)/2)`, and the edge is `s0 <= s <=
//! s1`.
//!
//! - Segment moments about the edge's start, `M_k = int_0^len r^k E(s0 + r) dr`,
//!   `k <= 2`: if the segment is short for the Gaussian (half-length `H`, centre `c`,
//!   `H (|c| + H) <= 1`), 12-point Gauss-Legendre (all terms positive, converged to
//!   1e-16). If it straddles the foot, about the foot `S_0 = e^{-h^2/2} sqrt(pi/2)
//!   (erf(s1/sqrt 2) - erf(s0/sqrt 2))`, `S_1 = E(s0) - E(s1)`, `S_2 = s0 E(s0) - s1
//!   E(s1) + S_0` (by parts), moved to the start by `|s0| <= len`. On one side of the
//!   foot (`0 <= s0`, else mirrored), about the nearer end `U_k = E(s0) V_k(s0) - E(s1)
//!   sum_j C(k, j) len^{k-j} V_j(s1)`, with the semi-infinite tails `V_j(y) = int_0^inf
//!   u^j e^{-y u - u^2/2} du` of [`crate::normal::tail_moments`]: every term is local
//!   to its end, so a segment far in the tail keeps its own relative accuracy, and as
//!   the segment is not short the subtracted tail is at most about half the first.
//!   Moments about an end keep any quadratic in `z` near the segment free of large
//!   shifts.
//! - Mass: the polygon is a signed fan of triangles from the origin. The triangle on
//!   an edge has mass `sweep - W`, the sweep angle less the radial tail `W = int
//!   e^{-R(theta)^2/2} dtheta` (`R` the distance to the edge along the ray) `= |h|
//!   int E(s) / (h^2+s^2) ds = 2 pi (T(|h|, s1/|h|) - T(|h|, s0/|h|))` with Owen's T
//!   ([`crate::normal`]). The sweeps add up to `2 pi` times the winding number, taken
//!   exactly (the origin on the boundary is detected and its angle summed instead),
//!   so `G_00 = 2 pi w - sum sign(h) W`: a polygon in the tail is the difference of
//!   local tails, not of large wedges. `W` is `T(h, x1) + T(h, -x0)` when the edge
//!   holds its foot, `T_c(h, x0) - T_c(h, x1)` (the complements, local to the nearer
//!   end) when it lies on one side, and the same Gauss-Legendre rule as the segment
//!   moments when it is short both for the Gaussian and for the kernel `1/(h^2+s^2)`
//!   (`4 H <= |c + i h|`), where the difference of T's would cancel.
//! - Higher moments about the origin by Green's theorem with `d_x e = -z_x e`
//!   (outward normal `n`, `n ds = (t_y, -t_x) ds` counter-clockwise): `G_10 = -oint e
//!   n_x`, `G_20 = G_00 - oint z_x e n_x`, `G_11 = -oint z_y e n_x`, `G_30 = 2 G_10 -
//!   oint z_x^2 e n_x`, `G_21 = -oint z_x^2 e n_y`, `G_12 = -oint z_y^2 e n_x`, and the
//!   mirror images; each edge's `oint z^a e` is a quadratic in `r` over `M_0, M_1,
//!   M_2`. Then the binomial shift to the centre.
//!
//! Error bound: every edge term is computed to a relative error below
//! [`SEGMENT_RTOL`] (segment moments) or [`TAIL_RTOL`] (radial tails); a moment's
//! bound is that times the sum of its terms' magnitudes, carried through the shift.
//! The tests check the bound covers the true error against independent references.

use crate::geom::{Vec2, cross};
use crate::normal::{ROOT_HALF_PI, exp_neg_half_square, owens_t, owens_t_complement, tail_moments};
use crate::quadrature::{Estimate, Tolerance, gauss_legendre_unit, integrate_triangles};
use std::f64::consts::{FRAC_1_SQRT_2, PI};
use std::sync::OnceLock;

/// Number of moments: `(i, j)` with `i + j <= 3`.
pub const MOMENTS: usize = 10;

/// The exponents `(i, j)` of each moment, in storage order.
pub const EXPONENTS: [(u32, u32); MOMENTS] = [
    (0, 0),
    (1, 0),
    (0, 1),
    (2, 0),
    (1, 1),
    (0, 2),
    (3, 0),
    (2, 1),
    (1, 2),
    (0, 3),
];

/// Bound on the relative error of one segment moment (the tests measure 1e-15).
pub const SEGMENT_RTOL: f64 = 1e-14;
/// Bound on the relative error of one radial tail (the tests measure 6e-14 at
/// worst, from Owen's T in the far tail).
pub const TAIL_RTOL: f64 = 3e-13;

/// Special-function evaluations counted for one Owen's T: its largest rule and two
/// erfc (an upper bound).
const T_EVALUATIONS: usize = 22;

/// Order of the Gauss-Legendre rule on short segments.
const SHORT_ORDER: usize = 12;

fn short_rule() -> &'static [(f64, f64)] {
    static RULE: OnceLock<Vec<(f64, f64)>> = OnceLock::new();
    RULE.get_or_init(|| gauss_legendre_unit(SHORT_ORDER))
}

/// The line of a segment `a -> b` seen from the origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeLine {
    /// The segment's first end, `a`.
    pub start: Vec2,
    /// Unit tangent from `a` to `b`.
    pub tangent: Vec2,
    /// Signed distance of the origin from the line, positive when the origin is on
    /// the left of `a -> b` (inside a counter-clockwise polygon).
    pub offset: f64,
    /// Arc length of `a` from the foot of the perpendicular, along `tangent`.
    pub from: f64,
    /// Arc length of `b`: `from + |b - a|`.
    pub to: f64,
}

impl EdgeLine {
    /// `None` for a segment of zero (or non-finite) length.
    pub fn new(a: Vec2, b: Vec2) -> Option<EdgeLine> {
        let len = (b - a).norm();
        if !(len > 0.0 && len.is_finite()) {
            return None;
        }
        let tangent = (b - a) / len;
        let from = tangent.dot(&a);
        Some(EdgeLine {
            start: a,
            tangent,
            offset: cross(a, tangent),
            from,
            to: from + len,
        })
    }

    pub fn length(&self) -> f64 {
        self.to - self.from
    }

    /// A bound on `|z|` over the segment.
    pub fn reach(&self) -> f64 {
        self.start.norm() + self.length()
    }

    /// The signed angle the segment subtends at the origin.
    fn sweep(&self) -> f64 {
        let h = self.offset;
        (h * self.length()).atan2(self.from * self.to + h * h)
    }

    fn centre(&self) -> f64 {
        0.5 * (self.from + self.to)
    }

    fn half_length(&self) -> f64 {
        0.5 * (self.to - self.from)
    }

    /// Whether `exp(-s^2/2)` is gentle enough over the segment for the fixed rule.
    fn is_short(&self) -> bool {
        let (c, h) = (self.centre(), self.half_length());
        h * (c.abs() + h) <= 1.0
    }

    /// `exp(-(offset^2 + s^2)/2)`.
    fn gaussian(&self, s: f64) -> f64 {
        exp_neg_half_square(self.offset) * exp_neg_half_square(s)
    }

    /// The fixed rule's nodes as (distance from the start, weight), weights summing
    /// to the length.
    fn nodes(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        let len = self.length();
        short_rule().iter().map(move |&(x, w)| (len * x, w * len))
    }
}

/// `M_k = int_0^len r^k exp(-|z|^2/2) dr` for `k = 0, 1, 2`, with `r` the distance
/// from the segment's start along it: moments about its own end, so a quadratic in
/// `z = start + r t` (or in any point near the segment) needs no large shift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentMoments {
    pub about_start: [f64; 3],
    /// Special-function evaluations (exp, erf, continued fraction) spent.
    pub evaluations: usize,
}

/// The segment moments of `line` (see the module doc for the method).
pub fn segment_moments(line: &EdgeLine) -> SegmentMoments {
    let len = line.length();
    let (about_start, evaluations) = if line.is_short() {
        let mut m = [0.0; 3];
        for (r, w) in line.nodes() {
            let e = w * line.gaussian(line.from + r);
            m[0] += e;
            m[1] += e * r;
            m[2] += e * r * r;
        }
        (m, SHORT_ORDER)
    } else if line.from < 0.0 && line.to > 0.0 {
        // About the foot, then to the start: |from| <= len, so no large shift.
        let [s0, s1, s2] = straddling_moments(line);
        let f = line.from;
        ([s0, s1 - f * s0, s2 - 2.0 * f * s1 + f * f * s0], 5)
    } else if line.from >= 0.0 {
        (near_end_moments(line.offset, line.from, len), 5)
    } else {
        // Mirrored: about `b`, the end nearer the foot, then to the start.
        let [u0, u1, u2] = near_end_moments(line.offset, -line.to, len);
        ([u0, len * u0 - u1, len * len * u0 - 2.0 * len * u1 + u2], 5)
    };
    SegmentMoments {
        about_start,
        evaluations,
    }
}

/// `S_k = int_from^to s^k E(s) ds` about the foot, for a segment holding it: erf
/// and exponentials.
fn straddling_moments(line: &EdgeLine) -> [f64; 3] {
    let (s0, s1) = (line.from, line.to);
    let (e0, e1) = (line.gaussian(s0), line.gaussian(s1));
    let erf = libm::erf(s1 * FRAC_1_SQRT_2) - libm::erf(s0 * FRAC_1_SQRT_2);
    let m0 = exp_neg_half_square(line.offset) * ROOT_HALF_PI * erf;
    [m0, e0 - e1, s0 * e0 - s1 * e1 + m0]
}

/// `U_k = int_0^len u^k E(s0 + u) du` for a segment `s0 >= 0` on one side of the
/// foot, about its nearer end: the difference of the two ends' semi-infinite tails,
/// `U_k = E(s0) V_k(s0) - E(s1) sum_j C(k, j) len^{k-j} V_j(s1)`.
fn near_end_moments(offset: f64, s0: f64, len: f64) -> [f64; 3] {
    let s1 = s0 + len;
    let eh = exp_neg_half_square(offset);
    let (e0, e1) = (eh * exp_neg_half_square(s0), eh * exp_neg_half_square(s1));
    let (v, w) = (tail_moments(s0), tail_moments(s1));
    let far = [
        w[0],
        len * w[0] + w[1],
        len * len * w[0] + 2.0 * len * w[1] + w[2],
    ];
    std::array::from_fn(|k| (e0 * v[k] - e1 * far[k]).max(0.0))
}

/// `W = int exp(-R(theta)^2/2) dtheta >= 0` over the segment's sweep from the origin.
fn radial_tail(line: &EdgeLine) -> (f64, usize) {
    let h = line.offset.abs();
    if h == 0.0 {
        return (0.0, 0);
    }
    let (c, half) = (line.centre(), line.half_length());
    if line.is_short() && 4.0 * half <= c.hypot(h) {
        let sum: f64 = line
            .nodes()
            .map(|(r, w)| {
                let s = line.from + r;
                w * line.gaussian(s) / (h * h + s * s)
            })
            .sum();
        return (h * sum, SHORT_ORDER);
    }
    let (x0, x1) = (line.from / h, line.to / h);
    let t = if x0 < 0.0 && x1 > 0.0 {
        owens_t(h, x1) + owens_t(h, -x0)
    } else if x0 >= 0.0 {
        owens_t_complement(h, x0) - owens_t_complement(h, x1)
    } else {
        owens_t_complement(h, -x1) - owens_t_complement(h, -x0)
    };
    ((2.0 * PI * t).max(0.0), 2 * T_EVALUATIONS)
}

/// `int e [1, x, y, xx, xy, yy] dr` along the segment for the polynomial
/// `x = origin + r direction` (`r` the distance from the start; `direction` of any
/// length, as when `r` is rescaled), from the moments about the start.
pub fn quadratic_moments(origin: Vec2, direction: Vec2, m: &[f64; 3]) -> [f64; 6] {
    let (o, t) = (origin, direction);
    let [m0, m1, m2] = *m;
    [
        m0,
        o.x * m0 + t.x * m1,
        o.y * m0 + t.y * m1,
        o.x * o.x * m0 + 2.0 * o.x * t.x * m1 + t.x * t.x * m2,
        o.x * o.y * m0 + (o.x * t.y + o.y * t.x) * m1 + t.x * t.y * m2,
        o.y * o.y * m0 + 2.0 * o.y * t.y * m1 + t.y * t.y * m2,
    ]
}

/// Sums over the polygon's edges for the closed form.
#[derive(Debug, Default)]
struct EdgeSums {
    sweep: f64,
    sweep_abs: f64,
    on_boundary: bool,
    /// `sum sign(h) W` and `sum W`.
    tail: f64,
    tail_abs: f64,
    /// `oint [1, x, y, xx, xy, yy] e n_x ds` and the same with `n_y`.
    flux_x: [f64; 6],
    flux_y: [f64; 6],
    /// `sum M_0 r^d`, `d = 0, 1, 2`, `r` a bound on the edge's `|z|`: the size of
    /// the flux terms of degree `d`.
    magnitude: [f64; 3],
    evaluations: usize,
}

impl EdgeSums {
    fn add_edge(&mut self, a: Vec2, b: Vec2) {
        let Some(line) = EdgeLine::new(a, b) else {
            return;
        };
        if line.offset == 0.0 {
            // The origin is on this edge's line: a fan triangle of zero area.
            self.on_boundary |= line.from <= 0.0 && line.to >= 0.0;
        } else {
            // From the line's own parameters, as W is: the angle between `(from, h)`
            // and `(to, h)`, so each fan triangle's sweep and tail describe the same
            // segment even when the origin is within rounding of a vertex.
            let sweep = line.sweep();
            self.sweep += sweep;
            self.sweep_abs += sweep.abs();
            let (w, evaluations) = radial_tail(&line);
            self.tail += w.copysign(line.offset);
            self.tail_abs += w;
            self.evaluations += evaluations;
        }
        let m = segment_moments(&line);
        self.evaluations += m.evaluations;
        let t = line.tangent;
        let q = quadratic_moments(line.start, t, &m.about_start);
        for ((fx, fy), q) in self.flux_x.iter_mut().zip(&mut self.flux_y).zip(q) {
            *fx += t.y * q;
            *fy -= t.x * q;
        }
        let r = line.reach();
        for (d, mag) in self.magnitude.iter_mut().enumerate() {
            *mag += m.about_start[0] * r.powi(d as i32);
        }
    }

    /// `G_00` and its error bound. Off the boundary the sweeps add up to a whole
    /// number of turns, taken exactly; on it (or within rounding of it, where the
    /// sum is not a whole number) the sum itself.
    fn mass(&self) -> (f64, f64) {
        let turns = self.sweep / (2.0 * PI);
        let whole_turns = !self.on_boundary && (turns - turns.round()).abs() < 1e-6;
        let (whole, whole_error) = if whole_turns {
            (2.0 * PI * turns.round(), 0.0)
        } else {
            (self.sweep, 4.0 * f64::EPSILON * self.sweep_abs)
        };
        let bound = TAIL_RTOL * self.tail_abs + whole_error;
        (whole - self.tail, bound)
    }

    /// The moments (Green's theorem) and their absolute error bounds.
    fn moments(&self) -> ([f64; MOMENTS], [f64; MOMENTS]) {
        let (g00, b00) = self.mass();
        let (fx, fy) = (&self.flux_x, &self.flux_y);
        let [m0, m1, m2] = self.magnitude.map(|m| SEGMENT_RTOL * m);
        let (g10, g01) = (-fx[0], -fy[0]);
        let value = [
            g00,
            g10,
            g01,
            g00 - fx[1],
            -fx[2],
            g00 - fy[2],
            2.0 * g10 - fx[3],
            -fy[3],
            -fx[5],
            2.0 * g01 - fy[5],
        ];
        let bound = [
            b00,
            m0,
            m0,
            b00 + m1,
            m1,
            b00 + m1,
            2.0 * m0 + m2,
            m2,
            m2,
            2.0 * m0 + m2,
        ];
        (value, bound)
    }
}

/// `EXPONENT_INDEX[i][j]`: where moment `(i, j)` is stored (`i + j <= 3`; the
/// other entries are unused).
const EXPONENT_INDEX: [[usize; 4]; 4] = [[0, 2, 5, 9], [1, 4, 8, 0], [3, 7, 0, 0], [6, 0, 0, 0]];

/// `C(n, k)` for `n <= 3`.
const BINOMIAL: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [1.0, 1.0, 0.0, 0.0],
    [1.0, 2.0, 1.0, 0.0],
    [1.0, 3.0, 3.0, 1.0],
];

/// Moments about the origin to moments about `centre`,
/// `(z - c)^(i, j) = sum C(i, p) C(j, q) (-c_x)^(i-p) (-c_y)^(j-q) z^(p, q)`, with the
/// absolute bounds carried through (plus the shift's own rounding).
fn shift(
    value: &[f64; MOMENTS],
    bound: &[f64; MOMENTS],
    c: Vec2,
) -> ([f64; MOMENTS], [f64; MOMENTS]) {
    let (mut v, mut b) = ([0.0; MOMENTS], [0.0; MOMENTS]);
    for (k, &(i, j)) in EXPONENTS.iter().enumerate() {
        for p in 0..=i {
            for q in 0..=j {
                let coef = BINOMIAL[i as usize][p as usize]
                    * BINOMIAL[j as usize][q as usize]
                    * (-c.x).powi((i - p) as i32)
                    * (-c.y).powi((j - q) as i32);
                let from = EXPONENT_INDEX[p as usize][q as usize];
                v[k] += coef * value[from];
                b[k] += coef.abs() * (bound[from] + 4.0 * f64::EPSILON * value[from].abs());
            }
        }
    }
    (v, b)
}

/// The size each moment's error is measured against: `max(|M_ij|, |M_00| s^(i+j))`
/// with `s` the polygon's largest distance from the centre.
pub fn moment_scales(value: &[f64; MOMENTS], size: f64) -> [f64; MOMENTS] {
    let m = value[0].abs();
    std::array::from_fn(|k| {
        let (i, j) = EXPONENTS[k];
        value[k].abs().max(m * size.powi((i + j) as i32))
    })
}

/// The largest of `bound_k / scale_k` (zero where the bound is zero).
fn relative_bound(bound: &[f64; MOMENTS], scales: &[f64; MOMENTS]) -> f64 {
    (0..MOMENTS)
        .map(|k| {
            if bound[k] == 0.0 {
                0.0
            } else {
                bound[k] / scales[k]
            }
        })
        .fold(0.0, f64::max)
}

/// The ten moments about a centre in closed form, with absolute error bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosedForm {
    pub value: [f64; MOMENTS],
    /// Bound on each moment's absolute error.
    pub bound: [f64; MOMENTS],
    /// Special-function evaluations spent.
    pub evaluations: usize,
}

/// The moments `int_P (z - centre)^(i, j) e dz` in closed form (see the module doc).
pub fn closed_form_moments(vertices: &[Vec2], centre: Vec2) -> ClosedForm {
    let n = vertices.len();
    let mut sums = EdgeSums::default();
    for k in 0..n {
        sums.add_edge(vertices[k], vertices[(k + 1) % n]);
    }
    let (origin_value, origin_bound) = sums.moments();
    let (value, bound) = shift(&origin_value, &origin_bound, centre);
    ClosedForm {
        value,
        bound,
        evaluations: sums.evaluations,
    }
}

/// The closed form as an estimate, its bound relative to `moment_scales`.
fn closed_form(vertices: &[Vec2], centre: Vec2) -> Estimate<MOMENTS> {
    let cf = closed_form_moments(vertices, centre);
    let scales = moment_scales(&cf.value, polygon_size(vertices, centre));
    Estimate {
        value: cf.value,
        error: relative_bound(&cf.bound, &scales),
        evaluations: cf.evaluations,
        regions: 0,
        converged: true,
    }
}

/// The point of the polygon nearest the origin (the origin itself when inside): a
/// centre for the moments near which the polygon's Gaussian mass lies, so that
/// moments about it need no large shift.
pub fn nearest_point(vertices: &[Vec2]) -> Vec2 {
    let n = vertices.len();
    let mut inside = false;
    let mut best = (f64::INFINITY, Vec2::zeros());
    for k in 0..n {
        let (a, b) = (vertices[k], vertices[(k + 1) % n]);
        // Crossing number of the ray from the origin along +x.
        if (a.y > 0.0) != (b.y > 0.0) && a.x + (b.x - a.x) * (-a.y / (b.y - a.y)) > 0.0 {
            inside = !inside;
        }
        let d = b - a;
        let t = if d.norm_squared() > 0.0 {
            (-a.dot(&d) / d.norm_squared()).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q = a + t * d;
        if q.norm_squared() < best.0 {
            best = (q.norm_squared(), q);
        }
    }
    if inside || n == 0 {
        Vec2::zeros()
    } else {
        best.1
    }
}

/// The largest distance from `centre` to a vertex.
pub fn polygon_size(vertices: &[Vec2], centre: Vec2) -> f64 {
    vertices
        .iter()
        .map(|v| (v - centre).norm())
        .fold(0.0, f64::max)
}

/// `e(z) (z - centre)^(i, j)` for every moment.
fn moment_integrand(z: Vec2, centre: Vec2) -> [f64; MOMENTS] {
    let e = (-0.5 * z.norm_squared()).exp();
    let y = z - centre;
    EXPONENTS.map(|(i, j)| e * y.x.powi(i as i32) * y.y.powi(j as i32))
}

/// The moments about `centre` by adaptive cubature over the fan of triangles from
/// the first vertex, the positively and negatively oriented ones apart (a convex
/// polygon has only one kind). The integrand is taken about the centre itself, so
/// nothing cancels; the error estimate is relative to [`moment_scales`].
pub fn moments_by_cubature(vertices: &[Vec2], centre: Vec2, tol: Tolerance) -> Estimate<MOMENTS> {
    let (mut positive, mut negative) = (Vec::new(), Vec::new());
    for k in 1..vertices.len().saturating_sub(1) {
        let tri = [vertices[0], vertices[k], vertices[k + 1]];
        if cross(tri[1] - tri[0], tri[2] - tri[0]) >= 0.0 {
            positive.push(tri);
        } else {
            negative.push(tri);
        }
    }
    let size = polygon_size(vertices, centre);
    let integrate = |tris: &[[Vec2; 3]]| {
        integrate_triangles(
            tris,
            tol,
            |z| moment_integrand(z, centre),
            |t| moment_scales(t, size),
        )
    };
    let (p, m) = (integrate(&positive), integrate(&negative));
    let mut value = p.value;
    for (v, w) in value.iter_mut().zip(m.value) {
        *v -= w;
    }
    Estimate {
        value,
        error: p.error + m.error,
        evaluations: p.evaluations + m.evaluations,
        regions: p.regions + m.regions,
        converged: p.converged && m.converged,
    }
}

/// All moments `int_P (z - centre)^(i, j) exp(-|z|^2/2) dz` over the simple polygon
/// with `vertices` (whitened frame), in closed form, or by adaptive cubature where the
/// closed form's error bound exceeds `tol.rtol`. `error` is the bound (closed form,
/// `regions == 0`) or the cubature's estimate, each moment's relative to
/// `max(|M_ij|, |M_00| s^(i+j))`, `s` the largest distance from the centre to a
/// vertex; `evaluations` counts special-function and integrand evaluations.
pub fn polygon_moments(vertices: &[Vec2], centre: Vec2, tol: Tolerance) -> Estimate<MOMENTS> {
    let closed = closed_form(vertices, centre);
    if closed.error <= tol.rtol {
        return closed;
    }
    let mut fallback = moments_by_cubature(vertices, centre, tol);
    fallback.evaluations += closed.evaluations;
    fallback
}

#[cfg(test)]
mod tests;
