//! The transport of a distributed run: fixed-size messages over iceoryx2 shared
//! memory; every wait sleeps until something arrives (no busy polling, which starves a
//! 2-core machine running many processes; a wait whose recent waits were a few dozen
//! microseconds polls for at most 100 us first, yielding its core, see
//! [`doorbell::Backoff`]), on the run's doorbells (see [`doorbell`]):
//! an agent waits for its tick on the ticks' slot, which the world rings once a step's
//! ticks are out, and for its peers on its own, where the sender of the last message
//! it waits for wakes it; the coordinator waits for the step's commands on the world's.
//! The paired event services (`<name>.ev`) wake a relay, which waits on many channels
//! at once ([`relay`]). Every wait has a deadline.
//!
//! Contract:
//! - Every message starts with a [`Header`]: run id, tick, sequence number, sender and
//!   the sender's incarnation. Receivers drop and count (see [`coverage_link::traffic`]) what is
//!   from another run, a stale tick or incarnation, an unknown or unlinked sender, not
//!   finite, or outside the arena; they never trust it.
//! - Services of a run live under a run-specific prefix, so two runs never see each
//!   other. Their limits are sized from the number of agents, with room for the
//!   coordinator, tools and restarted agents before dead ones are cleaned.
//! - The coordinator talks to agent `i` only on `tick.i` (its own pose, its reading,
//!   and the agents it is linked to this tick: alive and, with a communication radius,
//!   within it). Agent `i`'s inbox is `peer.i`: with a radius, peer messages are
//!   unicast to each linked agent, so what an agent receives grows with its neighbours,
//!   not with N; without one they are published once on `peer`, which every agent
//!   reads (see [`PeerRoute`]). Either way each recipient's doorbell is rung, and the
//!   sender knows
//!   its recipients, for the traffic counts. Commands go back on `cmd`,
//!   step traffic reports (bincode bytes) on `report`, and tools ask the coordinator
//!   for kills on `ctl`.
//!
//! The payload types are defined once, in [`crate::codec`], so every process opens the
//! same services with the same type names. `coordinator.rs` and `agent.rs` are the two
//! ends (the agent's implements [`coverage_link::link::AgentLink`]); this module holds
//! the run's identity, the service builders both ends use, and the clean-up.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Duration;

mod agent;
mod board;
mod coordinator;
mod doorbell;
pub mod relay;

use crate::codec::{CommandMsg, ControlMsg, PeerMsg, TickMsg};
pub use agent::{AgentBus, AgentEndpoint, HEARTBEAT, PeerRoute};
pub use coordinator::{ControlSender, CoordinatorBus, Eavesdropper, Injector, Received};

/// How long one wait sleeps before checking for termination and liveness.
pub const WAIT_SLICE: Duration = Duration::from_millis(100);

/// How many connections to publishers that have gone (with messages still unread) a
/// subscriber keeps until they are read: a few agents die at once at most. iceoryx2's
/// default, 128, makes every subscriber walk 128 more slots on each receive (an agent
/// receives dozens of messages a round, each a walk over every connection) and write
/// them at its creation.
const EXPIRED_CONNECTIONS: usize = 8;

pub use coverage_link::link::LinkError as BusError;

