//! The agent-side step driver, written once for every transport: a state machine
//! around [`AgentCore`] fed the events of an [`AgentLink`] and answering through it.
//!
//! Contract, per step: a tick (own pose, reading, linked agents) starts it; the state
//! goes to every linked agent and the driver collects theirs; each of the controller's
//! rounds goes to every linked agent and is collected from those heard in the phase
//! before; then the command and the step's report go to the world. A phase closes when
//! every awaited peer's message has come or the link says the peer is gone (never on
//! the driver's own guess). Every received message is judged ([`AgentDriver`] keeps the
//! rules in [`judge`](AgentDriver::judge)); what is dropped is counted by reason, never
//! used. Messages for a later phase are kept for it.
//!
//! [`advance`] runs a driver on a link until the link has nothing more for it: a
//! blocking link (a process) returns only when the run ends; the in-memory link returns
//! whenever its queues are empty, so the reference engine interleaves many drivers.

use crate::link::{AgentLink, Inbound, LinkError, Wait};
use crate::proto::{
    AgentId, COORDINATOR, CentralRequest, FromAgent, PeerBody, PeerMessage, StepOutput, StepReport,
    Tick, ToAgent,
};
use crate::traffic::{DropReason, Kind, StepTraffic, TrafficCounter};
use coverage_core::agent::{AgentCore, AgentError, Reading, RoundMsg, StateMsg};
use coverage_core::geom::Arena;

/// Why a driver stops with an error.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    /// The agent's own computation failed (a math error, not a transport one).
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The run addresses another process or incarnation as this agent.
    #[error(
        "the run expects incarnation {expected} of agent {agent}{}; this is incarnation {mine}{}",
        pid_note(*expected_pid),
        pid_note(*my_pid)
    )]
    Superseded {
        agent: AgentId,
        expected: u32,
        expected_pid: u32,
        mine: u32,
        my_pid: u32,
    },
}

fn pid_note(pid: u32) -> String {
    if pid == 0 {
        String::new()
    } else {
        format!(" (pid {pid})")
    }
}

/// Who the driver is in its run.
#[derive(Debug, Clone, PartialEq)]
pub struct DriverConfig {
    pub id: AgentId,
    pub incarnation: u32,
    /// Its process id (0: not checked, in memory).
    pub pid: u32,
    /// Agents in the run.
    pub agents: usize,
    pub arena: Arena,
}

/// What a received peer message is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The phase being collected.
    Use,
    /// A later phase or the next step: kept.
    Later,
    Drop(DropReason),
}

/// Where the driver is in its step.
#[derive(Debug, Clone, PartialEq)]
enum Stage {
    /// Between steps: waiting for a tick.
    Idle,
    /// Collecting the peer messages of a phase.
    Collecting(StepState),
    /// Under the centralised law: waiting for the world's velocity.
    Central(StepState),
    /// The run is over.
    Stopped,
}

/// One step in progress.
#[derive(Debug, Clone, PartialEq)]
struct StepState {
    step: u64,
    /// 0: states; `1 + r`: round `r`.
    phase: u32,
    /// Linked this step: whom it sends to and takes messages from.
    linked: Vec<AgentId>,
    /// Whom it still waits for in this phase.
    waiting: Vec<AgentId>,
    /// Heard in this phase.
    heard: Vec<AgentId>,
    states: Vec<StateMsg>,
    rounds: Vec<RoundMsg>,
}

/// How [`advance`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// The link has nothing more for now (in memory only).
    Idle,
    /// A stop arrived: the run is over.
    Stopped,
}

/// One agent's driver.
#[derive(Debug, Clone)]
pub struct AgentDriver {
    config: DriverConfig,
    core: AgentCore,
    stage: Stage,
    last_step: Option<u64>,
    /// Messages for a later phase, counted when they arrived.
    early: Vec<PeerMessage>,
    /// The newest incarnation heard from each agent.
    incarnations: Vec<u32>,
    traffic: TrafficCounter,
    /// The report of the last finished step.
    last_report: Option<coverage_core::agent::AgentReport>,
}

impl AgentDriver {
    pub fn new(config: DriverConfig, core: AgentCore) -> AgentDriver {
        AgentDriver {
            incarnations: vec![0; config.agents],
            config,
            core,
            stage: Stage::Idle,
            last_step: None,
            early: Vec::new(),
            traffic: TrafficCounter::default(),
            last_report: None,
        }
    }

