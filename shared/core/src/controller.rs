//! The coverage controllers (SPEC 2) as per-agent laws, and the normalisation that
//! turns a law's velocity into an actuator command.
//!
//! Contract: every law returns a single-integrator velocity `u_i` from one agent's
//! cell integrals and, for TVD-D1/TVD-Dk, its neighbours' values from the previous
//! message round. The centralised TVD law is kept apart in [`crate::central`]: it needs
//! every agent's blocks and is a reference, not something an agent can run.

use crate::geom::Vec2;
use crate::integrals::CellIntegrals;
use std::fmt;
use std::str::FromStr;

/// Largest number of neighbour rounds accepted for TVD-Dk.
pub const MAX_ROUNDS: u32 = 64;

/// Which control law an agent runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Controller {
    /// `u_i = -k (p_i - c_i)`.
    Lloyd,
    /// `u_i = c_i,t - (k + m_i,t / m_i)(p_i - c_i)`.
    TvdCortes,
    /// `k` neighbour rounds of `u <- w + (dc/dp) u` from `u = w`; `TvdD(1)` is TVD-D1.
    TvdD(u32),
    /// `u = (I - dc/dp)^-1 w`, solved centrally (reference only).
    TvdCentral,
}

/// Why a controller name is not understood.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown controller `{0}`: expected lloyd, tvd-cortes, tvd-d1, tvd-d<k> (1 <= k <= {MAX_ROUNDS}) or tvd-central"
)]
pub struct UnknownController(pub String);

impl FromStr for Controller {
    type Err = UnknownController;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let name = s.trim().to_ascii_lowercase();
        match name.as_str() {
            "lloyd" => return Ok(Controller::Lloyd),
            "tvd-cortes" => return Ok(Controller::TvdCortes),
            "tvd-central" => return Ok(Controller::TvdCentral),
            _ => {}
        }
        name.strip_prefix("tvd-d")
            .and_then(|k| k.parse::<u32>().ok())
            .filter(|k| (1..=MAX_ROUNDS).contains(k))
            .map(Controller::TvdD)
            .ok_or_else(|| UnknownController(s.to_string()))
    }
}

impl fmt::Display for Controller {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Controller::Lloyd => write!(f, "lloyd"),
            Controller::TvdCortes => write!(f, "tvd-cortes"),
            Controller::TvdD(k) => write!(f, "tvd-d{k}"),
            Controller::TvdCentral => write!(f, "tvd-central"),
        }
    }
}

impl Controller {
    /// The paper's three controllers, in the order its figures show them.
    pub const PAPER: [Controller; 3] = [
        Controller::Lloyd,
        Controller::TvdCortes,
        Controller::TvdD(1),
    ];

    /// Neighbour message rounds after the state round.
    pub fn rounds(&self) -> u32 {
        match self {
            Controller::TvdD(k) => *k,
            _ => 0,
        }
    }
}

/// `u_i = -k (p_i - c_i)`.
pub fn lloyd(p: Vec2, ints: &CellIntegrals, k: f64) -> Vec2 {
    -k * (p - ints.centroid)
}

/// `u_i = c_i,t - (k + m_i,t / m_i)(p_i - c_i)`; a zero-mass cell gives zero.
pub fn tvd_cortes(p: Vec2, ints: &CellIntegrals, k: f64) -> Vec2 {
    if ints.mass <= 0.0 {
        return Vec2::zeros();
    }
    ints.centroid_rate - (k + ints.mass_rate / ints.mass) * (p - ints.centroid)
}

/// `w_i = -k (p_i - c_i) + c_i,t`, the term TVD-D1/Dk and the central law share.
pub fn tvd_w(p: Vec2, ints: &CellIntegrals, k: f64) -> Vec2 {
    lloyd(p, ints, k) + ints.centroid_rate
}

/// One TVD-Dk round for agent `owner`: `w_i + sum_{j in N_i + i} (dc_i/dp_j) u_j`,
/// with `previous(j)` the value of round `r` from agent `j` (the agent's own for
/// `j == owner`). A neighbour whose value is missing contributes nothing.
pub fn tvd_round(
    owner: usize,
    w: Vec2,
    own_previous: Vec2,
    ints: &CellIntegrals,
    mut previous: impl FnMut(usize) -> Option<Vec2>,
) -> Vec2 {
    let mut u = w + ints.dcdp_self * own_previous;
    for (j, block) in &ints.dcdp {
        if *j == owner {
            continue;
        }
        if let Some(uj) = previous(*j) {
            u += block * uj;
        }
    }
    u
}

/// `g(u) = u / (1 + |u|)` scaled to the actuators: `v_max g(u)`, so `|u_cmd| < v_max`.
pub fn normalise(u: Vec2, v_max: f64) -> Vec2 {
    if !u.iter().all(|v| v.is_finite()) {
        return Vec2::zeros();
    }
    u * (v_max / (1.0 + u.norm()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for name in ["lloyd", "tvd-cortes", "tvd-d1", "tvd-d3", "tvd-central"] {
            let c: Controller = name.parse().unwrap();
            assert_eq!(c.to_string(), name);
        }
        assert_eq!("TVD-D1".parse::<Controller>().unwrap(), Controller::TvdD(1));
        for bad in ["tvd-d0", "tvd-d", "tvd-dx", "tvd-d65", "cortes", ""] {
            let e = bad.parse::<Controller>().unwrap_err();
            assert!(e.to_string().contains("unknown controller"), "{bad}");
        }
    }

    #[test]
    fn normalisation_stays_below_v_max() {
        for s in [0.0, 1e-3, 1.0, 1e3, 1e12] {
            let u = normalise(Vec2::new(s, -s), 0.2);
            assert!(u.norm() < 0.2);
        }
        let u = normalise(Vec2::new(3.0, 4.0), 0.2);
        assert!((u.norm() - 0.2 * 5.0 / 6.0).abs() < 1e-15);
        assert_eq!(normalise(Vec2::new(f64::NAN, 0.0), 0.2), Vec2::zeros());
    }
}
