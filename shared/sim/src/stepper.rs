//! The world-side stepper, written once for every transport: faults and membership,
//! the true cost, the ticks, the collection of every live agent's output, and the
//! physics, over any [`CoordinatorLink`] and on any [`Clock`].
//!
//! Contract: step `n` is (1) membership ([`Membership::start_step`]), (2) each live
//! agent's tick (its own pose and reading, and the live agents within range by the
//! poses handed out: the scenario's radius, or the ranges the agents asked for), (3) the
//! true cost `H(p_n, t_n)` over the live agents with the true density (once the ticks
//! are out, so that agents in processes work meanwhile; or, [`WorldStepper::defer_costs`],
//! left to whoever records the step, with the positions it is over), (4) under `tvd-central` only, the centralised law solved from
//! the agents' requests, (5) the outputs collected until the clock says stop, an agent
//! that sent nothing declared out (`dead`, or `hung`), (6) physics to `p_{n+1}`. A killed agent's robot
//! stops where it is; the centralised filter fuses only live agents' readings.

use crate::faults::{Cause, FaultPlan};
use crate::membership::{Event, EventKind, Membership, MembershipError};
use crate::physics::World;
use crate::scenario::Scenario;
use coverage_core::agent::{Command, Estimation, OwnPose, Reading};
use coverage_core::cell::CellError;
use coverage_core::central::{self, CentralError};
use coverage_core::controller::Controller;
use coverage_core::cost::coverage_cost;
use coverage_core::density::DensityError;
use coverage_core::discovery;
use coverage_core::geom::Vec2;
use coverage_core::kcf::{CentralKf, FilterError};
use coverage_core::quadrature::Tolerance;
use coverage_link::link::{Barrier, Clock, CoordinatorLink, LinkError};
use coverage_link::proto::{AgentId, FromAgent, StepReport, Tick, ToAgent};
use coverage_link::traffic::StepTraffic;

/// Why a run stops early.
#[derive(Debug, thiserror::Error)]
pub enum StepperError {
    #[error("step {step}: {source}")]
    Link { step: usize, source: LinkError },
    #[error(transparent)]
    Membership(#[from] MembershipError),
    #[error("step {step}: cost: {source}")]
    Cost { step: usize, source: CellError },
    #[error("step {step}: true density: {source}")]
    Density { step: usize, source: DensityError },
    #[error("step {step}: central law: {source}")]
    Central { step: usize, source: CentralError },
    #[error("step {step}: centralised Kalman filter: {source}")]
    CentralFilter { step: usize, source: FilterError },
    #[error("step {step}: agent {agent} sent no central request")]
    NoCentralRequest { step: usize, agent: AgentId },
    #[error("the run has already taken all {0} steps")]
    Finished(usize),
}

impl StepperError {
    /// Whether the run was stopped by SIGINT/SIGTERM rather than failing.
    pub fn is_termination(&self) -> bool {
        matches!(
            self,
            StepperError::Link {
                source: LinkError::Terminated,
                ..
            } | StepperError::Membership(MembershipError::Link(LinkError::Terminated))
        )
    }
}

/// What the world side sent and took in one step, for its traffic counts.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WorldTraffic {
    /// Ticks sent, by recipient, with their size on the wire.
    pub ticks: Vec<(AgentId, usize)>,
    /// Commands taken, by sender, with their size.
    pub commands: Vec<(AgentId, usize)>,
    /// Commands taken but not used.
    pub dropped: Vec<AgentId>,
}

/// What one step produced.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    pub step: usize,
    pub t: f64,
    /// `H(p_n, t_n)` with the true density, over the live agents.
    pub cost: StepCost,
    pub target: Vec2,
    /// `p_n`, by agent id (true coverage points).
    pub positions: Vec<Vec2>,
    /// What each agent that answered computed, in id order.
    pub reports: Vec<(AgentId, StepReport)>,
    /// Estimation errors, when the agents run the consensus filter.
    pub estimation: Option<EstimationRecord>,
    /// Membership changes and detections, in the order they happened.
    pub events: Vec<Event>,
    /// The agents' step traffic reports, in id order.
    pub traffic: Vec<StepTraffic>,
    pub world_traffic: WorldTraffic,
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

