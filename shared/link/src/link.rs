//! The link contract: what a transport does for each end of a run, over domain types.
//! The agent-side driver ([`crate::driver`]) and the world-side stepper
//! (`coverage_sim::stepper`) are written once against these traits; a transport is one
//! implementation of each (in memory: [`crate::memory`]; iceoryx2: `coverage_ipc`).
//!
//! Liveness is part of the contract: a waiting end never guesses a peer's death from
//! silence. The agent's link answers a wait for peers with [`Inbound::Gone`] (or the
//! world's [`ToAgent::Gone`](crate::proto::ToAgent::Gone)) only when it knows an awaited
//! peer will not send; the world's link reports exits, hung agents and broken waits
//! with a reason ([`Missing`], [`Collected::stalled`]).
//!
//! Network faults are not a link's business: the receiving driver decides each peer
//! message's fate ([`crate::netfault`]), so every transport carries them the same way.

use crate::proto::{AgentId, FromAgent, PeerMessage, ToAgent};
use crate::traffic::{DropReason, Kind};
use std::time::Instant;

/// Why a link failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// SIGINT or SIGTERM arrived while waiting.
    #[error("termination requested (SIGINT or SIGTERM)")]
    Terminated,
    /// The world side of the run is gone (its process died without a word).
    #[error("the coordinator of run `{0}` is gone")]
    CoordinatorGone(String),
    /// The transport failed; `what` says at which operation.
    #[error("{what}")]
    Transport {
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The channel to one agent is damaged (its shared memory, say): that agent can no
    /// longer be reached, the others can.
    #[error("the channel to agent {agent} is damaged: {what}")]
    Damaged { agent: AgentId, what: String },
    /// The transport cannot carry this message.
    #[error("this transport does not carry {0}")]
    Unsupported(&'static str),
    /// Starting or stopping an agent failed.
    #[error("{0}")]
    Fleet(String),
    /// An agent run inside the link (in memory) failed.
    #[error("agent {agent}: {source}")]
    Agent {
        agent: AgentId,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

impl LinkError {
    /// A transport failure at `what`, keeping its source.
    pub fn transport<E: std::error::Error + Send + Sync + 'static>(
        what: impl Into<String>,
    ) -> impl FnOnce(E) -> LinkError {
        let what = what.into();
        move |e| LinkError::Transport {
            what,
            source: Box::new(e),
        }
    }
}

/// What an agent is waiting for, so its link reads the right source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wait<'a> {
    /// The next tick (between steps).
    Tick,
    /// Peer messages of phase `phase` (0: states, `1 + r`: round `r`) of `step` from
    /// the agents of `expected`.
    Peers {
        step: u64,
        phase: u32,
        expected: &'a [AgentId],
    },
    /// The world's answer within a step (the centralised law's velocity).
    World,
    /// Anything, until the instant (the wall clock: an agent takes what comes until
    /// its loop's next turn, then acts on the freshest). `None` once it passes.
    Until(Instant),
}

/// What an agent's link hands it.
// Peer messages are the hot path and are moved, not stored: boxing would cost an
// allocation per message for nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Inbound {
    /// From the world, with its size on the wire.
    World(ToAgent, usize),
    /// From a peer, with its size on the wire.
    Peer(PeerMessage, usize),
    /// A message the transport could not take (another run, undecodable, unknown
    /// kind): counted as received and dropped, never used.
    Rejected {
        from: u32,
        kind: Kind,
        reason: DropReason,
        bytes: usize,
    },
    /// These awaited peers will not send in the phase waited for.
    Gone(Vec<AgentId>),
}

