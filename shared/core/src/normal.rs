//! Special functions of the standard normal distribution for the closed-form cell
//! integrals, each to a small *relative* error, also deep in the tails where the
//! value is many orders of magnitude below `1`.
//!
//! Contract: for `h >= 0`, `a >= 0` and `k >= 0`,
//! - [`upper_tail`]`(h) = Q(h) = int_h^inf phi`, `phi(x) = exp(-x^2/2) / sqrt(2 pi)`;
//! - [`tail_moments`]`(k)[j] = V_j(k) = int_0^inf u^j exp(-k u - u^2/2) du`, `j <= 2`
//!   (`V_0` is Mills' ratio `Q(k) / phi(k)`);
//! - [`owens_t`]`(h, a) = T(h, a) = (1/2 pi) int_0^a exp(-h^2 (1+x^2)/2) / (1+x^2) dx`
//!   (Owen 1956), odd in `a`, even in `h`;
//! - [`owens_t_complement`]`(h, a) = T(h, inf) - T(h, a) = Q(h)/2 - T(h, a)`.
//!
//! The results are pure functions of the arguments (no state, no threads), finite
//! and non-negative for any such argument, infinities included; values below the
//! smallest double come out as zero. The tests check every function against
//! adaptive quadrature of its definition and against values computed with 60-digit
//! arithmetic: the largest relative error seen is 9e-14 (`T_c`), 2e-14 (`T`), 3e-14
//! (`V_j`), 2e-15 (`Q`).
//!
//! Method. `Q` is `erfc`, with the rounding of `h / sqrt 2` put back (erfc would
//! amplify it by `h^2`). For `V_j` with `k <= 5`, `V_0 = sqrt(pi/2) e^{k^2/2}
//! erfc(k/sqrt 2)`, `V_1 = 1 - k V_0`, `V_2 = V_0 - k V_1` (integration by parts; the
//! cancellation costs at most a factor 30 here); beyond, Laplace's continued fraction
//! `V_0 = 1/(k + 1/(k + 2/(k + 3/(k + ...))))`, cut at `120/k + 5` levels: with `D_j
//! = k + (j+1)/D_{j+1} = y_j / y_{j+1}`, `y_j = k y_{j+1} + (j+1) y_{j+2}` (positive,
//! no division) and `V_j = j! / (D_0 ... D_j) = j! y_{j+1} / y_0`, so `V_1 ~ 1/k^2`
//! and `V_2 ~ 2/k^3` keep their relative accuracy.
//!
//! Owen's T follows the plan of Patefield & Tandy (2000, "Fast and accurate
//! calculation of Owen's T function", J. Stat. Softw. 5(5)): Gauss-Legendre on the
//! definition where the integrand is gentle, Owen's reflection identities elsewhere.
//! What is added is that the complement `T_c`, the small part when `a h` is large, is
//! computed directly and not by subtraction, which keeps the relative accuracy far
//! in the tail:
//! - `T(h, a)`, `a <= 1`, `a h <= 3`: 20-point Gauss-Legendre on the definition (the
//!   integrand's poles at `x = +-i` and its Gaussian factor give convergence to
//!   1e-20 at that order), `e^{-h^2/2}` factored out.
//! - `T(h, a)`, `a > 1`, `h <= 3`: `T(h, a) = Q(h)/2 + Q(a h) (1/2 - Q(h)) - T(a h,
//!   1/a)` (Owen 1956), the last term by the rule above; every term is at most `Q(h)`
//!   and `T(h, a) >= Q(h)/4`, so nothing cancels.
//! - otherwise `T(h, a) = Q(h)/2 - T_c(h, a)` with `T_c <= T/2` (for `a >= 1`,
//!   `T(h, a) >= T(h, 1) = Q(h)(1 - Q(h))/2`) or `T_c <= 2 Q(3) Q(h)/2` (for `a h >
//!   3`): no cancellation.
//! - `T_c(h, a)` for `a >= 0.7` is the Gaussian mass of the wedge `{x > h, y > a x}`
//!   over `2 pi`. Its apex `c = (h, a h)` is at `R = h sqrt(1 + a^2)`; in polar
//!   coordinates about the apex, `q = c + r (cos w, sin w)` with `w` measured from
//!   the radial direction `c / R` over the wedge's angle `psi = atan(1/a)`, `|q|^2 =
//!   R^2 + 2 r R cos w + r^2`, so `T_c(h, a) = exp(-R^2/2) / (2 pi) int_0^psi V_1(R
//!   cos w) dw`. The integrand is entire in `w` and bounded by 1 where `Re cos w > 0`,
//!   so Gauss-Legendre converges geometrically, with ratio `rho^-2` per point for the
//!   Bernstein ellipse that stays in `|Re w| < pi/2`; the order is chosen from `psi`
//!   for `rho^-2n <= 1e-17` (`rho = 5.8`, 12 points, at `psi = pi/4`; `rho = 4.3`,
//!   14 points, at `a = 0.7`; fewer for narrower wedges).
//! - `T_c(h, a)` for `a < 0.7` by the reflection `T_c(h, a) = Q(h) Q(a h) - T_c(a h,
//!   1/a)`: the two terms split the quadrant `{x > h, y > a h}` along the ray `y = a
//!   x`, and the subtracted part is the smaller (at most 0.64 of the whole for `a <=
//!   0.7`).