/// A transport failure at `what`, keeping the iceoryx2 error as its source.
fn ipc<E: std::error::Error + Send + Sync + 'static>(what: &'static str) -> impl Fn(E) -> BusError {
    move |e| BusError::Transport {
        what: format!("iceoryx2: {what}"),
        source: Box::new(e),
    }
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

    /// The folder that holds the run's iceoryx2 records (its nodes, its services, its
    /// listeners' sockets): `/dev/shm/<prefix>iox/`, on the shared-memory file system
    /// beside the run's segments and named under its prefix, so the run's end removes it
    /// with them. Not under iceoryx2's default `/tmp/iceoryx2`: a run creates and removes
    /// a file there for every port it opens, and on a disk file system (ext4 here) each
    /// creation scans the inodes deleted in the last half minute: a 64-agent run spent
    /// 1.5 s of its start-up there instead of 0.3 s, and its steps twice the time.
    pub fn root(&self) -> PathBuf {
        PathBuf::from(format!("{SHM_DIR}/{}iox/", self.prefix()))
    }

    /// The iceoryx2 configuration every process of the run uses. Built from defaults,
    /// never from a config file on the machine; its root is [`RunBus::root`].
    ///
    /// Dead nodes are cleaned when a node is created (a restarted agent cleans up after
    /// its predecessor) and when the run ends, not each time a service is opened: an
    /// agent opens one service per peer it talks to, and a scan per open costs
    /// milliseconds with many nodes.
    pub fn config(&self) -> Result<Config, BusError> {
        let mut cfg = Config::default();
        cfg.global.prefix = FileName::new(self.prefix().as_bytes()).map_err(ipc("run prefix"))?;
        let root = self.root();
        // A listener's socket is named `<root><prefix><u128 id>.event`: it must fit a
        // Unix socket's path (107 bytes and a NUL).
        let longest_socket = root.as_os_str().len() + self.prefix().len() + 39 + ".event".len();
        if longest_socket > 107 {
            return Err(BusError::Transport {
                what: format!("run name {:?}", self.name),
                source: format!(
                    "too long: its event sockets' paths would reach {longest_socket} bytes, more than a Unix socket's 107"
                )
                .into(),
            });
        }
        cfg.global.set_root_path(
            &iceoryx2::prelude::Path::new(root.as_os_str().as_encoded_bytes())
                .map_err(ipc("run root"))?,
        );
        cfg.global.service.cleanup_dead_nodes_on_open = false;
        cfg.defaults
            .publish_subscribe
            .subscriber_expired_connection_buffer = EXPIRED_CONNECTIONS;
        Ok(cfg)
    }

    /// Nodes a service may have: coordinator, every agent twice (a restarted agent
    /// before its dead predecessor is cleaned), tools.
    fn max_nodes(&self) -> usize {
        2 * self.agents + 4
    }

    /// A node of the run. iceoryx2 installs its SIGINT/SIGTERM handler lazily, at the
    /// first termination check: it is made here, so that a handler installed later
    /// ([`crate::guard`]) chains to it rather than being replaced by it.
    ///
    /// Only a node that may follow dead ones (`Cleaning::DeadNodes`: a restarted or
    /// hand-started agent, a tool) cleans up after them when it is created: that lists
    /// every node of the run, and 256 agents starting at once would list each other,
    /// N x N. No node cleans up when it goes: a run's end removes its objects by name,
    /// and an agent whose coordinator died calls [`clean_up_run`].
    fn node(&self, name: &str, cleaning: Cleaning) -> Result<Node<ipc::Service>, BusError> {
        let mut cfg = self.config()?;
        cfg.global.node.cleanup_dead_nodes_on_creation = cleaning == Cleaning::DeadNodes;
        cfg.global.node.cleanup_dead_nodes_on_destruction = false;
        let node = NodeBuilder::new()
            .name(&NodeName::new(name).map_err(ipc("node name"))?)
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(ipc("node"))?;
        check_termination(&node)?;
        Ok(node)
    }
}

/// Whether a new node cleans up after the run's dead nodes (see [`RunBus::node`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cleaning {
    DeadNodes,
    Nothing,
}

type Pub<T> = Publisher<ipc::Service, T, ()>;
type PubSubFactory<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;
type SliceFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;
type Sub<T> = Subscriber<ipc::Service, T, ()>;
/// How many messages a subscriber's queue holds (the oldest unread is replaced past
/// it): a phase's message from each sender, a few phases ahead.
const QUEUE: usize = 8;

/// An agent's tick queue: its step's tick and the world's words within the step, one
/// per answer once the step is irregular (an agent killed mid-step). Words come as
/// fast as agents answer, faster than a busy agent among dozens drains them: with 8,
/// words were pushed out unread and agents waited for peers already done (a kill in
/// `swarm-64`, 3 runs of 11 stalled), with 32 none of 8.
const TICK_QUEUE: usize = 32;

fn pubsub<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Option<(usize, usize, usize)>,
) -> Result<PubSubFactory<T>, BusError> {
    pubsub_queued(node, name, limits, QUEUE)
}