/// An agent's end of a run.
pub trait AgentLink {
    /// Sends `msg` to each agent of `to`.
    fn send_peers(&mut self, to: &[AgentId], msg: &PeerMessage) -> Result<(), LinkError>;
    /// Sends `msg` to the world.
    fn send_world(&mut self, msg: &FromAgent) -> Result<(), LinkError>;
    /// The next inbound event for `wait`. A blocking link sleeps until there is one; a
    /// link that does not block (in memory) returns `None` when there is none yet.
    fn recv(&mut self, wait: Wait<'_>) -> Result<Option<Inbound>, LinkError>;
    /// Bytes one message of `kind` takes on this link (0 when nothing is encoded).
    fn wire_size(&self, kind: Kind) -> usize;
}

/// How an agent joined or left, as the world's link reports it.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkEvent {
    /// A tool asked to kill `agent` (raw, unchecked), restarting it `restart_after`
    /// steps later if given.
    KillRequest {
        agent: u64,
        restart_after: Option<u32>,
    },
    /// A tool sent a request the link does not know.
    BadRequest { agent: u64, detail: String },
    /// A tool asks to add a network fault to the live run, from the next step on for
    /// `fault.steps[1]` steps (`fault.steps[0]` is 0; raw, unchecked).
    NetRequest(crate::netfault::NetFault),
    /// An agent started from outside asks to join as `incarnation`.
    Join(JoinRequest),
    /// One that cannot be admitted at all (not an agent process of this run).
    Refused { agent: AgentId, detail: String },
    /// The agent's process is gone (`status` says how).
    Exited { agent: AgentId, status: String },
    /// The machine the agent runs on is gone (its host daemon died, or the network to
    /// it was cut): the agent is out, whatever its process does.
    HostLost { agent: AgentId, host: String },
}

/// An agent started from outside that asks to join.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JoinRequest {
    pub agent: AgentId,
    pub incarnation: u32,
    pub pid: u32,
}

/// The outcome of starting an agent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Start {
    /// It runs and takes ticks; `pid` is its process (0 in memory).
    Ready { pid: u32 },
    /// It did not come up; why.
    Failed(String),
}

/// What a collection gathered: the messages of the awaited agents for the step, the
/// agents that will not send (with why), and what the world's end took off its queue
/// (for its traffic counts).
#[derive(Debug, Default)]
pub struct Collected {
    pub from: Vec<(AgentId, FromAgent)>,
    pub missing: Vec<(AgentId, Missing)>,
    /// Every command taken, by sender, with its size on the wire.
    pub received: Vec<(AgentId, usize)>,
    /// Commands taken but not used (a finished step, an old incarnation, a repeat).
    pub dropped: Vec<AgentId>,
    /// What the world's end sent during the collection (the word that a peer is gone),
    /// by recipient, with its size on the wire.
    pub sent: Vec<(AgentId, usize)>,
    /// Agents alive and waiting, with every agent they could wait for answered or out,
    /// for the health window: a message they wait for will never come (lost on the
    /// way). They were told to go on without it.
    pub stalled: Vec<AgentId>,
    /// The wall clock only: step reports of current members not attached to an output
    /// of this gathering (their output came in an earlier one), to be counted all the
    /// same.
    pub reports: Vec<crate::traffic::StepTraffic>,
    /// The wall clock only: when each output in `from` arrived.
    pub arrivals: Vec<(AgentId, Instant)>,
}

/// Why an awaited agent sent nothing for a step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Missing {
    /// Its process exited (how).
    Exited(String),
    /// Alive but without a sign of life for this long: hung (stopped, or stuck). The
    /// link has killed it and told the others it is gone.
    Hung(std::time::Duration),
    /// It sent nothing and the link knows no more.
    Silent,
    /// The machine it runs on is gone (named).
    HostLost(String),
}

impl std::fmt::Display for Missing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Missing::Exited(status) => write!(f, "process exited: {status}"),
            Missing::Hung(d) => write!(f, "no sign of life for {d:.1?}; killed"),
            Missing::Silent => write!(f, "sent nothing"),
            Missing::HostLost(host) => write!(f, "its host `{host}` is lost"),
        }
    }
}

/// What a world link dropped, for the summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Commands that were not for the step collected or not from a current member.
    pub stale_commands: usize,
    /// Step reports that could not be decoded.
    pub malformed_reports: usize,
    /// Step reports refused (dead agent, old incarnation, other step, repeat).
    pub stale_reports: usize,
    /// Commands, reports and requests not sealed under the run's key (dropped unread).
    pub unauthenticated: usize,
    /// Sealed commands and requests refused as copies of ones already taken.
    pub replayed: usize,
}

