//! Checks of the closed forms against independent references: erf products and
//! composite Gauss-Legendre products over rectangles at any position and rotation (the
//! Gaussian is isotropic, so a rotated rectangle is a product in its own frame), and
//! composite Gauss-Legendre over triangles through the collapsed (Duffy) square. Every
//! check also asserts that the reported error bound covers the true error.

use super::*;
use crate::reference::gl;
use proptest::prelude::*;

const TARGET: f64 = 1e-9;

/// Composite 10-point Gauss-Legendre of `f` over `[a, b]` in `panels` equal panels.
fn composite_vec<const K: usize>(
    a: f64,
    b: f64,
    panels: usize,
    f: impl FnMut(f64) -> [f64; K],
) -> [f64; K] {
    crate::reference::composite(a, b, panels, &gl(10), f)
}

fn composite(a: f64, b: f64, panels: usize, f: impl Fn(f64) -> f64) -> f64 {
    composite_vec(a, b, panels, |x| [f(x)])[0]
}

/// `int_a^b u^p exp(-u^2/2) du` for `p = 0..=3`, panels fine enough for the Gaussian.
fn line_moments(a: f64, b: f64) -> [f64; 4] {
    let panels = (((b - a) * (1.0 + a.abs().max(b.abs()))) / 0.5)
        .ceil()
        .clamp(1.0, 4000.0);
    let mut m = [0.0; 4];
    for (p, v) in m.iter_mut().enumerate() {
        *v = composite(a, b, panels as usize, |u| {
            u.powi(p as i32) * (-0.5 * u * u).exp()
        });
    }
    m
}

/// A polynomial in `(u, v)` of degree <= 3: `c[p][q] u^p v^q`.
type Poly = [[f64; 4]; 4];

fn poly_mul(a: &Poly, b: &Poly) -> Poly {
    let mut c = [[0.0; 4]; 4];
    for p in 0..4 {
        for q in 0..4 {
            for r in 0..4 - p {
                for s in 0..4 - q {
                    c[p + r][q + s] += a[p][q] * b[r][s];
                }
            }
        }
    }
    c
}

/// Exact moments of the rectangle `centre + R(angle) [-hu, hu] x [-hv, hv]`: in the
/// rectangle's frame `z = R (u, v)`, so `z_x^i z_y^j` is a polynomial in `u, v` and
/// every term a product of two one-dimensional moments.
fn rectangle_reference(centre: Vec2, hu: f64, hv: f64, angle: f64) -> [f64; MOMENTS] {
    let (s, c) = angle.sin_cos();
    let (cu, cv) = (c * centre.x + s * centre.y, -s * centre.x + c * centre.y);
    let (mu, mv) = (
        line_moments(cu - hu, cu + hu),
        line_moments(cv - hv, cv + hv),
    );
    let mut x: Poly = [[0.0; 4]; 4];
    let mut y: Poly = [[0.0; 4]; 4];
    (x[1][0], x[0][1]) = (c, -s);
    (y[1][0], y[0][1]) = (s, c);
    let mut one: Poly = [[0.0; 4]; 4];
    one[0][0] = 1.0;
    EXPONENTS.map(|(i, j)| {
        let mut p = one;
        for _ in 0..i {
            p = poly_mul(&p, &x);
        }
        for _ in 0..j {
            p = poly_mul(&p, &y);
        }
        let mut total = 0.0;
        for a in 0..4 {
            for b in 0..4 {
                total += p[a][b] * mu[a] * mv[b];
            }
        }
        total
    })
}

fn rectangle(centre: Vec2, hu: f64, hv: f64, angle: f64) -> Vec<Vec2> {
    let (s, c) = angle.sin_cos();
    [(-hu, -hv), (hu, -hv), (hu, hv), (-hu, hv)]
        .iter()
        .map(|&(u, v)| centre + Vec2::new(c * u - s * v, s * u + c * v))
        .collect()
}

/// Moments of a triangle about the origin.
fn triangle_reference(tri: [Vec2; 3]) -> [f64; MOMENTS] {
    triangle_reference_about(tri, Vec2::zeros())
}

