//! Moments of the standard bivariate Gaussian `exp(-|z|^2 / 2)` over a polygon,
//! `G_ij = int_P z_x^i z_y^j exp(-|z|^2/2) dz` for `i + j <= 3`, semi-analytically.
//!
//! Method: the polygon is a signed fan of triangles from the origin (the Gaussian's
//! centre), which is exact whether or not the origin is inside. Over the triangle on
//! edge `(a, b)`, in polar coordinates, the radial integral has a closed form: with
//! `R(theta)` the distance to the edge's line along the ray,
//! `int_0^R r^m e^{-r^2/2} dr = J_m(inf) - Jc_m(R)`, where `Jc_m(R) = int_R^inf ...`
//! (erfc and exponentials). The `J_m(inf)` part integrates in closed form over the
//! edge's angular sweep; the tail part `Jc_m(R(theta))` is a smooth one-dimensional
//! integral done by adaptive Gauss-Legendre (see [`crate::quadrature`]). Writing it
//! with the tails keeps a polygon far out in the Gaussian's tail accurate to its own
//! (tiny) size: the fan triangles' large parts cancel exactly through the sweeps
//! instead of numerically. This needs two orders of magnitude fewer evaluations than
//! a 2D rule on a narrow bump, and its error is measured the same way.

use crate::geom::{Vec2, cross};
use crate::quadrature::{Estimate, Tolerance, integrate_pieces};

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

const ROOT_HALF_PI: f64 = 1.253_314_137_315_500_3;

/// `Jc_m(R) = int_R^inf r^m exp(-r^2/2) dr` for `m = 0..=4` (by parts,
/// `Jc_m = R^{m-1} e^{-R^2/2} + (m-1) Jc_{m-2}`).
fn radial_tail(r: f64) -> [f64; 5] {
    let e = (-0.5 * r * r).exp();
    let j0 = ROOT_HALF_PI * libm::erfc(r / std::f64::consts::SQRT_2);
    let j1 = e;
    let j2 = r * e + j0;
    let j3 = r * r * e + 2.0 * j1;
    let j4 = r * r * r * e + 3.0 * j2;
    [j0, j1, j2, j3, j4]
}

/// `J_m(inf)` for `m = 0..=4`.
const RADIAL_WHOLE: [f64; 5] = [ROOT_HALF_PI, 1.0, ROOT_HALF_PI, 2.0, 3.0 * ROOT_HALF_PI];

/// Antiderivatives of `cos^i sin^j` for each moment's exponents.
fn angular_antiderivative(theta: f64) -> [f64; MOMENTS] {
    let (s, c) = theta.sin_cos();
    let s2 = 2.0 * s * c;
    [
        theta,
        s,
        -c,
        0.5 * theta + 0.25 * s2,
        0.5 * s * s,
        0.5 * theta - 0.25 * s2,
        s - s * s * s / 3.0,
        -c * c * c / 3.0,
        s * s * s / 3.0,
        -c + c * c * c / 3.0,
    ]
}

/// `int_0^{2 pi} cos^i sin^j` for each moment, times `J_{i+j+1}(inf)`: the moments
/// over the whole plane.
const WHOLE_PLANE: [f64; MOMENTS] = [
    2.0 * std::f64::consts::PI,
    0.0,
    0.0,
    2.0 * std::f64::consts::PI,
    0.0,
    2.0 * std::f64::consts::PI,
    0.0,
    0.0,
    0.0,
    0.0,
];

/// The line of one polygon edge seen from the origin: unit normal `n` pointing away
/// and distance `h > 0`, so the ray at angle `theta` meets it at
/// `R = h / (n . (cos theta, sin theta))`.
#[derive(Debug, Clone, Copy)]
struct EdgeLine {
    n: Vec2,
    h: f64,
}

/// `-c(theta) Jc(R(theta))` for every moment: the integrand of the tail part.
fn tail_integrand(line: &EdgeLine, theta: f64) -> [f64; MOMENTS] {
    let (s, c) = theta.sin_cos();
    let r = line.h / (line.n.x * c + line.n.y * s);
    let j = radial_tail(r);
    let (c2, s2, cs) = (c * c, s * s, c * s);
    [
        -j[1],
        -c * j[2],
        -s * j[2],
        -c2 * j[3],
        -cs * j[3],
        -s2 * j[3],
        -c2 * c * j[4],
        -c2 * s * j[4],
        -c * s2 * j[4],
        -s2 * s * j[4],
    ]
}

