//! The transport of a distributed run: fixed-size messages over iceoryx2 shared
//! memory, each publish-subscribe service paired with an event service so waits
//! sleep until something arrives (no busy polling, which starves a 2-core machine
//! running many processes). Every wait has a deadline.
//!
//! Contract:
//! - Every message starts with a [`Header`]: run id, tick, sequence number, sender and
//!   the sender's incarnation. Receivers drop (and count) what is from another run,
//!   another tick or phase, or not finite; they never trust it.
//! - Services of a run live under a run-specific prefix, so two runs never see each
//!   other. Their limits are sized from the number of agents, with room for the
//!   coordinator, tools and restarted agents before dead ones are cleaned.
//! - The coordinator talks to agent `i` only on `tick.i` (its own pose and reading);
//!   agents talk to each other on `peer`; commands go back on `cmd`.
//!
//! The payload types are defined here, in one crate, so every process opens the same
//! services with the same type names.

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

/// The sender id of the coordinator.
pub const COORDINATOR: u32 = u32::MAX;
/// Agents a run's bus can address (the size of the alive bitmask).
pub const MAX_BUS_AGENTS: usize = 1024;
/// How long one wait sleeps before checking for termination and liveness.
pub const WAIT_SLICE: Duration = Duration::from_millis(100);

/// What every message starts with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("coverage::bus::Header")]
pub struct Header {
    pub run: u64,
    pub tick: u64,
    pub seq: u64,
    pub sender: u32,
    pub incarnation: u32,
}

/// Tick message kinds.
pub const TICK_STEP: u32 = 0;
pub const TICK_STOP: u32 = 1;

/// Coordinator to one agent: its own pose and what it is told about the target, and
/// which agents are alive this tick (so a round knows whom to wait for).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("coverage::bus::TickMsg")]
pub struct TickMsg {
    pub header: Header,
    pub kind: u32,
    pub agents: u32,
    pub alive: [u64; MAX_BUS_AGENTS / 64],
    pub t: f64,
    /// `(x, y, theta)` of the agent's coverage point.
    pub pose: [f64; 3],
    pub target: [f64; 2],
    pub target_velocity: [f64; 2],
    /// Row-major 2x2.
    pub cov: [f64; 4],
    pub cov_rate: [f64; 4],
    /// What the agent is handed: [`READING_TOLD`] (the fields above),
    /// [`READING_SENSOR`] (a measurement below) or [`READING_NONE`] (nothing seen).
    pub reading: u32,
    pub _pad: u32,
    /// The measured target position and its noise covariance (row-major).
    pub z: [f64; 2],
    pub r: [f64; 4],
}

/// Tick reading kinds.
pub const READING_TOLD: u32 = 0;
pub const READING_SENSOR: u32 = 1;
pub const READING_NONE: u32 = 2;

impl TickMsg {
    /// A tick with no agent alive and every field zero.
    pub fn new(header: Header, kind: u32, agents: u32) -> TickMsg {
        TickMsg {
            header,
            kind,
            agents,
            alive: [0; MAX_BUS_AGENTS / 64],
            t: 0.0,
            pose: [0.0; 3],
            target: [0.0; 2],
            target_velocity: [0.0; 2],
            cov: [0.0; 4],
            cov_rate: [0.0; 4],
            reading: READING_TOLD,
            _pad: 0,
            z: [0.0; 2],
            r: [0.0; 4],
        }
    }

    pub fn is_alive(&self, agent: usize) -> bool {
        agent < MAX_BUS_AGENTS && self.alive[agent / 64] & (1 << (agent % 64)) != 0
    }

    pub fn set_alive(&mut self, agent: usize) {
        if agent < MAX_BUS_AGENTS {
            self.alive[agent / 64] |= 1 << (agent % 64);
        }
    }
}

/// Peer message kinds.
pub const PEER_STATE: u32 = 0;
pub const PEER_ROUND: u32 = 1;

/// Agent to agents: its position (state round) or a TVD-Dk round value.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("coverage::bus::PeerMsg")]
pub struct PeerMsg {
    pub header: Header,
    pub kind: u32,
    pub round: u32,
    pub value: [f64; 2],
    /// 1 when `filter` carries the sender's consensus-filter information.
    pub has_filter: u32,
    pub _pad: u32,
    /// `u` (4), `U` (16, row-major) and `xbar` (4) of the state round.
    pub filter: [f64; 24],
}