/// Moments of a triangle about `centre` by composite Gauss-Legendre on the collapsed
/// square `q = a + s (b - a) + s t (c - b)`, Jacobian `2 A s`, panels fine enough for
/// the Gaussian's variation over the triangle.
fn triangle_reference_about(tri: [Vec2; 3], centre: Vec2) -> [f64; MOMENTS] {
    let [a, b, c] = tri;
    let area2 = cross(b - a, c - a);
    let size = (b - a).norm().max((c - a).norm()).max((c - b).norm());
    let far = a.norm().max(b.norm()).max(c.norm());
    let panels = ((size * (1.0 + far)) / 0.1).ceil().clamp(2.0, 200.0) as usize;
    let out = composite_vec(0.0, 1.0, panels, |s| {
        composite_vec(0.0, 1.0, panels, |t| {
            let q = a + s * (b - a) + s * t * (c - b);
            moment_integrand(q, centre).map(|v| v * s)
        })
    });
    out.map(|v| v * area2)
}

/// Moments of a polygon as the sum of its fan triangles' references.
fn polygon_reference(poly: &[Vec2]) -> [f64; MOMENTS] {
    let mut total = [0.0; MOMENTS];
    for k in 1..poly.len() - 1 {
        let t = triangle_reference([poly[0], poly[k], poly[k + 1]]);
        for m in 0..MOMENTS {
            total[m] += t[m];
        }
    }
    total
}

/// The largest relative error, each moment against `max(|want_k|, |want_0|)`.
fn relative_error(got: &[f64; MOMENTS], want: &[f64; MOMENTS]) -> f64 {
    (0..MOMENTS)
        .map(|k| {
            let scale = want[k].abs().max(want[0].abs());
            if got[k] == want[k] {
                0.0
            } else {
                (got[k] - want[k]).abs() / scale
            }
        })
        .fold(0.0, f64::max)
}

/// Checks `poly` against `want`: within `TARGET`, and within the reported bound
/// (plus the reference's own error, `slack`).
fn check(name: &str, poly: &[Vec2], want: &[f64; MOMENTS], slack: f64) -> Estimate<MOMENTS> {
    let got = polygon_moments(poly, Vec2::zeros(), Tolerance::default());
    let e = relative_error(&got.value, want);
    assert!(
        e <= TARGET,
        "{name}: error {e:e}\n got {:?}\nwant {want:?}",
        got.value
    );
    // The bound is relative to max(|M_k|, |M_00| s^k), s the polygon's size.
    let scales = moment_scales(want, polygon_size(poly, Vec2::zeros()));
    let e_bound = (0..MOMENTS)
        .map(|k| (got.value[k] - want[k]).abs() / scales[k])
        .fold(0.0, f64::max);
    assert!(
        e_bound <= got.error + slack,
        "{name}: error {e_bound:e} above the bound {:e}",
        got.error
    );
    assert!(got.converged, "{name}: {got:?}");
    assert!(got.value.iter().all(|v| v.is_finite()), "{name}");
    got
}

fn square(c: Vec2, half: f64) -> Vec<Vec2> {
    rectangle(c, half, half, 0.0)
}

#[test]
fn the_whole_plane_limit_is_exact() {
    // A huge square holds the whole Gaussian: G00 = 2 pi, G20 = G02 = 2 pi, odd = 0.
    let m = polygon_moments(
        &square(Vec2::zeros(), 40.0),
        Vec2::zeros(),
        Tolerance::default(),
    );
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
    let m = polygon_moments(&poly, Vec2::zeros(), Tolerance::default());
    assert!((m.value[0] - f(x0, x1) * f(y0, y1)).abs() < 1e-14);
    assert!((m.value[1] - g(x0, x1) * f(y0, y1)).abs() < 1e-14);
    assert!((m.value[2] - f(x0, x1) * g(y0, y1)).abs() < 1e-14);
    assert_eq!(m.regions, 0, "closed form");
}

