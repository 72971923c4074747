//! The transport of a distributed run: fixed-size messages over iceoryx2 shared
//! memory, each publish-subscribe service paired with an event service so waits
//! sleep until something arrives (no busy polling, which starves a 2-core machine
//! running many processes). Every wait has a deadline.
//!
//! Contract:
//! - Every message starts with a [`Header`]: run id, tick, sequence number, sender and
//!   the sender's incarnation. Receivers drop and count (see [`crate::traffic`]) what is
//!   from another run, a stale tick or incarnation, an unknown or unlinked sender, not
//!   finite, or outside the arena; they never trust it.
//! - Services of a run live under a run-specific prefix, so two runs never see each
//!   other. Their limits are sized from the number of agents, with room for the
//!   coordinator, tools and restarted agents before dead ones are cleaned.
//! - The coordinator talks to agent `i` only on `tick.i` (its own pose, its reading,
//!   and the agents it is linked to this tick: alive and, with a communication radius,
//!   within it). Agent `i`'s inbox is `peer.i`: peer messages are unicast to each linked
//!   agent, so what an agent receives grows with its neighbours, not with N, and each
//!   message has one known recipient for the traffic counts. Commands go back on `cmd`,
//!   step traffic reports (bincode bytes) on `report`, and tools ask the coordinator
//!   for kills on `ctl`.
//!
//! The payload types are defined here, in one crate, so every process opens the same
//! services with the same type names.

use crate::geom::Vec2;
use crate::traffic::{DropReason, Kind, TrafficCounter};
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
/// which agents it is linked to this tick (alive, and within the communication radius
/// when there is one): whom it sends to and waits for.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("coverage::bus::TickMsg")]
pub struct TickMsg {
    pub header: Header,
    pub kind: u32,
    pub agents: u32,
    pub links: [u64; MAX_BUS_AGENTS / 64],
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
    /// The incarnation the coordinator expects of the recipient, and its process id:
    /// any other process subscribed as this agent is not part of the run and exits.
    pub incarnation: u32,
    pub pid: u32,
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
    /// A tick with no agent linked and every field zero.
    pub fn new(header: Header, kind: u32, agents: u32) -> TickMsg {
        TickMsg {
            header,
            kind,
            agents,
            links: [0; MAX_BUS_AGENTS / 64],
            t: 0.0,
            pose: [0.0; 3],
            target: [0.0; 2],
            target_velocity: [0.0; 2],
            cov: [0.0; 4],
            cov_rate: [0.0; 4],
            reading: READING_TOLD,
            incarnation: 0,
            pid: 0,
            _pad: 0,
            z: [0.0; 2],
            r: [0.0; 4],
        }
    }

    pub fn is_linked(&self, agent: usize) -> bool {
        agent < MAX_BUS_AGENTS && self.links[agent / 64] & (1 << (agent % 64)) != 0
    }

    pub fn set_linked(&mut self, agent: usize) {
        if agent < MAX_BUS_AGENTS {
            self.links[agent / 64] |= 1 << (agent % 64);
        }
    }

    /// The linked agents among the first `agents`, ascending.
    pub fn linked(&self, agents: usize) -> Vec<usize> {
        (0..agents.min(MAX_BUS_AGENTS))
            .filter(|&j| self.is_linked(j))
            .collect()
    }