impl Default for PeerMsg {
    fn default() -> Self {
        PeerMsg {
            header: Header::default(),
            kind: 0,
            round: 0,
            value: [0.0; 2],
            has_filter: 0,
            _pad: 0,
            filter: [0.0; 24],
        }
    }
}

/// Command message kinds.
pub const CMD_READY: u32 = 0;
pub const CMD_COMMAND: u32 = 1;

/// Command flags.
pub const FLAG_CELL_CERTAIN: u32 = 1;
pub const FLAG_CONVERGED: u32 = 2;
/// `wheels` holds the unicycle's `(v, omega)`.
pub const FLAG_UNICYCLE: u32 = 4;
/// The barrier certificates changed the command.
pub const FLAG_BARRIER_FILTERED: u32 = 8;
/// The barrier constraints conflicted and the robot stops.
pub const FLAG_BARRIER_FALLBACK: u32 = 16;
/// `estimate` holds the agent's consensus-filter position estimate.
pub const FLAG_ESTIMATE: u32 = 32;

/// Agent to coordinator: the velocity command and what the agent computed, for logs.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("coverage::bus::CommandMsg")]
pub struct CommandMsg {
    pub header: Header,
    pub kind: u32,
    pub neighbours: u32,
    pub heard: u32,
    pub flags: u32,
    pub dropped: u32,
    pub pid: u32,
    pub command: [f64; 2],
    /// `(v, omega)` for a unicycle (see [`FLAG_UNICYCLE`]).
    pub wheels: [f64; 2],
    pub u: [f64; 2],
    pub mass: f64,
    pub centroid: [f64; 2],
    pub cost: f64,
    pub mass_rate: f64,
    pub centroid_rate: [f64; 2],
    pub quadrature_error: f64,
    /// The consensus filter's position estimate (see [`FLAG_ESTIMATE`]).
    pub estimate: [f64; 2],
}

/// Why the bus failed.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("iceoryx2: {0}")]
    Ipc(String),
    #[error("termination requested (SIGINT or SIGTERM)")]
    Terminated,
    #[error("the coordinator of run `{0}` is gone")]
    CoordinatorGone(String),
}

fn ipc<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> BusError {
    move |e| BusError::Ipc(format!("{what}: {e:?}"))
}

/// A run's identity on the bus.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunBus {
    /// Short name; the service prefix is derived from it.
    pub name: String,
    /// Number of agents (ids `0..agents`).
    pub agents: usize,
}

impl RunBus {
    /// Run id carried in every header: FNV-1a of the name.
    pub fn id(&self) -> u64 {
        self.name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        })
    }

    /// The prefix of every shared-memory object of this run.
    pub fn prefix(&self) -> String {
        format!("cov_{}_", self.name)
    }

    /// The iceoryx2 configuration every process of the run uses. Built from defaults,
    /// never from a config file on the machine.
    pub fn config(&self) -> Result<Config, BusError> {
        let mut cfg = Config::default();
        cfg.global.prefix = FileName::new(self.prefix().as_bytes()).map_err(ipc("run prefix"))?;
        Ok(cfg)
    }

    /// Nodes a service may have: coordinator, every agent twice (a restarted agent
    /// before its dead predecessor is cleaned), tools.
    fn max_nodes(&self) -> usize {
        2 * self.agents + 4
    }

    fn node(&self, name: &str) -> Result<Node<ipc::Service>, BusError> {
        NodeBuilder::new()
            .name(&NodeName::new(name).map_err(ipc("node name"))?)
            .config(&self.config()?)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(ipc("node"))
    }
}

type Pub<T> = Publisher<ipc::Service, T, ()>;
type PubSubFactory<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;
type Sub<T> = Subscriber<ipc::Service, T, ()>;

/// One direction of a channel: publisher plus notifier.
struct Outbox<T: std::fmt::Debug + ZeroCopySend + 'static> {
    publisher: Pub<T>,
    notifier: Notifier<ipc::Service>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> Outbox<T> {
    fn send(&self, msg: T) -> Result<(), BusError> {
        self.publisher.send_copy(msg).map_err(ipc("send"))?;
        self.notifier.notify().map_err(ipc("notify"))?;
        Ok(())
    }
}