/// [`pubsub`], created with subscribers' queues `queue` deep.
fn pubsub_queued<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Option<(usize, usize, usize)>,
    queue: usize,
) -> Result<PubSubFactory<T>, BusError> {
    let b = node
        .service_builder(&ServiceName::new(name).map_err(ipc("service name"))?)
        .publish_subscribe::<T>();
    match limits {
        Some((publishers, subscribers, nodes)) => b
            .max_publishers(publishers)
            .max_subscribers(subscribers)
            .max_nodes(nodes)
            .subscriber_max_buffer_size(queue)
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

/// A publisher on agent `to`'s tick service `tick.<to>`; `limits` creates the service
/// (publishers, subscribers, nodes). A tick wakes its agent on the doorbells, so the
/// service has no event of its own.
fn tick_publisher(
    node: &Node<ipc::Service>,
    to: usize,
    limits: Option<(usize, usize, usize)>,
) -> Result<Pub<TickMsg>, BusError> {
    publisher_queued(node, &format!("tick.{to}"), limits, TICK_QUEUE)
}

/// A publisher on service `name` (created with `limits`, else opened).
fn publisher<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Option<(usize, usize, usize)>,
) -> Result<Pub<T>, BusError> {
    publisher_queued(node, name, limits, QUEUE)
}

/// [`publisher`], on a service created with subscribers' queues `queue` deep.
fn publisher_queued<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    limits: Option<(usize, usize, usize)>,
    queue: usize,
) -> Result<Pub<T>, BusError> {
    pubsub_queued::<T>(node, name, limits, queue)?
        .publisher_builder()
        .create()
        .map_err(ipc("publisher"))
}

/// Agent `to`'s inbox, to read (the agent's end: it sleeps on its doorbell, not on the
/// inbox's event).
fn inbox_subscriber(node: &Node<ipc::Service>, to: usize) -> Result<Sub<PeerMsg>, BusError> {
    pubsub::<PeerMsg>(node, &format!("peer.{to}"), None)?
        .subscriber_builder()
        .create()
        .map_err(ipc("inbox subscriber"))
}

/// Every message waiting on `subscriber`, copied out (each shared-memory slot released
/// at once).
fn drain<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
    subscriber: &Sub<T>,
    out: &mut Vec<T>,
) -> Result<(), BusError> {
    while let Some(s) = subscriber.receive().map_err(ipc("receive"))? {
        out.push(*s);
    }
    Ok(())
}

/// Wakes whoever waits on a doorbell slot: on the doorbell itself, and through the
/// slot's event too (`peer.<j>.ev`, or `cmd.ev` for the world's slot) when a relay
/// waits there by event ([`doorbell::Doorbells::wait_by_event`]); each event's
/// notifier is opened the first time it is needed.
#[derive(Default)]
struct Waker {
    notifiers: std::collections::BTreeMap<usize, Notifier<ipc::Service>>,
}

impl Waker {
    /// A sender after putting a message into `slot`'s inbox: counts it, and wakes the
    /// recipient if it was the last it waits for.
    fn ring(
        &mut self,
        node: &Node<ipc::Service>,
        bells: &doorbell::Doorbells,
        slot: usize,
    ) -> Result<(), BusError> {
        if bells.ring(slot) {
            bells.wake(slot);
            self.notify_if_by_event(node, bells, slot)?;
        }
        Ok(())
    }

    /// For what is not a counted message (a tick, the world's word, a READY, an
    /// injected message): counts once and wakes (see [`doorbell::Doorbells::nudge`]).
    fn nudge(
        &mut self,
        node: &Node<ipc::Service>,
        bells: &doorbell::Doorbells,
        slot: usize,
    ) -> Result<(), BusError> {
        bells.nudge(slot);
        self.notify_if_by_event(node, bells, slot)
    }

    /// Notifies `slot`'s event if a relay waits there by event.
    fn notify_if_by_event(
        &mut self,
        node: &Node<ipc::Service>,
        bells: &doorbell::Doorbells,
        slot: usize,
    ) -> Result<(), BusError> {
        if !bells.by_event(slot) {
            return Ok(());
        }
        let name = if slot == bells.world() {
            "cmd.ev".to_string()
        } else {
            format!("peer.{slot}.ev")
        };
        open_once(&mut self.notifiers, slot, || {
            event(node, &name, None)?
                .notifier_builder()
                .create()
                .map_err(ipc("notifier"))
        })?;
        self.notifiers[&slot].notify().map_err(ipc("notify"))?;
        Ok(())
    }
}

/// A publisher on the coordinator's command service `cmd` (it sleeps on the world's
/// doorbell, not on the service's event).
fn command_publisher(node: &Node<ipc::Service>) -> Result<Pub<CommandMsg>, BusError> {
    publisher(node, "cmd", None)
}