#[test]
fn rectangles_anywhere_match_their_product_form() {
    // (centre, half sizes, angle): around the origin, with the origin on an edge or a
    // vertex, in the tail (to 30 sigma), long and thin, small, rotated.
    let cases = [
        (Vec2::new(0.0, 0.0), 1.0, 2.0, 0.3),
        (Vec2::new(0.3, -0.2), 0.4, 0.1, 1.1),
        (Vec2::new(1.0, 0.0), 1.0, 0.5, 0.0),
        (Vec2::new(1.0, 1.0), 1.0, 1.0, 0.0),
        (Vec2::new(0.5, 0.7), 2.0, 0.3, 0.7),
        (Vec2::new(3.0, 2.0), 1.5, 0.5, -0.4),
        (Vec2::new(6.0, -2.0), 0.5, 2.0, 0.2),
        (Vec2::new(8.0, 8.0), 1.0, 1.0, 0.785),
        (Vec2::new(-12.0, 3.0), 0.7, 3.0, 2.0),
        (Vec2::new(20.0, 0.0), 0.2, 0.2, 0.1),
        (Vec2::new(0.0, -30.0), 0.05, 4.0, 0.0),
        (Vec2::new(4.0, 0.0), 0.001, 1.0, 0.3),
        (Vec2::new(0.0, 0.0), 10.0, 0.01, 0.5),
        (Vec2::new(2.0, 1.0), 0.01, 0.01, 0.0),
        (Vec2::new(0.0, 0.0), 0.01, 0.02, 0.2),
        (Vec2::new(5.0, 5.0), 6.0, 6.0, 0.0),
        (Vec2::new(1.0, 2.0), 30.0, 30.0, 0.4),
    ];
    let mut worst: f64 = 0.0;
    for (k, &(c, hu, hv, angle)) in cases.iter().enumerate() {
        let want = rectangle_reference(c, hu, hv, angle);
        let poly = rectangle(c, hu, hv, angle);
        // The rotated vertices are rounded: a relative change of the polygon of
        // about an ulp of the centre over its width, which the reference does not see.
        let rounding = 4.0 * f64::EPSILON * (1.0 + c.norm()) / hu.min(hv);
        let got = check(&format!("rectangle {k}"), &poly, &want, 1e-13 + rounding);
        worst = worst.max(relative_error(&got.value, &want));
    }
    eprintln!("rectangles: largest relative error {worst:e}");
}

#[test]
fn triangles_match_composite_cubature() {
    let v = Vec2::new;
    let cases = [
        // Origin inside, on a vertex, on an edge, outside.
        [v(-1.0, -0.5), v(2.0, -0.2), v(0.5, 1.5)],
        [v(0.0, 0.0), v(1.5, 0.2), v(0.3, 1.2)],
        [v(-1.0, 0.0), v(1.0, 0.0), v(0.2, 0.9)],
        [v(2.0, 1.0), v(4.0, 1.5), v(3.0, 3.0)],
        // Deep in the tail, with edges whose lines pass close to the origin.
        [v(9.0, 0.5), v(10.0, 0.0), v(9.5, 1.0)],
        [v(0.2, 15.0), v(-0.1, 16.0), v(1.0, 15.5)],
        [v(25.0, -1.0), v(25.5, 0.0), v(25.0, 1.0)],
        // Nearly degenerate: a sliver and a needle.
        [v(-2.0, -1.0), v(2.0, 1.0), v(0.0, 0.001)],
        [v(0.5, 0.5), v(3.0, 0.7), v(0.5, 0.5001)],
        // Large, the origin near a long edge.
        [v(-20.0, 1e-6), v(20.0, 1e-6), v(0.0, 20.0)],
        // Clockwise: negated moments.
        [v(0.5, 1.5), v(2.0, -0.2), v(-1.0, -0.5)],
    ];
    let mut worst: f64 = 0.0;
    for (k, tri) in cases.iter().enumerate() {
        let want = triangle_reference(*tri);
        let got = check(&format!("triangle {k}"), tri, &want, 1e-12);
        worst = worst.max(relative_error(&got.value, &want));
    }
    eprintln!("triangles: largest relative error {worst:e}");
}

