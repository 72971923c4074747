//! The in-process reference engine: a whole scenario in one process, every agent's
//! [`AgentCore`] stepped in lockstep with messages passed in memory.
//!
//! Contract: step `n` is (1) the true cost `H(p_n, t_n)` with the true density,
//! (2) every agent begins its step with its own position and what it is told, (3) the
//! state round, (4) the controller's extra rounds, (5) commands, (6) physics to
//! `p_{n+1}`. The same per-agent code runs in the agent processes, so a distributed
//! run can be compared with this one step by step.
//!
//! Faults: the scenario's fault plan is played at the start of each step. A killed
//! agent takes no part (its robot stops where it is, the cost is over the live agents,
//! the centralised filter fuses only live agents' readings); a restarted one starts
//! afresh, as a new process would.

use crate::faults::{Action, FaultEvent, FaultPlan};
use crate::physics::World;
use crate::scenario::Scenario;
use coverage_core::agent::Command;
use coverage_core::agent::{
    AgentConfig, AgentCore, AgentError, AgentReport, Estimation, Reading, RoundMsg, StateMsg,
};
use coverage_core::cell::CellError;
use coverage_core::central::{self, CentralError};
use coverage_core::controller::Controller;
use coverage_core::cost::coverage_cost;
use coverage_core::density::DensityError;
use coverage_core::geom::Vec2;
use coverage_core::kcf::{CentralKf, FilterError};
use coverage_core::quadrature::Tolerance;

/// Why a run stops early.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    #[error("step {step}: {source}")]
    Agent { step: usize, source: AgentError },
    #[error("step {step}: cost: {source}")]
    Cost { step: usize, source: CellError },
    #[error("step {step}: true density: {source}")]
    Density { step: usize, source: DensityError },
    #[error("step {step}: central law: {source}")]
    Central { step: usize, source: CentralError },
    #[error("step {step}: centralised Kalman filter: {source}")]
    CentralFilter { step: usize, source: FilterError },
    #[error("the run has already taken all {0} steps")]
    Finished(usize),
}

/// What one step produced.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    pub step: usize,
    pub t: f64,
    /// `H(p_n, t_n)` with the true density.
    pub cost: f64,
    pub target: Vec2,
    /// `p_n`, by agent id (true coverage points).
    pub positions: Vec<Vec2>,
    pub reports: Vec<AgentReport>,
    /// Estimation errors, when the agents run the consensus filter.
    pub estimation: Option<EstimationRecord>,
    /// Kills and restarts at the start of this step.
    pub events: Vec<FaultEvent>,
    /// Who took part in this step.
    pub alive: Vec<bool>,
}

/// The positions of the live agents, in id order.
pub fn live(positions: &[Vec2], alive: &[bool]) -> Vec<Vec2> {
    positions
        .iter()
        .zip(alive)
        .filter(|(_, a)| **a)
        .map(|(p, _)| *p)
        .collect()
}

/// How well the agents know where the target is, one step.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimationRecord {
    /// `|estimate_i - truth|` per agent.
    pub errors: Vec<f64>,
    /// The largest distance between two agents' estimates.
    pub disagreement: f64,
    /// The centralised filter's error.
    pub central_error: f64,
}

impl EstimationRecord {
    pub fn new(target: Vec2, reports: &[AgentReport], central: Vec2) -> Self {
        let est: Vec<Vec2> = reports
            .iter()
            .filter_map(|r| r.estimate.map(|e| e.position()))
            .collect();
        Self::from_estimates(target, &est, central)
    }

    /// From the agents' position estimates and the centralised filter's.
    pub fn from_estimates(target: Vec2, est: &[Vec2], central: Vec2) -> Self {
        let mut disagreement: f64 = 0.0;
        for (k, a) in est.iter().enumerate() {
            for b in &est[k + 1..] {
                disagreement = disagreement.max((a - b).norm());
            }
        }
        EstimationRecord {
            errors: est.iter().map(|e| (e - target).norm()).collect(),
            disagreement,
            central_error: (central - target).norm(),
        }
    }

    pub fn mean_error(&self) -> f64 {
        self.errors.iter().sum::<f64>() / self.errors.len().max(1) as f64
    }
}

/// The centralised Kalman filter fed every agent's measurement, the reference the
/// consensus filter is judged against; the physics side runs it (it sees every
/// reading), never an agent.
#[derive(Debug, Clone, PartialEq)]
pub struct CentralReference {
    kf: CentralKf,
    model: coverage_core::kcf::CvModel,
}