/// Running totals every run reports: `H_tot = sum_{n < steps} H_n dt` over the steps
/// whose cost is defined, `H_final` (NaN when undefined), and how many steps had no
/// live agent (their cost is undefined, never 0).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunTotals {
    pub h_tot: f64,
    pub h_final: f64,
    pub h_min: f64,
    pub steps: usize,
    /// Steps whose cost is undefined: no agent was alive.
    pub steps_without_agents: usize,
}

impl RunTotals {
    pub fn add_step(&mut self, cost: f64, dt: f64) {
        if cost.is_nan() {
            self.steps_without_agents += 1;
        } else {
            let first = self.steps == self.steps_without_agents;
            self.h_min = if first { cost } else { self.h_min.min(cost) };
            self.h_tot += cost * dt;
        }
        self.steps += 1;
    }

    pub fn finish(&mut self, final_cost: f64) {
        self.h_final = final_cost;
        // `min` ignores a NaN final cost.
        self.h_min = self.h_min.min(final_cost);
    }
}

/// Accuracy of the logged cost; the same for every run so runs compare.
pub const COST_TOLERANCE: Tolerance = Tolerance {
    rtol: coverage_core::quadrature::DEFAULT_RTOL,
    max_regions: coverage_core::quadrature::DEFAULT_MAX_REGIONS,
};

/// A step's true cost `H(p_n, t_n)`: computed, or left to whoever records the step
/// ([`WorldStepper::defer_costs`]).
#[derive(Debug, Clone, PartialEq)]
pub enum StepCost {
    Known(f64),
    /// The live agents' coverage points it is over, in id order.
    Deferred(Vec<Vec2>),
}

impl StepCost {
    /// The cost of step `step` of `scenario`, computed now if it was deferred.
    pub fn resolve(&self, scenario: &Scenario, step: usize) -> Result<f64, StepperError> {
        match self {
            StepCost::Known(cost) => Ok(*cost),
            StepCost::Deferred(covering) => true_cost(scenario, step, covering),
        }
    }
}

/// True cost of `positions` at step `step` of `scenario`.
pub fn true_cost(
    scenario: &Scenario,
    step: usize,
    positions: &[Vec2],
) -> Result<f64, StepperError> {
    if positions.is_empty() {
        // Nobody covers anything: the cost is undefined, not perfect.
        return Ok(f64::NAN);
    }
    let t = scenario.time(step);
    let density = scenario
        .target
        .truth(t)
        .density(scenario.density_height, scenario.density_floor)
        .map_err(|source| StepperError::Density { step, source })?;
    let indexed: Vec<(usize, Vec2)> = positions.iter().copied().enumerate().collect();
    coverage_cost(&indexed, &density, &scenario.arena, COST_TOLERANCE)
        .map_err(|source| StepperError::Cost { step, source })
}

/// `command` bounded to what the robot can do: a velocity of at most `v_max`, and for
/// a unicycle `|v| <= v_max` and `|omega| <= v_max / l` (what any velocity within
/// `v_max` maps to; the wheels' own limits are applied by the physics, as before).
/// Whether it had to be bounded: an agent's own law never asks for more, so only a
/// broken or forged command is.
pub fn bound_command(command: Command, scenario: &Scenario) -> (Command, bool) {
    let v_max = scenario.v_max;
    let slack = 1.0 + 1e-9;
    let mut out = command;
    let speed = command.velocity.norm();
    let mut clamped = false;
    if speed > v_max * slack {
        out.velocity = command.velocity * (v_max / speed);
        clamped = true;
    }
    if let (Some((v, w)), crate::physics::Dynamics::Unicycle { projection, .. }) =
        (command.unicycle, scenario.dynamics)
    {
        let w_max = v_max / projection;
        let (bv, bw) = (v.clamp(-v_max, v_max), w.clamp(-w_max, w_max));
        if v.abs() > v_max * slack || w.abs() > w_max * slack {
            clamped = true;
        }
        out.unicycle = Some((bv, bw));
    }
    (out, clamped)
}

/// What the radio uses at step 0 under adaptive discovery: the deployment plan's
/// ranges (the robots where `world` starts them) for the first incarnations (see
/// [`discovery::deployment_ranges`]).
fn first_ranges(scenario: &Scenario, world: &World) -> Vec<Option<(u32, Option<f64>)>> {
    let discovery::Discovery::Adaptive { margin } = scenario.discovery else {
        return vec![None; scenario.agents()];
    };
    let reach = scenario.v_max * scenario.dt;
    discovery::deployment_ranges(&world.points(), &scenario.arena, margin, reach)
        .into_iter()
        .map(|r| Some((0, r)))
        .collect()
}

