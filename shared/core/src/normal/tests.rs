//! Checks of the special functions against values computed with 60-digit arithmetic
//! (mpmath: composite Gauss-Legendre and tanh-sinh quadrature of the definitions,
//! with the exponential's peak factored out, agreeing to 1e-57; checked against
//! `T(h, 1) = Q(h)(1 - Q(h))/2`), and against adaptive Gauss-Legendre of the
//! definitions, relative to each value's own size.

use super::*;
use crate::quadrature::{Tolerance, integrate_interval};

/// (h, a, T(h, a)) to 20 digits.
#[allow(clippy::excessive_precision)] // the reference digits as computed
const T_VALUES: [(f64, f64, f64); 22] = [
    (0.0, 0.5, 0.073791808825216637088),
    (0.3, 0.2, 0.030016252331782207952),
    (0.5, 1.0, 0.10667106296144851629),
    (1.0, 0.5, 0.043064691120785365632),
    (1.0, 2.0, 0.078468186993084096345),
    (2.0, 0.9, 0.010928598829162457005),
    (2.5, 1.5, 0.0031046570510844967158),
    (3.0, 0.01, 0.000017677276242820114294),
    (4.0, 0.3, 0.000012575980812477511766),
    (5.0, 5.0, 1.4332578593959695584e-7),
    (8.0, 0.05, 9.8074151591932688145e-17),
    (8.0, 0.9, 3.1104802871348588525e-16),
    (8.0, 20.0, 3.1104802871358920618e-16),
    (12.0, 0.01, 8.5420415567996901865e-35),
    (12.0, 3.0, 8.8824105603883949885e-34),
    (20.0, 0.1, 1.314899142302014101e-89),
    (20.0, 1.0, 1.3768120593031168475e-89),
    (30.0, 0.001, 5.8781138058090335622e-200),
    (0.01, 100.0, 0.24767297891854383832),
    (0.1, 10000.0, 0.23008608136148550817),
    (1.5, 1000000.0, 0.033403600634429033002),
    (6.0, 1.0, 4.9329382203217147968e-10),
];

/// (h, a, T(h, inf) - T(h, a)) to 20 digits.
#[allow(clippy::excessive_precision)] // the reference digits as computed
const TC_VALUES: [(f64, f64, f64); 16] = [
    (0.0, 3.0, 0.051208191174783362912),
    (0.2, 0.1, 0.19482252399797664569),
    (0.5, 1.0, 0.047597706401544931887),
    (1.0, 0.4, 0.043515547379536345655),
    (1.0, 7.0, 5.9675541031255704209e-15),
    (2.0, 0.6, 0.0018452853055251973359),
    (3.0, 2.0, 2.7983111439181832146e-13),
    (4.0, 0.01, 0.000015301875689862896028),
    (5.0, 0.3, 1.7234529191348048108e-8),
    (8.0, 0.8, 2.9378538823814727346e-26),
    (10.0, 0.05, 2.3378852293022154188e-24),
    (15.0, 1.0, 6.737996418248351731e-102),
    (25.0, 0.2, 8.4135633941171696416e-145),
    (0.05, 50.0, 0.000015965411870879494502),
    (0.001, 1000.0, 0.000033238026111871672078),
    (30.0, 0.5, 1.4400435843142110125e-248),
];

/// (k, [V_0, V_1, V_2](k)) to 20 digits.
#[allow(clippy::excessive_precision)] // the reference digits as computed
const V_VALUES: [(f64, [f64; 3]); 13] = [
    (0.0, [1.2533141373155002512, 1.0, 1.2533141373155002512]),
    (
        0.5,
        [
            0.87636445645369234673,
            0.56181777177315382664,
            0.59545557056711543341,
        ],
    ),
    (
        1.0,
        [
            0.65567954241879847154,
            0.34432045758120152846,
            0.31135908483759694309,
        ],
    ),
    (
        2.0,
        [
            0.42136922928805447322,
            0.15726154142389105355,
            0.10684614644027236612,
        ],
    ),
    (
        3.0,
        [
            0.30459029871010329573,
            0.086229103869690112799,
            0.045902987101032957336,
        ],
    ),
    (
        4.5,
        [
            0.21257058044203179023,
            0.043432388010856943985,
            0.017124834393175542295,
        ],
    ),
    (
        4.99,
        [
            0.19316835116186708433,
            0.036089927702283208024,
            0.013079611927473868593,
        ],
    ),
    (
        5.01,
        [
            0.19244915934494550084,
            0.035829711681823081828,
            0.012942303819011868517,
        ],
    ),
    (
        6.0,
        [
            0.16237766089686746182,
            0.025734034618795229106,
            0.0079734531840960871802,
        ],
    ),
    (
        8.0,
        [
            0.12313196325793229628,
            0.014944293936541629743,
            0.0035776117655992583417,
        ],
    ),
    (
        12.0,
        [
            0.082766286501369177252,
            0.0068045619835698729728,
            0.0011115426985307015784,
        ],
    ),
    (
        20.0,
        [
            0.049875925981836783658,
            0.0024814803632643268352,
            0.00024631871655024695447,
        ],
    ),
    (
        35.0,
        [
            0.028548161843509268901,
            0.00081433547717558848088,
            0.00004642014236367206961,
        ],
    ),
];