/// The other direction: subscriber plus listener.
struct Inbox<T: std::fmt::Debug + ZeroCopySend + 'static> {
    subscriber: Sub<T>,
    listener: Listener<ipc::Service>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> Inbox<T> {
    /// Every message waiting, copied out (each shared-memory slot released at once).
    fn drain(&self, out: &mut Vec<T>) -> Result<(), BusError> {
        while let Some(s) = self.subscriber.receive().map_err(ipc("receive"))? {
            out.push(*s);
        }
        Ok(())
    }

    /// Sleeps until notified or `slice` passes; consumes the notifications. A signal
    /// ends the sleep early; the caller's next termination check sees a SIGINT/SIGTERM.
    fn sleep(&self, slice: Duration) -> Result<(), BusError> {
        match self.listener.timed_wait(|_| {}, slice) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(ipc("wait")(e)),
        }
    }
}

fn pubsub<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Option<(usize, usize, usize)>,
) -> Result<PubSubFactory<T>, BusError> {
    let b = node
        .service_builder(&ServiceName::new(name).map_err(ipc("service name"))?)
        .publish_subscribe::<T>();
    match limits {
        Some((publishers, subscribers, nodes)) => b
            .max_publishers(publishers)
            .max_subscribers(subscribers)
            .max_nodes(nodes)
            .subscriber_max_buffer_size(4)
            .history_size(0)
            .create()
            .map_err(ipc("create service")),
        None => b.open().map_err(ipc("open service")),
    }
}

fn event(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Option<(usize, usize, usize)>,
) -> Result<EventFactory, BusError> {
    let b = node
        .service_builder(&ServiceName::new(name).map_err(ipc("service name"))?)
        .event();
    match limits {
        Some((notifiers, listeners, nodes)) => b
            .max_notifiers(notifiers)
            .max_listeners(listeners)
            .max_nodes(nodes)
            .create()
            .map_err(ipc("create event")),
        None => b.open().map_err(ipc("open event")),
    }
}

/// Limits of a channel when creating it: `((publishers, subscribers), nodes)`, the
/// same for its event service (notifiers, listeners); `None` opens an existing one.
type Limits = Option<((usize, usize), usize)>;

/// A channel's publish-subscribe service and its paired event service `<name>.ev`.
fn channel<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Limits,
) -> Result<(PubSubFactory<T>, EventFactory), BusError> {
    let flat = limits.map(|((p, s), n)| (p, s, n));
    Ok((
        pubsub::<T>(node, name, flat)?,
        event(node, &format!("{name}.ev"), flat)?,
    ))
}

fn outbox<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Limits,
) -> Result<Outbox<T>, BusError> {
    let (svc, ev) = channel::<T>(node, name, limits)?;
    Ok(Outbox {
        publisher: svc.publisher_builder().create().map_err(ipc("publisher"))?,
        notifier: ev.notifier_builder().create().map_err(ipc("notifier"))?,
    })
}

fn inbox<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Limits,
) -> Result<Inbox<T>, BusError> {
    let (svc, ev) = channel::<T>(node, name, limits)?;
    Ok(Inbox {
        subscriber: svc
            .subscriber_builder()
            .create()
            .map_err(ipc("subscriber"))?,
        listener: ev.listener_builder().create().map_err(ipc("listener"))?,
    })
}

/// Checks for SIGINT/SIGTERM without sleeping.
fn check_termination(node: &Node<ipc::Service>) -> Result<(), BusError> {
    match node.wait(Duration::ZERO) {
        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest) => Err(BusError::Terminated),
        _ => Ok(()),
    }
}

/// The coordinator's end: creates every service of the run.
pub struct CoordinatorBus {
    run: RunBus,
    node: Node<ipc::Service>,
    ticks: Vec<Outbox<TickMsg>>,
    commands: Inbox<CommandMsg>,
    // Kept so the peer services exist for the agents' whole lifetime.
    _peer: (PubSubFactory<PeerMsg>, EventFactory),
    seq: std::cell::Cell<u64>,
}

impl CoordinatorBus {
    pub fn create(run: &RunBus) -> Result<Self, BusError> {
        let node = run.node("coordinator")?;
        let n = run.agents;
        let nodes = run.max_nodes();
        // Each agent may exist twice while a dead one awaits cleanup; tools add two.
        let per_agent = (2, 2 + 2);
        let ticks = (0..n)
            .map(|i| outbox::<TickMsg>(&node, &format!("tick.{i}"), Some((per_agent, nodes))))
            .collect::<Result<Vec<_>, _>>()?;
        let many = 2 * n + 2;
        let peer = channel::<PeerMsg>(&node, "peer", Some(((many, many + 2), nodes)))?;
        // The command channel: created here with room for every agent's publisher.
        let commands = inbox::<CommandMsg>(&node, "cmd", Some(((many, 4), nodes)))?;
        Ok(CoordinatorBus {
            run: run.clone(),
            node,
            ticks,
            commands,
            _peer: peer,
            seq: std::cell::Cell::new(0),
        })
    }

