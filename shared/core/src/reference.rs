//! Test-only reference rules shared by the crate's accuracy tests: plain composite
//! Gauss-Legendre, no adaptivity, so they are independent of what they check.

use gauss_quad::legendre::GaussLegendre;

/// The `n`-point Gauss-Legendre rule on `[-1, 1]` as `(node, weight)` pairs.
pub fn gl(n: usize) -> Vec<(f64, f64)> {
    GaussLegendre::new(n.try_into().unwrap())
        .as_node_weight_pairs()
        .to_vec()
}

/// Composite `rule` of `f` over `[a, b]` in `panels` equal panels, the panels summed
/// with Neumaier's compensation.
pub fn composite<const K: usize>(
    a: f64,
    b: f64,
    panels: usize,
    rule: &[(f64, f64)],
    mut f: impl FnMut(f64) -> [f64; K],
) -> [f64; K] {
    let h = (b - a) / panels as f64;
    let (mut acc, mut carry) = ([0.0; K], [0.0; K]);
    for p in 0..panels {
        let (lo, hi) = (a + h * p as f64, a + h * (p + 1) as f64);
        let mut panel = [0.0; K];
        for &(x, w) in rule {
            let v = f(0.5 * (hi - lo) * x + 0.5 * (hi + lo));
            for k in 0..K {
                panel[k] += 0.5 * (hi - lo) * w * v[k];
            }
        }
        for k in 0..K {
            let t = acc[k] + panel[k];
            carry[k] += if acc[k].abs() >= panel[k].abs() {
                (acc[k] - t) + panel[k]
            } else {
                (panel[k] - t) + acc[k]
            };
            acc[k] = t;
        }
    }
    std::array::from_fn(|k| acc[k] + carry[k])
}
