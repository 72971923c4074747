//! The centralised TVD law, `u = (I_2N - dc/dp)^-1 w` (SPEC 2), kept apart as a
//! reference: it needs every agent's Jacobian blocks at once, which no agent has.
//! TVD-Dk approaches it as k grows when the Neumann series converges.

use crate::geom::{Mat2, Vec2};
use nalgebra::{DMatrix, DVector};

/// Why the central system cannot be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CentralError {
    #[error("I - dc/dp is singular for this configuration")]
    Singular,
}

/// Solves `(I - J) u = w` where `J` is assembled from `blocks(i, j) = d c_i / d p_j`.
pub fn solve(
    w: &[Vec2],
    mut blocks: impl FnMut(usize, usize) -> Mat2,
) -> Result<Vec<Vec2>, CentralError> {
    let n = w.len();
    let mut a = DMatrix::<f64>::identity(2 * n, 2 * n);
    for i in 0..n {
        for j in 0..n {
            let b = blocks(i, j);
            for r in 0..2 {
                for c in 0..2 {
                    a[(2 * i + r, 2 * j + c)] -= b[(r, c)];
                }
            }
        }
    }
    let rhs = DVector::from_iterator(2 * n, w.iter().flat_map(|v| [v.x, v.y]));
    let u = a.lu().solve(&rhs).ok_or(CentralError::Singular)?;
    if !u.iter().all(|v| v.is_finite()) {
        return Err(CentralError::Singular);
    }
    Ok((0..n).map(|i| Vec2::new(u[2 * i], u[2 * i + 1])).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_a_block_system_and_matches_the_neumann_series() {
        let w = [Vec2::new(0.1, -0.2), Vec2::new(0.3, 0.05)];
        let j = |i: usize, k: usize| match (i, k) {
            (0, 0) => Mat2::new(0.2, 0.01, 0.0, 0.1),
            (0, 1) => Mat2::new(0.05, 0.0, 0.02, 0.03),
            (1, 0) => Mat2::new(0.04, 0.01, 0.0, 0.02),
            _ => Mat2::new(0.15, 0.0, 0.01, 0.25),
        };
        let u = solve(&w, j).unwrap();
        // Neumann: u = sum_r J^r w
        let mut term = w.to_vec();
        let mut sum = w.to_vec();
        for _ in 0..200 {
            let next: Vec<Vec2> = (0..2)
                .map(|i| (0..2).map(|k| j(i, k) * term[k]).sum())
                .collect();
            for i in 0..2 {
                sum[i] += next[i];
            }
            term = next;
        }
        for i in 0..2 {
            assert!((u[i] - sum[i]).norm() < 1e-14);
        }
    }

    #[test]
    fn singular_is_an_error() {
        let w = [Vec2::new(1.0, 0.0)];
        assert_eq!(
            solve(&w, |_, _| Mat2::identity()),
            Err(CentralError::Singular)
        );
    }
}
