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
//! Network faults ([`crate::netfault`]) are applied here, at the receiving end, to each
//! message the phase would use: a lost one is counted `injected` and not waited for; a
//! held one is not waited for either, and becomes usable at the tick of the step it is
//! due (or, overtaken by a later one of its sender, is dropped `injected`); a fault's
//! copy of a message is dropped `injected`. A receiver keeps, per sender, the freshest
//! state and round value it has had (with the step it was sent at; always, so faults
//! added to a live run find it); when a linked peer's message of a phase is lost or
//! held, it uses that one, and under network faults reports the ages of the states it
//! used (a cell built on a stale state is not certain). A lost message is never a
//! death: only the link's or the world's word is.
//!
//! [`advance`] runs a driver on a link until the link has nothing more for it: a
//! blocking link (a process) returns only when the run ends; the in-memory link returns
//! whenever its queues are empty, so the reference engine interleaves many drivers.

use crate::link::{AgentLink, Inbound, LinkError, Wait};
use crate::netfault::{Fate, NetFaults};
use crate::proto::{
    AgentId, COORDINATOR, CentralRequest, FromAgent, PeerBody, PeerMessage, StepOutput, StepReport,
    Tick, ToAgent,
};
use crate::traffic::{DropReason, Kind, StepTraffic, TrafficCounter};
use coverage_core::agent::{AgentCore, AgentError, Reading, RoundMsg, StateMsg};
use coverage_core::geom::Arena;

mod checks;
mod fresh;

pub(crate) use checks::{body_phase, linked_of, tick_is_well_formed};
use fresh::Memory;
pub(crate) use fresh::{Fresh, keep_fresher};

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
    /// Whether to count traffic and report it each step (off for a link without a
    /// wire, whose counts would mean nothing).
    pub count_traffic: bool,
    /// The run's network faults (none: every message is delivered as it comes).
    pub network: std::sync::Arc<NetFaults>,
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
    /// Whom the rounds go to and are awaited from, when both ends decide it alike
    /// ([`AgentCore::round_peers`]: everyone hearing everyone or a radius, every state
    /// taken, no peer gone, no network faults); `None`: every linked agent.
    round_to: Option<Vec<AgentId>>,
    /// Whom it still waits for in this phase, ascending.
    waiting: Vec<AgentId>,
    /// Peers the link or the world said are gone this step: not awaited again.
    gone: Vec<AgentId>,
    /// Heard in this phase, by agent id (a mask: judged once per message).
    heard: Vec<bool>,
    /// Paused by a network fault: it computes nothing and sends nothing, and takes
    /// (and drops) what its peers send it, phase by phase, so nothing piles up.
    paused: bool,
    /// Shared with the sender's other recipients (see [`PeerBody::State`]).
    states: Vec<std::sync::Arc<StateMsg>>,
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
    /// The buffer `early` is swapped with while it is re-judged (keeps both allocations).
    rejudge: Vec<PeerMessage>,
    /// What it had from its peers.
    memory: Memory,
    /// The newest incarnation heard from each agent.
    incarnations: Vec<u32>,
    /// The newest incarnation the world has started of any agent (from the last tick).
    newest_incarnation: u32,
    traffic: TrafficCounter,
    /// The report of the last finished step.
    last_report: Option<coverage_core::agent::AgentReport>,
    /// Its digest as sent (what a paused step repeats).
    last_digest: Option<StepReport>,
}