    /// Whether the fields an agent acts on are usable: finite, the pose inside `arena`.
    pub fn is_well_formed(&self, arena: &crate::geom::Arena) -> bool {
        let numbers = [self.t]
            .iter()
            .chain(&self.pose)
            .chain(&self.target)
            .chain(&self.target_velocity)
            .chain(&self.cov)
            .chain(&self.cov_rate)
            .chain(&self.z)
            .chain(&self.r)
            .all(|v| v.is_finite());
        numbers && arena.contains(Vec2::new(self.pose[0], self.pose[1]), 1e-9)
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

impl PeerMsg {
    /// The kind this message is counted as in the traffic (anything not a round is
    /// counted as a state message).
    pub fn traffic_kind(&self) -> Kind {
        if self.kind == PEER_ROUND {
            Kind::Round
        } else {
            Kind::State
        }
    }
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

/// Control request kinds.
pub const CTL_KILL: u32 = 1;
/// `restart_after` when the killed agent is not to be restarted.
pub const NO_RESTART: u32 = u32::MAX;

/// Tool to coordinator: a request against the live run.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("coverage::bus::ControlMsg")]
pub struct ControlMsg {
    pub header: Header,
    pub kind: u32,
    pub agent: u32,
    /// Steps after the kill at which to restart the agent ([`NO_RESTART`]: never).
    pub restart_after: u32,
    pub _pad: u32,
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
    #[error(
        "agent {agent}: run `{run}` runs incarnation {current} of it; this is incarnation {mine}"
    )]
    Superseded {
        run: String,
        agent: u32,
        current: u32,
        mine: u32,
    },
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
    ///
    /// Dead nodes are cleaned when a node is created (a restarted agent cleans up after
    /// its predecessor) and when the run ends, not each time a service is opened: an
    /// agent opens one service per peer it talks to, and a scan per open costs
    /// milliseconds with many nodes.
    pub fn config(&self) -> Result<Config, BusError> {
        let mut cfg = Config::default();
        cfg.global.prefix = FileName::new(self.prefix().as_bytes()).map_err(ipc("run prefix"))?;
        cfg.global.service.cleanup_dead_nodes_on_open = false;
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
type SliceFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>;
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
            .subscriber_max_buffer_size(8)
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

/// Agent `to`'s inbox, to send into.
fn peer_outbox(node: &Node<ipc::Service>, to: usize) -> Result<Outbox<PeerMsg>, BusError> {
    outbox::<PeerMsg>(node, &format!("peer.{to}"), None)
}

/// `map[key]`, opened with `open` the first time.
fn open_once<T>(
    map: &mut std::collections::BTreeMap<usize, T>,
    key: usize,
    open: impl FnOnce() -> Result<T, BusError>,
) -> Result<(), BusError> {
    if let std::collections::btree_map::Entry::Vacant(v) = map.entry(key) {
        v.insert(open()?);
    }
    Ok(())
}

/// Publishes `bytes` as one slice sample (a step report).
fn send_bytes(publisher: &SlicePub, bytes: &[u8]) -> Result<(), BusError> {
    publisher
        .loan_slice_uninit(bytes.len())
        .map_err(ipc("loan report"))?
        .write_from_slice(bytes)
        .send()
        .map_err(ipc("send report"))?;
    Ok(())
}

/// Checks for SIGINT/SIGTERM without sleeping.
fn check_termination(node: &Node<ipc::Service>) -> Result<(), BusError> {
    match node.wait(Duration::ZERO) {
        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest) => Err(BusError::Terminated),
        _ => Ok(()),
    }
}

type SlicePub = Publisher<ipc::Service, [u8], ()>;
type SliceSub = Subscriber<ipc::Service, [u8], ()>;

/// The step-report service: variable-size bincode bytes, agents to coordinator. (The
/// slice payload needs its own builder: [`pubsub`] is for fixed-size types.)
fn report_service(
    node: &Node<ipc::Service>,
    limits: Option<(usize, usize, usize)>,
) -> Result<SliceFactory, BusError> {
    let b = node
        .service_builder(&ServiceName::new("report").map_err(ipc("service name"))?)
        .publish_subscribe::<[u8]>();
    match limits {
        Some((publishers, subscribers, nodes)) => b
            .max_publishers(publishers)
            .max_subscribers(subscribers)
            .max_nodes(nodes)
            .subscriber_max_buffer_size(8)
            .history_size(0)
            .create()
            .map_err(ipc("create report service")),
        None => b.open().map_err(ipc("open report service")),
    }
}

/// The largest step report an agent of an `agents`-agent run can send: per peer and
/// the coordinator, two directions, four kinds, a dozen bytes each, plus drops.
fn max_report_len(agents: usize) -> usize {
    256 + 160 * (agents + 1)
}

/// The coordinator's end: creates every service of the run.
pub struct CoordinatorBus {
    run: RunBus,
    node: Node<ipc::Service>,
    ticks: Vec<Outbox<TickMsg>>,
    commands: Inbox<CommandMsg>,
    reports: SliceSub,
    control: Sub<ControlMsg>,
    // Kept so the agents' inboxes and the multicast service exist for the whole run.
    _peers: Vec<(PubSubFactory<PeerMsg>, EventFactory)>,
    _multicast: PubSubFactory<PeerMsg>,
    seq: std::cell::Cell<u64>,
    /// Command messages dropped: other run, unknown sender, not finite.
    pub dropped_commands: std::cell::Cell<usize>,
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
        // Every agent twice, plus tools, may publish into any inbox or to the coordinator.
        let many = 2 * n + 4;
        let peers = (0..n)
            .map(|i| channel::<PeerMsg>(&node, &format!("peer.{i}"), Some(((many, 4), nodes))))
            .collect::<Result<Vec<_>, _>>()?;
        let multicast = pubsub::<PeerMsg>(&node, "peer", Some((many, many, nodes)))?;
        let commands = inbox::<CommandMsg>(&node, "cmd", Some(((many, 4), nodes)))?;
        let reports = report_service(&node, Some((many, 4, nodes)))?
            .subscriber_builder()
            .create()
            .map_err(ipc("report subscriber"))?;
        let control = pubsub::<ControlMsg>(&node, "ctl", Some((4, 2, nodes)))?
            .subscriber_builder()
            .create()
            .map_err(ipc("control subscriber"))?;
        Ok(CoordinatorBus {
            run: run.clone(),
            node,
            ticks,
            commands,
            reports,
            control,
            _peers: peers,
            _multicast: multicast,
            seq: std::cell::Cell::new(0),
            dropped_commands: std::cell::Cell::new(0),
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

    /// Every command message waiting that is of this run, from an agent of it, and
    /// finite; the rest is dropped and counted in `dropped_commands`.
    pub fn receive_commands(&self) -> Result<Vec<CommandMsg>, BusError> {
        let mut buf = Vec::new();
        self.commands.drain(&mut buf)?;
        let before = buf.len();
        buf.retain(|m| {
            m.header.run == self.run.id()
                && (m.header.sender as usize) < self.run.agents
                && m.command
                    .iter()
                    .chain(&m.u)
                    .chain(&m.wheels)
                    .chain(&m.estimate)
                    .all(|v| v.is_finite())
        });
        self.dropped_commands
            .set(self.dropped_commands.get() + before - buf.len());
        Ok(buf)
    }

    /// Sleeps until a command arrives or `slice` passes; fails on SIGINT/SIGTERM.
    pub fn wait_commands(&self, slice: Duration) -> Result<(), BusError> {
        check_termination(&self.node)?;
        self.commands.sleep(slice.min(WAIT_SLICE))
    }

    /// Fails on SIGINT/SIGTERM.
    pub fn check_termination(&self) -> Result<(), BusError> {
        check_termination(&self.node)
    }

    /// Every step report waiting, decoded (or why not).
    pub fn receive_reports(
        &self,
    ) -> Result<Vec<Result<crate::traffic::StepTraffic, crate::traffic::DecodeError>>, BusError>
    {
        let mut out = Vec::new();
        while let Some(s) = self.reports.receive().map_err(ipc("receive report"))? {
            out.push(crate::traffic::decode(s.payload()));
        }
        Ok(out)
    }

    /// Every control request of this run waiting.
    pub fn receive_control(&self) -> Result<Vec<ControlMsg>, BusError> {
        let mut out = Vec::new();
        while let Some(s) = self.control.receive().map_err(ipc("receive control"))? {
            if s.header.run == self.run.id() {
                out.push(*s);
            }
        }
        Ok(out)
    }
}

/// A tool's end of a live run's control service. Keep it until the coordinator has
/// acted: a request whose publisher is gone before the coordinator's next read may
/// never reach it.
pub struct ControlSender {
    _node: Node<ipc::Service>,
    publisher: Pub<ControlMsg>,
}

impl ControlSender {
    pub fn open(run: &RunBus) -> Result<Self, BusError> {
        let node = run.node("tool")?;
        let publisher = pubsub::<ControlMsg>(&node, "ctl", None)?
            .publisher_builder()
            .create()
            .map_err(ipc("control publisher"))?;
        Ok(ControlSender {
            _node: node,
            publisher,
        })
    }

    pub fn send(&self, msg: ControlMsg) -> Result<(), BusError> {
        self.publisher.send_copy(msg).map_err(ipc("send control"))?;
        Ok(())
    }
}

/// A raw sender into a live run's agent inboxes and report channel, for tools and for
/// tests that feed a run bad input: whatever it sends, the agents and the coordinator
/// must drop and count, never trust.
pub struct Injector {
    node: Node<ipc::Service>,
    report: SlicePub,
    peers: std::collections::BTreeMap<usize, Outbox<PeerMsg>>,
}

impl Injector {
    pub fn open(run: &RunBus) -> Result<Self, BusError> {
        let node = run.node("injector")?;
        let report = report_service(&node, None)?
            .publisher_builder()
            .initial_max_slice_len(4096)
            .create()
            .map_err(ipc("report publisher"))?;
        Ok(Injector {
            node,
            report,
            peers: Default::default(),
        })
    }

    /// Sends `msg` into agent `to`'s inbox as is.
    pub fn send_peer(&mut self, to: usize, msg: PeerMsg) -> Result<(), BusError> {
        open_once(&mut self.peers, to, || peer_outbox(&self.node, to))?;
        self.peers[&to].send(msg)
    }

    /// Sends `bytes` as a step report.
    pub fn send_report(&self, bytes: &[u8]) -> Result<(), BusError> {
        send_bytes(&self.report, bytes)
    }
}

/// What to do with a peer message (see [`PeerFilter::classify`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It is for the phase being collected.
    Use,
    /// It is for a later phase or tick: keep it.
    Later,
    Drop(DropReason),
}

/// The phase being collected, and what an agent knows to judge a peer message.
#[derive(Debug, Clone, Copy)]
pub struct PeerFilter<'a> {
    pub run: u64,
    pub me: usize,
    pub agents: usize,
    pub tick: u64,
    pub kind: u32,
    pub round: u32,
    /// The controller's number of extra rounds.
    pub rounds: u32,
    pub arena: &'a crate::geom::Arena,
}

fn phase(kind: u32, round: u32) -> u64 {
    if kind == PEER_STATE {
        0
    } else {
        1 + round as u64
    }
}

impl PeerFilter<'_> {
    /// Judges `m`. `incarnations` holds the newest incarnation heard from each
    /// sender (raised by a newer one); `linked` is who the agent is linked to this
    /// tick; `got` what it already took in this phase.
    pub fn classify(
        &self,
        m: &PeerMsg,
        incarnations: &mut [u32],
        linked: &dyn Fn(usize) -> bool,
        got: &[PeerMsg],
    ) -> Verdict {
        let h = m.header;
        let j = h.sender as usize;
        if h.run != self.run {
            return Verdict::Drop(DropReason::OtherRun);
        }
        if j >= self.agents || j == self.me {
            return Verdict::Drop(DropReason::UnknownSender);
        }
        if h.incarnation < incarnations[j] {
            return Verdict::Drop(DropReason::StaleIncarnation);
        }
        let known_kind = m.kind == PEER_STATE || (m.kind == PEER_ROUND && m.round < self.rounds);
        if !known_kind || (m.kind == PEER_STATE && m.round != 0) {
            return Verdict::Drop(DropReason::Malformed);
        }
        if !m.value.iter().chain(&m.filter).all(|v| v.is_finite()) {
            return Verdict::Drop(DropReason::NonFinite);
        }
        if m.kind == PEER_STATE && !self.arena.contains(Vec2::new(m.value[0], m.value[1]), 1e-9) {
            return Verdict::Drop(DropReason::OutsideArena);
        }
        let (mine, theirs) = (phase(self.kind, self.round), phase(m.kind, m.round));
        if h.tick < self.tick || (h.tick == self.tick && theirs < mine) {
            return Verdict::Drop(DropReason::StaleTick);
        }
        // Nobody can be more than one tick ahead: the next tick starts only after
        // every command of this one.
        if h.tick > self.tick + 1 {
            return Verdict::Drop(DropReason::StaleTick);
        }
        if h.tick > self.tick || theirs > mine {
            return Verdict::Later;
        }
        if !linked(j) {
            return Verdict::Drop(DropReason::Unlinked);
        }
        if got.iter().any(|g| g.header.sender == h.sender) {
            return Verdict::Drop(DropReason::Duplicate);
        }
        incarnations[j] = h.incarnation;
        Verdict::Use
    }
}

/// An agent's end: opens the run's services.
pub struct AgentBus {
    run: RunBus,
    id: u32,
    incarnation: u32,
    node: Node<ipc::Service>,
    tick: Inbox<TickMsg>,
    inbox: Inbox<PeerMsg>,
    /// Outboxes into other agents' inboxes, opened the first time they are needed
    /// (unicast).
    outboxes: std::cell::RefCell<std::collections::BTreeMap<usize, Outbox<PeerMsg>>>,
    /// Multicast: one publish reaches every agent; each recipient is woken on its own
    /// inbox's event.
    multicast: Option<Multicast>,
    cmd: Outbox<CommandMsg>,
    report: SlicePub,
    coordinator_node: Option<u128>,
    /// The parent process at start, when the coordinator started this agent.
    parent: Option<u32>,
    seq: std::cell::Cell<u64>,
    /// This step's traffic so far.
    traffic: std::cell::RefCell<TrafficCounter>,
    /// The newest incarnation heard from each agent.
    incarnations: std::cell::RefCell<Vec<u32>>,
    arena: crate::geom::Arena,
    rounds: u32,
}

/// How peer messages travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerRoute {
    /// Into each recipient's inbox `peer.j`: what an agent receives grows with the
    /// agents it is linked to. For runs with a communication radius.
    Unicast,
    /// One publish on `peer` reaches every agent, and each linked recipient is
    /// notified: N - 1 times cheaper to send when everyone is linked anyway (no radius).
    Multicast,
}