#[test]
fn the_origin_at_or_within_rounding_of_a_vertex() {
    // Edges into a vertex at the origin have offsets of rounding size, and an origin
    // a few ulps off a vertex makes the fan's angles ill-defined: every fan
    // triangle's sweep and tail must still describe the same segment.
    let mut worst: f64 = 0.0;
    for k in 0..24 {
        let t = 0.37 + k as f64 * 0.261;
        let dir = |a: f64| Vec2::new(a.cos(), a.sin());
        for apex in [
            Vec2::zeros(),
            Vec2::new(1e-300, 0.0),
            Vec2::new(3e-17, -1e-17),
            Vec2::new(-2e-16, 4e-16),
        ] {
            let tri = [apex, apex + 1.3 * dir(t), apex + 0.9 * dir(t + 1.1)];
            let want = triangle_reference(tri);
            let got = check(&format!("apex {apex:?}, angle {t}"), &tri, &want, 1e-12);
            worst = worst.max(relative_error(&got.value, &want));
        }
    }
    eprintln!("origin at a vertex: largest relative error {worst:e}");
}

#[test]
fn a_clockwise_polygon_gives_the_negated_moments() {
    let poly = rectangle(Vec2::new(0.4, -0.3), 1.2, 0.6, 0.5);
    let reversed: Vec<Vec2> = poly.iter().rev().copied().collect();
    let (a, b) = (
        polygon_moments(&poly, Vec2::zeros(), Tolerance::default()),
        polygon_moments(&reversed, Vec2::zeros(), Tolerance::default()),
    );
    for k in 0..MOMENTS {
        assert!((a.value[k] + b.value[k]).abs() <= 1e-14 * a.value[0]);
    }
}

#[test]
fn thin_and_tiny_polygons_switch_to_cubature_and_stay_accurate() {
    // So thin or small that the closed form's edge terms cancel beyond the tolerance:
    // the bound says so and the cubature takes over. Dyadic sizes keep the vertices
    // exact, so the product form is the reference.
    for (c, hu, hv) in [
        (Vec2::new(3.0, 0.5), 2f64.powi(-30), 0.75),
        (Vec2::new(0.0, 0.0), 2f64.powi(-23), 2f64.powi(-24)),
        (Vec2::new(0.5, -0.25), 2f64.powi(-26), 2f64.powi(-26)),
        (Vec2::new(7.0, 0.0), 2f64.powi(-17), 2f64.powi(-17)),
    ] {
        let poly = rectangle(c, hu, hv, 0.0);
        let closed = closed_form(&poly, Vec2::zeros());
        assert!(closed.error > TARGET, "{closed:?}");
        let want = rectangle_reference(c, hu, hv, 0.0);
        let got = check("thin", &poly, &want, 1e-13);
        assert!(got.regions > 0, "fell back to cubature");
    }
    // A rotated sliver, against the triangles' reference on its actual vertices.
    let poly = rectangle(Vec2::new(2.0, 1.0), 1e-9, 0.8, 0.4);
    assert!(closed_form(&poly, Vec2::zeros()).error > TARGET);
    assert!(check("sliver", &poly, &polygon_reference(&poly), 1e-13).regions > 0);
    // Less thin: the closed form holds, and is accurate.
    let (c, hu, hv) = (Vec2::new(3.0, 0.5), 2f64.powi(-10), 0.75);
    let poly = rectangle(c, hu, hv, 0.0);
    let want = rectangle_reference(c, hu, hv, 0.0);
    assert_eq!(check("less thin", &poly, &want, 1e-13).regions, 0);
}

#[test]
fn degenerate_polygons_give_zero_without_nan() {
    let v = Vec2::new;
    let cases: Vec<Vec<Vec2>> = vec![
        vec![],
        vec![v(1.0, 2.0)],
        vec![v(1.0, 2.0), v(3.0, 1.0)],
        vec![v(0.0, 0.0), v(1.0, 1.0), v(2.0, 2.0)],
        vec![v(1.0, 0.0), v(1.0, 0.0), v(1.0, 0.0)],
        vec![v(-1.0, 0.0), v(1.0, 0.0), v(3.0, 0.0)],
    ];
    for poly in cases {
        let m = polygon_moments(&poly, Vec2::zeros(), Tolerance::default());
        assert!(m.value.iter().all(|x| x.abs() < 1e-14), "{poly:?}: {m:?}");
        assert!(m.converged);
    }
    // Repeated vertices (zero-length edges) change nothing.
    let sq = square(Vec2::new(0.3, 0.1), 0.8);
    let doubled = vec![sq[0], sq[0], sq[1], sq[2], sq[2], sq[3]];
    let (a, b) = (
        polygon_moments(&sq, Vec2::zeros(), Tolerance::default()),
        polygon_moments(&doubled, Vec2::zeros(), Tolerance::default()),
    );
    assert!(relative_error(&b.value, &a.value) < 1e-15);
}

