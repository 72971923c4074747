//! Checks of the cell integrals against independent references: an iterated
//! composite Gauss-Legendre rule over vertical strips of the polygon (no triangles, no
//! adaptivity), and five-point finite differences in space and time.

use super::*;
use crate::geom::Arena;
use crate::quadrature::Tolerance;
use crate::reference::{composite, gl};

const TARGET: f64 = 1e-9;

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

/// The brute force's panel width for `density`: 1 cm, or a third of a standard
/// deviation for a narrower bump (steep enough in its far tail for 8 points per
/// panel to need it).
fn panel_for(density: &Density) -> f64 {
    0.01 * (10.0 * density.min_sigma()).min(1.0)
}

/// Brute force: iterated composite rule over the polygon with panels of `h`, x split
/// at every vertex so the span is linear in x on each piece.
fn brute_force<const K: usize>(
    cell: &Cell,
    h: f64,
    mut f: impl FnMut(Vec2) -> [f64; K],
) -> [f64; K] {
    let rule = gl(8);
    let mut xs: Vec<f64> = cell.vertices.iter().map(|v| v.x).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup_by(|a, b| (*a - *b).abs() < 1e-14);
    let mut total = [0.0; K];
    for w in xs.windows(2) {
        let panels = ((w[1] - w[0]) / h).ceil().max(1.0) as usize;
        let part = composite(w[0], w[1], panels, &rule, |x| {
            let Some((ylo, yhi)) = vertical_span(&cell.vertices, x) else {
                return [0.0; K];
            };
            let py = ((yhi - ylo) / h).ceil().max(1.0) as usize;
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
    let v = brute_force(cell, panel_for(density), |q| {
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

/// `|a - b|` over `max(scale, |b|)`; zero when equal (a bump that underflows over
/// the whole cell has exactly zero rates).
fn rel(a: f64, b: f64, scale: f64) -> f64 {
    if a == b {
        0.0
    } else {
        (a - b).abs() / scale.max(b.abs())
    }
}

fn rel_v(a: Vec2, b: Vec2, scale: f64) -> f64 {
    if a == b {
        0.0
    } else {
        (a - b).norm() / scale.max(b.norm())
    }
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

/// The area quantities, in the order [`check_against_reference`] reports them.
const QUANTITIES: [&str; 5] = ["mass", "centroid", "cost", "mass_rate", "centroid_rate"];

/// Checks every area quantity of `cell` against the brute-force reference to
/// `TARGET`; returns the relative errors, in the order of `QUANTITIES`.
fn check_against_reference(cell: &Cell, density: &Density, label: &str) -> [f64; 5] {
    let got = integrate_cell(cell, density, Tolerance::default());
    let want = reference(cell, density);
    let size = cell.max_vertex_distance();
    let rate_scale = abs_rate(cell, density);
    let errs = [
        ("mass", rel(got.mass, want.mass, 0.0)),
        ("centroid", rel_v(got.centroid, want.centroid, size)),
        ("cost", rel(got.cost, want.cost, 0.0)),
        // Rates are measured against int |phi_t| (m_t itself can cancel to near zero).
        ("mass_rate", rel(got.mass_rate, want.mass_rate, rate_scale)),
        (
            "centroid_rate",
            rel_v(
                got.centroid_rate,
                want.centroid_rate,
                rate_scale * size / want.mass,
            ),
        ),
    ];
    for (name, e) in errs {
        assert!(
            e <= TARGET,
            "{label}, mean {:?}: {name} relative error {e:e}",
            density.mean()
        );
    }
    assert!(got.converged, "{label}");
    errs.map(|e| e.1)
}

/// Folds per-quantity errors into the largest seen and prints them.
fn report(name: &str, all: impl Iterator<Item = [f64; 5]>) {
    let worst = all.fold([0.0f64; 5], |w, e| std::array::from_fn(|k| w[k].max(e[k])));
    let line: Vec<String> = QUANTITIES
        .iter()
        .zip(worst)
        .map(|(q, e)| format!("{q} {e:.1e}"))
        .collect();
    eprintln!("{name}: largest relative errors: {}", line.join(", "));
}

#[test]
fn area_integrals_match_brute_force_to_1e9_for_gamma_10_and_40() {
    let known = sites();
    let mut errors = Vec::new();
    for gamma in [10.0, 40.0] {
        for density in densities(gamma) {
            for i in 0..known.len() {
                let label = format!("gamma {gamma}, agent {i}");
                errors.push(check_against_reference(
                    &cell_of(i, &known),
                    &density,
                    &label,
                ));
            }
        }
    }
    report("gamma 10 and 40", errors.into_iter());
}

/// Densities that stress the closed forms: a floor so small that the bump's own
/// relative accuracy shows far in its tail, narrow bumps, a bump centred on a cell
/// vertex and on a cell edge, and a tilted covariance.
fn hard_densities() -> Vec<(String, Density)> {
    let known = sites();
    let cell = cell_of(4, &known);
    let vertex = cell.vertices[0];
    let mid_edge = 0.5 * (cell.vertices[1] + cell.vertices[2]);
    let drift = Vec2::new(0.07, -0.12);
    let iso = |b: f64, mean: Vec2, gamma: f64| {
        Density::isotropic(1.0, b, mean, drift, gamma, -0.8).unwrap()
    };
    vec![
        (
            "far tail, gamma 10".into(),
            iso(1e-200, Vec2::new(4.0, 2.5), 10.0),
        ),
        (
            "corner tail, gamma 40".into(),
            iso(1e-200, Vec2::new(1.9, -1.3), 40.0),
        ),
        (
            "inside tail, gamma 40".into(),
            iso(1e-200, Vec2::new(1.2, 0.0), 40.0),
        ),
        ("gamma 100".into(), iso(1e-5, Vec2::new(0.3, -0.2), 100.0)),
        ("gamma 400 on a vertex".into(), iso(1e-5, vertex, 400.0)),
        ("gamma 150 on an edge".into(), iso(1e-200, mid_edge, 150.0)),
        (
            "tilted".into(),
            Density::new(
                1.0,
                1e-5,
                Vec2::new(0.4, 0.3),
                drift,
                Mat2::new(0.05, 0.03, 0.03, 0.04),
                Mat2::new(0.004, -0.001, -0.001, 0.002),
            )
            .unwrap(),
        ),
    ]
}

#[test]
fn area_integrals_match_brute_force_in_the_tail_and_for_narrow_or_tilted_bumps() {
    let known = sites();
    let mut errors = Vec::new();
    for (name, density) in hard_densities() {
        for i in 0..known.len() {
            let label = format!("{name}, agent {i}");
            errors.push(check_against_reference(
                &cell_of(i, &known),
                &density,
                &label,
            ));
        }
    }
    report("tail, narrow and tilted bumps", errors.into_iter());
}

/// A site boxed in by four close neighbours: a cell with edges of 1e-4 m.
fn tiny_cell_sites(centre: Vec2, gap: f64) -> Vec<(usize, Vec2)> {
    [(0.0, 0.0), (gap, 0.0), (-gap, 0.0), (0.0, gap), (0.0, -gap)]
        .iter()
        .enumerate()
        .map(|(i, &(x, y))| (i, centre + Vec2::new(x, y)))
        .collect()
}

#[test]
fn tiny_cells_match_brute_force() {
    let mut errors = Vec::new();
    for (centre, gap) in [
        (Vec2::new(1.2, 0.0), 1e-4),
        (Vec2::new(0.3, -0.1), 1e-3),
        (Vec2::new(-1.0, 0.6), 1e-4),
    ] {
        let known = tiny_cell_sites(centre, gap);
        for density in densities(40.0) {
            let cell = cell_of(0, &known);
            let label = format!("tiny cell at {centre:?}, gap {gap}");
            errors.push(check_against_reference(&cell, &density, &label));
        }
    }
    report("tiny cells", errors.into_iter());
}

/// `int_edge phi [1, x, y, xx, xy, yy] ds` by composite Gauss-Legendre along the edge.
fn edge_reference(a: Vec2, b: Vec2, p: Vec2, density: &Density) -> [f64; 6] {
    let len = (b - a).norm();
    let panels = ((len / 0.002).ceil() as usize).max(1);
    composite(0.0, len, panels, &gl(10), |s| {
        edge_integrand(density, p, a + (b - a) * (s / len))
    })
}

#[test]
fn edge_integrals_match_brute_force() {
    let mut cases: Vec<(String, Density)> = hard_densities();
    cases.extend(densities(10.0).into_iter().map(|d| ("gamma 10".into(), d)));
    let layouts = [sites(), tiny_cell_sites(Vec2::new(1.2, 0.05), 1e-4)];
    let mut worst: f64 = 0.0;
    for (name, density) in &cases {
        for known in &layouts {
            for (i, _) in known.iter().enumerate() {
                let cell = cell_of(i, known);
                let d = cell.max_vertex_distance();
                for edge in cell.edges() {
                    let got =
                        edge_integrals(edge.a, edge.b, cell.site, density, d, Tolerance::default());
                    let want = edge_reference(edge.a, edge.b, cell.site, density);
                    let m = want[0].abs();
                    let scales = [m, m * d, m * d, m * d * d, m * d * d, m * d * d];
                    for k in 0..6 {
                        let e = (got.value[k] - want[k]).abs() / scales[k];
                        worst = worst.max(e);
                        assert!(
                            e <= 1e-12,
                            "{name}, agent {i}, edge {:?}-{:?}: component {k} error {e:e}",
                            edge.a,
                            edge.b
                        );
                    }
                }
            }
        }
    }
    eprintln!("edges: largest relative error {worst:e}");
}

/// The scale rate errors are judged on: `int |phi_t|` by brute force.
fn abs_rate(cell: &Cell, density: &Density) -> f64 {
    brute_force(cell, panel_for(density), |q| [density.rate(q).abs()])[0]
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