struct Multicast {
    publisher: Pub<PeerMsg>,
    subscriber: Sub<PeerMsg>,
    /// Notifiers of other agents' inbox events, opened as needed.
    notifiers: std::cell::RefCell<std::collections::BTreeMap<usize, Notifier<ipc::Service>>>,
}

/// What waiting for a tick produced.
pub enum TickEvent {
    Step(Box<TickMsg>),
    Stop,
}

const PEER_BYTES: usize = std::mem::size_of::<PeerMsg>();
const TICK_BYTES: usize = std::mem::size_of::<TickMsg>();
const COMMAND_BYTES: usize = std::mem::size_of::<CommandMsg>();

impl AgentBus {
    /// Opens the run's services as agent `id`. `coordinator_node` (from the run file)
    /// lets the agent notice its coordinator is gone; so does `parent`, the process id
    /// of the coordinator when it started this agent (checked every wait slice).
    /// `arena` and `rounds` (the controller's extra rounds) judge peer messages.
    #[allow(clippy::too_many_arguments)]
    pub fn open(
        run: &RunBus,
        id: usize,
        incarnation: u32,
        coordinator_node: Option<u128>,
        parent: Option<u32>,
        arena: crate::geom::Arena,
        rounds: u32,
        route: PeerRoute,
    ) -> Result<Self, BusError> {
        let node = run.node(&format!("agent-{id}"))?;
        let multicast = match route {
            PeerRoute::Unicast => None,
            PeerRoute::Multicast => {
                let svc = pubsub::<PeerMsg>(&node, "peer", None)?;
                Some(Multicast {
                    publisher: svc.publisher_builder().create().map_err(ipc("publisher"))?,
                    subscriber: svc
                        .subscriber_builder()
                        .create()
                        .map_err(ipc("subscriber"))?,
                    notifiers: Default::default(),
                })
            }
        };
        let report = report_service(&node, None)?
            .publisher_builder()
            .initial_max_slice_len(max_report_len(run.agents))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc("report publisher"))?;
        Ok(AgentBus {
            tick: inbox::<TickMsg>(&node, &format!("tick.{id}"), None)?,
            inbox: inbox::<PeerMsg>(&node, &format!("peer.{id}"), None)?,
            outboxes: Default::default(),
            multicast,
            cmd: outbox::<CommandMsg>(&node, "cmd", None)?,
            report,
            run: run.clone(),
            id: id as u32,
            incarnation,
            node,
            coordinator_node,
            parent,
            seq: std::cell::Cell::new(0),
            traffic: Default::default(),
            incarnations: std::cell::RefCell::new(vec![0; run.agents]),
            arena,
            rounds,
        })
    }

    /// Agents in the run.
    pub fn agents(&self) -> usize {
        self.run.agents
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
    /// tick came for `patience` and the coordinator's node is not alive, and with
    /// `Superseded` when the tick is addressed to another incarnation of this agent.
    pub fn wait_tick(&self, last: Option<u64>, patience: Duration) -> Result<TickEvent, BusError> {
        let mut buf = Vec::new();
        let mut quiet_since = Instant::now();
        loop {
            buf.clear();
            self.tick.drain(&mut buf)?;
            let mut next: Option<TickMsg> = None;
            {
                let mut traffic = self.traffic.borrow_mut();
                for m in &buf {
                    traffic.received(crate::traffic::COORDINATOR_PEER, Kind::Tick, TICK_BYTES);
                    let coordinator = crate::traffic::COORDINATOR_PEER;
                    if m.header.run != self.run.id() {
                        traffic.dropped(coordinator, DropReason::OtherRun);
                    } else if m.header.sender != COORDINATOR {
                        traffic.dropped(coordinator, DropReason::UnknownSender);
                    } else if m.kind == TICK_STOP {
                        return Ok(TickEvent::Stop);
                    } else if m.kind != TICK_STEP {
                        traffic.dropped(coordinator, DropReason::Malformed);
                    } else if m.incarnation != self.incarnation
                        || (m.pid != 0 && m.pid != std::process::id())
                    {
                        return Err(BusError::Superseded {
                            run: self.run.name.clone(),
                            agent: self.id,
                            current: m.incarnation,
                            mine: self.incarnation,
                        });
                    } else if !m.is_well_formed(&self.arena) {
                        traffic.dropped(coordinator, DropReason::NonFinite);
                    } else if last.is_some_and(|l| m.header.tick <= l)
                        || next.is_some_and(|n| n.header.tick >= m.header.tick)
                    {
                        traffic.dropped(crate::traffic::COORDINATOR_PEER, DropReason::StaleTick);
                    } else {
                        if next.is_some() {
                            // A newer tick supersedes one not yet acted on.
                            traffic
                                .dropped(crate::traffic::COORDINATOR_PEER, DropReason::StaleTick);
                        }
                        next = Some(*m);
                    }
                }
            }
            if let Some(t) = next {
                return Ok(TickEvent::Step(Box::new(t)));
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

    /// Opens the ways to `peers` now rather than at their first message: opening one
    /// creates shared-memory connections, milliseconds that would otherwise land in the
    /// first step.
    pub fn open_outboxes(&self, peers: impl IntoIterator<Item = usize>) -> Result<(), BusError> {
        for to in peers.into_iter().filter(|&to| to != self.id as usize) {
            match &self.multicast {
                Some(m) => open_once(&mut m.notifiers.borrow_mut(), to, || {
                    event(&self.node, &format!("peer.{to}.ev"), None)?
                        .notifier_builder()
                        .create()
                        .map_err(ipc("notifier"))
                })?,
                None => open_once(&mut self.outboxes.borrow_mut(), to, || {
                    peer_outbox(&self.node, to)
                })?,
            }
        }
        Ok(())
    }

    /// Sends `msg` to each agent of `to` (see [`PeerRoute`]), counted per recipient.
    pub fn send_peers(&self, to: &[usize], msg: PeerMsg) -> Result<(), BusError> {
        self.open_outboxes(to.iter().copied())?;
        match &self.multicast {
            Some(m) => {
                if !to.is_empty() {
                    m.publisher.send_copy(msg).map_err(ipc("send"))?;
                }
                let notifiers = m.notifiers.borrow();
                for j in to {
                    notifiers[j].notify().map_err(ipc("notify"))?;
                }
            }
            None => {
                let outboxes = self.outboxes.borrow();
                for j in to {
                    outboxes[j].send(msg)?;
                }
            }
        }
        let mut traffic = self.traffic.borrow_mut();
        for &j in to {
            traffic.sent(j as u32, msg.traffic_kind(), PEER_BYTES);
        }
        Ok(())
    }

    /// Sends the command, counted, after the step's traffic report (so the
    /// coordinator has the report once it has the command).
    pub fn send_command(
        &self,
        msg: CommandMsg,
        lost: &[usize],
        rejoined: &[usize],
    ) -> Result<(), BusError> {
        if msg.kind == CMD_COMMAND {
            let mut report = {
                let mut t = self.traffic.borrow_mut();
                t.sent(
                    crate::traffic::COORDINATOR_PEER,
                    Kind::Command,
                    COMMAND_BYTES,
                );
                t.take(msg.header.tick, self.id, self.incarnation)
            };
            report.lost = lost.iter().map(|&j| j as u32).collect();
            report.rejoined = rejoined.iter().map(|&j| j as u32).collect();
            send_bytes(&self.report, &crate::traffic::encode(&report))?;
        }
        self.cmd.send(msg)
    }

    /// Messages dropped so far this step.
    pub fn dropped_this_step(&self) -> u64 {
        self.traffic.borrow().dropped_so_far()
    }

    /// Receives the peer messages of `kind`/`round` for `tick` from the agents in
    /// `expected` (ascending) until all have arrived or `deadline` passes. Messages for
    /// a later phase are kept in `early` for the next call; everything else is judged
    /// by [`PeerFilter::classify`], and what is dropped is counted.
    #[allow(clippy::too_many_arguments)]
    pub fn collect_peers(
        &self,
        tick: u64,
        kind: u32,
        round: u32,
        expected: &[usize],
        linked: &dyn Fn(usize) -> bool,
        deadline: Instant,
        early: &mut Vec<PeerMsg>,
    ) -> Result<Vec<PeerMsg>, BusError> {
        let filter = PeerFilter {
            run: self.run.id(),
            me: self.id as usize,
            agents: self.run.agents,
            tick,
            kind,
            round,
            rounds: self.rounds,
            arena: &self.arena,
        };
        let mut got: Vec<PeerMsg> = Vec::new();
        // Messages carried over from an earlier call were counted when they arrived.
        let mut pending = std::mem::take(early);
        let mut fresh = Vec::new();
        loop {
            fresh.clear();
            self.inbox.drain(&mut fresh)?;
            if let Some(m) = &self.multicast {
                while let Some(sample) = m.subscriber.receive().map_err(ipc("receive"))? {
                    // Multicast echoes the agent's own messages back: not traffic.
                    if sample.header.sender != self.id {
                        fresh.push(*sample);
                    }
                }
            }
            {
                let mut traffic = self.traffic.borrow_mut();
                for m in &fresh {
                    traffic.received(m.header.sender, m.traffic_kind(), PEER_BYTES);
                }
                pending.append(&mut fresh);
                let mut incarnations = self.incarnations.borrow_mut();
                for m in pending.drain(..) {
                    match filter.classify(&m, &mut incarnations, linked, &got) {
                        Verdict::Use => got.push(m),
                        // What honest peers can send ahead: a state and every round.
                        Verdict::Later
                            if early.len() < 2 * (self.rounds as usize + 2) * self.run.agents =>
                        {
                            early.push(m)
                        }
                        Verdict::Later => traffic.dropped(m.header.sender, DropReason::Malformed),
                        Verdict::Drop(reason) => traffic.dropped(m.header.sender, reason),
                    }
                }
            }
            let complete = expected
                .iter()
                .all(|&j| got.iter().any(|g| g.header.sender as usize == j));
            if complete {
                return Ok(got);
            }
            self.check()?;
            let now = Instant::now();
            if now >= deadline {
                return Ok(got);
            }
            self.inbox.sleep((deadline - now).min(WAIT_SLICE))?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Arena;

    fn msg(sender: u32, incarnation: u32, tick: u64, kind: u32, round: u32) -> PeerMsg {
        PeerMsg {
            header: Header {
                run: 42,
                tick,
                seq: 1,
                sender,
                incarnation,
            },
            kind,
            round,
            value: [0.1, 0.2],
            ..Default::default()
        }
    }

    #[test]
    fn peer_messages_are_judged_and_bad_ones_named() {
        let arena = Arena::ROBOTARIUM;
        let f = PeerFilter {
            run: 42,
            me: 0,
            agents: 4,
            tick: 10,
            kind: PEER_ROUND,
            round: 0,
            rounds: 2,
            arena: &arena,
        };
        let mut inc = vec![0, 1, 0, 0];
        let linked = |j: usize| j != 3;
        let mut judge = |m: PeerMsg| f.classify(&m, &mut inc, &linked, &[]);
        use DropReason::*;
        assert_eq!(judge(msg(1, 1, 10, PEER_ROUND, 0)), Verdict::Use);
        let mut other = msg(1, 1, 10, PEER_ROUND, 0);
        other.header.run = 7;
        assert_eq!(judge(other), Verdict::Drop(OtherRun));
        assert_eq!(
            judge(msg(9, 0, 10, PEER_ROUND, 0)),
            Verdict::Drop(UnknownSender)
        );
        assert_eq!(
            judge(msg(0, 0, 10, PEER_ROUND, 0)),
            Verdict::Drop(UnknownSender)
        );
        assert_eq!(
            judge(msg(1, 0, 10, PEER_ROUND, 0)),
            Verdict::Drop(StaleIncarnation)
        );
        assert_eq!(judge(msg(2, 0, 9, PEER_ROUND, 0)), Verdict::Drop(StaleTick));
        assert_eq!(
            judge(msg(2, 0, 10, PEER_STATE, 0)),
            Verdict::Drop(StaleTick)
        );
        assert_eq!(judge(msg(2, 0, 10, PEER_ROUND, 1)), Verdict::Later);
        assert_eq!(judge(msg(2, 0, 11, PEER_STATE, 0)), Verdict::Later);
        assert_eq!(
            judge(msg(2, 0, 12, PEER_STATE, 0)),
            Verdict::Drop(StaleTick)
        );
        assert_eq!(
            judge(msg(2, 0, u64::MAX, PEER_STATE, 0)),
            Verdict::Drop(StaleTick)
        );
        assert_eq!(
            judge(msg(2, 0, 10, PEER_ROUND, 2)),
            Verdict::Drop(Malformed)
        );
        assert_eq!(judge(msg(2, 0, 10, 7, 0)), Verdict::Drop(Malformed));
        assert_eq!(judge(msg(3, 0, 10, PEER_ROUND, 0)), Verdict::Drop(Unlinked));
        let mut nan = msg(2, 0, 10, PEER_ROUND, 0);
        nan.filter[5] = f64::NAN;
        assert_eq!(judge(nan), Verdict::Drop(NonFinite));
        let mut far = msg(2, 0, 11, PEER_STATE, 0);
        far.value = [5.0, 0.0];
        assert_eq!(judge(far), Verdict::Drop(OutsideArena));
        // A newer incarnation is accepted and makes the older one stale.
        assert_eq!(judge(msg(2, 3, 10, PEER_ROUND, 0)), Verdict::Use);
        assert_eq!(
            judge(msg(2, 2, 10, PEER_ROUND, 0)),
            Verdict::Drop(StaleIncarnation)
        );
        let got = [msg(1, 1, 10, PEER_ROUND, 0)];
        assert_eq!(
            f.classify(&msg(1, 1, 10, PEER_ROUND, 0), &mut inc, &linked, &got),
            Verdict::Drop(Duplicate)
        );
    }
}