    /// The coordinator node's id, for agents to check it is alive.
    pub fn node_id(&self) -> u128 {
        self.node.id().value()
    }

    pub fn header(&self, tick: u64) -> Header {
        let seq = self.seq.get() + 1;
        self.seq.set(seq);
        Header {
            run: self.run.id(),
            tick,
            seq,
            sender: COORDINATOR,
            incarnation: 0,
        }
    }

    /// Sends agent `agent` its tick.
    pub fn send_tick(&self, agent: usize, msg: TickMsg) -> Result<(), BusError> {
        self.ticks[agent].send(msg)
    }

    /// Receives command messages of `kind` for `tick` until every agent in `wanted`
    /// has answered or `deadline` passes; returns what arrived, and counts what was
    /// dropped (other run, other tick, unknown sender, not finite).
    pub fn collect_commands(
        &self,
        tick: u64,
        kind: u32,
        wanted: &[bool],
        deadline: Instant,
        dropped: &mut usize,
    ) -> Result<Vec<Option<CommandMsg>>, BusError> {
        let mut got: Vec<Option<CommandMsg>> = vec![None; wanted.len()];
        let mut missing = wanted.iter().filter(|w| **w).count();
        let mut buf = Vec::new();
        loop {
            buf.clear();
            self.commands.drain(&mut buf)?;
            for m in &buf {
                let i = m.header.sender as usize;
                let fine = m.header.run == self.run.id()
                    && m.header.tick == tick
                    && m.kind == kind
                    && i < wanted.len()
                    && m.command
                        .iter()
                        .chain(&m.u)
                        .chain(&m.wheels)
                        .all(|v| v.is_finite());
                if !fine {
                    *dropped += 1;
                    continue;
                }
                if wanted[i] && got[i].is_none() {
                    missing -= 1;
                }
                got[i] = Some(*m);
            }
            if missing == 0 {
                return Ok(got);
            }
            check_termination(&self.node)?;
            let now = Instant::now();
            if now >= deadline {
                return Ok(got);
            }
            self.commands.sleep((deadline - now).min(WAIT_SLICE))?;
        }
    }
}

/// An agent's end: opens the run's services.
pub struct AgentBus {
    run: RunBus,
    id: u32,
    incarnation: u32,
    node: Node<ipc::Service>,
    tick: Inbox<TickMsg>,
    peer_in: Inbox<PeerMsg>,
    peer_out: Outbox<PeerMsg>,
    cmd: Outbox<CommandMsg>,
    coordinator_node: Option<u128>,
    /// The parent process at start, when the coordinator started this agent.
    parent: Option<u32>,
    seq: std::cell::Cell<u64>,
}

/// What waiting for a tick produced.
pub enum TickEvent {
    Step(Box<TickMsg>),
    Stop,
}

impl AgentBus {
    /// Opens the run's services as agent `id`. `coordinator_node` (from the run file)
    /// lets the agent notice its coordinator is gone; so does `parent`, the process id
    /// of the coordinator when it started this agent (checked every wait slice).
    pub fn open(
        run: &RunBus,
        id: usize,
        incarnation: u32,
        coordinator_node: Option<u128>,
        parent: Option<u32>,
    ) -> Result<Self, BusError> {
        let node = run.node(&format!("agent-{id}"))?;
        Ok(AgentBus {
            tick: inbox::<TickMsg>(&node, &format!("tick.{id}"), None)?,
            peer_in: inbox::<PeerMsg>(&node, "peer", None)?,
            peer_out: outbox::<PeerMsg>(&node, "peer", None)?,
            cmd: outbox::<CommandMsg>(&node, "cmd", None)?,
            run: run.clone(),
            id: id as u32,
            incarnation,
            node,
            coordinator_node,
            parent,
            seq: std::cell::Cell::new(0),
        })
    }

    /// Termination requested, or the coordinator that started us is gone.
    fn check(&self) -> Result<(), BusError> {
        check_termination(&self.node)?;
        if let Some(p) = self.parent
            && std::os::unix::process::parent_id() != p
        {
            return Err(BusError::CoordinatorGone(self.run.name.clone()));
        }
        Ok(())
    }

    pub fn header(&self, tick: u64) -> Header {
        let seq = self.seq.get() + 1;
        self.seq.set(seq);
        Header {
            run: self.run.id(),
            tick,
            seq,
            sender: self.id,
            incarnation: self.incarnation,
        }
    }

