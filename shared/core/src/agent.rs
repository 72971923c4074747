//! One agent's control step, free of any transport: the same code runs inside the
//! in-process reference engine and inside an agent process.
//!
//! Contract: a step is a fixed sequence of calls, each fed only messages.
//! 1. [`AgentCore::begin_step`] with the agent's own position and target belief;
//!    returns the [`StateMsg`] to send to the others.
//! 2. [`AgentCore::receive_states`] with the state messages heard; builds the cell
//!    and its integrals and, for TVD-D1/Dk, returns the first [`RoundMsg`] (`w_i`).
//! 3. For each of the controller's rounds, [`AgentCore::receive_round`] with the
//!    round messages heard; returns the next round's message until the last.
//! 4. [`AgentCore::command`]: the normalised velocity command.
//!
//! A message from an unknown sender, with a non-finite value or from the wrong
//! round is dropped and counted, never trusted.
//!
//! Membership: an agent heard last step and silent now, whose last position was well
//! inside the range it hears within (it cannot have moved out of range), is presumed
//! dead. It drops out of the cell and the filter by not being heard; its last position
//! stays an obstacle for the safety filter (a dead robot stops where it is) until it
//! is heard again (restarted, with a new incarnation), which is reported as a rejoin.

use crate::barrier::{self, BarrierParams, Safety};
use crate::cell::{Cell, CellError};
use crate::controller::{self, Controller};
use crate::density::{Density, DensityError};
use crate::discovery::{self, Discovery};
use crate::geom::{Arena, Mat2, Vec2};
use crate::integrals::{CellIntegrals, integrate_cell};
use crate::kcf::{CvModel, FilterError, FilterInfo, KcfState, Mat4, Measurement, Posterior, Vec4};
use crate::quadrature::Tolerance;
use crate::target::TargetBelief;
use crate::unicycle;

/// What a robot is told about itself: its coverage point and heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OwnPose {
    pub point: Vec2,
    pub heading: f64,
}

/// What a robot asks for: a single-integrator velocity for its coverage point and,
/// for a unicycle, the wheel-level `(v, omega)` it maps to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    pub velocity: Vec2,
    pub unicycle: Option<(f64, f64)>,
}

/// Where an agent's belief about the target comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum Estimation {
    /// The physics side tells it (the paper's setting).
    Told,
    /// Its own Kalman consensus filter, fed its sensor and its neighbours.
    Consensus(ConsensusConfig),
}

/// The consensus filter's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ConsensusConfig {
    /// `eps` in the consensus gain `eps / (1 + |M|_F)`.
    pub gain: f64,
    pub model: CvModel,
    /// The density's spread is `base_sigma^2 I` plus the estimate's position covariance.
    pub base_sigma: f64,
    pub prior_mean: Vec4,
    pub prior_cov: Mat4,
}

/// What the physics side hands an agent each step besides its own position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// What it is told about the target ([`Estimation::Told`]).
    Told(TargetBelief),
    /// Its own sensor's measurement, if the target was seen ([`Estimation::Consensus`]).
    Sensor(Option<Measurement>),
}

/// What an agent is configured with; the same for every agent of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentConfig {
    pub arena: Arena,
    pub controller: Controller,
    pub gain: f64,
    pub v_max: f64,
    pub density_height: f64,
    pub density_floor: f64,
    pub tolerance: Tolerance,
    /// Whom the agent hears: everyone (as in the paper), a fixed radio range, or the
    /// range that makes its cell certain.
    pub discovery: Discovery,
    pub estimation: Estimation,
    /// Barrier certificates on the command (`None`: off).
    pub safety: Option<BarrierParams>,
    /// The robot is a unicycle whose coverage point is this far ahead of its axle:
    /// the command is also mapped to `(v, omega)`.
    pub projection: Option<f64>,
    /// The step length (s): how far a neighbour can move between two steps.
    pub dt: f64,
}

/// "Here I am": the state round's message, with the filter's information when the
/// agent runs the consensus filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateMsg {
    pub sender: usize,
    pub position: Vec2,
    pub filter: Option<FilterInfo>,
}

