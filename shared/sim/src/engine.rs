//! The in-process reference engine: the world-side stepper on the in-memory link, so
//! every agent's driver runs in this process, stepped in lockstep with messages passed
//! in memory. It is the same driver and the same stepper that a distributed run uses
//! (see `coverage_link::driver` and [`crate::stepper`]), so the two can be compared
//! step by step.

use crate::scenario::Scenario;
use crate::stepper::{FinalState, StepRecord, StepperError, WorldStepper};
use coverage_core::agent::AgentReport;
use coverage_core::controller::Controller;
use coverage_link::link::Lockstep;
use coverage_link::memory::Memory;
use coverage_link::proto::AgentId;

pub use crate::stepper::{EstimationRecord, RunTotals};

/// A scenario being run in one process.
pub struct Engine {
    stepper: WorldStepper<Memory, Lockstep>,
}

impl Engine {
    /// Starts `scenario` with `controller` (which may differ from the file's).
    pub fn new(scenario: &Scenario, controller: Controller) -> Engine {
        let link = Memory::new(
            scenario.agents(),
            scenario.agent_config(controller),
            scenario.faults.network.clone(),
        );
        // In memory every output is in once the drivers are idle: no deadline needed.
        let clock = Lockstep {
            deadline: std::time::Duration::ZERO,
        };
        Engine {
            stepper: WorldStepper::new(scenario, controller, link, clock),
        }
    }

    pub fn scenario(&self) -> &Scenario {
        self.stepper.scenario()
    }

    pub fn controller(&self) -> Controller {
        self.stepper.controller()
    }

    pub fn is_done(&self) -> bool {
        self.stepper.is_done()
    }

    /// Leaves each step's true cost to whoever takes the record (see
    /// [`WorldStepper::defer_costs`]).
    pub fn defer_costs(&mut self) {
        self.stepper.defer_costs();
    }

    /// Takes the next step and returns what it produced.
    pub fn step(&mut self) -> Result<StepRecord, StepperError> {
        self.stepper.step()
    }

    /// The state after the last step (or now), with its true cost.
    pub fn final_state(&self) -> Result<FinalState, StepperError> {
        self.stepper.final_state()
    }

