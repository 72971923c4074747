//! `coordinator inspect`: one configuration in, every agent's cell, integrals and
//! control velocities out, as JSON, for debugging a setup and for checking against
//! other implementations. Velocities are before normalisation.

use anyhow::{Context, Result, bail};
use coverage_core::cell::Cell;
use coverage_core::central;
use coverage_core::controller::{lloyd, tvd_cortes, tvd_round, tvd_w};
use coverage_core::density::Density;
use coverage_core::geom::{Arena, Vec2};
use coverage_core::integrals::{CellIntegrals, integrate_cell};
use coverage_core::quadrature::Tolerance;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

fn default_gamma() -> f64 {
    10.0
}
fn default_a() -> f64 {
    1.0
}
fn default_b() -> f64 {
    1e-5
}
fn default_k() -> f64 {
    0.9
}
fn default_arena() -> [f64; 4] {
    Arena::ROBOTARIUM.as_array()
}

/// The input object.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InspectInput {
    pub positions: Vec<[f64; 2]>,
    pub target: [f64; 2],
    pub target_velocity: [f64; 2],
    #[serde(default = "default_gamma")]
    pub gamma: f64,
    #[serde(default)]
    pub gamma_dot: f64,
    #[serde(default = "default_a")]
    pub a: f64,
    #[serde(default = "default_b")]
    pub b: f64,
    #[serde(default = "default_k")]
    pub k: f64,
    #[serde(default = "default_arena")]
    pub arena: [f64; 4],
}

#[derive(Debug, Serialize)]
pub struct InspectOutput {
    pub cost: f64,
    pub agents: Vec<AgentOut>,
}

#[derive(Debug, Serialize)]
pub struct AgentOut {
    pub id: usize,
    pub position: [f64; 2],
    pub vertices: Vec<[f64; 2]>,
    pub neighbours: Vec<usize>,
    pub mass: f64,
    pub centroid: [f64; 2],
    pub cost: f64,
    pub mass_dot: f64,
    pub centroid_dot: [f64; 2],
    /// Keyed by agent id as a string; the own id holds the diagonal block.
    pub dcdp: BTreeMap<String, [[f64; 2]; 2]>,
    pub u: BTreeMap<&'static str, [f64; 2]>,
}

fn arr(v: Vec2) -> [f64; 2] {
    [v.x, v.y]
}

/// Computes the output for one input.
pub fn inspect(input: &InspectInput) -> Result<InspectOutput> {
    let [xmin, xmax, ymin, ymax] = input.arena;
    let arena = Arena::new(xmin, xmax, ymin, ymax).context("field `arena`")?;
    if input.positions.is_empty() {
        bail!("field `positions`: needs at least one agent");
    }
    if !(input.k.is_finite() && input.k > 0.0) {
        bail!("field `k`: must be a positive number, got {}", input.k);
    }
    let density = Density::isotropic(
        input.a,
        input.b,
        Vec2::new(input.target[0], input.target[1]),
        Vec2::new(input.target_velocity[0], input.target_velocity[1]),
        input.gamma,
        input.gamma_dot,
    )
    .context("density fields (`target`, `target_velocity`, `gamma`, `gamma_dot`, `a`, `b`)")?;
    let known: Vec<(usize, Vec2)> = input
        .positions
        .iter()
        .map(|p| Vec2::new(p[0], p[1]))
        .enumerate()
        .collect();
    let tol = Tolerance::default();
    let mut cells = Vec::with_capacity(known.len());
    let mut ints: Vec<CellIntegrals> = Vec::with_capacity(known.len());
    for &(i, p) in &known {
        let cell =
            Cell::build(i, p, &known, &arena).with_context(|| format!("field `positions[{i}]`"))?;
        ints.push(integrate_cell(&cell, &density, tol));
        cells.push(cell);
    }
    let w: Vec<Vec2> = known
        .iter()
        .zip(&ints)
        .map(|(&(_, p), c)| tvd_w(p, c, input.k))
        .collect();
    let central = central::solve(&w, |i, j| ints[i].block(i, j)).ok();
    let agents = known
        .iter()
        .zip(cells.iter().zip(&ints))
        .map(|(&(i, p), (cell, c))| {
            let mut dcdp = BTreeMap::new();
            dcdp.insert(i.to_string(), to_rows(c.dcdp_self));
            for (j, m) in &c.dcdp {
                dcdp.insert(j.to_string(), to_rows(*m));
            }
            let d1 = tvd_round(i, w[i], w[i], c, |j| w.get(j).copied());
            let mut u = BTreeMap::new();
            u.insert("lloyd", arr(lloyd(p, c, input.k)));
            u.insert("tvd-cortes", arr(tvd_cortes(p, c, input.k)));
            u.insert("tvd-d1", arr(d1));
            if let Some(central) = &central {
                u.insert("tvd-central", arr(central[i]));
            }
            AgentOut {
                id: i,
                position: arr(p),
                vertices: cell.vertices.iter().map(|&v| arr(v)).collect(),
                neighbours: cell.neighbours(),
                mass: c.mass,
                centroid: arr(c.centroid),
                cost: c.cost,
                mass_dot: c.mass_rate,
                centroid_dot: arr(c.centroid_rate),
                dcdp,
                u,
            }
        })
        .collect();
    Ok(InspectOutput {
        cost: ints.iter().map(|c| c.cost).sum(),
        agents,
    })
}