/// A TVD-D1/Dk round's message: `u_i^(round)` (round 0 carries `w_i`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoundMsg {
    pub sender: usize,
    pub round: u32,
    pub value: Vec2,
}

/// Why an agent cannot take its step.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Cell(#[from] CellError),
    #[error("agent {agent}: bad target belief: {source}")]
    Density { agent: usize, source: DensityError },
    #[error("agent {agent}: got a {got} reading, but its estimation is {expected}")]
    Reading {
        agent: usize,
        got: &'static str,
        expected: &'static str,
    },
    #[error("agent {agent}: {source}")]
    Filter { agent: usize, source: FilterError },
    #[error("agent {agent}: {call} called out of order (phase {phase:?})")]
    OutOfOrder {
        agent: usize,
        call: &'static str,
        phase: Phase,
    },
}

/// Where the agent is in its step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Idle,
    AwaitingStates,
    AwaitingRound(u32),
    Ready,
}

/// Everything the agent computed this step, for logs and `inspect`.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentReport {
    pub id: usize,
    pub position: Vec2,
    pub cell: Cell,
    pub integrals: CellIntegrals,
    /// `w_i = -k (p_i - c_i) + c_i,t`.
    pub w: Vec2,
    /// The law's velocity before normalisation.
    pub u: Vec2,
    /// The command's velocity: `v_max g(u)`, made safe when barriers are on (before
    /// [`AgentCore::command`] is called, the unfiltered `v_max g(u)`).
    pub command: Vec2,
    /// Whether the cell is certainly the true Voronoi cell: every agent that could
    /// cut it is within the range heard (range >= twice the farthest vertex distance;
    /// see [`crate::discovery`]). Always true when everyone is heard.
    pub cell_certain: bool,
    /// Agents whose state was used this step.
    pub heard: usize,
    /// The range it heard within this step (`None`: everyone).
    pub range: Option<f64>,
    /// The range it asks for at the next step (adaptive discovery only; `None`:
    /// everyone, or not adaptive).
    pub next_range: Option<f64>,
    /// The filter's posterior this step (consensus estimation only).
    pub estimate: Option<Posterior>,
    /// What the safety filter did to the command (`None` without barriers).
    pub safety: Option<Safety>,
    /// Agents presumed dead this step (heard last step, silent now, in range).
    pub lost: Vec<usize>,
    /// Presumed-dead agents heard again this step.
    pub rejoined: Vec<usize>,
    /// Last positions of presumed-dead agents, kept as safety-filter obstacles.
    pub obstacles: Vec<(usize, Vec2)>,
}

/// Messages dropped this step, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Dropped {
    pub non_finite: usize,
    pub wrong_round: usize,
    pub unknown_sender: usize,
    /// States from agents beyond the communication radius (ignored, as a radio would).
    pub out_of_range: usize,
    /// A second state from the same sender in one step.
    pub duplicate: usize,
}

/// One agent's control logic.
#[derive(Debug, Clone)]
pub struct AgentCore {
    id: usize,
    config: AgentConfig,
    phase: Phase,
    position: Vec2,
    density: Option<Density>,
    cell: Option<Cell>,
    integrals: Option<CellIntegrals>,
    w: Vec2,
    u: Vec2,
    heard: usize,
    /// The range heard within this step (the radio's word), and the one asked for
    /// the next.
    range: Option<f64>,
    next_range: Option<f64>,
    dropped: Dropped,
    filter: Option<KcfState>,
    own_info: Option<FilterInfo>,
    estimate: Option<Posterior>,
    /// The spread of the previous step, for its rate of change.
    previous_spread: Option<Mat2>,
    heading: f64,
    /// The command sent this step.
    sent: Option<Command>,
    /// Positions heard this step, for the safety filter.
    heard_positions: Vec<Vec2>,
    safety: Option<Safety>,
    /// Who was heard at the previous step, and where.
    last_heard: Vec<(usize, Vec2)>,
    /// Agents presumed dead and their last positions (obstacles), by id.
    presumed_dead: Vec<(usize, Vec2)>,
    lost: Vec<usize>,
    rejoined: Vec<usize>,
}