/// All moments over the convex or simple polygon with `vertices` (in the whitened
/// frame, counter-clockwise). The error estimate is measured against the magnitude of
/// the result (each moment's, or the zeroth's when larger).
pub fn polygon_moments(vertices: &[Vec2], tol: Tolerance) -> Estimate<MOMENTS> {
    let n = vertices.len();
    let mut whole = [0.0; MOMENTS];
    let mut sweep_total = 0.0;
    let mut on_boundary = false;
    let mut pieces = Vec::with_capacity(n);
    for k in 0..n {
        let (a, b) = (vertices[k], vertices[(k + 1) % n]);
        let edge = b - a;
        let len = edge.norm();
        let area2 = cross(a, b);
        let mut normal = if len > 0.0 {
            Vec2::new(edge.y, -edge.x) / len
        } else {
            Vec2::zeros()
        };
        if normal.dot(&a) < 0.0 {
            normal = -normal;
        }
        let h = normal.dot(&a);
        if len == 0.0 || area2.abs() <= 1e-300 || h <= 0.0 {
            // The origin is on this edge's line: a degenerate fan triangle.
            on_boundary |= n >= 3;
            continue;
        }
        let t0 = a.y.atan2(a.x);
        let sweep = area2.atan2(a.dot(&b));
        let (f0, f1) = (
            angular_antiderivative(t0),
            angular_antiderivative(t0 + sweep),
        );
        for (k, &(i, j)) in EXPONENTS.iter().enumerate() {
            whole[k] += RADIAL_WHOLE[(i + j + 1) as usize] * (f1[k] - f0[k]);
        }
        sweep_total += sweep;
        pieces.push((EdgeLine { n: normal, h }, t0, t0 + sweep));
    }
    // Away from the boundary the sweeps add up to 2 pi times the winding number, and
    // the whole-ray parts to the whole-plane moments times it, exactly: use that,
    // rather than a sum that cancels numerically when the origin is outside.
    if !on_boundary {
        let winding = (sweep_total / (2.0 * std::f64::consts::PI)).round();
        whole = WHOLE_PLANE.map(|v| v * winding);
    }
    let mut total = integrate_pieces(&pieces, tol, tail_integrand, |t| {
        let mut s = [0.0; MOMENTS];
        for k in 0..MOMENTS {
            s[k] = (t[k] + whole[k]).abs();
        }
        let m = s[0];
        s.map(|v| v.max(m))
    });
    for (acc, w) in total.value.iter_mut().zip(whole) {
        *acc += w;
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quadrature::integrate_triangles;

    fn square(c: Vec2, half: f64) -> Vec<Vec2> {
        vec![
            c + Vec2::new(-half, -half),
            c + Vec2::new(half, -half),
            c + Vec2::new(half, half),
            c + Vec2::new(-half, half),
        ]
    }

    #[test]
    fn the_whole_plane_limit_is_exact() {
        // A huge square holds the whole Gaussian: G00 = 2 pi, G20 = G02 = 2 pi, odd = 0.
        let m = polygon_moments(&square(Vec2::zeros(), 40.0), Tolerance::default());
        let tp = 2.0 * std::f64::consts::PI;
        assert!((m.value[0] - tp).abs() < 1e-12);
        assert!((m.value[3] - tp).abs() < 1e-11 && (m.value[5] - tp).abs() < 1e-11);
        for k in [1, 2, 4, 6, 7, 8, 9] {
            assert!(m.value[k].abs() < 1e-11, "moment {k}: {}", m.value[k]);
        }
    }

    #[test]
    fn a_rectangle_matches_the_erf_product() {
        // int_{x0}^{x1} int_{y0}^{y1} exp(-(x^2+y^2)/2) = (pi/2)(erf(x1/r2)-erf(x0/r2))(..)
        let (x0, x1, y0, y1) = (-0.3, 1.7, 0.4, 2.5);
        let poly = vec![
            Vec2::new(x0, y0),
            Vec2::new(x1, y0),
            Vec2::new(x1, y1),
            Vec2::new(x0, y1),
        ];
        let r2 = std::f64::consts::SQRT_2;
        let f = |a: f64, b: f64| {
            (std::f64::consts::PI / 2.0).sqrt() * (libm::erf(b / r2) - libm::erf(a / r2))
        };
        let g = |a: f64, b: f64| (-0.5 * a * a).exp() - (-0.5 * b * b).exp();
        let m = polygon_moments(&poly, Tolerance::default());
        assert!((m.value[0] - f(x0, x1) * f(y0, y1)).abs() < 1e-14);
        assert!((m.value[1] - g(x0, x1) * f(y0, y1)).abs() < 1e-14);
        assert!((m.value[2] - f(x0, x1) * g(y0, y1)).abs() < 1e-14);
    }

    #[test]
    fn matches_adaptive_cubature_inside_outside_and_on_the_boundary() {
        let shapes = [
            vec![
                Vec2::new(-1.0, -0.5),
                Vec2::new(2.0, -0.2),
                Vec2::new(0.5, 1.5),
            ],
            vec![
                Vec2::new(2.0, 1.0),
                Vec2::new(4.0, 1.5),
                Vec2::new(3.0, 3.0),
                Vec2::new(1.8, 2.5),
            ],
            vec![
                Vec2::new(0.0, 0.0),
                Vec2::new(1.0, 0.0),
                Vec2::new(1.0, 1.0),
                Vec2::new(0.0, 1.0),
            ],
            vec![
                Vec2::new(-1.0, 0.0),
                Vec2::new(1.0, 0.0),
                Vec2::new(1.0, 1.0),
                Vec2::new(-1.0, 1.0),
            ],
        ];
        for (s, poly) in shapes.iter().enumerate() {
            let m = polygon_moments(poly, Tolerance::default());
            let apex = poly.iter().sum::<Vec2>() / poly.len() as f64;
            let tris: Vec<[Vec2; 3]> = (0..poly.len())
                .map(|k| [apex, poly[k], poly[(k + 1) % poly.len()]])
                .collect();
            let want = integrate_triangles(
                &tris,
                Tolerance {
                    rtol: 1e-13,
                    max_regions: 100_000,
                },
                |q| {
                    let e = (-0.5 * q.norm_squared()).exp();
                    EXPONENTS.map(|(i, j)| e * q.x.powi(i as i32) * q.y.powi(j as i32))
                },
                |t| {
                    let m = t[0].abs();
                    t.map(|v| v.abs().max(m))
                },
            );
            for k in 0..MOMENTS {
                let scale = want.value[k].abs().max(want.value[0].abs());
                assert!(
                    (m.value[k] - want.value[k]).abs() <= 1e-12 * scale,
                    "shape {s} moment {k}: {} vs {}",
                    m.value[k],
                    want.value[k]
                );
            }
            assert!(m.converged && m.evaluations < 2000, "{m:?}");
        }
    }
}
