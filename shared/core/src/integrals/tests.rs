//! Checks of the cell integrals against independent references: an iterated
//! composite Gauss-Legendre rule over vertical strips of the polygon (no triangles, no
//! adaptivity), and five-point finite differences in space and time.

use super::*;
use crate::geom::Arena;
use crate::quadrature::Tolerance;
use gauss_quad::legendre::GaussLegendre;

const TARGET: f64 = 1e-9;

fn gl(n: usize) -> Vec<(f64, f64)> {
    GaussLegendre::new(n.try_into().unwrap())
        .as_node_weight_pairs()
        .to_vec()
}

/// Composite Gauss-Legendre of `f` on `[a, b]` with `panels` panels of `rule`.
fn composite<const K: usize>(
    a: f64,
    b: f64,
    panels: usize,
    rule: &[(f64, f64)],
    mut f: impl FnMut(f64) -> [f64; K],
) -> [f64; K] {
    let mut acc = [0.0; K];
    let h = (b - a) / panels as f64;
    for p in 0..panels {
        let (lo, hi) = (a + h * p as f64, a + h * (p + 1) as f64);
        for &(x, w) in rule {
            let v = f(0.5 * (hi - lo) * x + 0.5 * (hi + lo));
            for k in 0..K {
                acc[k] += 0.5 * (hi - lo) * w * v[k];
            }
        }
    }
    acc
}

/// The interval `[ylo, yhi]` of the convex polygon on the vertical line at `x`.
fn vertical_span(vertices: &[Vec2], x: f64) -> Option<(f64, f64)> {
    let n = vertices.len();
    let mut ys = Vec::new();
    for k in 0..n {
        let (a, b) = (vertices[k], vertices[(k + 1) % n]);
        let (lo, hi) = if a.x <= b.x { (a, b) } else { (b, a) };
        if x >= lo.x && x <= hi.x && hi.x > lo.x {
            ys.push(lo.y + (hi.y - lo.y) * (x - lo.x) / (hi.x - lo.x));
        }
    }
    let lo = ys.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (lo <= hi).then_some((lo, hi))
}

/// Brute force: iterated composite rule over the polygon, x split at every vertex so
/// the span is linear in x on each piece.
fn brute_force<const K: usize>(cell: &Cell, mut f: impl FnMut(Vec2) -> [f64; K]) -> [f64; K] {
    let rule = gl(8);
    let mut xs: Vec<f64> = cell.vertices.iter().map(|v| v.x).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup_by(|a, b| (*a - *b).abs() < 1e-14);
    let mut total = [0.0; K];
    for w in xs.windows(2) {
        let panels = ((w[1] - w[0]) / 0.01).ceil().max(1.0) as usize;
        let part = composite(w[0], w[1], panels, &rule, |x| {
            let Some((ylo, yhi)) = vertical_span(&cell.vertices, x) else {
                return [0.0; K];
            };
            let py = ((yhi - ylo) / 0.01).ceil().max(1.0) as usize;
            composite(ylo, yhi, py, &rule, |y| f(Vec2::new(x, y)))
        });
        for k in 0..K {
            total[k] += part[k];
        }
    }
    total
}

struct Reference {
    mass: f64,
    centroid: Vec2,
    cost: f64,
    mass_rate: f64,
    centroid_rate: Vec2,
}

fn reference(cell: &Cell, density: &Density) -> Reference {
    let p = cell.site;
    let v = brute_force(cell, |q| {
        let (phi, phi_t) = density.value_and_rate(q);
        let x = q - p;
        [
            phi,
            phi * x.x,
            phi * x.y,
            phi * x.norm_squared(),
            phi_t,
            phi_t * x.x,
            phi_t * x.y,
        ]
    });
    let xc = Vec2::new(v[1], v[2]) / v[0];
    Reference {
        mass: v[0],
        centroid: p + xc,
        cost: v[3],
        mass_rate: v[4],
        centroid_rate: (Vec2::new(v[5], v[6]) - v[4] * xc) / v[0],
    }
}