    pub fn id(&self) -> AgentId {
        self.config.id
    }

    pub fn is_stopped(&self) -> bool {
        self.stage == Stage::Stopped
    }

    /// Between steps (no step begun or the last one finished).
    pub fn is_idle(&self) -> bool {
        self.stage == Stage::Idle
    }

    /// The full report of the last finished step (for in-process inspection).
    pub fn last_report(&self) -> Option<&coverage_core::agent::AgentReport> {
        self.last_report.as_ref()
    }

    /// What the driver waits for now.
    pub fn wait(&self) -> Wait<'_> {
        match &self.stage {
            Stage::Idle | Stage::Stopped => Wait::Tick,
            Stage::Central(_) => Wait::World,
            Stage::Collecting(s) => Wait::Peers {
                step: s.step,
                phase: s.phase,
                expected: &s.waiting,
            },
        }
    }

    /// Takes one inbound event, answering through `link`.
    pub fn handle<L: AgentLink + ?Sized>(
        &mut self,
        event: Inbound,
        link: &mut L,
    ) -> Result<(), DriverError> {
        match event {
            Inbound::World(msg, bytes) => {
                let kind = match msg {
                    ToAgent::Tick(_) | ToAgent::Stop => Kind::Tick,
                    ToAgent::Central(_) => Kind::Command,
                };
                self.traffic.received(COORDINATOR, kind, bytes);
                self.world(msg, link)
            }
            Inbound::Peer(m, bytes) => {
                self.traffic.received(m.sender() as u32, m.kind(), bytes);
                self.peer(m, link)
            }
            Inbound::Rejected {
                from,
                kind,
                reason,
                bytes,
            } => {
                self.traffic.received(from, kind, bytes);
                self.traffic.dropped(from, reason);
                Ok(())
            }
            Inbound::Gone(peers) => {
                if let Stage::Collecting(s) = &mut self.stage {
                    s.waiting.retain(|j| !peers.contains(j));
                }
                self.close_phase_if_done(link)
            }
            Inbound::Lost { from, .. } => {
                if let Stage::Collecting(s) = &mut self.stage {
                    s.waiting.retain(|&j| j != from);
                }
                self.close_phase_if_done(link)
            }
        }
    }

    fn world<L: AgentLink + ?Sized>(
        &mut self,
        msg: ToAgent,
        link: &mut L,
    ) -> Result<(), DriverError> {
        match (msg, &self.stage) {
            (ToAgent::Stop, _) => {
                self.stage = Stage::Stopped;
                Ok(())
            }
            (ToAgent::Tick(t), Stage::Idle) => self.tick(*t, link),
            (ToAgent::Central(u), Stage::Central(_)) => {
                let Stage::Central(s) = std::mem::replace(&mut self.stage, Stage::Idle) else {
                    unreachable!("matched above");
                };
                self.core.set_central_velocity(u);
                self.finish(s, link)
            }
            // A tick within a step, or a velocity nobody asked for.
            (_, _) => {
                self.traffic.dropped(COORDINATOR, DropReason::Malformed);
                Ok(())
            }
        }
    }

    fn tick<L: AgentLink + ?Sized>(&mut self, t: Tick, link: &mut L) -> Result<(), DriverError> {
        let c = &self.config;
        if t.incarnation != c.incarnation || (t.pid != 0 && c.pid != 0 && t.pid != c.pid) {
            return Err(DriverError::Superseded {
                agent: c.id,
                expected: t.incarnation,
                expected_pid: t.pid,
                mine: c.incarnation,
                my_pid: c.pid,
            });
        }
        if !tick_is_well_formed(&t, &c.arena) {
            self.traffic.dropped(COORDINATOR, DropReason::NonFinite);
            return Ok(());
        }
        if self.last_step.is_some_and(|l| t.step <= l) {
            self.traffic.dropped(COORDINATOR, DropReason::StaleTick);
            return Ok(());
        }
        self.last_step = Some(t.step);
        let linked: Vec<AgentId> = t
            .linked
            .iter()
            .copied()
            .filter(|&j| j != c.id && j < c.agents)
            .collect();
        let state = self.core.begin_step(t.pose, &t.reading)?;
        let msg = PeerMessage {
            step: t.step,
            incarnation: c.incarnation,
            body: PeerBody::State(state),
        };
        self.send_peers(&linked, &msg, link)?;
        self.stage = Stage::Collecting(StepState {
            step: t.step,
            phase: 0,
            waiting: linked.clone(),
            linked,
            heard: Vec::new(),
            states: Vec::new(),
            rounds: Vec::new(),
        });
        self.take_early(link)
    }

    fn send_peers<L: AgentLink + ?Sized>(
        &mut self,
        to: &[AgentId],
        msg: &PeerMessage,
        link: &mut L,
    ) -> Result<(), DriverError> {
        link.send_peers(to, msg)?;
        let bytes = link.wire_size(msg.kind());
        for &j in to {
            self.traffic.sent(j as u32, msg.kind(), bytes);
        }
        Ok(())
    }

    /// Judges `m` against the phase being collected (see the module doc): what is
    /// from an unknown sender, an older incarnation, malformed, not finite, outside the
    /// arena, from a phase already over or more than a step ahead, unlinked, or a
    /// repeat is dropped; what is for a later phase is kept.
    pub fn judge(&self, m: &PeerMessage) -> Verdict {
        let Stage::Collecting(s) = &self.stage else {
            return Verdict::Later;
        };
        let c = &self.config;
        let j = m.sender();
        if j >= c.agents || j == c.id {
            return Verdict::Drop(DropReason::UnknownSender);
        }
        if m.incarnation < self.incarnations[j] {
            return Verdict::Drop(DropReason::StaleIncarnation);
        }
        let theirs = match &m.body {
            PeerBody::State(st) => {
                let finite = st.position.iter().all(|v| v.is_finite())
                    && st.filter.is_none_or(|f| f.is_finite());
                if !finite {
                    return Verdict::Drop(DropReason::NonFinite);
                }
                if !c.arena.contains(st.position, 1e-9) {
                    return Verdict::Drop(DropReason::OutsideArena);
                }
                0
            }
            PeerBody::Round(r) => {
                if r.round >= self.core.config().controller.rounds() {
                    return Verdict::Drop(DropReason::Malformed);
                }
                if !r.value.iter().all(|v| v.is_finite()) {
                    return Verdict::Drop(DropReason::NonFinite);
                }
                1 + r.round
            }
        };
        if m.step < s.step || (m.step == s.step && theirs < s.phase) {
            return Verdict::Drop(DropReason::StaleTick);
        }
        // Nobody can be more than one step ahead: the next tick comes only after every
        // command of this one.
        if m.step > s.step + 1 {
            return Verdict::Drop(DropReason::StaleTick);
        }
        if m.step > s.step || theirs > s.phase {
            return Verdict::Later;
        }
        if !s.linked.contains(&j) {
            return Verdict::Drop(DropReason::Unlinked);
        }
        if s.heard.contains(&j) {
            return Verdict::Drop(DropReason::Duplicate);
        }
        Verdict::Use
    }

    /// Early messages kept at most: a state and every round from every agent, twice.
    fn early_cap(&self) -> usize {
        2 * (self.core.config().controller.rounds() as usize + 2) * self.config.agents
    }

    fn peer<L: AgentLink + ?Sized>(
        &mut self,
        m: PeerMessage,
        link: &mut L,
    ) -> Result<(), DriverError> {
        self.take(m);
        self.close_phase_if_done(link)
    }

    /// Judges and files one message.
    fn take(&mut self, m: PeerMessage) {
        let j = m.sender();
        match self.judge(&m) {
            Verdict::Use => {
                self.incarnations[j] = m.incarnation;
                let Stage::Collecting(s) = &mut self.stage else {
                    unreachable!("judge uses only while collecting");
                };
                s.heard.push(j);
                s.waiting.retain(|&k| k != j);
                match m.body {
                    PeerBody::State(st) => s.states.push(st),
                    PeerBody::Round(r) => s.rounds.push(r),
                }
            }
            Verdict::Later if self.early.len() < self.early_cap() => self.early.push(m),
            Verdict::Later => self.traffic.dropped(j as u32, DropReason::Malformed),
            Verdict::Drop(reason) => {
                tracing::debug!(from = j, reason = reason.name(), "dropped a peer message");
                self.traffic.dropped(j as u32, reason)
            }
        }
    }

    /// Re-judges the messages kept for later against the phase now collected.
    fn take_early<L: AgentLink + ?Sized>(&mut self, link: &mut L) -> Result<(), DriverError> {
        for m in std::mem::take(&mut self.early) {
            self.take(m);
        }
        self.close_phase_if_done(link)
    }

    fn close_phase_if_done<L: AgentLink + ?Sized>(
        &mut self,
        link: &mut L,
    ) -> Result<(), DriverError> {
        let done = matches!(&self.stage, Stage::Collecting(s) if s.waiting.is_empty());
        if !done {
            return Ok(());
        }
        let Stage::Collecting(mut s) = std::mem::replace(&mut self.stage, Stage::Idle) else {
            unreachable!("checked above");
        };
        let next = if s.phase == 0 {
            let states = std::mem::take(&mut s.states);
            self.core.receive_states(&states)?
        } else {
            let rounds = std::mem::take(&mut s.rounds);
            self.core.receive_round(&rounds)?
        };
        if s.phase == 0
            && self.core.config().controller == coverage_core::controller::Controller::TvdCentral
        {
            let request = CentralRequest {
                step: s.step,
                position: self.core.position(),
                w: self.core.w(),
                integrals: self.core.integrals().cloned().expect("integrated"),
            };
            link.send_world(&FromAgent::Central(Box::new(request)))?;
            self.stage = Stage::Central(s);
            return Ok(());
        }
        match next {
            None => self.finish(s, link),
            Some(round) => {
                let msg = PeerMessage {
                    step: s.step,
                    incarnation: self.config.incarnation,
                    body: PeerBody::Round(round),
                };
                self.send_peers(&s.linked.clone(), &msg, link)?;
                // Only peers heard in the phase before are waited for.
                s.waiting = std::mem::take(&mut s.heard);
                s.phase += 1;
                self.stage = Stage::Collecting(s);
                self.take_early(link)
            }
        }
    }

    fn finish<L: AgentLink + ?Sized>(
        &mut self,
        s: StepState,
        link: &mut L,
    ) -> Result<(), DriverError> {
        let command = self.core.command()?;
        let report = self.core.report().expect("a complete step has a report");
        self.traffic
            .sent(COORDINATOR, Kind::Command, link.wire_size(Kind::Command));
        let traffic: StepTraffic =
            self.traffic
                .take(s.step, self.config.id as u32, self.config.incarnation);
        for &p in &report.lost {
            tracing::info!(
                step = s.step,
                peer = p,
                "presumed peer {p} dead: heard last step, silent now"
            );
        }
        for &p in &report.rejoined {
            tracing::info!(step = s.step, peer = p, "peer {p} is back");
        }
        let output = StepOutput {
            step: s.step,
            incarnation: self.config.incarnation,
            command,
            report: StepReport::of(&report),
            lost: report.lost.clone(),
            rejoined: report.rejoined.clone(),
            traffic: Some(traffic),
        };
        self.last_report = Some(report);
        self.stage = Stage::Idle;
        link.send_world(&FromAgent::Output(Box::new(output)))?;
        Ok(())
    }
}