    /// Whether the coordinator's node is still alive (true when it is not known).
    pub fn coordinator_alive(&self) -> bool {
        let Some(id) = self.coordinator_node else {
            return true;
        };
        let Ok(cfg) = self.run.config() else {
            return true;
        };
        let mut alive = false;
        let _ = Node::<ipc::Service>::list(&cfg, |s| {
            if s.node_id().value() == id {
                alive = matches!(s, NodeState::Alive(_));
                return CallbackProgression::Stop;
            }
            CallbackProgression::Continue
        });
        alive
    }

    /// Waits for the next tick after `last`. Gives up with `CoordinatorGone` when no
    /// tick came for `patience` and the coordinator's node is not alive.
    pub fn wait_tick(&self, last: Option<u64>, patience: Duration) -> Result<TickEvent, BusError> {
        let mut buf = Vec::new();
        let mut quiet_since = Instant::now();
        loop {
            buf.clear();
            self.tick.drain(&mut buf)?;
            for m in buf.iter().rev() {
                if m.header.run != self.run.id() || m.header.sender != COORDINATOR {
                    continue;
                }
                if m.kind == TICK_STOP {
                    return Ok(TickEvent::Stop);
                }
                if last.is_none_or(|l| m.header.tick > l) {
                    return Ok(TickEvent::Step(Box::new(*m)));
                }
            }
            self.check()?;
            if quiet_since.elapsed() >= patience {
                if !self.coordinator_alive() {
                    return Err(BusError::CoordinatorGone(self.run.name.clone()));
                }
                quiet_since = Instant::now();
            }
            self.tick.sleep(WAIT_SLICE.min(patience))?;
        }
    }

    pub fn send_peer(&self, msg: PeerMsg) -> Result<(), BusError> {
        self.peer_out.send(msg)
    }

    pub fn send_command(&self, msg: CommandMsg) -> Result<(), BusError> {
        self.cmd.send(msg)
    }

    /// Receives peer messages of `kind`/`round` for `tick` from the agents in
    /// `expected` until all have arrived or `deadline` passes. Messages of this tick
    /// but a later phase are kept in `early` for the next call; everything else
    /// (other run, stale tick, own echo, not finite) is dropped and counted.
    #[allow(clippy::too_many_arguments)]
    pub fn collect_peers(
        &self,
        tick: u64,
        kind: u32,
        round: u32,
        expected: &dyn Fn(usize) -> bool,
        deadline: Instant,
        early: &mut Vec<PeerMsg>,
        dropped: &mut usize,
    ) -> Result<Vec<PeerMsg>, BusError> {
        let mut got: Vec<PeerMsg> = Vec::new();
        let mut pending = std::mem::take(early);
        loop {
            self.peer_in.drain(&mut pending)?;
            for m in pending.drain(..) {
                let h = m.header;
                if h.run != self.run.id() || h.sender == self.id || h.tick < tick {
                    *dropped += 1;
                    continue;
                }
                if !m.value.iter().chain(&m.filter).all(|v| v.is_finite()) {
                    *dropped += 1;
                    continue;
                }
                if h.tick > tick || (m.kind, m.round) != (kind, round) {
                    early.push(m);
                    continue;
                }
                if got.iter().any(|g| g.header.sender == h.sender) {
                    *dropped += 1;
                    continue;
                }
                got.push(m);
            }
            let complete = (0..self.run.agents)
                .filter(|&j| j != self.id as usize && expected(j))
                .all(|j| got.iter().any(|g| g.header.sender as usize == j));
            if complete {
                return Ok(got);
            }
            self.check()?;
            let now = Instant::now();
            if now >= deadline {
                return Ok(got);
            }
            self.peer_in.sleep((deadline - now).min(WAIT_SLICE))?;
        }
    }
}

/// Removes what iceoryx2 leaves of a run once no process of it is alive: stale
/// resources of dead nodes and the per-prefix node counter. Returns the number of
/// nodes still alive (nothing global is removed while any is).
pub fn clean_up_run(run: &RunBus) -> Result<usize, BusError> {
    let cfg = run.config()?;
    let mut alive = 0;
    Node::<ipc::Service>::list(&cfg, |s| {
        match s {
            NodeState::Dead(view) => {
                let _ = view.try_remove_stale_resources();
            }
            _ => alive += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(ipc("list nodes"))?;
    if alive == 0 {
        // Safety: no node of this run's prefix is alive, and the prefix is unique to it.
        unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&cfg) }
            .map_err(ipc("remove node counter"))?;
    }
    Ok(alive)
}