fn rel(a: f64, b: f64, scale: f64) -> f64 {
    (a - b).abs() / scale.max(b.abs())
}

fn rel_v(a: Vec2, b: Vec2, scale: f64) -> f64 {
    (a - b).norm() / scale.max(b.norm())
}

const SITES: [[f64; 2]; 5] = [
    [-1.2, -0.6],
    [1.1, -0.7],
    [1.0, 0.7],
    [-1.0, 0.8],
    [0.15, 0.05],
];

fn sites() -> Vec<(usize, Vec2)> {
    SITES
        .iter()
        .enumerate()
        .map(|(i, p)| (i, Vec2::new(p[0], p[1])))
        .collect()
}

fn cell_of(i: usize, known: &[(usize, Vec2)]) -> Cell {
    Cell::build(i, known[i].1, known, &Arena::ROBOTARIUM).unwrap()
}

fn densities(gamma: f64) -> Vec<Density> {
    let means = [
        Vec2::new(1.2, 0.0),
        Vec2::new(0.1, 0.1),
        Vec2::new(1.55, 0.95),
        Vec2::new(-0.4, -0.3),
    ];
    means
        .iter()
        .map(|&m| Density::isotropic(1.0, 1e-5, m, Vec2::new(0.07, -0.12), gamma, -0.8).unwrap())
        .collect()
}

#[test]
fn area_integrals_match_brute_force_to_1e9_for_gamma_10_and_40() {
    let known = sites();
    for gamma in [10.0, 40.0] {
        for density in densities(gamma) {
            for i in 0..known.len() {
                let cell = cell_of(i, &known);
                let got = integrate_cell(&cell, &density, Tolerance::default());
                let want = reference(&cell, &density);
                let size = cell.max_vertex_distance();
                let errs = [
                    ("mass", rel(got.mass, want.mass, 0.0)),
                    ("centroid", rel_v(got.centroid, want.centroid, size)),
                    ("cost", rel(got.cost, want.cost, 0.0)),
                    // Rates are measured against int |phi_t| (m_t itself can cancel to
                    // near zero).
                    (
                        "mass_rate",
                        rel(got.mass_rate, want.mass_rate, abs_rate(&cell, &density)),
                    ),
                    (
                        "centroid_rate",
                        rel_v(
                            got.centroid_rate,
                            want.centroid_rate,
                            abs_rate(&cell, &density) * size / want.mass,
                        ),
                    ),
                ];
                for (name, e) in errs {
                    assert!(
                        e <= TARGET,
                        "gamma {gamma}, mean {:?}, agent {i}: {name} relative error {e:e}",
                        density.mean()
                    );
                }
                assert!(got.converged);
            }
        }
    }
}

/// The scale rate errors are judged on: `int |phi_t|` by brute force.
fn abs_rate(cell: &Cell, density: &Density) -> f64 {
    brute_force(cell, |q| [density.rate(q).abs()])[0]
}

#[test]
fn cells_tile_the_arena_so_masses_add_up() {
    let known = sites();
    let density = &densities(40.0)[1];
    let whole = Cell::build(0, Vec2::zeros(), &[], &Arena::ROBOTARIUM).unwrap();
    let total = reference(&whole, density);
    let sum: f64 = (0..known.len())
        .map(|i| integrate_cell(&cell_of(i, &known), density, Tolerance::default()).mass)
        .sum();
    assert!(rel(sum, total.mass, 0.0) < TARGET);
}

/// Five-point central difference of `f` at 0 with step `h`.
fn five_point<T>(h: f64, mut f: impl FnMut(f64) -> T) -> T
where
    T: std::ops::Sub<Output = T> + std::ops::Mul<f64, Output = T> + std::ops::Add<Output = T>,
{
    let (m2, m1, p1, p2) = (f(-2.0 * h), f(-h), f(h), f(2.0 * h));
    ((m2 - p2) + (p1 - m1) * 8.0) * (1.0 / (12.0 * h))
}

const FINE: Tolerance = Tolerance {
    rtol: 1e-13,
    max_regions: 20_000,
};