impl AgentCore {
    pub fn new(id: usize, config: AgentConfig) -> Self {
        let filter = match &config.estimation {
            Estimation::Told => None,
            Estimation::Consensus(c) => Some(KcfState::new(c.prior_mean, c.prior_cov)),
        };
        AgentCore {
            filter,
            own_info: None,
            estimate: None,
            previous_spread: None,
            heading: 0.0,
            sent: None,
            heard_positions: Vec::new(),
            safety: None,
            last_heard: Vec::new(),
            presumed_dead: Vec::new(),
            lost: Vec::new(),
            rejoined: Vec::new(),
            id,
            config,
            phase: Phase::Idle,
            position: Vec2::zeros(),
            density: None,
            cell: None,
            integrals: None,
            w: Vec2::zeros(),
            u: Vec2::zeros(),
            heard: 0,
            range: None,
            next_range: None,
            dropped: Dropped::default(),
        }
    }

    pub fn id(&self) -> usize {
        self.id
    }

    /// The own position it was given this step.
    pub fn position(&self) -> Vec2 {
        self.position
    }

    pub fn config(&self) -> &AgentConfig {
        &self.config
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Messages dropped since the step began.
    pub fn dropped(&self) -> Dropped {
        self.dropped
    }

    /// The time since the agent's last step (s), for the next step's prediction and
    /// reach: the step length in lockstep; on the wall clock, the physics steps since
    /// the tick it last acted on times their length (an agent slower than the physics
    /// skips ticks).
    pub fn set_dt(&mut self, dt: f64) {
        self.config.dt = dt;
        if let Estimation::Consensus(c) = &mut self.config.estimation {
            c.model.dt = dt;
        }
    }

    /// Step 1: take the own position and reading; returns the state message.
    /// `range` is what the radio says the agent hears within this step (adaptive
    /// discovery; under a fixed radius the configured one is used, and everyone
    /// without).
    pub fn begin_step(
        &mut self,
        own: OwnPose,
        reading: &Reading,
        range: Option<f64>,
    ) -> Result<StateMsg, AgentError> {
        let position = own.point;
        self.heading = own.heading;
        self.safety = None;
        self.sent = None;
        let (density, filter) = match (reading, &self.filter) {
            (Reading::Told(belief), None) => {
                let d = belief
                    .density(self.config.density_height, self.config.density_floor)
                    .map_err(|source| AgentError::Density {
                        agent: self.id,
                        source,
                    })?;
                (Some(d), None)
            }
            (Reading::Sensor(m), Some(kcf)) => (None, Some(kcf.info(m.as_ref()))),
            (Reading::Told(_), Some(_)) => return Err(self.wrong_reading("told", "consensus")),
            (Reading::Sensor(_), None) => return Err(self.wrong_reading("sensor", "told")),
        };
        self.position = position;
        self.range = self.config.discovery.range(range);
        self.density = density;
        self.own_info = filter;
        self.estimate = None;
        self.cell = None;
        self.integrals = None;
        self.dropped = Dropped::default();
        self.phase = Phase::AwaitingStates;
        Ok(StateMsg {
            sender: self.id,
            position,
            filter,
        })
    }

    fn wrong_reading(&self, got: &'static str, expected: &'static str) -> AgentError {
        AgentError::Reading {
            agent: self.id,
            got,
            expected,
        }
    }

    /// The consensus update with the neighbours' information (sender order), and the
    /// density it induces: mean and velocity from the estimate, spread `base^2 I` plus
    /// the position covariance, the spread's rate from the previous step's.
    fn fuse(&mut self, states: &[StateMsg], neighbours: &[usize]) -> Result<Density, AgentError> {
        let Estimation::Consensus(cfg) = &self.config.estimation else {
            unreachable!("fuse is called for consensus estimation only");
        };
        let mut infos: Vec<(usize, FilterInfo)> = states
            .iter()
            .filter(|s| neighbours.contains(&s.sender))
            .filter_map(|s| s.filter.map(|f| (s.sender, f)))
            .filter(|(_, f)| f.is_finite())
            .collect();
        infos.sort_by_key(|&(id, _)| id);
        infos.dedup_by_key(|&mut (id, _)| id);
        let infos: Vec<FilterInfo> = infos.into_iter().map(|(_, f)| f).collect();
        let own = self.own_info.expect("set in begin_step");
        let kcf = self
            .filter
            .as_mut()
            .expect("consensus estimation has a filter");
        let post = kcf
            .update(&own, &infos, cfg.gain, &cfg.model)
            .map_err(|source| AgentError::Filter {
                agent: self.id,
                source,
            })?;
        let spread = Mat2::identity() * cfg.base_sigma * cfg.base_sigma + post.position_cov();
        let rate = self
            .previous_spread
            .map_or_else(Mat2::zeros, |p| (spread - p) / cfg.model.dt);
        self.previous_spread = Some(spread);
        self.estimate = Some(post);
        Density::new(
            self.config.density_height,
            self.config.density_floor,
            post.position(),
            post.velocity(),
            spread,
            rate,
        )
        .map_err(|source| AgentError::Density {
            agent: self.id,
            source,
        })
    }

    /// Step 2: build the cell from the states heard (own message ignored) and
    /// integrate; returns the first round message if the controller has rounds.
    /// The result does not depend on the order the states arrived in: they are used
    /// in sender order, so a distributed run reproduces the reference bit for bit.
    ///
    /// The states may be held by value or shared (`Arc<StateMsg>`): one state reaches
    /// every linked agent, and an in-process run need not copy it for each.
    pub fn receive_states<S: std::borrow::Borrow<StateMsg>>(
        &mut self,
        states: &[S],
    ) -> Result<Option<RoundMsg>, AgentError> {
        if self.phase != Phase::AwaitingStates {
            return Err(self.out_of_order("receive_states"));
        }
        let mut known: Vec<(usize, Vec2)> = Vec::with_capacity(states.len());
        for s in states.iter().map(|s| s.borrow()) {
            if s.sender == self.id {
                continue;
            }
            if !s.position.iter().all(|v| v.is_finite()) {
                self.dropped.non_finite += 1;
                continue;
            }
            // A fixed radio drops what is beyond it; adaptive links are symmetric (the
            // larger range of the two), so a farther state is a true one, and kept.
            if let Discovery::Radius(r) = self.config.discovery
                && (s.position - self.position).norm() > r
            {
                self.dropped.out_of_range += 1;
                continue;
            }
            known.push((s.sender, s.position));
        }
        known.sort_by_key(|&(id, _)| id);
        let before = known.len();
        known.dedup_by_key(|&mut (id, _)| id);
        self.dropped.duplicate += before - known.len();
        self.heard = known.len();
        self.heard_positions = known.iter().map(|&(_, p)| p).collect();
        self.update_membership(&known);
        let cell = self.build_cell(&known)?;
        if let Discovery::Adaptive { margin } = self.config.discovery {
            let reach = self.config.v_max * self.config.dt;
            self.next_range =
                discovery::next_range(&cell, margin, reach, self.config.arena.diameter());
        }
        if self.filter.is_some() {
            let heard: Vec<StateMsg> = states
                .iter()
                .map(|s| *s.borrow())
                .filter(|s| known.iter().any(|(id, _)| *id == s.sender))
                .collect();
            let d = self.fuse(&heard, &cell.neighbours())?;
            self.density = Some(d);
        }
        let density = self.density.as_ref().expect("set in begin_step or fused");
        let ints = integrate_cell(&cell, density, self.config.tolerance);
        let (p, k) = (self.position, self.config.gain);
        self.w = controller::tvd_w(p, &ints, k);
        self.u = match self.config.controller {
            Controller::Lloyd => controller::lloyd(p, &ints, k),
            Controller::TvdCortes => controller::tvd_cortes(p, &ints, k),
            // u^(0) = w; the central law's u is set by the engine.
            Controller::TvdD(_) | Controller::TvdCentral => self.w,
        };
        self.cell = Some(cell);
        self.integrals = Some(ints);
        match self.config.controller.rounds() {
            0 => {
                self.phase = Phase::Ready;
                Ok(None)
            }
            _ => {
                self.phase = Phase::AwaitingRound(0);
                Ok(Some(RoundMsg {
                    sender: self.id,
                    round: 0,
                    value: self.w,
                }))
            }
        }
    }

    /// The cell from the agents heard, then again from its neighbours alone: the same
    /// polygon, but its vertices no longer depend on which non-neighbours were heard
    /// (each clip rounds a little differently), so a cell built from the agents within
    /// a range equals, bit for bit, the one built from everyone when both are certain.
    fn build_cell(&self, known: &[(usize, Vec2)]) -> Result<Cell, AgentError> {
        Ok(Cell::build_canonical(
            self.id,
            self.position,
            known,
            &self.config.arena,
        )?)
    }

    /// Compares who is heard now with who was heard last step (see the module doc).
    fn update_membership(&mut self, known: &[(usize, Vec2)]) {
        self.lost.clear();
        self.rejoined.clear();
        // A live neighbour moves at most v_max dt per step, and so does this agent.
        let reach = self
            .range
            .map(|r| r - 2.0 * self.config.v_max * self.config.dt);
        for &(j, p) in &self.last_heard {
            let heard = known.iter().any(|&(k, _)| k == j);
            let in_range = reach.is_none_or(|r| (p - self.position).norm() <= r);
            if !heard && in_range {
                self.lost.push(j);
                self.presumed_dead.push((j, p));
            }
        }
        self.presumed_dead.retain(|&(j, _)| {
            let back = known.iter().any(|&(k, _)| k == j);
            if back {
                self.rejoined.push(j);
            }
            !back
        });
        self.presumed_dead.sort_by_key(|&(j, _)| j);
        self.last_heard = known.to_vec();
    }

    /// Step 3: one TVD-Dk round, `u^(r+1) = w + sum_j (dc_i/dp_j) u_j^(r)`; returns
    /// the next round's message, or `None` after the last round.
    pub fn receive_round(&mut self, msgs: &[RoundMsg]) -> Result<Option<RoundMsg>, AgentError> {
        let Phase::AwaitingRound(r) = self.phase else {
            return Err(self.out_of_order("receive_round"));
        };
        let ints = self.integrals.as_ref().expect("set in receive_states");
        let mut heard: Vec<(usize, Vec2)> = Vec::with_capacity(msgs.len());
        for m in msgs {
            if m.sender == self.id {
                continue;
            }
            if m.round != r {
                self.dropped.wrong_round += 1;
            } else if !m.value.iter().all(|v| v.is_finite()) {
                self.dropped.non_finite += 1;
            } else if !ints.dcdp.iter().any(|(j, _)| *j == m.sender) {
                // Not a Voronoi neighbour: its value would multiply a zero block.
                self.dropped.unknown_sender += 1;
            } else {
                heard.push((m.sender, m.value));
            }
        }
        self.u = controller::tvd_round(self.id, self.w, self.u, ints, |j| {
            heard.iter().find(|(k, _)| *k == j).map(|&(_, v)| v)
        });
        let next = r + 1;
        if next < self.config.controller.rounds() {
            self.phase = Phase::AwaitingRound(next);
            Ok(Some(RoundMsg {
                sender: self.id,
                round: next,
                value: self.u,
            }))
        } else {
            self.phase = Phase::Ready;
            Ok(None)
        }
    }

    /// Whom this step's rounds go to and are awaited from, when this agent took a
    /// state from each of `linked` (every agent its radio links it to), decided as each
    /// of them decides it from the same positions ([`crate::shared_edge`]), so a round
    /// value goes exactly to those that wait for it: with everyone hearing everyone,
    /// the agents it shares a Voronoi edge with (`None` when two sites coincide); under
    /// a radius, those it shares an edge with among the sites both ends hear (a
    /// superset of each end's cell neighbours). `None` (send to and await every linked
    /// agent) under adaptive discovery (an end does not know the ranges the others
    /// asked for, so not whom they hear), before the cell is built, or when a state of
    /// `linked` was not taken.
    pub fn round_peers(&self, linked: &[usize]) -> Option<Vec<usize>> {
        let cell = self.cell.as_ref()?;
        if !self
            .last_heard
            .iter()
            .map(|&(j, _)| j)
            .eq(linked.iter().copied())
        {
            return None;
        }
        let mut sites = self.last_heard.clone();
        let at = sites.partition_point(|&(j, _)| j < self.id);
        sites.insert(at, (self.id, self.position));
        let arena = &self.config.arena;
        match self.config.discovery {
            Discovery::Everyone => crate::shared_edge::round_peers(cell, &sites, arena),
            Discovery::Radius(r) => Some(crate::shared_edge::round_peers_within(
                self.id, &sites, r, arena,
            )),
            Discovery::Adaptive { .. } => None,
        }
    }

    /// For the centralised reference law only: the engine solved `u` for everyone.
    pub fn set_central_velocity(&mut self, u: Vec2) {
        self.u = u;
    }

    /// `w_i = -k (p_i - c_i) + c_i,t` this step (after `receive_states`).
    pub fn w(&self) -> Vec2 {
        self.w
    }

    /// The agent's integrals this step (after `receive_states`).
    pub fn integrals(&self) -> Option<&CellIntegrals> {
        self.integrals.as_ref()
    }

    /// Step 4: the normalised command `v_max u / (1 + |u|)`, made safe by the
    /// barrier certificates when configured (with every agent heard this step and the
    /// walls), and mapped to `(v, omega)` for a unicycle.
    pub fn command(&mut self) -> Result<Command, AgentError> {
        if self.phase != Phase::Ready {
            return Err(self.out_of_order("command"));
        }
        self.phase = Phase::Idle;
        let mut velocity = controller::normalise(self.u, self.config.v_max);
        if let Some(params) = &self.config.safety {
            // Neighbours heard, and the robots of presumed-dead ones where they stopped.
            let mut others = self.heard_positions.clone();
            others.extend(self.presumed_dead.iter().map(|&(_, p)| p));
            let cons = barrier::constraints(self.position, &others, &self.config.arena, params);
            let outcome = barrier::filter(velocity, &cons);
            velocity = outcome.velocity();
            self.safety = Some(outcome);
        }
        let cmd = Command {
            velocity,
            unicycle: self
                .config
                .projection
                .map(|l| unicycle::si_to_uni(velocity, self.heading, l)),
        };
        self.sent = Some(cmd);
        Ok(cmd)
    }

    /// What the agent computed this step.
    pub fn report(&self) -> Option<AgentReport> {
        Some(AgentReport {
            id: self.id,
            position: self.position,
            cell: self.cell.clone()?,
            integrals: self.integrals.clone()?,
            w: self.w,
            u: self.u,
            command: self.sent.map_or_else(
                || controller::normalise(self.u, self.config.v_max),
                |c| c.velocity,
            ),
            cell_certain: self.cell_certain(),
            heard: self.heard,
            range: self.range,
            next_range: self.next_range,
            estimate: self.estimate,
            safety: self.safety,
            lost: self.lost.clone(),
            rejoined: self.rejoined.clone(),
            obstacles: self.presumed_dead.clone(),
        })
    }

    /// See [`AgentReport::cell_certain`]; false before the cell is built.
    pub fn cell_certain(&self) -> bool {
        self.cell
            .as_ref()
            .is_some_and(|c| discovery::certain(c, self.range))
    }

    fn out_of_order(&self, call: &'static str) -> AgentError {
        AgentError::OutOfOrder {
            agent: self.id,
            call,
            phase: self.phase,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::barrier::BarrierParams;
    use crate::geom::Arena;

    /// Agent 0 of a lloyd run in the Robotarium arena with barriers on, told the
    /// target sits still at (1.2, 0) with the default spread (gamma = 10).
    fn core(radius: f64) -> (AgentCore, Reading) {
        let config = AgentConfig {
            arena: Arena::ROBOTARIUM,
            controller: Controller::Lloyd,
            gain: 0.9,
            v_max: 0.2,
            density_height: 1.0,
            density_floor: 1e-5,
            tolerance: Tolerance::default(),
            discovery: Discovery::Radius(radius),
            estimation: Estimation::Told,
            safety: Some(BarrierParams::default()),
            projection: None,
            dt: 0.033,
        };
        let told = TargetBelief {
            position: Vec2::new(1.2, 0.0),
            velocity: Vec2::zeros(),
            cov: Mat2::identity() * 0.05,
            cov_rate: Mat2::zeros(),
        };
        (AgentCore::new(0, config), Reading::Told(told))
    }

    fn step(a: &mut AgentCore, r: &Reading, heard: &[(usize, [f64; 2])]) -> AgentReport {
        let own = OwnPose {
            point: Vec2::new(-0.5, 0.0),
            heading: 0.0,
        };
        a.begin_step(own, r, None).unwrap();
        let states: Vec<StateMsg> = heard
            .iter()
            .map(|&(sender, [x, y])| StateMsg {
                sender,
                position: Vec2::new(x, y),
                filter: None,
            })
            .collect();
        a.receive_states(&states).unwrap();
        a.command().unwrap();
        a.report().unwrap()
    }

    #[test]
    fn a_silent_neighbour_in_range_is_presumed_dead_and_kept_as_an_obstacle() {
        let (mut a, r) = core(2.5);
        let all = [(1, [0.5, 0.0]), (2, [0.0, 0.5]), (3, [1.5, 0.0])];
        let rep = step(&mut a, &r, &all);
        assert!(rep.lost.is_empty() && rep.obstacles.is_empty());
        assert_eq!(rep.heard, 3);
        // Agent 2 falls silent: presumed dead, its last position an obstacle.
        let rep = step(&mut a, &r, &[all[0], all[2]]);
        assert_eq!(rep.lost, vec![2]);
        assert_eq!(rep.obstacles, vec![(2, Vec2::new(0.0, 0.5))]);
        assert!(!rep.cell.neighbours().contains(&2));
        // Reported once, kept until heard again.
        let rep = step(&mut a, &r, &[all[0], all[2]]);
        assert!(rep.lost.is_empty());
        assert_eq!(rep.obstacles.len(), 1);
        let rep = step(&mut a, &r, &all);
        assert_eq!(rep.rejoined, vec![2]);
        assert!(rep.obstacles.is_empty());
    }

    #[test]
    fn a_neighbour_at_the_edge_of_the_radius_may_have_left_it() {
        // Agent 3 is 2.0 m away, inside a 2.005 m radius but within 2 v_max dt of its
        // edge: when it falls silent it may simply have moved out of range.
        let (mut a, r) = core(2.005);
        step(&mut a, &r, &[(1, [0.5, 0.0]), (3, [1.5, 0.0])]);
        let rep = step(&mut a, &r, &[(1, [0.5, 0.0])]);
        assert!(rep.lost.is_empty(), "{:?}", rep.lost);
        assert!(rep.obstacles.is_empty());
    }

    #[test]
    fn the_barrier_avoids_a_presumed_dead_robot() {
        let (mut a, r) = core(2.5);
        // Agent 1 sits just ahead; the cell pulls agent 0 towards it.
        let near = [(1, [-0.33, 0.0])];
        step(&mut a, &r, &near);
        let silent = step(&mut a, &r, &[]);
        assert_eq!(silent.obstacles.len(), 1);
        assert!(
            matches!(
                silent.safety,
                Some(Safety::Filtered(_)) | Some(Safety::Fallback)
            ),
            "{:?}",
            silent.safety
        );
        // The same step for an agent that never heard of that robot is not filtered.
        let (mut fresh, r) = core(2.5);
        let alone = step(&mut fresh, &r, &[]);
        assert!(
            matches!(alone.safety, Some(Safety::Unchanged(_))),
            "{:?}",
            alone.safety
        );
        assert_ne!(alone.command, silent.command);
    }
}
