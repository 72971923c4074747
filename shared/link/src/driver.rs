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

/// The freshest message had from one sender (under network faults).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Fresh<T> {
    /// The step it was sent at.
    pub(crate) step: u64,
    pub(crate) incarnation: u32,
    pub(crate) msg: T,
}

/// What a receiver has had from its peers, for when a fault keeps the current message
/// from it.
#[derive(Debug, Clone, Default)]
struct Memory {
    /// Per sender.
    states: Vec<Option<Fresh<std::sync::Arc<StateMsg>>>>,
    /// Per sender and round (`sender * rounds + round`).
    rounds: Vec<Option<Fresh<RoundMsg>>>,
    /// Messages a fault holds, with the step from which they are usable.
    held: Vec<(u64, PeerMessage)>,
    /// The ages (steps) of the states used this step.
    ages: Vec<u64>,
}

impl Memory {
    fn state_slot(&mut self, sender: AgentId) -> &mut Option<Fresh<std::sync::Arc<StateMsg>>> {
        if self.states.len() <= sender {
            self.states.resize(sender + 1, None);
        }
        &mut self.states[sender]
    }

    fn round_slot(
        &mut self,
        sender: AgentId,
        round: usize,
        rounds: usize,
    ) -> &mut Option<Fresh<RoundMsg>> {
        let k = sender * rounds + round;
        if self.rounds.len() <= k {
            self.rounds.resize(k + 1, None);
        }
        &mut self.rounds[k]
    }
}

impl<T> Fresh<T> {
    /// Whether `(step, incarnation)` is newer than this.
    fn older_than(&self, step: u64, incarnation: u32) -> bool {
        (self.incarnation, self.step) < (incarnation, step)
    }
}

