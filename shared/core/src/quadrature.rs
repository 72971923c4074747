//! Adaptive Gauss quadrature over triangles and segments, for vector-valued
//! integrands, with a measured error.
//!
//! Contract: [`integrate_triangles`] and [`integrate_segment`] return the integral of
//! every component together with an error estimate in *relative* units: the sum over
//! regions of `max_k |Q_hi,k - Q_lo,k| / scale_k`, where `Q_hi` and `Q_lo` are two
//! Gauss rules of different order on the same region and `scale_k` comes from the
//! caller (typically the magnitude of the component's total). Refinement splits the
//! worst region first (triangles into four by their midpoints, segments in two) until
//! the estimate is at most `rtol` or the region budget is spent, which is reported.
//! The estimate bounds the error of the *lower* rule, so the returned higher-rule value
//! is usually several orders more accurate; tests measure the true error.

use crate::geom::{Vec2, cross};
use gauss_quad::legendre::GaussLegendre;
use std::sync::OnceLock;

/// Default relative tolerance of the error estimate.
///
/// The cell integrals take their closed forms when the closed form's error bound is
/// within it (about 1e-12 on the integral tests' cells) and fall back to these
/// adaptive rules only beyond. For the rules themselves, over the integral tests'
/// cells and densities (gamma 10 and 40), 1e-9 on the estimate gave a largest true
/// error of 8e-14 against the brute-force reference (1e-8 gave 1.3e-13, 1e-7 gave
/// 1.8e-10); see `integrals::tests`.
pub const DEFAULT_RTOL: f64 = 1e-9;
/// Default region budget for one integral.
pub const DEFAULT_MAX_REGIONS: usize = 4096;

/// Orders of the rule pairs: collapsed (Duffy) tensor Gauss-Legendre on triangles
/// (`n x n` points), plain Gauss-Legendre on segments.
const TRI_HI: usize = 10;
const TRI_LO: usize = 7;
const SEG_HI: usize = 10;
const SEG_LO: usize = 6;

/// Accuracy settings for one integral.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    pub rtol: f64,
    pub max_regions: usize,
}

impl Default for Tolerance {
    fn default() -> Self {
        Tolerance {
            rtol: DEFAULT_RTOL,
            max_regions: DEFAULT_MAX_REGIONS,
        }
    }
}

/// The result of one adaptive integration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate<const K: usize> {
    pub value: [f64; K],
    /// Error estimate in the caller's relative units (see the module doc).
    pub error: f64,
    /// Integrand evaluations spent.
    pub evaluations: usize,
    /// Regions in the final partition.
    pub regions: usize,
    /// Whether `error <= rtol` was reached within the region budget.
    pub converged: bool,
}

/// A unit rule: points in reference coordinates with weights summing to 1.
struct UnitRule {
    points: Vec<(f64, f64)>,
    weights: Vec<f64>,
}

struct Rules {
    tri_hi: UnitRule,
    tri_lo: UnitRule,
    seg_hi: UnitRule,
    seg_lo: UnitRule,
}

pub(crate) fn gauss_legendre_unit(n: usize) -> Vec<(f64, f64)> {
    let rule = GaussLegendre::new(std::num::NonZeroUsize::new(n).expect("order is positive"));
    rule.as_node_weight_pairs()
        .iter()
        .map(|&(x, w)| (0.5 * (x + 1.0), 0.5 * w))
        .collect()
}

/// Triangle rule in barycentric form `v0 + alpha (v1 - v0) + beta (v2 - v0)`: the
/// square `(s, t)` maps by `alpha = s (1 - t)`, `beta = s t`, Jacobian `2 s`.
fn triangle_rule(n: usize) -> UnitRule {
    let gl = gauss_legendre_unit(n);
    let mut points = Vec::with_capacity(n * n);
    let mut weights = Vec::with_capacity(n * n);
    for &(s, ws) in &gl {
        for &(t, wt) in &gl {
            points.push((s * (1.0 - t), s * t));
            weights.push(2.0 * s * ws * wt);
        }
    }
    UnitRule { points, weights }
}

fn segment_rule(n: usize) -> UnitRule {
    let gl = gauss_legendre_unit(n);
    UnitRule {
        points: gl.iter().map(|&(x, _)| (x, 0.0)).collect(),
        weights: gl.iter().map(|&(_, w)| w).collect(),
    }
}

fn rules() -> &'static Rules {
    static RULES: OnceLock<Rules> = OnceLock::new();
    RULES.get_or_init(|| Rules {
        tri_hi: triangle_rule(TRI_HI),
        tri_lo: triangle_rule(TRI_LO),
        seg_hi: segment_rule(SEG_HI),
        seg_lo: segment_rule(SEG_LO),
    })
}

/// A region with both rule values and its error at the scales of the last rebuild.
struct Scored<R, const K: usize> {
    region: R,
    hi: [f64; K],
    diff: [f64; K],
    error: f64,
}