impl CentralReference {
    /// `Some` when the scenario's agents run the consensus filter.
    pub fn for_scenario(scenario: &Scenario) -> Option<Self> {
        match &scenario.estimation {
            Estimation::Consensus(c) => Some(CentralReference {
                kf: CentralKf::new(c.prior_mean, c.prior_cov),
                model: c.model,
            }),
            Estimation::Told => None,
        }
    }

    /// Fuses this step's measurements of the live agents; returns the position
    /// estimate.
    pub fn update(&mut self, readings: &[Reading], alive: &[bool]) -> Result<Vec2, FilterError> {
        let all: Vec<_> = readings
            .iter()
            .zip(alive)
            .filter(|(_, a)| **a)
            .filter_map(|(r, _)| match r {
                Reading::Sensor(m) => *m,
                Reading::Told(_) => None,
            })
            .collect();
        Ok(self.kf.update(&all, &self.model)?.position())
    }
}

/// What each agent is handed at step `n`: the told belief, or its own sensor's
/// measurement of the true target from its position.
pub fn readings(scenario: &Scenario, n: usize, positions: &[Vec2]) -> Vec<Reading> {
    let t = scenario.time(n);
    match (&scenario.estimation, &scenario.sensing) {
        (Estimation::Consensus(_), Some(sensor)) => {
            let target = scenario.target.truth(t).position;
            positions
                .iter()
                .enumerate()
                .map(|(i, &p)| Reading::Sensor(sensor.measure(n, i, p, target)))
                .collect()
        }
        _ => {
            let told = scenario.target.told(t, &scenario.told);
            positions.iter().map(|_| Reading::Told(told)).collect()
        }
    }
}

/// The state after the last step.
#[derive(Debug, Clone, PartialEq)]
pub struct FinalState {
    pub step: usize,
    pub t: f64,
    pub cost: f64,
    pub target: Vec2,
    pub positions: Vec<Vec2>,
}

/// Running totals every run reports: `H_tot = sum_{n < steps} H_n dt`, `H_final`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunTotals {
    pub h_tot: f64,
    pub h_final: f64,
    pub h_min: f64,
    pub steps: usize,
}

impl RunTotals {
    pub fn add_step(&mut self, cost: f64, dt: f64) {
        self.h_min = if self.steps == 0 {
            cost
        } else {
            self.h_min.min(cost)
        };
        self.h_tot += cost * dt;
        self.steps += 1;
    }

    pub fn finish(&mut self, final_cost: f64) {
        self.h_final = final_cost;
        self.h_min = self.h_min.min(final_cost);
    }
}

/// Accuracy of the logged cost; the same for every run so runs compare.
pub const COST_TOLERANCE: Tolerance = Tolerance {
    rtol: coverage_core::quadrature::DEFAULT_RTOL,
    max_regions: coverage_core::quadrature::DEFAULT_MAX_REGIONS,
};

/// True cost of `positions` at step `step` of `scenario`.
pub fn true_cost(scenario: &Scenario, step: usize, positions: &[Vec2]) -> Result<f64, EngineError> {
    let t = scenario.time(step);
    let density = scenario
        .target
        .truth(t)
        .density(scenario.density_height, scenario.density_floor)
        .map_err(|source| EngineError::Density { step, source })?;
    let indexed: Vec<(usize, Vec2)> = positions.iter().copied().enumerate().collect();
    coverage_cost(&indexed, &density, &scenario.arena, COST_TOLERANCE)
        .map_err(|source| EngineError::Cost { step, source })
}

/// A scenario being run in one process.
pub struct Engine {
    scenario: Scenario,
    controller: Controller,
    agents: Vec<AgentCore>,
    config: AgentConfig,
    world: World,
    faults: FaultPlan,
    step: usize,
    /// The centralised Kalman filter run alongside consensus estimation.
    central: Option<CentralReference>,
}