fn to_rows(m: coverage_core::geom::Mat2) -> [[f64; 2]; 2] {
    [[m[(0, 0)], m[(0, 1)]], [m[(1, 0)], m[(1, 1)]]]
}

/// Reads one JSON object from `text` and returns the output JSON.
pub fn inspect_json(text: &str) -> Result<String> {
    let de = &mut serde_json::Deserializer::from_str(text);
    let input: InspectInput = serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        anyhow::anyhow!("stdin: field `{path}`: {}", e.into_inner())
    })?;
    let out = inspect(&input).context("stdin")?;
    Ok(serde_json::to_string_pretty(&out)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER: &str = r#"{"positions": [[-1.2,-0.6],[1.1,-0.7],[1.0,0.7],[-1.0,0.8]],
        "target": [1.2, 0.0], "target_velocity": [0.0, 0.1]}"#;

    #[test]
    fn paper_start_has_a_consistent_output() {
        let v: serde_json::Value = serde_json::from_str(&inspect_json(PAPER).unwrap()).unwrap();
        let agents = v["agents"].as_array().unwrap();
        assert_eq!(agents.len(), 4);
        let sum: f64 = agents.iter().map(|a| a["cost"].as_f64().unwrap()).sum();
        assert!((sum - v["cost"].as_f64().unwrap()).abs() < 1e-15);
        for a in agents {
            let id = a["id"].as_u64().unwrap().to_string();
            assert!(a["dcdp"].get(&id).is_some(), "own block present");
            for n in a["neighbours"].as_array().unwrap() {
                assert!(a["dcdp"].get(n.to_string()).is_some());
            }
            for law in ["lloyd", "tvd-cortes", "tvd-d1", "tvd-central"] {
                assert_eq!(a["u"][law].as_array().unwrap().len(), 2);
            }
            // counter-clockwise vertices: positive shoelace area
            let vs: Vec<(f64, f64)> = a["vertices"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
                .collect();
            let area: f64 = (0..vs.len())
                .map(|k| {
                    let (p, q) = (vs[k], vs[(k + 1) % vs.len()]);
                    p.0 * q.1 - p.1 * q.0
                })
                .sum();
            assert!(area > 0.0);
        }
    }

    #[test]
    fn bad_input_names_the_field() {
        let e = inspect_json(r#"{"positions": [[0,0]], "target": [0,0]}"#).unwrap_err();
        assert!(format!("{e:#}").contains("target_velocity"), "{e:#}");
        let e = inspect_json(
            r#"{"positions": [[0,0]], "target": [0,0], "target_velocity": [0,0], "gamma": -1}"#,
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("gamma"), "{e:#}");
        let e =
            inspect_json(r#"{"positions": [[5,0]], "target": [0,0], "target_velocity": [0,0]}"#)
                .unwrap_err();
        assert!(format!("{e:#}").contains("positions[0]"), "{e:#}");
        let e =
            inspect_json(r#"{"positions": [["a",0]], "target": [0,0], "target_velocity": [0,0]}"#)
                .unwrap_err();
        assert!(format!("{e:#}").contains("positions[0]"), "{e:#}");
    }
}