fn rel(got: f64, want: f64) -> f64 {
    if got == want {
        0.0
    } else {
        ((got - want) / want).abs()
    }
}

/// (h, Q(h)) to 20 digits.
#[allow(clippy::excessive_precision)] // the reference digits as computed
const Q_VALUES: [(f64, f64); 5] = [
    (0.5, 0.30853753872598689636),
    (3.0, 0.0013498980316300945267),
    (8.0, 6.2209605742717841235e-16),
    (20.0, 2.7536241186062336951e-89),
    (37.0, 5.7255712225245768227e-300),
];

#[test]
fn upper_tail_matches_50_digit_values() {
    for (h, want) in Q_VALUES {
        let e = rel(upper_tail(h), want);
        assert!(e < 2e-15, "Q({h}) = {} vs {want}: {e:e}", upper_tail(h));
    }
}

#[test]
fn tail_moments_match_50_digit_values() {
    let mut worst: f64 = 0.0;
    for (k, want) in V_VALUES {
        let got = tail_moments(k);
        for j in 0..3 {
            let e = rel(got[j], want[j]);
            worst = worst.max(e);
            assert!(e < 1e-13, "V_{j}({k}) = {} vs {}: {e:e}", got[j], want[j]);
        }
    }
    eprintln!("tail moments: largest relative error {worst:e}");
}

#[test]
fn owens_t_matches_50_digit_values() {
    let mut worst: f64 = 0.0;
    for (h, a, want) in T_VALUES {
        let e = rel(owens_t(h, a), want);
        worst = worst.max(e);
        assert!(
            e < 1e-13,
            "T({h}, {a}) = {} vs {want}: {e:e}",
            owens_t(h, a)
        );
        assert_eq!(owens_t(-h, a), owens_t(h, a));
        assert_eq!(owens_t(h, -a), -owens_t(h, a));
    }
    for (h, a, want) in TC_VALUES {
        let e = rel(owens_t_complement(h, a), want);
        worst = worst.max(e);
        assert!(
            e < 1e-13,
            "T_c({h}, {a}) = {} vs {want}: {e:e}",
            owens_t_complement(h, a)
        );
    }
    eprintln!("Owen's T: largest relative error {worst:e}");
}

#[test]
fn owens_t_known_values() {
    // T(h, 1) = Q(h) (1 - Q(h)) / 2, T(0, a) = atan(a) / (2 pi), T(h, 0) = 0,
    // T(h, inf) = Q(h) / 2.
    for h in [
        0.0, 0.1, 0.7, 1.0, 2.2, 3.0, 4.5, 7.0, 11.0, 19.0, 27.0, 37.0,
    ] {
        let q = upper_tail(h);
        assert!(rel(owens_t(h, 1.0), 0.5 * q * (1.0 - q)) < 1e-13, "h {h}");
        assert!(
            rel(owens_t_complement(h, 1.0), 0.5 * q * q) < 1e-13,
            "h {h}"
        );
        assert_eq!(owens_t(h, 0.0), 0.0);
        assert_eq!(owens_t_complement(h, f64::INFINITY), 0.0);
        assert!(rel(owens_t(h, f64::INFINITY), 0.5 * q) < 1e-15, "h {h}");
    }
    for a in [
        1e-300_f64, 1e-8, 0.01, 0.3, 0.5, 0.99, 1.0, 1.01, 2.0, 10.0, 1e5, 1e300,
    ] {
        let want = a.atan() / (2.0 * PI);
        assert!(rel(owens_t(0.0, a), want) < 1e-15, "a {a}");
        let want_c = (1.0 / a).atan() / (2.0 * PI);
        assert!(rel(owens_t_complement(0.0, a), want_c) < 1e-14, "a {a}");
    }
}

const REFERENCE: Tolerance = Tolerance {
    rtol: 1e-15,
    max_regions: 100_000,
};

fn by_quadrature(lo: f64, hi: f64, f: impl Fn(f64) -> f64) -> f64 {
    integrate_interval(lo, hi, REFERENCE, |x| [f(x)], |t| [t[0].abs()]).value[0]
}