impl AgentDriver {
    pub fn new(config: DriverConfig, core: AgentCore) -> AgentDriver {
        let traffic = if config.count_traffic {
            TrafficCounter::default()
        } else {
            TrafficCounter::off()
        };
        AgentDriver {
            incarnations: vec![0; config.agents],
            newest_incarnation: 0,
            config,
            core,
            stage: Stage::Idle,
            last_step: None,
            early: Vec::new(),
            rejudge: Vec::new(),
            memory: Memory::default(),
            traffic,
            last_report: None,
            last_digest: None,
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
                    ToAgent::Tick(_) | ToAgent::Stop | ToAgent::Gone { .. } => Kind::Tick,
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
                self.traffic.rejected(from, kind, reason, bytes);
                Ok(())
            }
            Inbound::Gone(peers) => self.peers_gone(None, peers, link),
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
            (ToAgent::Gone { step, peers }, _) => self.peers_gone(Some(step), peers, link),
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

    /// `peers` will not send in this step (`step`: the one the word is about, if it
    /// says): not awaited now, nor in the step's later phases.
    fn peers_gone<L: AgentLink + ?Sized>(
        &mut self,
        step: Option<u64>,
        peers: Vec<AgentId>,
        link: &mut L,
    ) -> Result<(), DriverError> {
        if let Stage::Collecting(s) = &mut self.stage
            && step.is_none_or(|n| n == s.step)
        {
            s.waiting.retain(|j| !peers.contains(j));
            // A word repeats the names of the words before it.
            s.gone.extend(peers);
            s.gone.sort_unstable();
            s.gone.dedup();
        }
        self.close_phase_if_done(link)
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
        // Lockstep moves by one step at a time, and the reading must be of the kind
        // this agent's estimation takes: a tick that contradicts the run is dropped and
        // counted, never obeyed.
        let skips = self.last_step.is_some_and(|l| t.step != l + 1);
        let consensus = matches!(
            self.core.config().estimation,
            coverage_core::agent::Estimation::Consensus(_)
        );
        let wrong_reading = matches!(t.reading, Reading::Sensor(_)) != consensus;
        if skips || wrong_reading {
            self.traffic.dropped(COORDINATOR, DropReason::Malformed);
            return Ok(());
        }
        self.last_step = Some(t.step);
        self.newest_incarnation = t.newest_incarnation;
        if let Some(network) = &t.network {
            // From this step on (faults added live begin here).
            self.config.network = network.clone();
        }
        let c = &self.config;
        if self.config.network.paused(c.id, t.step) {
            let linked = self.linked_of(&t);
            self.stage = Stage::Collecting(StepState {
                step: t.step,
                phase: 0,
                waiting: self.awaited(&linked, &[], t.step),
                gone: Vec::new(),
                heard: vec![false; self.config.agents],
                paused: true,
                states: Vec::new(),
                rounds: Vec::new(),
                round_to: None,
                linked,
            });
            return self.take_early(link);
        }
        let linked = self.linked_of(&t);
        let state = self.core.begin_step(t.pose, &t.reading, t.range)?;
        let msg = PeerMessage {
            step: t.step,
            incarnation: c.incarnation,
            body: PeerBody::State(std::sync::Arc::new(state)),
        };
        self.release_held(t.step);
        self.send_peers(&linked, &msg, link)?;
        self.stage = Stage::Collecting(StepState {
            step: t.step,
            phase: 0,
            waiting: self.awaited(&linked, &[], t.step),
            paused: false,
            gone: Vec::new(),
            heard: vec![false; self.config.agents],
            states: Vec::with_capacity(linked.len()),
            rounds: Vec::with_capacity(linked.len()),
            round_to: None,
            linked,
        });
        self.take_early(link)
    }

    fn linked_of(&self, t: &Tick) -> Vec<AgentId> {
        linked_of(t, self.config.id, self.config.agents)
    }

    /// Whom a phase of `step` awaits: every linked peer not gone and not paused (a
    /// paused peer sends nothing).
    fn awaited(&self, linked: &[AgentId], gone: &[AgentId], step: u64) -> Vec<AgentId> {
        let network = &self.config.network;
        linked
            .iter()
            .copied()
            .filter(|&j| !gone.contains(&j) && !network.paused(j, step))
            .collect()
    }

    fn send_peers<L: AgentLink + ?Sized>(
        &mut self,
        to: &[AgentId],
        msg: &PeerMessage,
        link: &mut L,
    ) -> Result<(), DriverError> {
        send_counted(link, &mut self.traffic, to, msg)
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
        let theirs = match body_phase(&m.body, &c.arena, self.core.config().controller.rounds()) {
            Ok(phase) => phase,
            Err(reason) => return Verdict::Drop(reason),
        };
        if m.step < s.step || (m.step == s.step && theirs < s.phase) {
            // Honest lateness is at most a step old; anything older was never sent by
            // a peer of this run in time.
            return Verdict::Drop(if m.step + 1 >= s.step {
                DropReason::Late
            } else {
                DropReason::StaleTick
            });
        }
        // Nobody can be more than one step ahead: the next tick comes only after every
        // command of this one.
        if m.step > s.step + 1 {
            return Verdict::Drop(DropReason::StaleTick);
        }
        if m.step > s.step || theirs > s.phase {
            return Verdict::Later;
        }
        // Judged only for this step's messages: the next step's tick may raise it.
        if m.incarnation > self.newest_incarnation {
            return Verdict::Drop(DropReason::UnknownIncarnation);
        }
        // `linked` is ascending (the tick's order, filtered).
        if s.linked.binary_search(&j).is_err() {
            return Verdict::Drop(DropReason::Unlinked);
        }
        if s.heard[j] {
            return Verdict::Drop(DropReason::Duplicate);
        }
        Verdict::Use
    }

    /// Early messages kept at most from one sender: what an honest peer can send
    /// ahead (this step's remaining rounds, the next step's state and rounds). Per
    /// sender, so junk under one name cannot crowd out another's messages.
    fn early_cap(&self) -> usize {
        2 * (self.core.config().controller.rounds() as usize + 1)
    }

    fn peer<L: AgentLink + ?Sized>(
        &mut self,
        m: PeerMessage,
        link: &mut L,
    ) -> Result<(), DriverError> {
        self.take(m);
        self.close_phase_if_done(link)
    }

    /// Judges and files one message; one the phase would use meets its network fate.
    fn take(&mut self, m: PeerMessage) {
        let j = m.sender();
        match self.judge(&m) {
            Verdict::Use if matches!(&self.stage, Stage::Collecting(s) if s.paused) => {
                // Sent to it while a fault paused it: taken off the queue, dropped.
                self.traffic.dropped(j as u32, DropReason::Injected);
                if let Stage::Collecting(s) = &mut self.stage
                    && let Ok(k) = s.waiting.binary_search(&j)
                {
                    s.waiting.remove(k);
                }
            }
            Verdict::Use => {
                let fate = if self.config.network.is_empty() {
                    Fate::Deliver
                } else {
                    self.config
                        .network
                        .fate(j, self.config.id, m.step, m.phase())
                };
                let Stage::Collecting(s) = &mut self.stage else {
                    unreachable!("judge uses only while collecting");
                };
                // Heard, lost or held: not awaited any more in this phase.
                if let Ok(k) = s.waiting.binary_search(&j) {
                    s.waiting.remove(k);
                }
                match fate {
                    Fate::Lose => self.traffic.dropped(j as u32, DropReason::Injected),
                    Fate::Hold { until } => self.memory.held.push((until, m)),
                    Fate::Deliver | Fate::Duplicate => {
                        self.incarnations[j] = m.incarnation;
                        s.heard[j] = true;
                        let copy = (fate == Fate::Duplicate).then(|| m.clone());
                        match m.body {
                            PeerBody::State(st) => s.states.push(st),
                            PeerBody::Round(r) => s.rounds.push(r),
                        }
                        if let Some(copy) = copy {
                            // The copy arrives after it: a repeat the fault made.
                            self.traffic.received(j as u32, copy.kind(), 0);
                            self.traffic.dropped(j as u32, DropReason::Injected);
                        }
                    }
                }
            }
            Verdict::Later => {
                let kept = self.early.iter().filter(|k| k.sender() == j).count();
                if kept < self.early_cap() {
                    self.early.push(m);
                } else {
                    self.traffic.dropped(j as u32, DropReason::Malformed);
                }
            }
            Verdict::Drop(reason) => {
                tracing::debug!(from = j, reason = reason.name(), "dropped a peer message");
                self.traffic.dropped(j as u32, reason)
            }
        }
    }

    /// At the tick of `step`: what a fault held until now becomes what the receiver
    /// has from its sender, unless it already has something fresher (then it is late).
    fn release_held(&mut self, step: u64) {
        if self.memory.held.is_empty() {
            return;
        }
        let rounds = self.core.config().controller.rounds() as usize;
        let held = std::mem::take(&mut self.memory.held);
        for (until, m) in held {
            if until > step {
                self.memory.held.push((until, m));
                continue;
            }
            let j = m.sender();
            if m.incarnation < self.incarnations[j] {
                self.traffic.dropped(j as u32, DropReason::StaleIncarnation);
                continue;
            }
            let fresher = match m.body {
                PeerBody::State(st) => {
                    keep_fresher(self.memory.state_slot(j), m.step, m.incarnation, st)
                }
                PeerBody::Round(r) => {
                    let slot = self.memory.round_slot(j, r.round as usize, rounds);
                    keep_fresher(slot, m.step, m.incarnation, r)
                }
            };
            if !fresher {
                // Overtaken by a later message of its sender (reordered).
                self.traffic.dropped(j as u32, DropReason::Injected);
            }
        }
    }

    /// At the close of a phase of `s`: files what was heard as the freshest from its
    /// sender (always, so that faults added to a live run find a memory), and adds,
    /// for every linked peer not heard and not gone, the freshest it has (with its age,
    /// for states); without network faults every linked peer not gone was heard.
    fn fill_from_memory(&mut self, s: &mut StepState) {
        let rounds = self.core.config().controller.rounds() as usize;
        let peers = if s.phase == 0 {
            &s.linked
        } else {
            s.round_to.as_ref().unwrap_or(&s.linked)
        };
        let missing: Vec<AgentId> = peers
            .iter()
            .copied()
            .filter(|&j| !s.heard[j] && !s.gone.contains(&j))
            .collect();
        let (memory, incarnations) = (&mut self.memory, &self.incarnations);
        if s.phase == 0 {
            memory.ages.clear();
            for st in &s.states {
                let j = st.sender;
                keep_fresher(memory.state_slot(j), s.step, incarnations[j], st.clone());
                memory.ages.push(0);
            }
            for j in missing {
                if let Some(f) = memory.state_slot(j)
                    && f.incarnation >= incarnations[j]
                {
                    s.states.push(f.msg.clone());
                    let age = s.step - f.step;
                    memory.ages.push(age);
                }
            }
        } else {
            let r = (s.phase - 1) as usize;
            for m in &s.rounds {
                let j = m.sender;
                keep_fresher(memory.round_slot(j, r, rounds), s.step, incarnations[j], *m);
            }
            for j in missing {
                if let Some(f) = memory.round_slot(j, r, rounds)
                    && f.incarnation >= incarnations[j]
                {
                    s.rounds.push(f.msg);
                }
            }
        }
    }

    /// Re-judges the messages kept for later against the phase now collected.
    fn take_early<L: AgentLink + ?Sized>(&mut self, link: &mut L) -> Result<(), DriverError> {
        std::mem::swap(&mut self.early, &mut self.rejudge);
        let mut kept = std::mem::take(&mut self.rejudge);
        for m in kept.drain(..) {
            self.take(m);
        }
        self.rejudge = kept;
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
        if s.paused {
            if s.phase < self.core.config().controller.rounds() {
                s.phase += 1;
                s.waiting = self.awaited(&s.linked, &s.gone, s.step);
                self.stage = Stage::Collecting(s);
                return self.take_early(link);
            }
            return self.sit_out(s.step, link);
        }
        self.fill_from_memory(&mut s);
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
                if s.phase == 0 && s.gone.is_empty() && self.config.network.is_empty() {
                    // Every peer heard, none gone: each end decides alike whom the
                    // rounds concern (see `round_to`).
                    s.round_to = self.core.round_peers(&s.linked);
                }
                let to = s.round_to.clone().unwrap_or_else(|| s.linked.clone());
                self.send_peers(&to, &msg, link)?;
                // Every peer the rounds concern, not gone, sends every round (a fault
                // may keep one from here, but the receiver learns that).
                s.waiting = self.awaited(&to, &s.gone, s.step);
                s.heard.iter_mut().for_each(|h| *h = false);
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
        let traffic: Option<StepTraffic> = (!self.traffic.is_off()).then(|| {
            self.traffic
                .take(s.step, self.config.id as u32, self.config.incarnation)
        });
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
        let mut digest = StepReport::of(&report);
        let ages = &self.memory.ages;
        if !self.config.network.is_empty() && !ages.is_empty() {
            let max = ages.iter().copied().max().unwrap_or(0);
            digest.state_age_max = u32::try_from(max).unwrap_or(u32::MAX);
            digest.state_age_mean = ages.iter().sum::<u64>() as f64 / ages.len() as f64;
            // Built on where a neighbour was, not where it is.
            digest.cell_certain &= max == 0;
        }
        self.last_digest = Some(digest);
        let output = StepOutput {
            step: s.step,
            incarnation: self.config.incarnation,
            command,
            report: digest,
            lost: report.lost.clone(),
            rejoined: report.rejoined.clone(),
            traffic,
        };
        self.last_report = Some(report);
        self.stage = Stage::Idle;
        link.send_world(&FromAgent::Output(Box::new(output)))?;
        Ok(())
    }
}

impl AgentDriver {
    /// The end of a step a network fault pauses this agent for (its peers' messages
    /// taken and dropped): it computed nothing and sent no peer anything; its robot is
    /// told to stand still, and the world hears it as ever (so a pause never looks like
    /// a hang).
    fn sit_out<L: AgentLink + ?Sized>(
        &mut self,
        step: u64,
        link: &mut L,
    ) -> Result<(), DriverError> {
        let command = coverage_core::agent::Command {
            velocity: coverage_core::geom::Vec2::zeros(),
            unicycle: self.core.config().projection.map(|_| (0.0, 0.0)),
        };
        self.traffic
            .sent(COORDINATOR, Kind::Command, link.wire_size(Kind::Command));
        let (id, incarnation) = (self.config.id as u32, self.config.incarnation);
        let traffic = (!self.traffic.is_off()).then(|| self.traffic.take(step, id, incarnation));
        let output = StepOutput {
            step,
            incarnation,
            command,
            report: StepReport::paused(self.last_digest.as_ref()),
            lost: Vec::new(),
            rejoined: Vec::new(),
            traffic,
        };
        link.send_world(&FromAgent::Output(Box::new(output)))?;
        Ok(())
    }
}

/// Sends `msg` to `to` over `link`, counting each copy as sent.
pub(crate) fn send_counted<L: AgentLink + ?Sized>(
    link: &mut L,
    traffic: &mut TrafficCounter,
    to: &[AgentId],
    msg: &PeerMessage,
) -> Result<(), DriverError> {
    link.send_peers(to, msg)?;
    let bytes = link.wire_size(msg.kind());
    for &j in to {
        traffic.sent(j as u32, msg.kind(), bytes);
    }
    Ok(())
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

#[cfg(test)]
pub(crate) mod tests;