use crate::quadrature::gauss_legendre_unit;
use std::f64::consts::{FRAC_1_SQRT_2, PI};
use std::sync::OnceLock;

/// `sqrt(pi / 2)`.
pub const ROOT_HALF_PI: f64 = 1.253_314_137_315_500_3;

/// `exp(-x^2/2)` is below the smallest subnormal double beyond this.
pub const UNDERFLOW: f64 = 38.6;

/// Where [`tail_moments`] switches from erfc to the continued fraction.
const CONTINUED_FRACTION_FROM: f64 = 5.0;
/// Depth of the continued fraction at `k`: `120/k + 5` levels reach 2e-17 in `V_0`
/// and `V_1` for every `k >= 5` (29 at `k = 5`, 9 at `k = 38`).
fn continued_fraction_depth(k: f64) -> usize {
    (120.0 / k + 5.0).ceil().min(40.0) as usize
}
/// `T(h, a)` by quadrature of its definition for `a <= 1` and `a h` up to this.
const QUADRATURE_REACH: f64 = 3.0;
/// `T_c(h, a)` by the wedge integral from this `a` on; below by reflection.
const WEDGE_FROM: f64 = 0.7;

/// The largest Gauss-Legendre order used.
const MAX_ORDER: usize = 20;

/// The `order`-point Gauss-Legendre rule on `[0, 1]` (`order <= 20`), weights
/// summing to 1.
fn rule(order: usize) -> &'static [(f64, f64)] {
    static RULES: [OnceLock<Vec<(f64, f64)>>; MAX_ORDER + 1] =
        [const { OnceLock::new() }; MAX_ORDER + 1];
    let order = order.clamp(1, MAX_ORDER);
    RULES[order].get_or_init(|| gauss_legendre_unit(order))
}

/// Gauss-Legendre order for the wedge integral over `[0, psi]`: the Bernstein
/// ellipse of the interval that stays in `|Re w| < pi/2` has `rho = alpha +
/// sqrt(alpha^2 - 1)`, `alpha = (pi - psi) / psi`, and `n` points reach `rho^-2n <=
/// 1e-17` (12 points at `psi = pi/4`, 14 at `atan(1/0.7)`, 6 at `atan(1/5)`).
fn wedge_order(psi: f64) -> usize {
    let alpha = (PI - psi) / psi;
    let rho = alpha + (alpha * alpha - 1.0).max(0.0).sqrt();
    let n = 0.5 * 17.0 * std::f64::consts::LN_10 / rho.ln();
    if n.is_finite() {
        (n.ceil() as usize).clamp(4, 16)
    } else {
        4
    }
}

/// `1/sqrt 2 - FRAC_1_SQRT_2`: the rounding of the constant, which `erfc(x)` for
/// large `x` would otherwise amplify by `2 x^2`.
const FRAC_1_SQRT_2_LO: f64 = -4.833_646_656_726_457e-17;

/// `Q(h) = erfc(h / sqrt 2) / 2`, the standard normal's upper tail. The argument's
/// rounding `d` is put back to first order, `erfc(x + d) = erfc(x) - d 2 e^{-x^2} /
/// sqrt(pi)`, so the result keeps its relative accuracy up to `h = 38`.
pub fn upper_tail(h: f64) -> f64 {
    let x = h * FRAC_1_SQRT_2;
    if !x.is_finite() {
        return 0.5 * libm::erfc(x);
    }
    let d = h.mul_add(FRAC_1_SQRT_2, -x) + h * FRAC_1_SQRT_2_LO;
    0.5 * libm::erfc(x) - d * (-x * x).exp() / PI.sqrt()
}

/// `exp(x^2)` without the rounding of `x^2` (which would cost `x^2` ulps).
fn exp_square(x: f64) -> f64 {
    let hi = x * x;
    if hi == f64::INFINITY {
        return hi;
    }
    let lo = x.mul_add(x, -hi);
    hi.exp() * (1.0 + lo)
}

/// `exp(-x^2/2)` without the rounding of `x^2`.
pub fn exp_neg_half_square(x: f64) -> f64 {
    let hi = x * x;
    if hi == f64::INFINITY {
        return 0.0;
    }
    let lo = x.mul_add(x, -hi);
    (-0.5 * hi).exp() * (1.0 - 0.5 * lo)
}

/// `[V_0, V_1, V_2](k)` with `V_j(k) = int_0^inf u^j exp(-k u - u^2/2) du`, `k >= 0`
/// (a negative `k` is taken as 0).
pub fn tail_moments(k: f64) -> [f64; 3] {
    let k = k.max(0.0);
    if k <= CONTINUED_FRACTION_FROM {
        tail_moments_by_erfc(k)
    } else {
        tail_moments_by_fraction(k)
    }
}