#[test]
fn segment_moments_match_composite_quadrature() {
    // Short, long, straddling the foot, on one side (either), far in the tail, tiny
    // offsets, from or towards the foot.
    let v = Vec2::new;
    let segments = [
        (v(0.1, -0.2), v(0.3, 0.1)),
        (v(-3.0, 1.0), v(4.0, 1.0)),
        (v(1.0, -9.0), v(1.0, 9.0)),
        (v(2.0, 0.5), v(6.0, 0.5)),
        (v(6.0, 0.5), v(2.0, 0.5)),
        (v(-8.0, 0.1), v(-2.5, 0.1)),
        (v(0.3, 12.0), v(0.3, 14.0)),
        (v(0.3, 14.0), v(0.3, 12.0)),
        (v(20.0, 3.0), v(20.0, 3.01)),
        (v(5.0, 5.0), v(5.0 + 1e-9, 5.0)),
        (v(-1.0, 1e-12), v(30.0, 1e-12)),
        (v(0.0, 0.0), v(3.0, 4.0)),
        (v(1.5, 1.5), v(1.6, 1.7)),
        (v(-4.0, 7.0), v(9.0, -2.0)),
        (v(0.0, 1.0), v(0.0, 1.2)),
    ];
    let mut worst: f64 = 0.0;
    for (k, &(a, b)) in segments.iter().enumerate() {
        let line = EdgeLine::new(a, b).unwrap();
        let m = segment_moments(&line);
        let len = line.length();
        let panels = ((len * (1.0 + line.reach())) / 0.5).ceil().max(1.0) as usize;
        let want = composite_vec(0.0, len, panels, |r| {
            let e = (-0.5 * (a + r * line.tangent).norm_squared()).exp();
            [e, e * r, e * r * r]
        });
        for (j, (got, want)) in m.about_start.iter().zip(want).enumerate() {
            // Every M_k is a positive integral: measured against itself.
            let e = (got - want).abs() / want;
            worst = worst.max(e);
            assert!(
                e <= SEGMENT_RTOL,
                "segment {k} M_{j}: {got} vs {want}: {e:e}"
            );
        }
    }
    eprintln!("segments: largest relative error {worst:e}");
}

#[test]
fn moments_about_a_centre_keep_a_small_far_polygon_accurate_to_its_size() {
    // Moments about a point of the polygon, measured against max(|M_k|, |M_00| s^k):
    // what a cell far from the bump needs for its centroid and rates.
    let v = Vec2::new;
    let cases = [
        ([v(9.0, 0.5), v(9.3, 0.45), v(9.1, 0.8)], v(9.1, 0.55)),
        ([v(0.2, 15.0), v(-0.1, 15.2), v(0.3, 15.1)], v(0.1, 15.1)),
        (
            [v(4.0, 4.0), v(4.001, 4.0), v(4.0, 4.002)],
            v(4.0005, 4.0005),
        ),
        ([v(-1.0, -0.5), v(2.0, -0.2), v(0.5, 1.5)], v(0.4, 0.2)),
        ([v(2.0, 1.0), v(4.0, 1.5), v(3.0, 3.0)], v(3.0, 1.8)),
        ([v(0.0, 0.0), v(1e-3, 0.0), v(0.0, 1e-3)], v(2e-4, 3e-4)),
    ];
    let mut worst: f64 = 0.0;
    for (k, (tri, centre)) in cases.iter().enumerate() {
        let want = triangle_reference_about(*tri, *centre);
        let got = polygon_moments(tri, *centre, Tolerance::default());
        let scales = moment_scales(&want, polygon_size(tri, *centre));
        let e = (0..MOMENTS)
            .map(|m| (got.value[m] - want[m]).abs() / scales[m])
            .fold(0.0, f64::max);
        worst = worst.max(e);
        assert!(
            e <= TARGET,
            "case {k}: {e:e}\n got {:?}\nwant {want:?}",
            got.value
        );
        assert!(
            e <= got.error + 1e-13,
            "case {k}: {e:e} above {:e}",
            got.error
        );
    }
    eprintln!("about a centre: largest relative error {worst:e}");
}