/// The world's end of a run.
pub trait CoordinatorLink {
    /// Starts each `(agent, incarnation)` of `agents` at `step`, all at once, and waits
    /// until each takes ticks or has failed; the outcomes in the same order.
    fn start(
        &mut self,
        agents: &[(AgentId, u32)],
        step: usize,
    ) -> Result<Vec<(AgentId, Start)>, LinkError>;
    /// Stops `agent` at `step`; whether it was still running.
    fn kill(&mut self, agent: AgentId, step: usize) -> Result<bool, LinkError>;
    /// Admits an agent that asked to join.
    fn admit(&mut self, join: &JoinRequest, step: usize) -> Result<(), LinkError>;
    /// What happened since the last call that the world did not ask for.
    fn events(&mut self, alive: &[bool]) -> Result<Vec<LinkEvent>, LinkError>;
    /// Sends `msg` to `agent`; returns its size on the wire.
    fn send(&mut self, agent: AgentId, msg: &ToAgent) -> Result<usize, LinkError>;
    /// Collects what the agents of `expected` (id, incarnation) send for `step` until
    /// each has sent, or is known gone, or `until` passes.
    fn collect(
        &mut self,
        step: u64,
        expected: &[(AgentId, u32)],
        until: Instant,
    ) -> Result<Collected, LinkError>;
    /// The wall clock: what the agents of `expected` (id, incarnation) send until
    /// `until`, waiting for none of them: every output for a step up to `step`, in the
    /// order they came. An agent that exits is reported as in [`collect`](Self::collect);
    /// one that shows no sign of life for `health` (across gatherings) is hung.
    fn gather(
        &mut self,
        _step: u64,
        _expected: &[(AgentId, u32)],
        _until: Instant,
        _health: std::time::Duration,
    ) -> Result<Collected, LinkError> {
        Err(LinkError::Unsupported("the wall clock"))
    }
    /// Persists who is a member now, if the link keeps such a record.
    fn flush(&mut self) -> Result<(), LinkError> {
        Ok(())
    }
    /// A step's ticks are all sent: a link that wakes the agents in one go (rather
    /// than one by one as each tick goes) does it now.
    fn ticks_sent(&mut self) -> Result<(), LinkError> {
        Ok(())
    }
    /// The run's network faults changed (the `epoch`-th time): from the next ticks on,
    /// the agents must hold `faults` (every tick says the epoch; the link gets the
    /// faults to an agent that has not seen it).
    fn set_network(
        &mut self,
        _faults: &std::sync::Arc<crate::netfault::NetFaults>,
        _epoch: u32,
    ) -> Result<(), LinkError> {
        Ok(())
    }
    /// What the link dropped so far.
    fn stats(&self) -> LinkStats {
        LinkStats::default()
    }
    /// Stops every agent; returns those that had to be killed.
    fn shut_down(&mut self) -> Result<Vec<AgentId>, LinkError>;
}

/// When the world stops collecting a step: the stepper takes one, so lockstep and
/// the wall clock are two clocks, not two steppers.
pub trait Clock {
    /// The instant by which every awaited agent's output for `step` must be in
    /// (lockstep), or at which the step's physics comes (the wall clock).
    fn until(&mut self, step: usize) -> Instant;
    /// Whether a step waits for every live agent.
    fn barrier(&self) -> Barrier {
        Barrier::EveryAgent
    }
}

/// What a step waits for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Barrier {
    /// Every live agent's output for the step (lockstep).
    EveryAgent,
    /// Nobody: at [`Clock::until`], every `period`, the physics applies each robot's
    /// latest command; an agent silent for `health` is hung.
    Nothing {
        health: std::time::Duration,
        period: std::time::Duration,
    },
}

/// The wall clock: step `n`'s physics comes at `start + (n - first + 1) * period`,
/// `start` being when it is first asked, for step `first`. A step whose instant has
/// passed comes at once: the achieved rate says how far the world fell behind.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    pub period: std::time::Duration,
    pub health: std::time::Duration,
    /// When it was first asked, and for which step.
    pub start: Option<(Instant, usize)>,
}

impl Clock for WallClock {
    fn until(&mut self, step: usize) -> Instant {
        let (start, first) = *self.start.get_or_insert_with(|| (Instant::now(), step));
        start + self.period.mul_f64((step.saturating_sub(first) + 1) as f64)
    }

    fn barrier(&self) -> Barrier {
        Barrier::Nothing {
            health: self.health,
            period: self.period,
        }
    }
}

/// Lockstep: every step waits for every live agent, up to `deadline` after the ticks.
#[derive(Debug, Clone, Copy)]
pub struct Lockstep {
    pub deadline: std::time::Duration,
}

impl Clock for Lockstep {
    fn until(&mut self, _step: usize) -> Instant {
        Instant::now() + self.deadline
    }
}

/// A clock chosen at run time (`coordinator run --clock`).
impl<C: Clock + ?Sized> Clock for Box<C> {
    fn until(&mut self, step: usize) -> Instant {
        (**self).until(step)
    }

    fn barrier(&self) -> Barrier {
        (**self).barrier()
    }
}