/// `V_0` from erfc, `V_1` and `V_2` by parts.
fn tail_moments_by_erfc(k: f64) -> [f64; 3] {
    let x = k * FRAC_1_SQRT_2;
    let v0 = ROOT_HALF_PI * exp_square(x) * libm::erfc(x);
    let v1 = 1.0 - k * v0;
    [v0, v1, v0 - k * v1]
}

/// Laplace's continued fraction, evaluated from its tail up without divisions: with
/// `D_j = y_j / y_{j+1}`, `D_j = k + (j+1)/D_{j+1}` is the positive recurrence
/// `y_j = k y_{j+1} + (j+1) y_{j+2}`, and `V_j = j! y_{j+1} / y_0`.
fn tail_moments_by_fraction(k: f64) -> [f64; 3] {
    if k > 1e8 {
        // The leading terms, to 1e-16 (and no overflow of the recurrence).
        let r = 1.0 / k;
        return [r, r * r, 2.0 * r * r * r];
    }
    let depth = continued_fraction_depth(k);
    // y_{depth+1} = 1, y_{depth+2} = 0: the fraction cut at D_depth = k.
    let (mut y1, mut y2) = (1.0, 0.0);
    let mut y = [0.0; 4];
    for j in (0..=depth).rev() {
        let y0 = k * y1 + (j + 1) as f64 * y2;
        (y2, y1) = (y1, y0);
        if j < 4 {
            y[j] = y0;
        }
    }
    let r = 1.0 / y[0];
    [y[1] * r, y[2] * r, 2.0 * y[3] * r]
}

/// Owen's `T(h, a)`.
pub fn owens_t(h: f64, a: f64) -> f64 {
    let (h, x) = (h.abs(), a.abs());
    let t = if x == 0.0 {
        0.0
    } else if x == f64::INFINITY {
        0.5 * upper_tail(h)
    } else if x <= 1.0 && h * x <= QUADRATURE_REACH {
        t_by_quadrature(h, x)
    } else if x > 1.0 && h <= QUADRATURE_REACH {
        t_by_reflection(h, x)
    } else {
        0.5 * upper_tail(h) - owens_t_complement(h, x)
    };
    if a < 0.0 { -t } else { t }
}

/// `T(h, a) = Q(h)/2 + Q(a h) (1/2 - Q(h)) - T(a h, 1/a)` for `a > 1` (Owen 1956),
/// the last term by quadrature (its `a h / a = h` is within reach). Every term is
/// at most `Q(h)` and `T(h, a) >= Q(h)/4`: no cancellation.
fn t_by_reflection(h: f64, a: f64) -> f64 {
    let (qh, qah) = (upper_tail(h), upper_tail(a * h));
    0.5 * qh + qah * (0.5 - qh) - t_by_quadrature(a * h, 1.0 / a)
}

/// `T_c(h, a) = T(h, inf) - T(h, a)` for `a >= 0` (a negative `a` is taken as 0;
/// `a` may be infinite).
pub fn owens_t_complement(h: f64, a: f64) -> f64 {
    let (h, a) = (h.abs(), a.max(0.0));
    if a >= WEDGE_FROM {
        wedge(h, a)
    } else if a == 0.0 {
        0.5 * upper_tail(h)
    } else {
        complement_by_reflection(h, a)
    }
}

/// `T_c(h, a) = Q(h) Q(a h) - T_c(a h, 1/a)` for `0 < a`.
fn complement_by_reflection(h: f64, a: f64) -> f64 {
    upper_tail(h) * upper_tail(a * h) - wedge(a * h, 1.0 / a)
}

/// `T(h, a)` for `0 <= a <= 1` by Gauss-Legendre on the definition.
fn t_by_quadrature(h: f64, a: f64) -> f64 {
    let sum: f64 = rule(20)
        .iter()
        .map(|&(x, w)| {
            let ax = a * x;
            w * exp_neg_half_square(h * ax) / (1.0 + ax * ax)
        })
        .sum();
    exp_neg_half_square(h) * a * sum / (2.0 * PI)
}

/// `T_c(h, a)` for `a >= 0.7` as the integral over the wedge's angle about its apex.
fn wedge(h: f64, a: f64) -> f64 {
    let psi = (1.0 / a).atan();
    if h == 0.0 {
        return psi / (2.0 * PI);
    }
    let r = h.hypot(a * h);
    // Beyond (or NaN): below the smallest double.
    if r.partial_cmp(&UNDERFLOW) != Some(std::cmp::Ordering::Less) {
        return 0.0;
    }
    let sum: f64 = rule(wedge_order(psi))
        .iter()
        .map(|&(x, w)| w * tail_moments(r * (psi * x).cos())[1])
        .sum();
    exp_neg_half_square(r) * psi * sum / (2.0 * PI)
}

#[cfg(test)]
mod tests;
