//! Cost of the per-agent control step and of a whole reference run.
//!
//! - `step::one_agent`: one agent's step (cell, integrals, control law, normalisation)
//!   for `N` = 4, 16, 64 agents, taking the agent whose cell needs the most
//!   evaluations (`CellIntegrals::evaluations`: the closed forms' special-function
//!   evaluations). For TVD-D1 the neighbours' `w_j` (the round-0 messages it hears)
//!   are computed beforehand.
//! - `step::all_agents`: the same step for every agent of the swarm, TVD-D1's round
//!   included.
//! - `added::consensus_filter`, `added::barrier_qp`: what the Kalman consensus
//!   update and the barrier-certificate QP add to one agent's step at N = 4 and 64.
//! - `ideal_run`: the paper's ideal study (4 agents, lemniscate target, 1500 steps)
//!   run in process by [`Engine`], true cost included.
//!
//! Agents are placed by the scenario loader (`count = N`, `placement = "random"`,
//! `seed = 1`); the density has its mean at (1.2, 0) moving at (0, 0.1) m/s.
//!
//! Run with `cargo bench -p coverage-sim --bench control_step`. Absolute times
//! depend on the machine: quote figures in the README or issue notes as ratios
//! between rows measured in one run.

use coverage_core::cell::Cell;
use coverage_core::controller::{self, Controller};
use coverage_core::density::Density;
use coverage_core::geom::{Arena, Vec2};
use coverage_core::integrals::{CellIntegrals, integrate_cell};
use coverage_core::quadrature::Tolerance;
use coverage_sim::engine::Engine;
use coverage_sim::scenario::Scenario;
use divan::{Bencher, black_box};
use std::path::Path;

/// The scenario defaults: gain `k` and speed limit.
const GAIN: f64 = 0.9;
const V_MAX: f64 = 0.2;

fn main() {
    divan::main();
}

/// Everything the agents of one step know.
struct Swarm {
    arena: Arena,
    sites: Vec<(usize, Vec2)>,
    density: Density,
}

impl Swarm {
    fn new(n: usize) -> Swarm {
        let text = format!("seed = 1\n[agents]\ncount = {n}\nplacement = \"random\"\n");
        let scenario = Scenario::parse(&text, Path::new("bench.toml")).unwrap();
        let (mean, mean_rate) = (Vec2::new(1.2, 0.0), Vec2::new(0.0, 0.1));
        Swarm {
            arena: scenario.arena,
            sites: scenario.starts.into_iter().enumerate().collect(),
            density: Density::isotropic(1.0, 1e-5, mean, mean_rate, 10.0, 0.0).unwrap(),
        }
    }

    fn integrals(&self, i: usize) -> CellIntegrals {
        let (id, p) = self.sites[i];
        let cell = Cell::build(id, p, &self.sites, &self.arena).unwrap();
        integrate_cell(&cell, &self.density, Tolerance::default())
    }

    /// Agent `i`'s command; `w` holds every agent's round-0 message for TVD-D1.
    fn command(&self, controller: Controller, i: usize, ints: &CellIntegrals, w: &[Vec2]) -> Vec2 {
        let p = self.sites[i].1;
        let u = match controller {
            Controller::Lloyd => controller::lloyd(p, ints, GAIN),
            Controller::TvdCortes => controller::tvd_cortes(p, ints, GAIN),
            // The paper's TVD-D1: one neighbour round (the benches run Controller::PAPER).
            Controller::TvdD(_) | Controller::TvdCentral => {
                let w_i = controller::tvd_w(p, ints, GAIN);
                controller::tvd_round(i, w_i, w_i, ints, |j| w.get(j).copied())
            }
        };
        controller::normalise(u, V_MAX)
    }

    /// Every agent's round-0 message `w_j`.
    fn round_zero(&self, ints: &[CellIntegrals]) -> Vec<Vec2> {
        self.sites
            .iter()
            .zip(ints)
            .map(|(&(_, p), c)| controller::tvd_w(p, c, GAIN))
            .collect()
    }
}

mod step {
    use super::*;

