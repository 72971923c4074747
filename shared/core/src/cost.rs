//! The true coverage cost `H = sum_i int_{V_i} |q - p_i|^2 phi` (SPEC 1), the metric
//! the coordinator logs. It partitions the arena among all live agents with the true
//! density; no agent uses it.

use crate::cell::{Cell, CellError};
use crate::density::Density;
use crate::geom::{Arena, Vec2};
use crate::integrals::cell_cost;
use crate::quadrature::Tolerance;

/// `H` for agents at `positions` (indexed by id) under `density`.
pub fn coverage_cost(
    positions: &[(usize, Vec2)],
    density: &Density,
    arena: &Arena,
    tol: Tolerance,
) -> Result<f64, CellError> {
    let mut total = 0.0;
    for &(id, p) in positions {
        let cell = Cell::build(id, p, positions, arena)?;
        total += cell_cost(&cell, density, tol);
    }
    Ok(total)
}