impl<R, const K: usize> PartialEq for Scored<R, K> {
    fn eq(&self, other: &Self) -> bool {
        self.error.total_cmp(&other.error).is_eq()
    }
}
impl<R, const K: usize> Eq for Scored<R, K> {}
impl<R, const K: usize> PartialOrd for Scored<R, K> {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl<R, const K: usize> Ord for Scored<R, K> {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.error.total_cmp(&other.error)
    }
}

fn relative_error<const K: usize>(diff: &[f64; K], scales: &[f64; K]) -> f64 {
    (0..K)
        .map(|k| {
            if diff[k] == 0.0 {
                0.0
            } else {
                diff[k] / scales[k].max(f64::MIN_POSITIVE)
            }
        })
        .fold(0.0, f64::max)
}

/// The shared refinement loop: `apply` evaluates both rules on a region, `split`
/// divides one, `scales` turns the current totals into per-component error scales.
///
/// Regions sit in a max-heap by error. The scales move as the totals converge, so the
/// heap is re-keyed whenever the region count has doubled and before accepting a
/// result; the work is O(R log R) for R regions.
fn adapt<R: Copy, const K: usize>(
    initial: &[R],
    tol: Tolerance,
    mut apply: impl FnMut(&R) -> ([f64; K], [f64; K], usize),
    split: impl Fn(&R) -> Vec<R>,
    scales: impl Fn(&[f64; K]) -> [f64; K],
) -> Estimate<K> {
    let mut evaluations = 0;
    let mut score = |region: R, sc: &[f64; K], evaluations: &mut usize| {
        let (hi, lo, evals) = apply(&region);
        *evaluations += evals;
        let mut diff = [0.0; K];
        for k in 0..K {
            diff[k] = (hi[k] - lo[k]).abs();
        }
        let error = relative_error(&diff, sc);
        Scored {
            region,
            hi,
            diff,
            error,
        }
    };
    let totals = |heap: &std::collections::BinaryHeap<Scored<R, K>>| {
        let mut total = [0.0; K];
        for r in heap.iter() {
            for (t, h) in total.iter_mut().zip(&r.hi) {
                *t += h;
            }
        }
        total
    };
    let unit = [1.0; K];
    let mut heap: std::collections::BinaryHeap<Scored<R, K>> = initial
        .iter()
        .map(|&r| score(r, &unit, &mut evaluations))
        .collect();
    let mut sc = scales(&totals(&heap));
    let mut rekey_at = 0;
    let mut error = f64::INFINITY;
    loop {
        if heap.len() >= rekey_at || error <= tol.rtol {
            sc = scales(&totals(&heap));
            heap = heap
                .into_iter()
                .map(|mut r| {
                    r.error = relative_error(&r.diff, &sc);
                    r
                })
                .collect();
            error = heap.iter().map(|r| r.error).sum();
            rekey_at = 2 * heap.len().max(1);
            let converged = error <= tol.rtol;
            if converged || heap.len() + 3 > tol.max_regions {
                return Estimate {
                    value: totals(&heap),
                    error,
                    evaluations,
                    regions: heap.len(),
                    converged,
                };
            }
        }
        if heap.len() + 3 > tol.max_regions {
            rekey_at = 0;
            continue;
        }
        let Some(parent) = heap.pop() else {
            rekey_at = 0;
            continue;
        };
        error -= parent.error;
        for child in split(&parent.region) {
            let c = score(child, &sc, &mut evaluations);
            error += c.error;
            heap.push(c);
        }
    }
}

/// Integrates `f` over the union of the given triangles (any orientation; each
/// contributes its absolute area). `scales` maps the current totals to the size each
/// component's error is measured against.
pub fn integrate_triangles<const K: usize>(
    triangles: &[[Vec2; 3]],
    tol: Tolerance,
    mut f: impl FnMut(Vec2) -> [f64; K],
    scales: impl Fn(&[f64; K]) -> [f64; K],
) -> Estimate<K> {
    let rules = rules();
    let mut eval_rule = |t: &[Vec2; 3], rule: &UnitRule| {
        let area = 0.5 * cross(t[1] - t[0], t[2] - t[0]).abs();
        let (e1, e2) = (t[1] - t[0], t[2] - t[0]);
        let mut acc = [0.0; K];
        for (&(al, be), &w) in rule.points.iter().zip(&rule.weights) {
            let v = f(t[0] + al * e1 + be * e2);
            for k in 0..K {
                acc[k] += w * v[k];
            }
        }
        for a in &mut acc {
            *a *= area;
        }
        acc
    };
    adapt(
        triangles,
        tol,
        |t| {
            let hi = eval_rule(t, &rules.tri_hi);
            let lo = eval_rule(t, &rules.tri_lo);
            (
                hi,
                lo,
                rules.tri_hi.weights.len() + rules.tri_lo.weights.len(),
            )
        },
        |t| {
            let m01 = 0.5 * (t[0] + t[1]);
            let m12 = 0.5 * (t[1] + t[2]);
            let m20 = 0.5 * (t[2] + t[0]);
            vec![
                [t[0], m01, m20],
                [m01, t[1], m12],
                [m20, m12, t[2]],
                [m01, m12, m20],
            ]
        },
        scales,
    )
}