    #[divan::bench(consts = [4, 16, 64], args = Controller::PAPER)]
    fn one_agent<const N: usize>(bencher: Bencher, controller: Controller) {
        let swarm = Swarm::new(N);
        let all: Vec<_> = (0..N).map(|j| swarm.integrals(j)).collect();
        let w = swarm.round_zero(&all);
        // The costliest cell. At N = 16 and 64 this is not the cell holding the peak:
        // cells in the bump's tail take two of Owen's T complements per edge.
        let i = (0..N).max_by_key(|&j| all[j].evaluations).unwrap();
        bencher.bench(|| {
            let swarm = black_box(&swarm);
            swarm.command(controller, i, &swarm.integrals(i), &w)
        });
    }

    #[divan::bench(consts = [4, 16, 64], args = Controller::PAPER)]
    fn all_agents<const N: usize>(bencher: Bencher, controller: Controller) {
        let swarm = Swarm::new(N);
        bencher.bench(|| {
            let swarm = black_box(&swarm);
            let ints: Vec<_> = (0..N).map(|i| swarm.integrals(i)).collect();
            let w = swarm.round_zero(&ints);
            (0..N)
                .map(|i| swarm.command(controller, i, &ints[i], &w))
                .collect::<Vec<_>>()
        });
    }
}

/// What the consensus filter and the barrier QP add to one agent's step, for the
/// agent with the most Voronoi neighbours (the filter fuses their information; the
/// barrier takes one constraint per agent heard, here every other agent).
mod added {
    use super::*;
    use coverage_core::barrier::{BarrierParams, constraints, filter};
    use coverage_core::geom::Mat2;
    use coverage_core::kcf::{CvModel, KcfState, Mat4, Measurement, Vec4};

    const MODEL: CvModel = CvModel {
        dt: 0.033,
        accel_noise: 0.01,
    };

    fn busiest(swarm: &Swarm, n: usize) -> (usize, Vec<usize>) {
        (0..n)
            .map(|i| {
                let (id, p) = swarm.sites[i];
                (
                    i,
                    Cell::build(id, p, &swarm.sites, &swarm.arena)
                        .unwrap()
                        .neighbours(),
                )
            })
            .max_by_key(|(_, nb)| nb.len())
            .unwrap()
    }

    #[divan::bench(consts = [4, 64])]
    fn consensus_filter<const N: usize>(bencher: Bencher) {
        let swarm = Swarm::new(N);
        let (_, neighbours) = busiest(&swarm, N);
        let prior = KcfState::new(Vec4::new(1.0, 0.1, 0.0, 0.0), Mat4::identity() * 0.1);
        let z = Measurement {
            z: Vec2::new(1.2, 0.0),
            r: Mat2::identity() * 4e-4,
        };
        let infos: Vec<_> = neighbours.iter().map(|_| prior.info(Some(&z))).collect();
        bencher.bench(|| {
            let mut kcf = black_box(&prior).clone();
            let own = kcf.info(Some(&z));
            kcf.update(&own, black_box(&infos), 0.5, &MODEL).unwrap()
        });
    }

    #[divan::bench(consts = [4, 64])]
    fn barrier_qp<const N: usize>(bencher: Bencher) {
        let swarm = Swarm::new(N);
        let (i, _) = busiest(&swarm, N);
        let p = swarm.sites[i].1;
        let others: Vec<Vec2> = swarm
            .sites
            .iter()
            .filter(|&&(j, _)| j != i)
            .map(|&(_, q)| q)
            .collect();
        let params = BarrierParams::default();
        // Heading straight at the nearest agent, so the filter has work to do.
        let nearest = others
            .iter()
            .min_by(|a, b| (*a - p).norm().total_cmp(&(*b - p).norm()))
            .unwrap();
        let u_hat = (nearest - p).normalize() * 0.2;
        bencher.bench(|| {
            let cons = constraints(black_box(p), black_box(&others), &swarm.arena, &params);
            filter(u_hat, &cons)
        });
    }
}

const IDEAL: &str = r#"
steps = 1500
dt = 0.033
[agents]
starts = [[-1.2, -0.6], [1.1, -0.7], [1.0, 0.7], [-1.0, 0.8]]
[target]
path = "lemniscate"
amplitude = 1.2
peak_speed = 0.10
"#;

#[divan::bench(args = Controller::PAPER, sample_count = 3, sample_size = 1)]
fn ideal_run(bencher: Bencher, controller: Controller) {
    let scenario = Scenario::parse(IDEAL, Path::new("bench.toml")).unwrap();
    bencher.bench(|| {
        let mut e = Engine::new(black_box(&scenario), controller);
        while !e.is_done() {
            e.step().unwrap();
        }
        e.final_state().unwrap()
    });
}