/// One step's radio: who is where, alive, and hearing within what range.
struct Radio<'a> {
    own: Vec<OwnPose>,
    alive: &'a [bool],
    ranges: Vec<Option<f64>>,
}

impl Radio<'_> {
    /// The live agents linked to `i`, ascending: those within the larger of the two
    /// agents' ranges by the poses handed out (the agents apply the same test to what
    /// they hear).
    fn linked(&self, i: AgentId) -> Vec<AgentId> {
        let (p, r) = (self.own[i].point, self.ranges[i]);
        (0..self.alive.len())
            .filter(|&j| j != i && self.alive[j])
            .filter(|&j| discovery::linked(p, r, self.own[j].point, self.ranges[j]))
            .collect()
    }

    /// Adaptive discovery: an agent gone since the last tick (`ticked`) leaves its
    /// cell to its neighbours, whose cells then outgrow the ranges they asked for. So
    /// every live agent that would have been linked to it (where its robot stopped, by
    /// its own last range) widens for this step to take the departed cell in (see
    /// [`discovery::range_after_departure`]), and its cell stays certain.
    fn rescan_around(&mut self, ticked: &[bool]) {
        let gone: Vec<AgentId> = (0..self.alive.len())
            .filter(|&k| ticked[k] && !self.alive[k])
            .collect();
        let widened: Vec<(AgentId, Option<f64>)> = (0..self.alive.len())
            .filter(|&j| self.alive[j])
            .map(|j| {
                let pj = self.own[j].point;
                let range = gone.iter().fold(self.ranges[j], |r, &k| {
                    let (pk, rk) = (self.own[k].point, self.ranges[k]);
                    if discovery::linked(pj, self.ranges[j], pk, rk) {
                        discovery::range_after_departure(pj, r, pk, rk)
                    } else {
                        r
                    }
                });
                (j, range)
            })
            .collect();
        for (j, range) in widened {
            self.ranges[j] = range;
        }
    }
}

/// How the detail of a `refused` event for a live network fault begins.
pub const NET_REFUSED: &str = "network fault: ";

/// A run's world side over `link`, on `clock`.
pub struct WorldStepper<L, C> {
    scenario: Scenario,
    controller: Controller,
    link: L,
    clock: C,
    world: World,
    members: Membership,
    central: Option<CentralReference>,
    /// Per agent, the range its incarnation asked for at its last step (adaptive
    /// discovery).
    asked: Vec<Option<(u32, Option<f64>)>>,
    /// Who was ticked at the last step.
    ticked: Vec<bool>,
    step: usize,
    started: bool,
    /// Whether the last step had a live agent (to log when the swarm empties).
    had_agents: bool,
    /// The run's network faults: the scenario's, and any added live.
    network: std::sync::Arc<coverage_link::netfault::NetFaults>,
    /// How many times faults were added live.
    network_epoch: u32,
    /// The wall clock: per agent, the latest command (of which incarnation, computed
    /// from the tick of which step), which its robot moves on until another comes.
    latest: Vec<Option<(u32, Command, u64)>>,
    /// The wall clock: what the run measures about itself.
    wall: Option<crate::wall_stats::WallStats>,
    /// Leave each step's true cost to whoever records it ([`StepCost::Deferred`]).
    defer_costs: bool,
}

impl<L: CoordinatorLink, C: Clock> WorldStepper<L, C> {
    /// The world side of `scenario` under `controller` (which may differ from the
    /// file's); no agent is started before the first [`step`](Self::step) or
    /// [`start`](Self::start).
    pub fn new(scenario: &Scenario, controller: Controller, link: L, clock: C) -> Self {
        let world = scenario.world();
        WorldStepper {
            scenario: scenario.clone(),
            controller,
            link,
            clock,
            asked: first_ranges(scenario, &world),
            world,
            members: Membership::new(FaultPlan::new(&scenario.faults, scenario.agents())),
            central: CentralReference::for_scenario(scenario),
            ticked: vec![false; scenario.agents()],
            step: 0,
            started: false,
            had_agents: true,
            network: std::sync::Arc::new(scenario.faults.network.clone()),
            network_epoch: 0,
            latest: vec![None; scenario.agents()],
            wall: None,
            defer_costs: false,
        }
    }