    /// The full report (with the cell) of `agent`'s last step, while it is live.
    pub fn agent_report(&self, agent: AgentId) -> Option<&AgentReport> {
        self.stepper.link().driver(agent)?.last_report()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stepper::StepCost;
    use coverage_core::agent::{AgentCore, Reading, StateMsg};
    use std::path::Path;

    fn ideal(v: f64, steps: usize) -> Scenario {
        let text = format!(
            "steps = {steps}\n[agents]\nstarts = [[-1.2, -0.6], [1.1, -0.7], [1.0, 0.7], [-1.0, 0.8]]\n\
             [target]\npath = \"lemniscate\"\namplitude = 1.2\npeak_speed = {v}\n"
        );
        Scenario::parse(&text, Path::new("ideal.toml")).unwrap()
    }

    /// A step's record with every live agent's full report (cell included).
    #[derive(Debug, PartialEq)]
    struct Rec {
        cost: f64,
        positions: Vec<coverage_core::geom::Vec2>,
        reports: Vec<AgentReport>,
        estimation: Option<EstimationRecord>,
    }

    fn run(s: &Scenario, c: Controller) -> (RunTotals, Vec<Rec>) {
        let mut e = Engine::new(s, c);
        let mut totals = RunTotals::default();
        let mut recs = Vec::new();
        while !e.is_done() {
            let r = e.step().unwrap();
            let cost = r.cost.resolve(s, r.step).unwrap();
            totals.add_step(cost, s.dt);
            let reports = r
                .reports
                .iter()
                .map(|(id, _)| e.agent_report(*id).unwrap().clone())
                .collect();
            recs.push(Rec {
                cost,
                positions: r.positions,
                reports,
                estimation: r.estimation,
            });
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
    fn under_a_radius_rounds_to_the_pairs_that_use_them_change_nothing() {
        // The rounds of TVD-D2 go to the pairs both ends decide alike; a network fault
        // that touches no message makes every agent send them to every linked agent
        // instead. The runs are the same to the bit, a kill and restart included.
        let body = "steps = 40\nseed = 4\n[agents]\ncount = 30\nplacement = \"random\"\n\
                    [communication]\nradius = 0.8\n\
                    [[faults.kill]]\nagent = 5\nstep = 12\nrestart = 25\n";
        let pairs = Scenario::parse(body, Path::new("pairs.toml")).unwrap();
        let text = format!(
            "{body}[[faults.network]]\nkind = \"loss\"\nfrom = [0]\nto = [1]\nsteps = [39, 40]\n\
             probability = 1e-300\n"
        );
        let everyone = Scenario::parse(&text, Path::new("linked.toml")).unwrap();
        let (a, ra) = run(&pairs, Controller::TvdD(2));
        let (b, rb) = run(&everyone, Controller::TvdD(2));
        assert_eq!(a.h_tot.to_bits(), b.h_tot.to_bits());
        assert!(ra == rb, "the runs differ");
    }

    /// The largest distance between the two runs' robots over every step.
    fn largest_gap(a: &[Rec], b: &[Rec]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .flat_map(|(x, y)| x.positions.iter().zip(&y.positions))
            .map(|(p, q)| (p - q).norm())
            .fold(0.0, f64::max)
    }

    #[test]
    fn adaptive_discovery_gives_everyones_cells_while_hearing_a_few() {
        // 40 random agents, a kill and a restart: the neighbours of the dead agent
        // widen for a step, the restarted one hears everyone at its first.
        let body = "steps = 60\nseed = 11\n[agents]\ncount = 40\nplacement = \"random\"\n\
                    [[faults.kill]]\nagent = 7\nstep = 20\nrestart = 40\n";
        let all = Scenario::parse(body, Path::new("all.toml")).unwrap();
        let text = format!("{body}[communication]\ndiscovery = \"adaptive\"\n");
        let adaptive = Scenario::parse(&text, Path::new("adaptive.toml")).unwrap();
        for c in [Controller::Lloyd, Controller::TvdD(1)] {
            let (ta, ra) = run(&all, c);
            let (tb, rb) = run(&adaptive, c);
            let gap = largest_gap(&ra, &rb);
            assert!(gap <= 1e-12, "{c:?}: trajectories differ by {gap:e}");
            assert!((ta.h_tot - tb.h_tot).abs() <= 1e-12 * ta.h_tot, "{c:?}");
            let reports = rb.iter().flat_map(|r| &r.reports);
            assert!(reports.clone().all(|r| r.cell_certain), "{c:?}");
            // A fraction of the swarm from step 0 on (the deployment plan's ranges).
            assert!(rb[0].reports.iter().all(|r| r.range.is_some()));
            let all: Vec<_> = rb.iter().flat_map(|r| &r.reports).collect();
            let mean = all.iter().map(|r| r.heard as f64).sum::<f64>() / all.len() as f64;
            assert!(
                mean < 16.0,
                "{c:?}: an agent heard {mean} agents on average"
            );
            // The restarted agent hears everyone at its first step back.
            let back = rb[40].reports.iter().find(|r| r.id == 7).unwrap();
            assert_eq!((back.heard, back.range), (39, None));
        }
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
        a.begin_step(own, &Reading::Told(belief), None).unwrap();
        b.begin_step(own, &Reading::Told(belief), None).unwrap();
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

    /// A deferred cost is over the step's live agents and resolves to the cost the
    /// stepper computes, bit for bit, through a kill and a restart (and the steps
    /// between, with one agent fewer).
    #[test]
    fn a_deferred_cost_is_the_cost_over_the_steps_live_agents() {
        let body = "steps = 30\nseed = 5\n[agents]\ncount = 6\nplacement = \"random\"\n\
                    [[faults.kill]]\nagent = 2\nstep = 10\nrestart = 20\n";
        let s = Scenario::parse(body, Path::new("kill.toml")).unwrap();
        let mut known = Engine::new(&s, Controller::TvdD(1));
        let mut deferred = Engine::new(&s, Controller::TvdD(1));
        deferred.defer_costs();
        let mut fewer = 0;
        while !known.is_done() {
            let (a, b) = (known.step().unwrap(), deferred.step().unwrap());
            let StepCost::Known(cost) = a.cost else {
                panic!("step {}: not computed", a.step)
            };
            let StepCost::Deferred(covering) = &b.cost else {
                panic!("step {}: not deferred", b.step)
            };
            let live: Vec<_> = (0..b.alive.len())
                .filter(|&i| b.alive[i])
                .map(|i| b.positions[i])
                .collect();
            assert_eq!(covering, &live, "step {}", b.step);
            fewer += usize::from(live.len() < 6);
            assert_eq!(
                b.cost.resolve(&s, b.step).unwrap().to_bits(),
                cost.to_bits()
            );
        }
        assert!(fewer >= 9, "the kill left {fewer} steps with fewer agents");
    }

    #[test]
    fn stepping_past_the_end_is_an_error() {
        let s = ideal(0.0, 1);
        let mut e = Engine::new(&s, Controller::Lloyd);
        e.step().unwrap();
        assert!(matches!(e.step().unwrap_err(), StepperError::Finished(1)));
    }
}

#[cfg(test)]
mod totals {
    use super::*;

    #[test]
    fn steps_without_a_live_agent_are_counted_not_summed() {
        let mut t = RunTotals::default();
        for cost in [f64::NAN, 2.0, f64::NAN, 1.0] {
            t.add_step(cost, 0.5);
        }
        t.finish(f64::NAN);
        assert_eq!(t.steps, 4);
        assert_eq!(t.steps_without_agents, 2);
        assert_eq!(t.h_tot, 1.5);
        assert_eq!(t.h_min, 1.0);
        assert!(t.h_final.is_nan());
    }
}