impl Engine {
    /// Starts `scenario` with `controller` (which may differ from the file's).
    pub fn new(scenario: &Scenario, controller: Controller) -> Engine {
        let config = scenario.agent_config(controller);
        Engine {
            scenario: scenario.clone(),
            controller,
            agents: (0..scenario.agents())
                .map(|i| AgentCore::new(i, config.clone()))
                .collect(),
            config,
            faults: FaultPlan::new(&scenario.faults, scenario.agents()),
            world: scenario.world(),
            step: 0,
            central: CentralReference::for_scenario(scenario),
        }
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn controller(&self) -> Controller {
        self.controller
    }

    /// Steps taken so far.
    pub fn steps_taken(&self) -> usize {
        self.step
    }

    pub fn is_done(&self) -> bool {
        self.step >= self.scenario.steps
    }

    /// Takes step `n` and returns what it produced.
    pub fn step(&mut self) -> Result<StepRecord, EngineError> {
        let n = self.step;
        if self.is_done() {
            return Err(EngineError::Finished(self.scenario.steps));
        }
        let events = self.faults.due(n);
        for e in &events {
            if e.action == Action::Restart {
                self.agents[e.agent] = AgentCore::new(e.agent, self.config.clone());
            }
        }
        let alive = self.faults.alive().to_vec();
        let t = self.scenario.time(n);
        let positions = self.world.points();
        let cost = true_cost(&self.scenario, n, &live(&positions, &alive))?;
        let agent_err = |source| EngineError::Agent { step: n, source };
        let readings = readings(&self.scenario, n, &positions);
        let central = self
            .central
            .as_mut()
            .map(|c| c.update(&readings, &alive))
            .transpose()
            .map_err(|source| EngineError::CentralFilter { step: n, source })?;

        let mut states: Vec<StateMsg> = Vec::with_capacity(self.agents.len());
        for (i, a) in self.agents.iter_mut().enumerate() {
            if alive[i] {
                states.push(
                    a.begin_step(self.world.own_pose(n, i), &readings[i])
                        .map_err(agent_err)?,
                );
            }
        }
        let mut round: Vec<RoundMsg> = Vec::new();
        for (i, a) in self.agents.iter_mut().enumerate() {
            if alive[i]
                && let Some(m) = a.receive_states(&states).map_err(agent_err)?
            {
                round.push(m);
            }
        }
        while !round.is_empty() {
            let mut next = Vec::with_capacity(round.len());
            for (i, a) in self.agents.iter_mut().enumerate() {
                if alive[i]
                    && let Some(m) = a.receive_round(&round).map_err(agent_err)?
                {
                    next.push(m);
                }
            }
            round = next;
        }
        if self.controller == Controller::TvdCentral {
            self.solve_central(n, &alive)?;
        }
        let mut commands: Vec<Option<Command>> = vec![None; self.agents.len()];
        for (i, a) in self.agents.iter_mut().enumerate() {
            if alive[i] {
                commands[i] = Some(a.command().map_err(agent_err)?);
            }
        }
        let reports: Vec<AgentReport> = self
            .agents
            .iter()
            .zip(&alive)
            .filter(|(_, a)| **a)
            .filter_map(|(a, _)| a.report())
            .collect();
        let target = self.scenario.target.truth(t).position;
        let estimation = central.map(|c| EstimationRecord::new(target, &reports, c));
        let record = StepRecord {
            step: n,
            t,
            cost,
            target,
            positions,
            reports,
            estimation,
            events,
            alive,
        };
        self.world.apply(n, &commands);
        self.step += 1;
        Ok(record)
    }

    fn solve_central(&mut self, step: usize, alive: &[bool]) -> Result<(), EngineError> {
        // The live agents, renumbered 0..m for the solve.
        let ids: Vec<usize> = (0..self.agents.len()).filter(|&i| alive[i]).collect();
        let ints: Vec<_> = ids
            .iter()
            .map(|&i| {
                self.agents[i]
                    .integrals()
                    .cloned()
                    .expect("integrated this step")
            })
            .collect();
        let w: Vec<Vec2> = ids
            .iter()
            .zip(&ints)
            .map(|(&i, g)| {
                coverage_core::controller::tvd_w(self.agents[i].position(), g, self.scenario.gain)
            })
            .collect();
        let u = central::solve(&w, |a, b| ints[a].block(ids[a], ids[b]))
            .map_err(|source| EngineError::Central { step, source })?;
        for (&i, u) in ids.iter().zip(u) {
            self.agents[i].set_central_velocity(u);
        }
        Ok(())
    }

    /// The state after the last step (or now), with its true cost.
    pub fn final_state(&self) -> Result<FinalState, EngineError> {
        let t = self.scenario.time(self.step);
        let positions = self.world.points();
        Ok(FinalState {
            step: self.step,
            t,
            cost: true_cost(
                &self.scenario,
                self.step,
                &live(&positions, self.faults.alive()),
            )?,
            target: self.scenario.target.truth(t).position,
            positions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn ideal(v: f64, steps: usize) -> Scenario {
        let text = format!(
            "steps = {steps}\n[agents]\nstarts = [[-1.2, -0.6], [1.1, -0.7], [1.0, 0.7], [-1.0, 0.8]]\n\
             [target]\npath = \"lemniscate\"\namplitude = 1.2\npeak_speed = {v}\n"
        );
        Scenario::parse(&text, Path::new("ideal.toml")).unwrap()
    }

    fn run(s: &Scenario, c: Controller) -> (RunTotals, Vec<StepRecord>) {
        let mut e = Engine::new(s, c);
        let mut totals = RunTotals::default();
        let mut recs = Vec::new();
        while !e.is_done() {
            let r = e.step().unwrap();
            totals.add_step(r.cost, s.dt);
            recs.push(r);
        }
        totals.finish(e.final_state().unwrap().cost);
        (totals, recs)
    }

    #[test]
    fn lloyd_reduces_the_cost_of_a_static_target() {
        let s = ideal(0.0, 300);
        let (t, recs) = run(&s, Controller::Lloyd);
        assert!(
            t.h_final < 0.5 * recs[0].cost,
            "{} vs {}",
            t.h_final,
            recs[0].cost
        );
        assert!((t.h_tot - recs.iter().map(|r| r.cost * s.dt).sum::<f64>()).abs() < 1e-15);
    }

    #[test]
    fn commands_respect_v_max_and_positions_stay_inside() {
        let s = ideal(0.18, 60);
        for c in [
            Controller::Lloyd,
            Controller::TvdCortes,
            Controller::TvdD(1),
            Controller::TvdD(3),
            Controller::TvdCentral,
        ] {
            let (_, recs) = run(&s, c);
            for r in &recs {
                for rep in &r.reports {
                    assert!(rep.command.norm() < s.v_max);
                    assert!(s.arena.contains(rep.position, 0.0));
                }
            }
        }
    }

    #[test]
    fn tvd_dk_approaches_the_central_law() {
        // One step from the same positions: the gap to the central velocity shrinks
        // with k when the Neumann series converges.
        let s = ideal(0.1, 1);
        let u_of = |c| {
            run(&s, c).1[0]
                .reports
                .iter()
                .map(|r| r.u)
                .collect::<Vec<_>>()
        };
        let central = u_of(Controller::TvdCentral);
        let gap = |k| {
            u_of(Controller::TvdD(k))
                .iter()
                .zip(&central)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max)
        };
        let (g1, g4, g16) = (gap(1), gap(4), gap(16));
        assert!(g4 < g1 && g16 < g4, "{g1} {g4} {g16}");
        assert!(
            g16 < 1e-3
                * central
                    .iter()
                    .map(|v| v.norm())
                    .fold(0.0, f64::max)
                    .max(1e-12)
                || g16 < 1e-9
        );
    }

    #[test]
    fn runs_repeat_exactly() {
        let s = ideal(0.1, 40);
        let (a, ra) = run(&s, Controller::TvdD(1));
        let (b, rb) = run(&s, Controller::TvdD(1));
        assert_eq!(a, b);
        assert_eq!(ra, rb);
    }

    #[test]
    fn a_communication_radius_limits_who_is_heard_and_certainty() {
        let text = "steps = 1\nseed = 3\n[agents]\ncount = 16\n[communication]\nradius = 0.9\n";
        let s = Scenario::parse(text, Path::new("radius.toml")).unwrap();
        let (_, recs) = run(&s, Controller::TvdD(1));
        let r = &recs[0];
        let mut some_uncertain = false;
        for rep in &r.reports {
            let within = r
                .positions
                .iter()
                .enumerate()
                .filter(|&(j, p)| j != rep.id && (p - rep.position).norm() <= 0.9)
                .count();
            assert_eq!(rep.heard, within);
            assert_eq!(
                rep.cell_certain,
                0.9 >= 2.0 * rep.cell.max_vertex_distance()
            );
            some_uncertain |= !rep.cell_certain;
            // A certain cell is the true Voronoi cell.
            if rep.cell_certain {
                let all: Vec<_> = r.positions.iter().copied().enumerate().collect();
                let truth =
                    coverage_core::cell::Cell::build(rep.id, rep.position, &all, &s.arena).unwrap();
                assert!((truth.area() - rep.cell.area()).abs() < 1e-12);
            }
        }
        assert!(
            some_uncertain,
            "radius 0.9 leaves some cells uncertain with 16 agents"
        );
        // Without a radius everyone hears everyone.
        let all = Scenario::parse(
            "steps = 1\nseed = 3\n[agents]\ncount = 16\n",
            Path::new("x.toml"),
        )
        .unwrap();
        let (_, recs) = run(&all, Controller::Lloyd);
        assert!(
            recs[0]
                .reports
                .iter()
                .all(|r| r.heard == 15 && r.cell_certain)
        );
    }

    #[test]
    fn state_order_does_not_matter() {
        let s = ideal(0.1, 1);
        let config = s.agent_config(Controller::TvdD(1));
        let belief = s.target.told(0.0, &s.told);
        let states: Vec<StateMsg> = s
            .starts
            .iter()
            .enumerate()
            .map(|(i, &p)| StateMsg {
                sender: i,
                position: p,
                filter: None,
            })
            .collect();
        let mut reversed = states.clone();
        reversed.reverse();
        let mut a = AgentCore::new(1, config.clone());
        let mut b = AgentCore::new(1, config);
        let own = coverage_core::agent::OwnPose {
            point: s.starts[1],
            heading: 0.0,
        };
        a.begin_step(own, &Reading::Told(belief)).unwrap();
        b.begin_step(own, &Reading::Told(belief)).unwrap();
        assert_eq!(
            a.receive_states(&states).unwrap(),
            b.receive_states(&reversed).unwrap()
        );
        assert_eq!(a.report(), b.report());
    }

    fn consensus(steps: usize, blackout: &str) -> Scenario {
        let text = format!(
            "steps = {steps}\nseed = 1\n[agents]\nstarts = [[-1.2, -0.6], [1.1, -0.7], [1.0, 0.7], [-1.0, 0.8]]\n\
             [target]\npath = \"lemniscate\"\namplitude = 1.2\npeak_speed = 0.1\n\
             [sensing]\nsigma0 = 0.02\nkappa = 0.05\nrange = 1.5\n{blackout}\n\
             [estimation]\nsource = \"consensus\"\n"
        );
        Scenario::parse(&text, Path::new("kcf.toml")).unwrap()
    }

    #[test]
    fn the_consensus_filter_in_the_loop_tracks_close_to_the_central_filter() {
        let s = consensus(400, "");
        let (_, recs) = run(&s, Controller::TvdD(1));
        let late = &recs[200..];
        let mean = |f: &dyn Fn(&EstimationRecord) -> f64| {
            late.iter()
                .map(|r| f(r.estimation.as_ref().unwrap()))
                .sum::<f64>()
                / late.len() as f64
        };
        let (e, c, d) = (
            mean(&|e| e.mean_error()),
            mean(&|e| e.central_error),
            mean(&|e| e.disagreement),
        );
        // Stated factor: within twice the centralised filter's mean error.
        assert!(e < 2.0 * c, "consensus {e} vs central {c}");
        assert!(e < 0.03 && d < 0.05, "error {e}, disagreement {d}");
        // Every agent's density is its own estimate: nobody was told the truth.
        assert!(
            recs.iter()
                .all(|r| r.reports.iter().all(|a| a.estimate.is_some()))
        );
    }

    #[test]
    fn a_blackout_grows_the_estimates_uncertainty_until_the_target_is_seen() {
        let s = consensus(360, "blackouts = [[100, 300]]");
        let (_, recs) = run(&s, Controller::TvdD(1));
        let spread = |n: usize| {
            recs[n]
                .reports
                .iter()
                .map(|r| r.estimate.unwrap().position_cov().trace())
                .fold(0.0, f64::max)
        };
        assert!(
            spread(299) > 10.0 * spread(99),
            "{} vs {}",
            spread(299),
            spread(99)
        );
        for n in 101..299 {
            assert!(
                spread(n + 1) >= spread(n),
                "uncertainty shrank at step {n} in the dark"
            );
        }
        assert!(
            spread(330) < 0.2 * spread(299),
            "seen again: {} vs {}",
            spread(330),
            spread(299)
        );
    }

    #[test]
    fn stepping_past_the_end_is_an_error() {
        let s = ideal(0.0, 1);
        let mut e = Engine::new(&s, Controller::Lloyd);
        e.step().unwrap();
        assert_eq!(e.step().unwrap_err(), EngineError::Finished(1));
    }
}