    /// Leaves each step's true cost to whoever records the step: it hands over the
    /// positions the cost is over ([`StepCost::Deferred`]) instead of computing it
    /// between the ticks and the commands. Nothing in a step uses the cost, so a
    /// recorder on a thread of low priority computes it where the agents leave a core
    /// idle (at N = 4, leaving it out of the step loop altogether made a run 0.89 of
    /// the wall time).
    pub fn defer_costs(&mut self) {
        self.defer_costs = true;
    }

    /// What the run measured about its timing (the wall clock only).
    pub fn wall_report(&self) -> Option<crate::wall_stats::WallReport> {
        self.wall.as_ref().map(|w| w.report())
    }

    /// The run's network faults as played: the scenario's, then those added live (by
    /// `coordinator net`), in the order they came.
    pub fn network(&self) -> &coverage_link::netfault::NetFaults {
        &self.network
    }

    /// The faults asked for live at the start of step `n`: each checked against the
    /// run (agent ids), placed at `[n, n + duration)` (to the end of the run at most)
    /// and handed to the link; a bad one is refused and logged.
    fn add_live_faults(&mut self, n: usize) -> Result<(), StepperError> {
        let asked = self.members.take_net_requests();
        if asked.is_empty() {
            return Ok(());
        }
        let agents = self.scenario.agents();
        let mut network = (*self.network).clone();
        for mut f in asked {
            let bad = [&f.from, &f.to]
                .into_iter()
                .flatten()
                .flatten()
                .find(|&&a| a >= agents);
            let why = match bad {
                Some(&a) => Some(format!(
                    "a {} fault naming agent {a}, of a run of {agents}: refused",
                    f.kind.name()
                )),
                None if self.clock.barrier() != Barrier::EveryAgent => Some(format!(
                    "a {} fault on the wall clock, which has no steps and phases to decide by: refused",
                    f.kind.name()
                )),
                None => None,
            };
            if let Some(why) = why {
                let detail = format!("{NET_REFUSED}{why}");
                self.members
                    .event(n, EventKind::Refused, 0, None, Some(Cause::Command), detail);
                continue;
            }
            let len = f.steps[1].saturating_sub(f.steps[0]).max(1);
            let end = (n as u64)
                .saturating_add(len)
                .min(self.scenario.steps as u64);
            f.steps = [n as u64, end.max(n as u64 + 1)];
            network.faults.push(f);
        }
        if network.faults.len() == self.network.faults.len() {
            return Ok(());
        }
        self.network = std::sync::Arc::new(network);
        self.network_epoch += 1;
        self.link
            .set_network(&self.network, self.network_epoch)
            .map_err(|source| StepperError::Link { step: n, source })
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn controller(&self) -> Controller {
        self.controller
    }

    pub fn link(&self) -> &L {
        &self.link
    }

    pub fn link_mut(&mut self) -> &mut L {
        &mut self.link
    }

    /// Steps completed.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    pub fn is_done(&self) -> bool {
        self.step >= self.scenario.steps
    }

    /// Starts every agent (done by the first step if not called).
    pub fn start(&mut self) -> Result<(), StepperError> {
        if !self.started {
            self.members.start_all(&mut self.link)?;
            self.started = true;
        }
        Ok(())
    }