/// Integrates `f(s)` over the interval from `a` to `b` (negative when `b < a`).
pub fn integrate_interval<const K: usize>(
    a: f64,
    b: f64,
    tol: Tolerance,
    mut f: impl FnMut(f64) -> [f64; K],
    scales: impl Fn(&[f64; K]) -> [f64; K],
) -> Estimate<K> {
    let rules = rules();
    let mut eval_rule = |&(lo, hi): &(f64, f64), rule: &UnitRule| {
        let len = hi - lo;
        let mut acc = [0.0; K];
        for (&(x, _), &w) in rule.points.iter().zip(&rule.weights) {
            let v = f(lo + x * len);
            for (a, v) in acc.iter_mut().zip(v) {
                *a += w * v;
            }
        }
        acc.map(|a| a * len)
    };
    adapt(
        &[(a, b)],
        tol,
        |s| {
            let hi = eval_rule(s, &rules.seg_hi);
            let lo = eval_rule(s, &rules.seg_lo);
            (
                hi,
                lo,
                rules.seg_hi.weights.len() + rules.seg_lo.weights.len(),
            )
        },
        |&(lo, hi)| {
            let m = 0.5 * (lo + hi);
            vec![(lo, m), (m, hi)]
        },
        scales,
    )
}

/// Integrates `f(q)` with respect to arc length along the segment from `a` to `b`.
pub fn integrate_segment<const K: usize>(
    a: Vec2,
    b: Vec2,
    tol: Tolerance,
    mut f: impl FnMut(Vec2) -> [f64; K],
    scales: impl Fn(&[f64; K]) -> [f64; K],
) -> Estimate<K> {
    let len = (b - a).norm();
    integrate_interval(
        0.0,
        len,
        tol,
        |s| f(a + (b - a) * (s / len.max(f64::MIN_POSITIVE))),
        scales,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_scales<const K: usize>(t: &[f64; K]) -> [f64; K] {
        t.map(|v| v.abs().max(1e-300))
    }

    #[test]
    fn rules_are_exact_on_low_degree_polynomials() {
        let r = rules();
        for rule in [&r.tri_hi, &r.tri_lo] {
            let w: f64 = rule.weights.iter().sum();
            assert!((w - 1.0).abs() < 1e-14);
        }
        // Reference triangle (0,0),(1,0),(0,1): integral of x^2 y^3 = 2! 3! / 7! = 1/420.
        let tri = [[Vec2::zeros(), Vec2::new(1.0, 0.0), Vec2::new(0.0, 1.0)]];
        let e = integrate_triangles(
            &tri,
            Tolerance::default(),
            |q| [q.x.powi(2) * q.y.powi(3)],
            unit_scales,
        );
        assert!((e.value[0] - 1.0 / 420.0).abs() < 1e-16);
        assert_eq!(e.regions, 1);
    }

    #[test]
    fn narrow_gaussian_on_a_segment_refines_and_meets_the_tolerance() {
        // int_{-1}^{1} exp(-400 x^2) dx = sqrt(pi/400) erf(20) = sqrt(pi)/20 (to 1e-170).
        let e = integrate_segment(
            Vec2::new(-1.0, 0.0),
            Vec2::new(1.0, 0.0),
            Tolerance {
                rtol: 1e-12,
                max_regions: 1000,
            },
            |q| [(-400.0 * q.x * q.x).exp()],
            unit_scales,
        );
        let exact = std::f64::consts::PI.sqrt() / 20.0;
        assert!(e.converged);
        assert!(e.regions > 1);
        assert!(
            ((e.value[0] - exact) / exact).abs() < 1e-13,
            "{}",
            e.value[0] - exact
        );
    }

    #[test]
    fn narrow_gaussian_on_a_square_meets_the_tolerance() {
        // Square [-1,1]^2 as two triangles; exact: (sqrt(pi)/20)^2.
        let (a, b, c, d) = (
            Vec2::new(-1.0, -1.0),
            Vec2::new(1.0, -1.0),
            Vec2::new(1.0, 1.0),
            Vec2::new(-1.0, 1.0),
        );
        let e = integrate_triangles(
            &[[a, b, c], [a, c, d]],
            Tolerance {
                rtol: 1e-11,
                max_regions: 4096,
            },
            |q| [(-400.0 * q.norm_squared()).exp()],
            unit_scales,
        );
        let exact = std::f64::consts::PI / 400.0;
        assert!(e.converged, "{e:?}");
        assert!(
            ((e.value[0] - exact) / exact).abs() < 1e-12,
            "{}",
            e.value[0] - exact
        );
    }

    #[test]
    fn a_spent_budget_is_reported() {
        let e = integrate_segment(
            Vec2::new(-1.0, 0.0),
            Vec2::new(1.0, 0.0),
            Tolerance {
                rtol: 1e-15,
                max_regions: 4,
            },
            |q| [(-1e4 * q.x * q.x).exp()],
            unit_scales,
        );
        assert!(!e.converged);
        assert!(e.error > 1e-15);
    }
}