/// A publisher into agent `to`'s inbox.
fn peer_publisher(node: &Node<ipc::Service>, to: usize) -> Result<Pub<PeerMsg>, BusError> {
    publisher(node, &format!("peer.{to}"), None)
}

/// `map[key]`, opened with `open` the first time.
fn open_once<K: Ord, T>(
    map: &mut std::collections::BTreeMap<K, T>,
    key: K,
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
    // iceoryx2's check is a system call (a sleep of zero) and two locks, and every
    // wait checks: once the guard's handlers are in, a signal sets its flag, so one
    // check of iceoryx2's own (which saw any signal before them) is enough.
    static ASKED_ICEORYX2: std::sync::atomic::AtomicBool =
        std::sync::atomic::AtomicBool::new(false);
    let installed = crate::guard::installed();
    if installed && ASKED_ICEORYX2.load(std::sync::atomic::Ordering::Relaxed) {
        return if crate::guard::termination_requested() {
            Err(BusError::Terminated)
        } else {
            Ok(())
        };
    }
    match node.wait(Duration::ZERO) {
        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest) => Err(BusError::Terminated),
        _ => {
            if installed {
                ASKED_ICEORYX2.store(true, std::sync::atomic::Ordering::Relaxed);
            }
            Ok(())
        }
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
            .subscriber_max_buffer_size(QUEUE)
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

/// What [`clean_up_run`] found and did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cleanup {
    /// Nodes of the run still alive (nothing global is removed while any is).
    pub alive: usize,
    /// Objects removed: dead nodes' resources, and files left under the run's prefix.
    pub removed: usize,
    /// Why iceoryx2's own clean-up was given up, when it was (it did not finish within
    /// [`CLEANUP_LIMIT`], or failed, on damaged management data): the run's files were
    /// then removed by name alone.
    pub gave_up: Option<String>,
}

/// How long iceoryx2's clean-up of a run may take before it is given up for removing
/// the run's files by name: its waits on a damaged segment never end.
pub const CLEANUP_LIMIT: Duration = Duration::from_secs(3);

/// Where a run's objects are: its shared-memory segments, named under its prefix, and
/// its iceoryx2 records in its root folder ([`RunBus::root`]), named so too.
const SHM_DIR: &str = "/dev/shm";

/// Removes what iceoryx2 leaves of a run once no process of it is alive: stale
/// resources of dead nodes, the per-prefix node counter, and then every file still
/// named under the run's prefix (an agent killed mid-operation can leave event
/// segments iceoryx2's own clean-up does not know): one listing of each folder.
/// iceoryx2's part is bounded by [`CLEANUP_LIMIT`]; if it does not finish, or fails,
/// the files are removed by name (see [`Cleanup::gave_up`]). Never hangs.
pub fn clean_up_run(run: &RunBus) -> Result<Cleanup, BusError> {
    let cfg = run.config()?;
    let bounded = crate::guard::within(CLEANUP_LIMIT, move || remove_dead_nodes(&cfg));
    let (alive, mut removed, gave_up) = match bounded {
        Some(Ok((alive, removed))) => (alive, removed, None),
        Some(Err(e)) => (0, 0, Some(format!("{e}"))),
        None => (
            0,
            0,
            Some(format!(
                "iceoryx2's clean-up did not finish within {CLEANUP_LIMIT:?}"
            )),
        ),
    };
    if alive == 0 {
        removed += sweep(&run.prefix());
    }
    Ok(Cleanup {
        alive,
        removed,
        gave_up,
    })
}

/// Removes every object of `run` by name, in one listing of `/dev/shm`, without
/// asking iceoryx2 which of its nodes are alive: for the end of a run whose every
/// process is known gone (its coordinator's node dropped, its agents reaped). How many.
pub fn remove_run_objects(run: &RunBus) -> usize {
    sweep(&run.prefix())
}