    /// Takes the next step and returns what it produced.
    pub fn step(&mut self) -> Result<StepRecord, StepperError> {
        let n = self.step;
        if self.is_done() {
            return Err(StepperError::Finished(self.scenario.steps));
        }
        self.start()?;
        let link_err = |source| StepperError::Link { step: n, source };
        self.members.start_step(&mut self.link, n)?;
        let alive = self.members.alive().to_vec();
        let t = self.scenario.time(n);
        let positions = self.world.points();
        let covering = live(&positions, &alive);
        if covering.is_empty() && self.had_agents {
            // The swarm just emptied: said once per stretch, under the last to leave.
            let last = self.members.last_to_leave().unwrap_or_default();
            self.members.event(
                n,
                EventKind::NoLiveAgent,
                last,
                None,
                None,
                "no live agent: the cost is undefined until one comes back".into(),
            );
        }
        self.had_agents = !covering.is_empty();
        self.add_live_faults(n)?;
        for (k, f, starts) in self.network.edges(n as u64) {
            let agent = f
                .from
                .as_ref()
                .and_then(|v| v.first().copied())
                .unwrap_or(0);
            let edge = if starts { "starts" } else { "ends" };
            let detail = format!("faults.network[{k}] {edge}: {}", f.describe());
            self.members
                .event(n, EventKind::NetworkFault, agent, None, None, detail);
        }
        let readings = readings(&self.scenario, n, &positions);
        let central = self
            .central
            .as_mut()
            .map(|c| c.update(&readings, &alive))
            .transpose()
            .map_err(|source| StepperError::CentralFilter { step: n, source })?;
        let mut world_traffic = WorldTraffic::default();
        let own: Vec<OwnPose> = (0..alive.len())
            .map(|i| self.world.own_pose(n, i))
            .collect();
        let mut radio = Radio {
            ranges: (0..alive.len()).map(|i| self.range(i)).collect(),
            own,
            alive: &alive,
        };
        if self.scenario.discovery.is_adaptive() {
            radio.rescan_around(&self.ticked);
        }
        self.ticked.clone_from(&alive);
        for (i, reading) in readings.into_iter().enumerate() {
            if alive[i] {
                let tick = self.tick(n, t, i, reading, &radio);
                let bytes = self
                    .link
                    .send(i, &ToAgent::Tick(Box::new(tick)))
                    .map_err(link_err)?;
                world_traffic.ticks.push((i, bytes));
            }
        }
        self.link.ticks_sent().map_err(link_err)?;
        // Computed once the ticks are out, so that over processes the agents work
        // while the world does: the cost is only logged, nothing in the step uses it.
        let cost = if self.defer_costs {
            StepCost::Deferred(covering)
        } else {
            StepCost::Known(true_cost(&self.scenario, n, &covering)?)
        };
        let expected: Vec<(AgentId, u32)> = (0..alive.len())
            .filter(|&i| alive[i])
            .map(|i| (i, self.members.incarnation(i)))
            .collect();
        if self.controller == Controller::TvdCentral {
            self.solve_central(n, &expected)?;
        }
        let mut reports: Vec<(AgentId, StepReport)> = Vec::with_capacity(expected.len());
        let mut traffic = Vec::new();
        let clock = self.clock.barrier();
        let on_wall = clock != Barrier::EveryAgent;
        if let Barrier::Nothing { period, .. } = clock {
            let (agents, period) = (alive.len(), period.as_secs_f64());
            self.wall
                .get_or_insert_with(|| crate::wall_stats::WallStats::new(agents, period));
        }
        // On the wall clock the first step waits for every agent all the same (its first
        // turn opens its ways to its peers), and the clock starts after it.
        let barrier = if on_wall && n == 0 {
            Barrier::EveryAgent
        } else {
            clock
        };
        let mut collected = match barrier {
            Barrier::EveryAgent => {
                let until = match clock {
                    Barrier::Nothing { health, .. } => std::time::Instant::now() + health,
                    Barrier::EveryAgent => self.clock.until(n),
                };
                self.link.collect(n as u64, &expected, until)
            }
            Barrier::Nothing { health, .. } => {
                let until = self.clock.until(n);
                if let Some(w) = &mut self.wall {
                    w.begin_step(std::time::Instant::now(), until);
                }
                self.link.gather(n as u64, &expected, until, health)
            }
        }
        .map_err(link_err)?;
        if let Some(wall) = &mut self.wall {
            for (&(id, at), (_, msg)) in collected.arrivals.iter().zip(&collected.from) {
                if let FromAgent::Output(out) = msg {
                    wall.output(id, out.incarnation, at, u64::from(out.report.state_age_max));
                }
            }
        }
        // Reports whose output came in an earlier gathering (the wall clock).
        for late in std::mem::take(&mut collected.reports) {
            let (lost, rejoined) = (late.lost.iter(), late.rejoined.iter());
            let widen = |p: &u32| *p as AgentId;
            self.presumptions(
                n,
                late.agent as AgentId,
                lost.map(widen),
                rejoined.map(widen),
            );
            traffic.push(late);
        }
        world_traffic.ticks.append(&mut collected.sent);
        for &id in &collected.stalled {
            self.members.event(
                n,
                EventKind::Stalled,
                id,
                None,
                None,
                "waited past the health timeout for messages that never came; told to go on without them".into(),
            );
        }
        world_traffic.commands = std::mem::take(&mut collected.received);
        world_traffic.dropped = std::mem::take(&mut collected.dropped);
        collected.from.sort_by_key(|(id, _)| *id);
        let mut commands: Vec<Option<Command>> = vec![None; alive.len()];
        for (id, msg) in collected.from {
            let FromAgent::Output(out) = msg else {
                continue;
            };
            let (lost, rejoined) = (out.lost.iter().copied(), out.rejoined.iter().copied());
            self.presumptions(n, id, lost, rejoined);
            traffic.extend(out.traffic);
            let (command, clamped) = bound_command(out.command, &self.scenario);
            if clamped {
                self.members.event(
                    n,
                    EventKind::Clamped,
                    id,
                    None,
                    None,
                    format!(
                        "asked for ({:.3}, {:.3}) m/s{}; bounded to what the robot can do",
                        out.command.velocity.x,
                        out.command.velocity.y,
                        out.command.unicycle.map_or(String::new(), |(v, w)| format!(
                            ", (v, omega) = ({v:.3}, {w:.3})"
                        ))
                    ),
                );
            }
            commands[id] = Some(command);
            // A range that is not a positive number is no range: everyone.
            let next = out.report.next_range.and_then(discovery::range_from);
            self.asked[id] = Some((out.incarnation, next));
            if on_wall {
                // The wall clock: the newest of an agent's outputs counts (sorted by
                // id, stable, so it is the last of its run).
                if reports.last().is_some_and(|(last, _)| *last == id) {
                    reports.pop();
                }
                self.latest[id] = Some((out.incarnation, command, out.step));
            }
            reports.push((id, out.report));
        }
        if on_wall {
            // Each live robot moves on its agent's latest command, however old.
            for (i, c) in commands.iter_mut().enumerate() {
                // An agent found out of the run in this gathering drives nothing.
                let out = collected.missing.iter().any(|(m, _)| *m == i);
                let latest = self.latest[i]
                    .filter(|&(inc, _, _)| alive[i] && !out && inc == self.members.incarnation(i));
                *c = latest.map(|(_, command, _)| command);
                if alive[i]
                    && !out
                    && let Some(w) = &mut self.wall
                {
                    w.moved(
                        i,
                        latest.map(|(_, _, step)| (n as u64).saturating_sub(step)),
                    );
                }
            }
        }
        collected.missing.sort_by_key(|(id, _)| *id);
        for (id, missing) in collected.missing {
            if self.members.alive()[id] {
                self.members
                    .declare_missing(&mut self.link, n, id, &missing)?;
            }
        }
        self.link.flush().map_err(link_err)?;
        let target = self.scenario.target.truth(t).position;
        let estimation = central.map(|c| {
            let estimates: Vec<Vec2> = reports
                .iter()
                .filter_map(|(_, r)| r.estimate.map(|e| e.position))
                .collect();
            EstimationRecord::from_estimates(target, &estimates, c)
        });
        let record = StepRecord {
            step: n,
            t,
            cost,
            target,
            positions,
            reports,
            estimation,
            events: self.members.take_events(),
            traffic,
            world_traffic,
            alive,
        };
        self.world.apply(n, &commands);
        if let Some(w) = &mut self.wall {
            w.end_step(std::time::Instant::now());
        }
        self.step += 1;
        Ok(record)
    }