/// `T(h, a)` by adaptive quadrature: `[0, min(a, 1)]` in `x`, the rest in `t = 1/x`.
fn t_reference(h: f64, a: f64) -> f64 {
    let f = |x: f64| (-0.5 * h * h * (1.0 + x * x)).exp() / (1.0 + x * x);
    let g = |t: f64| {
        if t == 0.0 {
            0.0
        } else {
            (-0.5 * h * h * (1.0 + t * t) / (t * t)).exp() / (1.0 + t * t)
        }
    };
    let inner = by_quadrature(0.0, a.min(1.0), f);
    let outer = if a > 1.0 {
        by_quadrature(1.0 / a, 1.0, g)
    } else {
        0.0
    };
    (inner + outer) / (2.0 * PI)
}

/// `T_c(h, a)` by adaptive quadrature in `t = 1/x` over `[0, 1/a]`.
fn tc_reference(h: f64, a: f64) -> f64 {
    let g = |t: f64| {
        if t == 0.0 {
            0.0
        } else {
            (-0.5 * h * h * (1.0 + t * t) / (t * t)).exp() / (1.0 + t * t)
        }
    };
    let b = 1.0 / a;
    // Split where the integrand turns on, so the reference resolves its ramp.
    let knee = (h / 6.0).min(0.5 * b);
    (by_quadrature(0.0, knee, g) + by_quadrature(knee, b, g)) / (2.0 * PI)
}

#[test]
fn owens_t_matches_adaptive_quadrature_over_a_grid() {
    let hs = [
        0.0, 0.05, 0.4, 1.0, 1.9, 2.9, 3.1, 4.0, 6.0, 9.0, 14.0, 22.0, 33.0,
    ];
    let as_ = [
        1e-6, 0.02, 0.2, 0.49, 0.5, 0.51, 0.8, 0.999, 1.0, 1.001, 1.7, 3.0, 9.0, 40.0, 1e3,
    ];
    let (mut worst_t, mut worst_c): (f64, f64) = (0.0, 0.0);
    for &h in &hs {
        for &a in &as_ {
            let (t, want_t) = (owens_t(h, a), t_reference(h, a));
            let (c, want_c) = (owens_t_complement(h, a), tc_reference(h, a));
            // Values below 1e-290 are not resolved by the reference's own scale.
            if want_t > 1e-290 {
                worst_t = worst_t.max(rel(t, want_t));
                assert!(rel(t, want_t) < 1e-13, "T({h}, {a}) = {t} vs {want_t}");
            }
            if want_c > 1e-290 {
                worst_c = worst_c.max(rel(c, want_c));
                assert!(rel(c, want_c) < 1e-13, "T_c({h}, {a}) = {c} vs {want_c}");
            }
        }
    }
    eprintln!("grid: T {worst_t:e}, T_c {worst_c:e}");
}

#[test]
fn both_sides_of_every_switch_agree() {
    // Each switch point lies in the domain of both methods: they must agree there.
    let k = CONTINUED_FRACTION_FROM;
    let (a, b) = (tail_moments_by_erfc(k), tail_moments_by_fraction(k));
    for j in 0..3 {
        assert!(rel(a[j], b[j]) < 1e-13, "V_{j}({k}): {} vs {}", a[j], b[j]);
    }
    for h in [0.0, 0.5, 2.0, 3.0, 6.0, 15.0, 30.0] {
        let a = WEDGE_FROM;
        let (w, r) = (wedge(h, a), complement_by_reflection(h, a));
        assert!(rel(w, r) < 1e-13, "T_c({h}, {a}): {w} vs {r}");
        for a in [1.0 + 1e-12, 2.0, 50.0]
            .into_iter()
            .filter(|_| h <= QUADRATURE_REACH)
        {
            let (r, c) = (
                t_by_reflection(h, a),
                0.5 * upper_tail(h) - owens_t_complement(h, a),
            );
            assert!(rel(r, c) < 1e-13, "T({h}, {a}): {r} vs {c}");
        }
        let reach = (QUADRATURE_REACH / h).min(1.0);
        for a in [1.0, reach].into_iter().filter(|&a| a <= reach) {
            let (q, c) = (
                t_by_quadrature(h, a),
                0.5 * upper_tail(h) - owens_t_complement(h, a),
            );
            assert!(rel(q, c) < 1e-13, "T({h}, {a}): {q} vs {c}");
        }
    }
}

#[test]
fn nothing_is_nan_at_the_extremes() {
    for h in [0.0, 1e-300, 1e-10, 1.0, 38.0, 39.0, 1e10, f64::INFINITY] {
        for a in [0.0, 1e-300, 1e-10, 0.5, 1.0, 1e10, 1e300, f64::INFINITY] {
            let (t, c) = (owens_t(h, a), owens_t_complement(h, a));
            assert!(
                t.is_finite() && t >= 0.0 && c.is_finite() && c >= 0.0,
                "{h} {a}: {t} {c}"
            );
        }
        for v in tail_moments(h) {
            assert!(v.is_finite() && v >= 0.0, "V({h}) = {v}");
        }
    }
}