/// Files `msg` of `step` in `slot` if it is fresher than what is there.
pub(crate) fn keep_fresher<T>(
    slot: &mut Option<Fresh<T>>,
    step: u64,
    incarnation: u32,
    msg: T,
) -> bool {
    let fresher = slot
        .as_ref()
        .is_none_or(|f| f.older_than(step, incarnation));
    if fresher {
        *slot = Some(Fresh {
            step,
            incarnation,
            msg,
        });
    }
    fresher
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
                self.traffic.received(from, kind, bytes);
                self.traffic.dropped(from, reason);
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
            s.gone.extend(peers);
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
        let missing: Vec<AgentId> = s
            .linked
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
                self.send_peers(&s.linked.clone(), &msg, link)?;
                // Every linked peer not gone sends every round (a fault may keep one
                // from here, but the receiver learns that).
                s.waiting = self.awaited(&s.linked, &s.gone, s.step);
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

/// The tick's linked agents: others (than `me`) of the run of `agents`, ascending,
/// once each.
pub(crate) fn linked_of(t: &Tick, me: AgentId, agents: usize) -> Vec<AgentId> {
    let mut linked: Vec<AgentId> = t
        .linked
        .iter()
        .copied()
        .filter(|&j| j != me && j < agents)
        .collect();
    linked.sort_unstable();
    linked.dedup();
    linked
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

/// The phase a peer message's body is for (0: its state; `1 + r`: round `r`), or why
/// it is unusable: a value not finite, a position outside `arena`, a round the
/// controller (of `rounds` rounds) does not have.
pub(crate) fn body_phase(body: &PeerBody, arena: &Arena, rounds: u32) -> Result<u32, DropReason> {
    match body {
        PeerBody::State(st) => {
            let finite = st.position.iter().all(|v| v.is_finite())
                && st.filter.is_none_or(|f| f.is_finite());
            if !finite {
                return Err(DropReason::NonFinite);
            }
            if !arena.contains(st.position, 1e-9) {
                return Err(DropReason::OutsideArena);
            }
            Ok(0)
        }
        PeerBody::Round(r) => {
            if r.round >= rounds {
                return Err(DropReason::Malformed);
            }
            if !r.value.iter().all(|v| v.is_finite()) {
                return Err(DropReason::NonFinite);
            }
            Ok(1 + r.round)
        }
    }
}

/// Whether the fields an agent acts on are usable: finite, the pose inside `arena`.
pub(crate) fn tick_is_well_formed(t: &Tick, arena: &Arena) -> bool {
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::netfault::{FaultKind, NetFault};
    use coverage_core::agent::{AgentConfig, Estimation, OwnPose};
    use coverage_core::controller::Controller;
    use coverage_core::geom::{Mat2, Vec2};
    use coverage_core::quadrature::Tolerance;
    use coverage_core::target::TargetBelief;
    use std::collections::VecDeque;

    /// An agent in the Robotarium arena, told the target, under `controller` (the
    /// in-memory link's tests use it too).
    pub(crate) fn config(controller: Controller) -> AgentConfig {
        AgentConfig {
            arena: Arena::ROBOTARIUM,
            controller,
            gain: 0.9,
            v_max: 0.2,
            density_height: 1.0,
            density_floor: 1e-5,
            tolerance: Tolerance::default(),
            discovery: coverage_core::discovery::Discovery::Everyone,
            estimation: Estimation::Told,
            safety: None,
            projection: None,
            dt: 0.033,
        }
    }

    fn driver(id: AgentId, controller: Controller) -> AgentDriver {
        faulty_driver(id, controller, NetFaults::default())
    }

    fn faulty_driver(id: AgentId, controller: Controller, network: NetFaults) -> AgentDriver {
        AgentDriver::new(
            DriverConfig {
                id,
                incarnation: 0,
                pid: 0,
                agents: 4,
                arena: Arena::ROBOTARIUM,
                count_traffic: true,
                network: std::sync::Arc::new(network),
            },
            AgentCore::new(id, config(controller)),
        )
    }

    /// `kind` on every message from `from` to agent 0 in steps `steps`.
    fn from_to_0(kind: FaultKind, from: AgentId, steps: [u64; 2], ticks: u32) -> NetFaults {
        NetFaults {
            seed: 1,
            faults: vec![NetFault {
                kind,
                from: Some(vec![from]),
                to: Some(vec![0]),
                steps,
                ticks,
                jitter: 0,
                probability: 1.0,
                symmetric: false,
            }],
        }
    }

    pub(crate) fn tick(step: u64, me: AgentId, incarnation: u32) -> Tick {
        Tick {
            step,
            t: 0.0,
            pose: OwnPose {
                point: Vec2::new(-1.0 + 0.5 * me as f64, 0.1 * me as f64),
                heading: 0.0,
            },
            reading: Reading::Told(TargetBelief {
                position: Vec2::new(1.2, 0.0),
                velocity: Vec2::zeros(),
                cov: Mat2::identity() * 0.05,
                cov_rate: Mat2::zeros(),
            }),
            linked: (0..4).filter(|&j| j != me).collect(),
            range: None,
            incarnation,
            pid: 0,
            newest_incarnation: 3,
            network_epoch: 0,
            network: None,
        }
    }

    pub(crate) fn state(sender: AgentId, step: u64) -> PeerMessage {
        PeerMessage {
            step,
            incarnation: 0,
            body: PeerBody::State(std::sync::Arc::new(StateMsg {
                sender,
                position: Vec2::new(-1.0 + 0.5 * sender as f64, 0.1 * sender as f64),
                filter: None,
            })),
        }
    }

    /// A link fed by a script; what is sent is recorded. Returns `None` when the script
    /// is used up, as the in-memory link does when its queues are empty.
    #[derive(Default)]
    pub(crate) struct Script {
        pub(crate) inbound: VecDeque<Inbound>,
        pub(crate) peers: Vec<(Vec<AgentId>, PeerMessage)>,
        pub(crate) world: Vec<FromAgent>,
    }

    impl AgentLink for Script {
        fn send_peers(&mut self, to: &[AgentId], msg: &PeerMessage) -> Result<(), LinkError> {
            self.peers.push((to.to_vec(), msg.clone()));
            Ok(())
        }
        fn send_world(&mut self, msg: &FromAgent) -> Result<(), LinkError> {
            self.world.push(msg.clone());
            Ok(())
        }
        fn recv(&mut self, _wait: Wait<'_>) -> Result<Option<Inbound>, LinkError> {
            Ok(self.inbound.pop_front())
        }
        fn wire_size(&self, _kind: Kind) -> usize {
            10
        }
    }

    pub(crate) fn world(t: Tick) -> Inbound {
        Inbound::World(ToAgent::Tick(Box::new(t)), 10)
    }

    #[test]
    fn a_step_closes_when_every_linked_peer_is_heard_and_not_before() {
        let mut d = driver(0, Controller::Lloyd);
        let mut link = Script::default();
        link.inbound.extend([
            world(tick(0, 0, 0)),
            Inbound::Peer(state(1, 0), 10),
            Inbound::Peer(state(2, 0), 10),
        ]);
        advance(&mut d, &mut link).unwrap();
        assert_eq!(link.peers.len(), 1, "the state went out once");
        assert_eq!(link.peers[0].0, vec![1, 2, 3]);
        assert!(link.world.is_empty(), "agent 3 is still awaited");
        assert_eq!(
            d.wait(),
            Wait::Peers {
                step: 0,
                phase: 0,
                expected: &[3]
            }
        );
        link.inbound.push_back(Inbound::Peer(state(3, 0), 10));
        advance(&mut d, &mut link).unwrap();
        let [FromAgent::Output(out)] = link.world.as_slice() else {
            panic!("one output: {:?}", link.world);
        };
        assert_eq!(out.report.heard, 3);
        let t = out.traffic.as_ref().unwrap();
        assert_eq!(t.sent_total(Some(Kind::State)).messages, 3);
        assert_eq!(t.received_total(Some(Kind::State)).messages, 3);
        assert_eq!(t.sent_total(Some(Kind::Command)).bytes, 10);
        assert!(d.is_idle());
    }

    #[test]
    fn a_peer_the_link_calls_gone_is_not_waited_for_in_later_phases() {
        let mut d = driver(0, Controller::TvdD(2));
        let mut link = Script::default();
        link.inbound.extend([
            world(tick(0, 0, 0)),
            Inbound::Peer(state(1, 0), 10),
            Inbound::Peer(state(2, 0), 10),
            Inbound::Gone(vec![3]),
        ]);
        advance(&mut d, &mut link).unwrap();
        // Round 0 goes to every linked agent, but only 1 and 2 are awaited.
        assert_eq!(link.peers.len(), 2);
        assert_eq!(link.peers[1].0, vec![1, 2, 3]);
        assert_eq!(
            d.wait(),
            Wait::Peers {
                step: 0,
                phase: 1,
                expected: &[1, 2]
            }
        );
    }

    /// The output of the one step `link` closed.
    fn output(link: &Script) -> &StepOutput {
        let Some(FromAgent::Output(out)) = link.world.last() else {
            panic!("the step closed: {:?}", link.world);
        };
        out
    }

    #[test]
    fn a_message_lost_by_a_network_fault_is_known_lost_not_waited_for() {
        let mut d = faulty_driver(
            0,
            Controller::Lloyd,
            from_to_0(FaultKind::Partition, 2, [0, 5], 0),
        );
        let mut link = Script::default();
        link.inbound.extend([
            world(tick(0, 0, 0)),
            Inbound::Peer(state(1, 0), 10),
            Inbound::Peer(state(2, 0), 10),
            Inbound::Peer(state(3, 0), 10),
        ]);
        advance(&mut d, &mut link).unwrap();
        let out = output(&link);
        assert_eq!(out.report.heard, 2, "agent 2's state never arrived");
        let traffic = out.traffic.as_ref().unwrap();
        assert_eq!(traffic.dropped_by(DropReason::Injected), 1);
        assert!(out.lost.is_empty(), "a lost message is not a death");
    }

    #[test]
    fn a_delayed_state_is_used_at_the_step_it_is_due_and_the_freshest_otherwise() {
        // Agent 1's states to agent 0 are 2 steps late from step 1 on.
        let mut d = faulty_driver(
            0,
            Controller::Lloyd,
            from_to_0(FaultKind::Delay, 1, [1, 10], 2),
        );
        let mut link = Script::default();
        let mut ages = Vec::new();
        for step in 0..5 {
            link.inbound.extend([
                world(tick(step, 0, 0)),
                Inbound::Peer(state(1, step), 10),
                Inbound::Peer(state(2, step), 10),
                Inbound::Peer(state(3, step), 10),
            ]);
            advance(&mut d, &mut link).unwrap();
            let out = output(&link);
            assert_eq!(out.step, step);
            assert_eq!(
                out.report.heard, 3,
                "step {step}: agent 1 is used, stale or not"
            );
            ages.push((out.report.state_age_max, out.report.cell_certain));
        }
        // Step 0 on time; steps 1 and 2 use step 0's state (ages 1, 2); from step 3 on
        // the state sent 2 steps before is due (age 2).
        assert_eq!(
            ages,
            vec![(0, true), (1, false), (2, false), (2, false), (2, false)]
        );
    }

    #[test]
    fn a_tick_for_another_incarnation_stops_the_driver_naming_both() {
        let mut d = driver(1, Controller::Lloyd);
        let mut link = Script::default();
        link.inbound.push_back(world(tick(0, 1, 4)));
        let e = advance(&mut d, &mut link).unwrap_err();
        assert!(matches!(
            e,
            DriverError::Superseded {
                agent: 1,
                expected: 4,
                mine: 0,
                ..
            }
        ));
        assert_eq!(
            e.to_string(),
            "the run expects incarnation 4 of agent 1; this is incarnation 0"
        );
    }

    #[test]
    fn peer_messages_are_judged_and_bad_ones_named() {
        let mut d = driver(0, Controller::TvdD(2));
        let mut link = Script::default();
        link.inbound.extend([
            world(tick(10, 0, 0)),
            Inbound::Peer(state(1, 10), 10),
            Inbound::Peer(state(2, 10), 10),
            Inbound::Peer(state(3, 10), 10),
        ]);
        advance(&mut d, &mut link).unwrap();
        // Now collecting round 0 of step 10.
        assert_eq!(
            d.wait(),
            Wait::Peers {
                step: 10,
                phase: 1,
                expected: &[1, 2, 3]
            }
        );
        let round = |sender, step, round, value: [f64; 2], incarnation| PeerMessage {
            step,
            incarnation,
            body: PeerBody::Round(RoundMsg {
                sender,
                round,
                value: Vec2::new(value[0], value[1]),
            }),
        };
        use DropReason::*;
        assert_eq!(d.judge(&round(1, 10, 0, [0.1, 0.2], 0)), Verdict::Use);
        assert_eq!(
            d.judge(&round(9, 10, 0, [0.1, 0.2], 0)),
            Verdict::Drop(UnknownSender)
        );
        assert_eq!(
            d.judge(&round(0, 10, 0, [0.1, 0.2], 0)),
            Verdict::Drop(UnknownSender)
        );
        assert_eq!(d.judge(&round(2, 9, 0, [0.1, 0.2], 0)), Verdict::Drop(Late));
        assert_eq!(
            d.judge(&round(2, 8, 0, [0.1, 0.2], 0)),
            Verdict::Drop(StaleTick)
        );
        assert_eq!(d.judge(&state(2, 10)), Verdict::Drop(Late));
        assert_eq!(d.judge(&round(2, 10, 1, [0.1, 0.2], 0)), Verdict::Later);
        assert_eq!(d.judge(&state(2, 11)), Verdict::Later);
        assert_eq!(d.judge(&state(2, 12)), Verdict::Drop(StaleTick));
        assert_eq!(d.judge(&state(2, u64::MAX)), Verdict::Drop(StaleTick));
        assert_eq!(
            d.judge(&round(2, 10, 2, [0.1, 0.2], 0)),
            Verdict::Drop(Malformed)
        );
        assert_eq!(
            d.judge(&round(2, 10, 0, [f64::NAN, 0.2], 0)),
            Verdict::Drop(NonFinite)
        );
        let mut far = state(2, 11);
        if let PeerBody::State(s) = &mut far.body {
            std::sync::Arc::make_mut(s).position = Vec2::new(5.0, 0.0);
        }
        assert_eq!(d.judge(&far), Verdict::Drop(OutsideArena));
        // No incarnation newer than the world's newest is taken: a forged one cannot
        // make the real sender's messages stale.
        for forged in [4, u32::MAX] {
            assert_eq!(
                d.judge(&round(2, 10, 0, [0.1, 0.2], forged)),
                Verdict::Drop(UnknownIncarnation)
            );
        }
        // A newer incarnation is taken and makes the older one stale.
        d.handle(Inbound::Peer(round(2, 10, 0, [0.1, 0.2], 3), 10), &mut link)
            .unwrap();
        assert_eq!(
            d.judge(&round(2, 10, 0, [0.1, 0.2], 2)),
            Verdict::Drop(StaleIncarnation)
        );
        assert_eq!(
            d.judge(&round(2, 10, 0, [0.1, 0.2], 3)),
            Verdict::Drop(Duplicate)
        );
    }

    #[test]
    fn a_tick_that_contradicts_the_run_is_dropped_not_obeyed() {
        let mut d = driver(0, Controller::Lloyd);
        let mut link = Script::default();
        let mut sensor = tick(0, 0, 0);
        sensor.reading = Reading::Sensor(None);
        let mut far = tick(1_000_000, 0, 0);
        far.linked = vec![];
        let mut next = tick(1, 0, 0);
        next.linked = vec![];
        let mut first = tick(0, 0, 0);
        first.linked = vec![];
        link.inbound.extend([
            // A sensor reading for an agent that is told the target: dropped.
            world(sensor),
            world(first),
            // A tick a million steps ahead: dropped; the next one is taken.
            world(far),
            world(next),
        ]);
        advance(&mut d, &mut link).unwrap();
        assert_eq!(link.world.len(), 2, "steps 0 and 1 answered, nothing else");
        let FromAgent::Output(out) = &link.world[1] else {
            panic!("an output")
        };
        assert_eq!(out.step, 1);
        let t = out.traffic.as_ref().unwrap();
        assert_eq!(t.dropped_total(), 1, "the far tick, counted in step 1");
    }

    #[test]
    fn a_linked_set_without_a_peer_makes_it_unlinked() {
        let mut d = driver(0, Controller::Lloyd);
        let mut link = Script::default();
        let mut t = tick(0, 0, 0);
        t.linked = vec![1, 2];
        link.inbound.push_back(world(t));
        advance(&mut d, &mut link).unwrap();
        assert_eq!(d.judge(&state(3, 0)), Verdict::Drop(DropReason::Unlinked));
    }
}