/// iceoryx2's part of [`clean_up_run`]: (nodes alive, objects removed).
fn remove_dead_nodes(cfg: &Config) -> Result<(usize, usize), BusError> {
    let mut alive = 0;
    let mut removed = 0;
    Node::<ipc::Service>::list(cfg, |s| {
        match s {
            NodeState::Dead(view) => {
                if view.try_remove_stale_resources().is_ok() {
                    removed += 1;
                }
            }
            _ => alive += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(ipc("list nodes"))?;
    if alive == 0 {
        // Safety: no node of this run's prefix is alive, and the prefix is unique to it.
        unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(cfg) }
            .map_err(ipc("remove node counter"))?;
    }
    Ok((alive, removed))
}

/// Every entry of the shared-memory folder named `prefix...` (the run's segments and
/// its root folder): one listing.
fn objects_named(prefix: &str) -> Vec<PathBuf> {
    std::fs::read_dir(SHM_DIR).map_or_else(
        |_| Vec::new(),
        |es| {
            es.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
                .map(|e| e.path())
                .collect()
        },
    )
}

/// The objects at `path`: a file, or a folder and everything within it.
fn objects_at(path: &Path) -> usize {
    match std::fs::read_dir(path) {
        Ok(es) => 1 + es.flatten().map(|e| objects_at(&e.path())).sum::<usize>(),
        Err(_) => 1,
    }
}

/// Removes every object named `prefix...` (see [`objects_named`]), a folder with what
/// it holds; how many objects (see [`objects_at`]).
fn sweep(prefix: &str) -> usize {
    let mut removed = 0;
    for path in objects_named(prefix) {
        let objects = objects_at(&path);
        let gone = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        if gone.is_ok() {
            removed += objects;
        }
    }
    removed
}

/// How many objects of run `name` exist (its segments, its root folder and what that holds).
pub fn objects_of(name: &str) -> usize {
    let prefix = RunBus {
        name: name.to_string(),
        agents: 0,
    }
    .prefix();
    objects_named(&prefix).iter().map(|p| objects_at(p)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(name: &str) -> RunBus {
        RunBus {
            name: name.into(),
            agents: 2,
        }
    }

    #[test]
    fn a_runs_iceoryx2_records_live_in_a_folder_of_its_own_in_shared_memory() {
        let bus = run("rootcheck");
        let root = bus.root();
        assert_eq!(root, Path::new("/dev/shm/cov_rootcheck_iox/"));
        let cfg = bus.config().unwrap();
        assert_eq!(cfg.global.root_path().to_string(), root.to_string_lossy());
    }

    /// The coordinator's wait for commands, with nothing coming, returns at once for a
    /// slice under a microsecond (the end of a wall-clock deadline), as for zero.
    #[test]
    fn a_sleep_shorter_than_a_microsecond_returns_at_once() {
        let bus = run(&format!("sleep{}", std::process::id()));
        let (done, finished) = std::sync::mpsc::channel();
        let sleeper = bus.clone();
        std::thread::spawn(move || {
            let key = coverage_link::auth::RunKey::derive(
                &coverage_link::auth::RunKey::fresh().unwrap(),
                "sleep",
                1,
            );
            let world = CoordinatorBus::create(&sleeper, &key).unwrap();
            for slice in [
                Duration::ZERO,
                Duration::from_nanos(500),
                Duration::from_micros(1),
            ] {
                world.wait_commands(u64::MAX, slice).unwrap();
            }
            done.send(()).unwrap();
        });
        let slept = finished.recv_timeout(Duration::from_secs(20));
        remove_run_objects(&bus);
        assert!(slept.is_ok(), "a sleep of less than a microsecond blocked");
    }

    #[test]
    fn a_run_name_too_long_for_a_sockets_path_is_refused_naming_it() {
        let long = "r".repeat(40);
        let Err(e) = run(&long).config() else {
            panic!("a {}-byte run name was taken", long.len())
        };
        let e = e.to_string();
        assert!(e.contains(&long), "{e}");
        // The names `coordinator run` makes fit.
        assert!(run("r3fffff0ffffff").config().is_ok());
    }

    #[test]
    fn the_sweep_removes_the_root_folder_with_what_it_holds_and_counts_it() {
        let bus = run(&format!("sweep{}", std::process::id()));
        let root = bus.root();
        std::fs::create_dir_all(root.join("nodes/42")).unwrap();
        std::fs::write(root.join("nodes/42/x.details"), b"").unwrap();
        let segment = PathBuf::from(format!("{SHM_DIR}/{}seg", bus.prefix()));
        std::fs::write(&segment, b"").unwrap();
        // The folder, `nodes`, `nodes/42`, its file, and the segment.
        assert_eq!(objects_of(&bus.name), 5);
        assert_eq!(remove_run_objects(&bus), 5);
        assert!(!root.exists() && !segment.exists());
        assert_eq!(objects_of(&bus.name), 0);
    }
}