    /// Agent `id`'s word at step `n` that it presumed the peers `lost` dead and heard
    /// the presumed-dead `rejoined` again, as events.
    fn presumptions(
        &mut self,
        n: usize,
        id: AgentId,
        lost: impl Iterator<Item = AgentId>,
        rejoined: impl Iterator<Item = AgentId>,
    ) {
        for p in lost {
            self.members
                .event(n, EventKind::Lost, id, Some(p), None, String::new());
        }
        for p in rejoined {
            self.members
                .event(n, EventKind::Rejoined, id, Some(p), None, String::new());
        }
    }

    /// The range agent `i` hears within this step: the scenario's radius, or under
    /// adaptive discovery what its current incarnation asked for at its last step
    /// (`None`, everyone, at its first; see [`coverage_core::discovery`]).
    fn range(&self, i: AgentId) -> Option<f64> {
        // A departed agent's incarnation stays the world's word until it restarts: its
        // range is then the one it last asked for (where its cell reached).
        let asked = self.asked[i]
            .filter(|&(incarnation, _)| incarnation == self.members.incarnation(i))
            .and_then(|(_, r)| r);
        self.scenario.discovery.range(asked)
    }

    /// Agent `i`'s tick: its own pose and reading, and whom the radio links it to.
    fn tick(&self, n: usize, t: f64, i: AgentId, reading: Reading, radio: &Radio) -> Tick {
        Tick {
            step: n as u64,
            t,
            pose: radio.own[i],
            reading,
            linked: radio.linked(i),
            range: radio.ranges[i],
            incarnation: self.members.incarnation(i),
            pid: self.members.pid(i),
            newest_incarnation: self.members.newest_incarnation(),
            network_epoch: self.network_epoch,
            network: (self.network_epoch > 0).then(|| self.network.clone()),
        }
    }