#[test]
fn dcdp_matches_finite_differences_in_space() {
    let base = sites();
    for gamma in [10.0, 40.0] {
        let density = &densities(gamma)[1];
        for i in 0..base.len() {
            let cell = cell_of(i, &base);
            let got = integrate_cell(&cell, density, Tolerance::default());
            let mut blocks = vec![(i, got.dcdp_self)];
            blocks.extend(got.dcdp.iter().copied());
            let scale = blocks.iter().map(|(_, m)| m.norm()).fold(0.0, f64::max);
            for (j, block) in blocks {
                let mut fd = Mat2::zeros();
                for axis in 0..2 {
                    let col = five_point(1e-3, |h| {
                        let mut moved = base.clone();
                        moved[j].1[axis] += h;
                        integrate_cell(&cell_of(i, &moved), density, FINE).centroid
                    });
                    fd.set_column(axis, &col);
                }
                let e = (block - fd).norm() / scale;
                assert!(
                    e <= TARGET,
                    "gamma {gamma}: dc_{i}/dp_{j} error {e:e}\n{block}\nvs\n{fd}"
                );
            }
            // A non-neighbour has a zero block: moving it leaves c_i alone.
            for &(k, _) in &base {
                if k != i && !cell.neighbours().contains(&k) {
                    assert_eq!(got.block(i, k), Mat2::zeros());
                }
            }
        }
    }
}

#[test]
fn rates_match_finite_differences_in_time() {
    let known = sites();
    for gamma in [10.0, 40.0] {
        for density in densities(gamma) {
            for i in 0..known.len() {
                let cell = cell_of(i, &known);
                let got = integrate_cell(&cell, &density, Tolerance::default());
                let mt = five_point(1e-3, |h| {
                    integrate_cell(&cell, &density.advanced(h).unwrap(), FINE).mass
                });
                let ct = five_point(1e-3, |h| {
                    integrate_cell(&cell, &density.advanced(h).unwrap(), FINE).centroid
                });
                let r = abs_rate(&cell, &density);
                // A difference quotient of integrals good to FINE.rtol cannot see rates
                // below its own noise, rtol * m / h: allow that on top of 1e-9.
                let noise = 10.0 * FINE.rtol * got.mass / 1e-3;
                let em = (got.mass_rate - mt).abs();
                let ec = (got.centroid_rate - ct).norm();
                let size = cell.max_vertex_distance();
                assert!(
                    em <= TARGET * r + noise,
                    "gamma {gamma} agent {i}: m_t error {em:e} (scale {r:e})"
                );
                assert!(
                    ec <= TARGET * r * size / got.mass + noise * size / got.mass,
                    "gamma {gamma} agent {i}: c_t error {ec:e}"
                );
            }
        }
    }
}

#[test]
fn static_density_has_zero_rates_and_cost_agrees() {
    let known = sites();
    let d = Density::isotropic(1.0, 1e-5, Vec2::new(0.3, 0.2), Vec2::zeros(), 10.0, 0.0).unwrap();
    for i in 0..known.len() {
        let cell = cell_of(i, &known);
        let got = integrate_cell(&cell, &d, Tolerance::default());
        assert_eq!(got.mass_rate, 0.0);
        assert_eq!(got.centroid_rate, Vec2::zeros());
        let c = cell_cost(&cell, &d, Tolerance::default());
        assert!(rel(c, got.cost, 0.0) < TARGET);
    }
}

#[test]
fn coincident_sites_give_finite_results() {
    let p = Vec2::new(0.2, 0.1);
    let known = vec![(0, p), (1, p), (2, Vec2::new(-1.0, 0.5))];
    let d = &densities(10.0)[0];
    for i in 0..3 {
        let got = integrate_cell(&cell_of(i, &known), d, Tolerance::default());
        assert!(got.mass > 0.0 && got.centroid.iter().all(|v| v.is_finite()));
        assert!(got.dcdp_self.iter().all(|v| v.is_finite()));
        for (_, m) in &got.dcdp {
            assert!(m.iter().all(|v| v.is_finite()));
        }
    }
}