#[test]
fn radial_tails_match_composite_quadrature() {
    // W = |h| int e^{-(h^2+s^2)/2} / (h^2+s^2) ds by brute force, for every path.
    let v = Vec2::new;
    let segments = [
        (v(1.0, -1.0), v(1.0, 1.0)),
        (v(0.01, -5.0), v(0.01, 5.0)),
        (v(3.0, 0.5), v(3.0, 0.6)),
        (v(3.0, 2.0), v(3.0, 9.0)),
        (v(0.2, 1.0), v(0.2, 3.0)),
        (v(8.0, -1.0), v(8.0, 0.5)),
        (v(0.5, 6.0), v(0.5, 7.0)),
        (v(15.0, 15.0), v(16.0, 14.0)),
        (v(-2.0, -30.0), v(-2.0, -29.0)),
        (v(1e-8, 0.5), v(1e-8, 2.0)),
        (v(25.0, -0.1), v(25.0, 0.2)),
    ];
    let mut worst: f64 = 0.0;
    for (k, &(a, b)) in segments.iter().enumerate() {
        let line = EdgeLine::new(a, b).unwrap();
        let (w, _) = radial_tail(&line);
        let h = line.offset.abs();
        let panels = ((line.length() * (1.0 + line.reach() + 1.0 / h.max(1e-3))) / 0.02)
            .ceil()
            .min(200_000.0) as usize;
        let want = composite(line.from, line.to, panels, |s| {
            h * (-0.5 * (h * h + s * s)).exp() / (h * h + s * s)
        });
        let e = (w - want).abs() / want;
        worst = worst.max(e);
        assert!(e <= TAIL_RTOL, "segment {k}: W = {w} vs {want}: {e:e}");
    }
    eprintln!("radial tails: largest relative error {worst:e}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, .. ProptestConfig::default() })]

    /// Random triangles within 10 sigma: closed form (or its fallback) against the
    /// composite cubature, within the target and within the reported bound, both in
    /// the contract's norm (`moment_scales`: each moment relative to
    /// `max(|M_ij|, |M_00| s^(i+j))`, `s` the farthest vertex from the centre). A
    /// moment that is small only by cancellation, far from the centre, is held to
    /// that scale, not to its own size: CI once drew a 0.5-wide triangle 9.5 sigma
    /// out whose `x y^2` moment was 1.1e-9 off its own size and 9e-12 off the
    /// contract's (kept in `proptest-regressions/`).
    #[test]
    fn random_triangles_match_composite_cubature(
        p in prop::array::uniform6(-10.0f64..10.0),
        scale in prop::sample::select(vec![1.0, 0.3, 0.05]),
    ) {
        let c = Vec2::new(p[0], p[1]);
        let tri = [
            c,
            c + scale * Vec2::new(p[2], p[3]),
            c + scale * Vec2::new(p[4], p[5]),
        ];
        prop_assume!(cross(tri[1] - tri[0], tri[2] - tri[0]).abs() > 1e-6 * scale * scale);
        let want = triangle_reference(tri);
        let got = polygon_moments(&tri, Vec2::zeros(), Tolerance::default());
        let scales = moment_scales(&want, polygon_size(&tri, Vec2::zeros()));
        let e = (0..MOMENTS)
            .map(|k| (got.value[k] - want[k]).abs() / scales[k])
            .fold(0.0, f64::max);
        prop_assert!(e <= TARGET, "{tri:?}: {e:e}");
        prop_assert!(e <= got.error + 1e-13, "{tri:?}: {e:e} above {:e}", got.error);
    }
}