    /// The centralised reference law: every live agent's request, solved at once, each
    /// agent sent its velocity.
    fn solve_central(
        &mut self,
        step: usize,
        expected: &[(AgentId, u32)],
    ) -> Result<(), StepperError> {
        let link_err = |source| StepperError::Link { step, source };
        let until = self.clock.until(step);
        let got = self
            .link
            .collect(step as u64, expected, until)
            .map_err(link_err)?;
        let mut requests = Vec::with_capacity(expected.len());
        for &(id, _) in expected {
            let request = got.from.iter().find_map(|(a, m)| match m {
                FromAgent::Central(c) if *a == id => Some(c),
                _ => None,
            });
            match request {
                Some(r) => requests.push((id, r)),
                None => return Err(StepperError::NoCentralRequest { step, agent: id }),
            }
        }
        let ids: Vec<AgentId> = requests.iter().map(|(id, _)| *id).collect();
        let w: Vec<Vec2> = requests.iter().map(|(_, r)| r.w).collect();
        // The live agents, renumbered 0..m for the solve.
        let u = central::solve(&w, |a, b| requests[a].1.integrals.block(ids[a], ids[b]))
            .map_err(|source| StepperError::Central { step, source })?;
        for (&id, u) in ids.iter().zip(u) {
            self.link.send(id, &ToAgent::Central(u)).map_err(link_err)?;
        }
        Ok(())
    }

    /// The state after the last step (or now), with its true cost.
    pub fn final_state(&self) -> Result<FinalState, StepperError> {
        let t = self.scenario.time(self.step);
        let positions = self.world.points();
        Ok(FinalState {
            step: self.step,
            t,
            cost: true_cost(
                &self.scenario,
                self.step,
                &live(&positions, self.members.alive()),
            )?,
            target: self.scenario.target.truth(t).position,
            positions,
        })
    }

    /// Events of a step that did not complete (interrupted or failed), so they can
    /// still be logged.
    pub fn take_pending_events(&mut self) -> Vec<Event> {
        self.members.take_events()
    }

    /// Stops every agent; returns those that had to be killed.
    pub fn shut_down(&mut self) -> Result<Vec<AgentId>, StepperError> {
        self.link.shut_down().map_err(|source| StepperError::Link {
            step: self.step,
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn a_command_beyond_the_robot_is_bounded_and_said_so() {
        let s = Scenario::parse("[agents]\nstarts = [[0.0, 0.0]]\n", Path::new("s.toml")).unwrap();
        let ask = |x: f64, y: f64| Command {
            velocity: Vec2::new(x, y),
            unicycle: None,
        };
        let (c, clamped) = bound_command(ask(1e6, 0.0), &s);
        assert!(clamped);
        assert!((c.velocity - Vec2::new(s.v_max, 0.0)).norm() < 1e-12);
        let within = ask(0.1, -0.1);
        assert_eq!(bound_command(within, &s), (within, false));
        let u = Scenario::parse(
            "[agents]\nstarts = [[0.0, 0.0]]\n[dynamics]\nmodel = \"unicycle\"\n",
            Path::new("u.toml"),
        )
        .unwrap();
        let wheels = Command {
            velocity: Vec2::new(0.1, 0.0),
            unicycle: Some((0.1, 1e6)),
        };
        let (c, clamped) = bound_command(wheels, &u);
        assert!(clamped);
        let (_, w) = c.unicycle.unwrap();
        assert!(w <= u.v_max / 0.05 + 1e-12, "{w}");
    }
}