/// Whether the fields an agent acts on are usable: finite, the pose inside `arena`.
fn tick_is_well_formed(t: &Tick, arena: &Arena) -> bool {
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    let reading = match &t.reading {
        Reading::Told(b) => {
            finite(b.position.as_slice())
                && finite(b.velocity.as_slice())
                && finite(b.cov.as_slice())
                && finite(b.cov_rate.as_slice())
        }
        Reading::Sensor(Some(m)) => finite(m.z.as_slice()) && finite(m.r.as_slice()),
        Reading::Sensor(None) => true,
    };
    t.t.is_finite()
        && t.pose.heading.is_finite()
        && reading
        && arena.contains(t.pose.point, 1e-9)
        && t.pose.point.iter().all(|v| v.is_finite())
}

/// Runs `driver` on `link` until the link has nothing more for it now ([`Progress::Idle`],
/// in memory) or the run is over ([`Progress::Stopped`]).
pub fn advance<L: AgentLink + ?Sized>(
    driver: &mut AgentDriver,
    link: &mut L,
) -> Result<Progress, DriverError> {
    loop {
        if driver.is_stopped() {
            return Ok(Progress::Stopped);
        }
        let Some(event) = link.recv(driver.wait())? else {
            return Ok(Progress::Idle);
        };
        driver.handle(event, link)?;
    }
}
