//! The shared-memory end of a bridge between hosts, for a run that spans machines.
//! On each host a relay stands in, on that host's services, for the processes that run
//! elsewhere: [`Egress`] takes off the host's services what its processes send to
//! processes on other hosts, as [`Frame`]s; [`Ingress`] puts frames from other hosts
//! into the host's services as their senders would if they were local. The other end,
//! over the network, is `coverage_hosts`; nothing here knows of it.
//!
//! Contract:
//! - A frame is one wire message, byte for byte as its sender sealed it: relaying
//!   neither decodes nor re-seals it, so receivers judge it exactly as they judge a
//!   local message (7.3 of the design), and a run across hosts is the same run.
//! - On the coordinator's host ([`Side::World`]) every agent runs elsewhere: the relay
//!   forwards every tick, and delivers commands and reports. On an agents' host
//!   ([`Side::Host`]) the relay creates the run's services (the coordinator is
//!   elsewhere), forwards what local agents send to agents elsewhere, their commands
//!   and their reports, and delivers ticks and peer messages to local agents.
//! - A frame is checked at the door: its MAC under the run's key, and that its
//!   recipient runs on this host. What fails is counted ([`Ingress::refused`]) and never
//!   delivered.
//! - Wake-ups follow the doorbells' contract ([`super::doorbell`]): for every agent it
//!   stands in for, the egress marks the agent's slot as waited on by event and asks
//!   to be woken at the next arrival, so local senders notify that agent's inbox event
//!   once per message they put into its inbox, and it sleeps otherwise (an iceoryx2
//!   wait set over those events, in slices of [`WAIT_SLICE`](super::WAIT_SLICE)); on an
//!   agents' host it marks the world's slot too (it waits for local commands on the
//!   command event), and on the coordinator's host every agent's (it waits for their
//!   ticks). The ingress wakes a local agent on its doorbell as a local sender would,
//!   after the world's word on its tick service (a `Gone`, the `Stop`), and the agents
//!   waiting for their ticks together once the frames at hand are delivered
//!   ([`Ingress::wake_ticked`]).
//! - A report is forwarded before the command taken in the same drain (an agent sends
//!   its report first), so the coordinator has a step's report once it has its command.
//! - The ingress delivers each remote sender's messages through a publisher of its own
//!   (opened at its first message), as that sender would locally: iceoryx2 queues are
//!   per publisher and subscriber (8 deep), so one publisher for every remote sender
//!   would overwrite all but the last 8 messages of a phase.

use super::coordinator::RunServices;
use super::*;
use crate::codec::Sealed;
use coverage_link::auth::{RunKey, Tag};
use iceoryx2::waitset::{WaitSetBuilder, WaitSetRunResult};
use std::sync::atomic::{AtomicBool, Ordering};

/// One wire message between hosts.
#[derive(Debug, Clone, PartialEq)]
pub enum Frame {
    /// Agent `to`'s tick (or the world's word to it).
    Tick { to: u32, msg: TickMsg },
    /// A peer message into agent `to`'s inbox.
    Peer { to: u32, msg: PeerMsg },
    /// A peer message on the run's multicast service (everyone hears everyone).
    Multicast(PeerMsg),
    /// A command, a heartbeat or a READY, to the coordinator.
    Command(CommandMsg),
    /// A step report's bytes (MAC last), to the coordinator.
    Report(Vec<u8>),
}

/// Why bytes are not a frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("an empty frame")]
    Empty,
    #[error("unknown frame kind {0}")]
    Kind(u8),
    #[error("a frame of kind {kind} with {got} bytes (expected {want})")]
    Length { kind: u8, got: usize, want: usize },
}

const TICK: u8 = 0;
const PEER: u8 = 1;
const MULTICAST: u8 = 2;
const COMMAND: u8 = 3;
const REPORT: u8 = 4;

impl Frame {
    /// The frame's bytes: its kind, the recipient (ticks and unicast peer messages,
    /// little endian), then the message.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(5 + std::mem::size_of::<TickMsg>());
        match self {
            Frame::Tick { to, msg } => {
                out.push(TICK);
                out.extend_from_slice(&to.to_le_bytes());
                out.extend_from_slice(bytemuck::bytes_of(msg));
            }
            Frame::Peer { to, msg } => {
                out.push(PEER);
                out.extend_from_slice(&to.to_le_bytes());
                out.extend_from_slice(bytemuck::bytes_of(msg));
            }
            Frame::Multicast(msg) => {
                out.push(MULTICAST);
                out.extend_from_slice(bytemuck::bytes_of(msg));
            }
            Frame::Command(msg) => {
                out.push(COMMAND);
                out.extend_from_slice(bytemuck::bytes_of(msg));
            }
            Frame::Report(bytes) => {
                out.push(REPORT);
                out.extend_from_slice(bytes);
            }
        }
        out
    }

    /// The frame in `bytes`; a length that is not the kind's is an error.
    pub fn decode(bytes: &[u8]) -> Result<Frame, FrameError> {
        let (&kind, rest) = bytes.split_first().ok_or(FrameError::Empty)?;
        fn pod<T: bytemuck::Pod>(kind: u8, b: &[u8]) -> Result<T, FrameError> {
            let want = std::mem::size_of::<T>();
            if b.len() != want {
                return Err(FrameError::Length {
                    kind,
                    got: b.len(),
                    want,
                });
            }
            Ok(bytemuck::pod_read_unaligned(b))
        }
        fn addressed(kind: u8, b: &[u8], want: usize) -> Result<(u32, &[u8]), FrameError> {
            if b.len() != 4 + want {
                return Err(FrameError::Length {
                    kind,
                    got: b.len(),
                    want: 4 + want,
                });
            }
            let (to, msg) = b.split_at(4);
            Ok((u32::from_le_bytes(to.try_into().expect("4 bytes")), msg))
        }
        match kind {
            TICK => {
                let (to, msg) = addressed(kind, rest, std::mem::size_of::<TickMsg>())?;
                Ok(Frame::Tick {
                    to,
                    msg: pod(kind, msg)?,
                })
            }
            PEER => {
                let (to, msg) = addressed(kind, rest, std::mem::size_of::<PeerMsg>())?;
                Ok(Frame::Peer {
                    to,
                    msg: pod(kind, msg)?,
                })
            }
            MULTICAST => Ok(Frame::Multicast(pod(kind, rest)?)),
            COMMAND => Ok(Frame::Command(pod(kind, rest)?)),
            REPORT => Ok(Frame::Report(rest.to_vec())),
            k => Err(FrameError::Kind(k)),
        }
    }

    /// Whether the message is sealed under `key`.
    pub fn authentic(&self, key: &RunKey) -> bool {
        match self {
            Frame::Tick { msg, .. } => msg.authentic(key),
            Frame::Peer { msg, .. } | Frame::Multicast(msg) => msg.authentic(key),
            Frame::Command(msg) => msg.authentic(key),
            Frame::Report(bytes) => {
                let Some(split) = bytes.len().checked_sub(std::mem::size_of::<Tag>()) else {
                    return false;
                };
                let (body, tag) = bytes.split_at(split);
                key.verify(body, tag.try_into().expect("split at the tag's length"))
            }
        }
    }

    /// The agent the frame is for (`None`: the coordinator, or every agent).
    pub fn recipient(&self) -> Option<u32> {
        match self {
            Frame::Tick { to, .. } | Frame::Peer { to, .. } => Some(*to),
            _ => None,
        }
    }

    /// The agent that sent it (`None`: the coordinator, or a report, whose sender is
    /// inside its sealed bytes).
    pub fn sender(&self) -> Option<u32> {
        match self {
            Frame::Peer { msg, .. } | Frame::Multicast(msg) => Some(msg.header.sender),
            Frame::Command(msg) => Some(msg.header.sender),
            Frame::Tick { .. } | Frame::Report(_) => None,
        }
    }
}

/// Which host a relay is on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Side {
    /// The coordinator's: no agent runs here.
    World,
    /// An agents' host: `local[i]` when agent `i` runs here.
    Host { local: Vec<bool> },
}

impl Side {
    fn is_local(&self, agent: u32) -> bool {
        match self {
            Side::World => false,
            Side::Host { local } => local.get(agent as usize).copied().unwrap_or(false),
        }
    }
}

/// What local processes send elsewhere, taken off the host's services.
pub struct Egress {
    side: Side,
    /// The host's services, on an agents' host (the relay made them).
    services: Option<RunServices>,
    _node: Option<Node<ipc::Service>>,
    /// The world: every agent's tick service.
    ticks: Vec<(u32, Sub<TickMsg>)>,
    /// A host: the inboxes of the agents that run elsewhere.
    inboxes: Vec<(u32, Sub<PeerMsg>)>,
    multicast: Option<Sub<PeerMsg>>,
    /// What wakes the relay: the inbox events of the agents it stands in for.
    wakers: Vec<Listener<ipc::Service>>,
}

impl Egress {
    /// The coordinator's host: opens the services the coordinator created.
    pub fn world(run: &RunBus) -> Result<Egress, BusError> {
        let node = run.node("relay-out", Cleaning::Nothing)?;
        let mut ticks = Vec::new();
        let mut wakers = Vec::new();
        // Every agent runs elsewhere, and this relay waits for their ticks on their
        // events: the coordinator notifies those as well as the doorbells.
        let bells = super::doorbell::Doorbells::open(&run.prefix(), run.agents)?;
        for i in 0..run.agents {
            bells.wait_by_event(i);
            ticks.push((
                i as u32,
                pubsub::<TickMsg>(&node, &format!("tick.{i}"), None)?
                    .subscriber_builder()
                    .create()
                    .map_err(ipc("tick subscriber"))?,
            ));
            wakers.push(
                event(&node, &format!("peer.{i}.ev"), None)?
                    .listener_builder()
                    .create()
                    .map_err(ipc("listener"))?,
            );
        }
        Ok(Egress {
            side: Side::World,
            services: None,
            _node: Some(node),
            ticks,
            inboxes: Vec::new(),
            multicast: None,
            wakers,
        })
    }

    /// An agents' host: creates the run's services here (before any agent opens them)
    /// and stands in for the agents not in `local`.
    pub fn host(run: &RunBus, local: Vec<bool>) -> Result<Egress, BusError> {
        let services = RunServices::create(run, "relay-out")?;
        let mut inboxes = Vec::new();
        let mut wakers = Vec::new();
        let side = Side::Host { local };
        // It waits for local agents' commands on the command event too.
        services.bells.wait_by_event(services.bells.world());
        wakers.push(
            event(&services.node, "cmd.ev", None)?
                .listener_builder()
                .create()
                .map_err(ipc("command listener"))?,
        );
        for j in (0..run.agents as u32).filter(|&j| !side.is_local(j)) {
            // This relay waits on many inboxes at once, through their events: local
            // senders notify the event of an agent it stands in for, not its doorbell.
            services.bells.wait_by_event(j as usize);
            let (svc, ev) = channel::<PeerMsg>(&services.node, &format!("peer.{j}"), None)?;
            inboxes.push((
                j,
                svc.subscriber_builder()
                    .create()
                    .map_err(ipc("subscriber"))?,
            ));
            wakers.push(ev.listener_builder().create().map_err(ipc("listener"))?);
        }
        let multicast = pubsub::<PeerMsg>(&services.node, "peer", None)?
            .subscriber_builder()
            .create()
            .map_err(ipc("multicast subscriber"))?;
        Ok(Egress {
            side,
            services: Some(services),
            _node: None,
            ticks: Vec::new(),
            inboxes,
            multicast: Some(multicast),
            wakers,
        })
    }

    /// The relay's node id (on an agents' host, the node agents watch as their
    /// coordinator's).
    pub fn node_id(&self) -> u128 {
        match (&self.services, &self._node) {
            (Some(s), _) => s.node.id().value(),
            (None, Some(n)) => n.id().value(),
            (None, None) => 0,
        }
    }

    /// Forwards what comes, through `send`, until `stop` is set (checked every slice),
    /// or SIGINT/SIGTERM ([`BusError::Terminated`]).
    pub fn run(
        &self,
        stop: &AtomicBool,
        mut send: impl FnMut(Frame) -> Result<(), BusError>,
    ) -> Result<(), BusError> {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(ipc("wait set"))?;
        let mut guards = Vec::new();
        for l in &self.wakers {
            guards.push(waitset.attach_notification(l).map_err(ipc("attach"))?);
        }
        let stand_ins: Vec<usize> = self.inboxes.iter().map(|(j, _)| *j as usize).collect();
        let mut batch = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            // Before the drain: whatever lands after it is counted after this.
            let seen: Vec<u64> = match &self.services {
                Some(s) => stand_ins.iter().map(|&j| s.bells.arrivals(j)).collect(),
                None => Vec::new(),
            };
            // The commands of local agents, for the coordinator elsewhere.
            let commands_seen = self
                .services
                .as_ref()
                .map(|s| s.bells.arrivals(s.bells.world()));
            self.drain(&mut batch)?;
            for f in batch.drain(..) {
                send(f)?;
            }
            let mut again = false;
            if let Some(s) = &self.services {
                for (&j, &seen) in stand_ins.iter().zip(&seen) {
                    again |= !s.bells.wake_at(j, seen + 1);
                }
                if let Some(c) = commands_seen {
                    again |= !s.bells.wake_at(s.bells.world(), c + 1);
                }
            }
            if !again {
                match waitset.wait_and_process_once_with_timeout(
                    |_| CallbackProgression::Continue,
                    WAIT_SLICE,
                ) {
                    Ok(WaitSetRunResult::TerminationRequest) => return Err(BusError::Terminated),
                    Ok(_) => {}
                    Err(e) => return Err(ipc("wait")(e)),
                }
            }
            for l in &self.wakers {
                let _ = l.try_wait(|_| {});
            }
        }
        Ok(())
    }

    /// Everything waiting, as frames: ticks (the world), peer messages for agents
    /// elsewhere, then reports before commands (a host).
    fn drain(&self, out: &mut Vec<Frame>) -> Result<(), BusError> {
        for (i, sub) in &self.ticks {
            while let Some(s) = sub.receive().map_err(ipc("receive tick"))? {
                out.push(Frame::Tick { to: *i, msg: *s });
            }
        }
        for (j, sub) in &self.inboxes {
            while let Some(s) = sub.receive().map_err(ipc("receive"))? {
                // A peer message relayed in for a local agent never goes out again.
                if self.side.is_local(s.header.sender) {
                    out.push(Frame::Peer { to: *j, msg: *s });
                }
            }
        }
        if let Some(m) = &self.multicast {
            while let Some(s) = m.receive().map_err(ipc("receive"))? {
                // What the ingress published for local agents is not sent back.
                if self.side.is_local(s.header.sender) {
                    out.push(Frame::Multicast(*s));
                }
            }
        }
        if let Some(s) = &self.services {
            let mut commands = Vec::new();
            drain(&s.commands, &mut commands)?;
            while let Some(r) = s.reports.receive().map_err(ipc("receive report"))? {
                out.push(Frame::Report(r.payload().to_vec()));
            }
            out.extend(commands.into_iter().map(Frame::Command));
            // Tools on an agents' host have no coordinator here to ask.
            while s
                .control
                .receive()
                .map_err(ipc("receive control"))?
                .is_some()
            {}
        }
        Ok(())
    }
}

/// What became of a frame at the door.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Delivery {
    Delivered,
    /// Not delivered, and why.
    Refused(String),
}

/// Frames from elsewhere, put into the host's services.
pub struct Ingress {
    side: Side,
    key: RunKey,
    node: Node<ipc::Service>,
    /// Local agents' tick services (the coordinator is their one sender).
    ticks: std::collections::BTreeMap<usize, Pub<TickMsg>>,
    /// Per (remote sender, local recipient): a publisher into the recipient's inbox.
    peers: std::collections::BTreeMap<(u32, usize), Pub<PeerMsg>>,
    /// Per remote sender: a publisher on the multicast service.
    multicast: std::collections::BTreeMap<u32, Pub<PeerMsg>>,
    bells: Option<super::doorbell::Doorbells>,
    /// The world: per remote agent, a publisher of commands, and one of reports.
    cmd: std::collections::BTreeMap<u32, Pub<CommandMsg>>,
    /// Wakes local recipients as their senders would (see [`Waker`]).
    waker: Waker,
    reports: std::collections::BTreeMap<u32, SlicePub>,
    agents: usize,
    /// Ticks delivered whose agents are not woken yet.
    ticked: bool,
    /// Frames refused at the door.
    pub refused: u64,
}

impl Ingress {
    /// Opens the host's services (made by its coordinator, or by its [`Egress`]) to
    /// deliver into, checking every frame under `key`.
    pub fn open(run: &RunBus, side: Side, key: &RunKey) -> Result<Ingress, BusError> {
        let node = run.node("relay-in", Cleaning::Nothing)?;
        let mut ingress = Ingress {
            side: side.clone(),
            key: key.clone(),
            ticks: Default::default(),
            peers: Default::default(),
            multicast: Default::default(),
            bells: None,
            cmd: Default::default(),
            waker: Waker::default(),
            reports: Default::default(),
            agents: run.agents,
            ticked: false,
            refused: 0,
            node,
        };
        match &side {
            Side::World => {
                ingress.bells = Some(super::doorbell::Doorbells::open(&run.prefix(), run.agents)?);
            }
            Side::Host { .. } => {
                for i in (0..run.agents).filter(|&i| side.is_local(i as u32)) {
                    let tick = tick_publisher(&ingress.node, i, None)?;
                    ingress.ticks.insert(i, tick);
                }
                ingress.bells = Some(super::doorbell::Doorbells::open(&run.prefix(), run.agents)?);
            }
        }
        Ok(ingress)
    }

    /// `map[key]`, a publisher on service `name` opened the first time.
    fn publisher<K: Ord, T: std::fmt::Debug + ZeroCopySend + 'static>(
        node: &Node<ipc::Service>,
        map: &mut std::collections::BTreeMap<K, Pub<T>>,
        key: K,
        name: &str,
    ) -> Result<(), BusError> {
        open_once(map, key, || publisher(node, name, None))
    }

    /// Checks `frame` and puts it into the host's services, waking its recipient.
    pub fn deliver(&mut self, frame: &Frame) -> Result<Delivery, BusError> {
        if !frame.authentic(&self.key) {
            return Ok(self.refuse("not sealed under the run's key"));
        }
        if let Some(to) = frame.recipient()
            && !(self.side.is_local(to) && (to as usize) < self.agents)
        {
            return Ok(self.refuse(&format!("for agent {to}, which does not run here")));
        }
        if let Some(from) = frame.sender()
            && (from as usize >= self.agents || self.side.is_local(from))
        {
            return Ok(self.refuse(&format!("from agent {from}, which does not run elsewhere")));
        }
        match (frame, &self.side) {
            (Frame::Tick { to, msg }, Side::Host { .. }) => {
                let to = *to as usize;
                self.ticks[&to].send_copy(*msg).map_err(ipc("send tick"))?;
                // As the coordinator would: agents waiting for their ticks are woken
                // together once the frames at hand are delivered (`wake_ticked`); the
                // world's word wakes one waiting for its peers on its own doorbell.
                let bells = self.bells.as_ref().expect("a host's ingress has them");
                if msg.kind != crate::codec::TickKind::Step as u32 {
                    bells.nudge(to);
                }
                self.ticked = true;
            }
            (Frame::Peer { to, msg }, Side::Host { .. }) => {
                let (from, to) = (msg.header.sender, *to as usize);
                Self::publisher(
                    &self.node,
                    &mut self.peers,
                    (from, to),
                    &format!("peer.{to}"),
                )?;
                self.peers[&(from, to)]
                    .send_copy(*msg)
                    .map_err(ipc("send"))?;
                // As a local sender would: the last awaited message wakes the agent on
                // its doorbell.
                let bells = self.bells.as_ref().expect("a host's ingress has them");
                self.waker.ring(&self.node, bells, to)?;
            }
            (Frame::Multicast(msg), Side::Host { .. }) => {
                let from = msg.header.sender;
                Self::publisher(&self.node, &mut self.multicast, from, "peer")?;
                self.multicast[&from].send_copy(*msg).map_err(ipc("send"))?;
                let bells = self.bells.as_ref().expect("a host's ingress has them");
                for &i in self.ticks.keys() {
                    self.waker.ring(&self.node, bells, i)?;
                }
            }
            (Frame::Command(msg), Side::World) => {
                let from = msg.header.sender;
                Self::publisher(&self.node, &mut self.cmd, from, "cmd")?;
                self.cmd[&from].send_copy(*msg).map_err(ipc("send"))?;
                // As a local agent would: a command rings the world's doorbell, a READY
                // wakes the coordinator each time, a heartbeat never.
                let bells = self.bells.as_ref().expect("the world's ingress has them");
                let (node, world) = (&self.node, bells.world());
                match crate::codec::CommandKind::try_from(msg.kind) {
                    Ok(crate::codec::CommandKind::Command) => {
                        self.waker.ring(node, bells, world)?
                    }
                    Ok(crate::codec::CommandKind::Alive) => {}
                    _ => self.waker.nudge(node, bells, world)?,
                }
            }
            (Frame::Report(bytes), Side::World) => {
                let Some(from) =
                    crate::codec::report_sender(bytes).filter(|&a| (a as usize) < self.agents)
                else {
                    return Ok(self.refuse("a report that names no agent of the run"));
                };
                let agents = self.agents;
                open_once(&mut self.reports, from, || {
                    report_service(&self.node, None)?
                        .publisher_builder()
                        .initial_max_slice_len(max_report_len(agents))
                        .allocation_strategy(AllocationStrategy::PowerOfTwo)
                        .create()
                        .map_err(ipc("report publisher"))
                })?;
                send_bytes(&self.reports[&from], bytes)?
            }
            (f, _) => {
                let what = match f {
                    Frame::Tick { .. } => "a tick",
                    Frame::Peer { .. } | Frame::Multicast(_) => "a peer message",
                    Frame::Command(_) => "a command",
                    Frame::Report(_) => "a report",
                };
                return Ok(self.refuse(&format!("{what}, which is not for this side")));
            }
        }
        Ok(Delivery::Delivered)
    }

    /// Wakes every local agent waiting for its tick, with one call, if ticks were
    /// delivered since the last call: after the frames at hand (as the coordinator does
    /// once a step's ticks are out).
    pub fn wake_ticked(&mut self) {
        if std::mem::take(&mut self.ticked)
            && let Some(b) = &self.bells
        {
            b.nudge(b.ticks());
        }
    }

    fn refuse(&mut self, why: &str) -> Delivery {
        self.refused += 1;
        Delivery::Refused(why.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::Header;

    fn key() -> RunKey {
        RunKey::derive(&RunKey::fresh().unwrap(), "relay-test", 7)
    }

    fn peer_msg(sender: u32, key: &RunKey) -> PeerMsg {
        let msg = PeerMsg {
            header: Header {
                run: 42,
                tick: 3,
                seq: 9,
                sender,
                incarnation: 1,
                mac: [0; 32],
            },
            ..PeerMsg::default()
        };
        msg.seal(key)
    }

    #[test]
    fn frames_round_trip_byte_for_byte_and_refuse_bad_lengths() {
        let k = key();
        let frames = [
            Frame::Tick {
                to: 5,
                msg: TickMsg::stop(Header::default(), 8).seal(&k),
            },
            Frame::Peer {
                to: 2,
                msg: peer_msg(1, &k),
            },
            Frame::Multicast(peer_msg(3, &k)),
            Frame::Command(CommandMsg::alive(Header::default()).seal(&k)),
            Frame::Report(vec![1, 2, 3]),
        ];
        for f in &frames {
            let bytes = f.encode();
            assert_eq!(&Frame::decode(&bytes).unwrap(), f);
            if !matches!(f, Frame::Report(_)) {
                assert!(matches!(
                    Frame::decode(&bytes[..bytes.len() - 1]),
                    Err(FrameError::Length { .. })
                ));
                assert!(f.authentic(&k));
                assert!(!f.authentic(&key()));
            }
        }
        assert_eq!(Frame::decode(&[]), Err(FrameError::Empty));
        assert_eq!(Frame::decode(&[9, 0]), Err(FrameError::Kind(9)));
        let report = coverage_link::traffic::StepTraffic::default();
        let sealed = Frame::Report(crate::codec::encode(&report, &k));
        assert!(sealed.authentic(&k) && !sealed.authentic(&key()));
    }

    fn bus(tag: &str, agents: usize) -> RunBus {
        RunBus {
            name: format!("t{tag}{}", std::process::id()),
            agents,
        }
    }

    /// How a sleeper sleeps on a doorbell slot.
    enum Sleep {
        /// Until the count reaches this (an agent awaiting its peers, the coordinator).
        Until(u64),
        /// While the count is still this (an agent awaiting its tick).
        While(u64),
    }

    /// A sleeper on doorbell slot `slot` of `run`, in a thread of its own (as an agent
    /// or the coordinator would be); joining it says how long it slept.
    fn asleep_on(
        run: &RunBus,
        slot: usize,
        how: Sleep,
        slice: Duration,
    ) -> std::thread::JoinHandle<Duration> {
        let (prefix, agents) = (run.prefix(), run.agents);
        std::thread::spawn(move || {
            let bells = super::super::doorbell::Doorbells::open(&prefix, agents).unwrap();
            let started = std::time::Instant::now();
            match how {
                Sleep::Until(count) => {
                    bells.sleep_until(slot, count, slice, &mut Default::default())
                }
                Sleep::While(seen) => bells.sleep_while(slot, seen, slice, &mut Default::default()),
            }
            started.elapsed()
        })
    }

    /// A host's two relays for agents {0, 1} of a run of 3, and the run's key.
    fn host_of_two_of_three(tag: &str) -> (RunBus, RunKey, Egress, Ingress) {
        let run = bus(tag, 3);
        let k = key();
        let local = vec![true, true, false];
        let egress = Egress::host(&run, local.clone()).unwrap();
        let ingress = Ingress::open(&run, Side::Host { local }, &k).unwrap();
        (run, k, egress, ingress)
    }

    /// A host relay for agents {0, 1} of 3: a peer message agent 0 sends to agent 2
    /// (elsewhere) comes out of the egress; one for agent 1 from agent 2 goes into
    /// agent 1's inbox and rings its doorbell; a forged one and one for agent 2 are
    /// refused.
    #[test]
    fn a_host_relay_forwards_what_leaves_and_delivers_what_comes() {
        let (run, k, egress, mut ingress) = host_of_two_of_three("hr");
        // Agent 0's side: it sends into agent 2's inbox as it would locally.
        let node = run.node("agent-0", Cleaning::Nothing).unwrap();
        let to_two = peer_publisher(&node, 2).unwrap();
        to_two.send_copy(peer_msg(0, &k)).unwrap();
        let inbox_one = channel::<PeerMsg>(&node, "peer.1", None)
            .unwrap()
            .0
            .subscriber_builder()
            .create()
            .unwrap();
        let mut out = Vec::new();
        egress.drain(&mut out).unwrap();
        assert_eq!(
            out,
            [Frame::Peer {
                to: 2,
                msg: peer_msg(0, &k)
            }]
        );
        let bells = super::super::doorbell::Doorbells::open(&run.prefix(), 3).unwrap();
        let before = bells.arrivals(1);
        let came = Frame::Peer {
            to: 1,
            msg: peer_msg(2, &k),
        };
        assert_eq!(ingress.deliver(&came).unwrap(), Delivery::Delivered);
        assert_eq!(bells.arrivals(1), before + 1);
        assert_eq!(*inbox_one.receive().unwrap().unwrap(), peer_msg(2, &k));
        let forged = Frame::Peer {
            to: 1,
            msg: peer_msg(2, &key()),
        };
        assert!(matches!(
            ingress.deliver(&forged).unwrap(),
            Delivery::Refused(_)
        ));
        let elsewhere = Frame::Peer {
            to: 2,
            msg: peer_msg(0, &k),
        };
        assert!(matches!(
            ingress.deliver(&elsewhere).unwrap(),
            Delivery::Refused(_)
        ));
        assert_eq!(ingress.refused, 2);
        assert!(inbox_one.receive().unwrap().is_none());
        // Nothing relayed in goes out again.
        egress.drain(&mut out).unwrap();
        assert_eq!(out.len(), 1);
        drop((to_two, inbox_one, node, ingress, egress, bells));
        remove_run_objects(&run);
    }

    /// A host's ingress wakes a local agent sleeping on its doorbell as a local sender
    /// would: at the last peer message it awaits; and at the world's word on its tick
    /// service (here the `Stop`); and the agents waiting for their ticks, on the ticks'
    /// doorbell, once the frames at hand are delivered. The agents it stands in for are
    /// marked as woken by event.
    #[test]
    fn a_hosts_ingress_wakes_a_local_agent_on_its_doorbell() {
        let (run, k, _egress, mut ingress) = host_of_two_of_three("hw");
        let bells = super::super::doorbell::Doorbells::open(&run.prefix(), 3).unwrap();
        assert!(bells.by_event(2) && !bells.by_event(0) && !bells.by_event(1));
        let slice = Duration::from_secs(20);
        // Agent `i` sleeps, in a thread of its own, until `count` messages have come;
        // how long it slept.
        let sleeper = |i: usize, count: u64| asleep_on(&run, i, Sleep::Until(count), slice);
        // Agent 1 awaits one message: the ingress delivers it.
        let asleep = sleeper(1, bells.arrivals(1) + 1);
        std::thread::sleep(Duration::from_millis(50));
        let frame = Frame::Peer {
            to: 1,
            msg: peer_msg(2, &k),
        };
        assert_eq!(ingress.deliver(&frame).unwrap(), Delivery::Delivered);
        let slept = asleep.join().unwrap();
        assert!(
            slept < slice / 4,
            "not woken by its peer message: {slept:?}"
        );
        // Agent 0 awaits a peer; a frame on its tick service (the world's word) wakes it.
        let asleep = sleeper(0, bells.arrivals(0) + 1);
        std::thread::sleep(Duration::from_millis(50));
        let tick = TickMsg::stop(
            Header {
                run: run.id(),
                tick: u64::MAX,
                seq: 1,
                sender: crate::codec::COORDINATOR,
                incarnation: 0,
                mac: [0; 32],
            },
            3,
        )
        .seal(&k);
        let frame = Frame::Tick { to: 0, msg: tick };
        // Agent 1 waits for its tick, on the ticks' doorbell: woken once the frames at
        // hand are delivered, all ticked agents at once.
        let seen = bells.arrivals(bells.ticks());
        let ticked = asleep_on(&run, bells.ticks(), Sleep::While(seen), slice);
        assert_eq!(ingress.deliver(&frame).unwrap(), Delivery::Delivered);
        let slept = asleep.join().unwrap();
        assert!(
            slept < slice / 4,
            "not woken by the world's word: {slept:?}"
        );
        assert!(
            !ticked.is_finished(),
            "a tick-waiter woken before the frames were delivered"
        );
        ingress.wake_ticked();
        let slept = ticked.join().unwrap();
        assert!(
            slept < slice / 4,
            "the ticks delivered woke nobody: {slept:?}"
        );
        drop((ingress, bells));
        remove_run_objects(&run);
    }

    /// The world's ingress wakes the coordinator as local agents would, on the world's
    /// doorbell: a command is counted and wakes only at the coordinator's target, a
    /// heartbeat is not counted and wakes nobody, a READY wakes it each time.
    #[test]
    fn the_worlds_ingress_rings_the_coordinators_doorbell_for_commands_only() {
        let run = bus("wd", 2);
        let k = key();
        let world = crate::bus::CoordinatorBus::create(&run, &k).unwrap();
        let mut ingress = Ingress::open(&run, Side::World, &k).unwrap();
        let command = |kind: crate::codec::CommandKind, seq: u64| {
            let mut m = CommandMsg::alive(Header {
                run: run.id(),
                tick: 3,
                seq,
                sender: 1,
                incarnation: 0,
                mac: [0; 32],
            });
            m.kind = kind as u32;
            Frame::Command(m.seal(&k))
        };
        let slice = Duration::from_secs(20);
        // The coordinator, in a thread of its own, asleep on the world's slot until
        // `count` commands have come; how long it slept.
        let sleeper = |count: u64| asleep_on(&run, run.agents, Sleep::Until(count), slice);
        let seen = world.commands_arrived();
        let beat = command(crate::codec::CommandKind::Alive, 1);
        assert_eq!(ingress.deliver(&beat).unwrap(), Delivery::Delivered);
        assert_eq!(world.commands_arrived(), seen, "a heartbeat is not counted");
        // It awaits two commands: the first leaves it asleep, the second wakes it.
        let asleep = sleeper(seen + 2);
        std::thread::sleep(Duration::from_millis(50));
        let cmd = command(crate::codec::CommandKind::Command, 2);
        assert_eq!(ingress.deliver(&cmd).unwrap(), Delivery::Delivered);
        assert_eq!(world.commands_arrived(), seen + 1);
        std::thread::sleep(Duration::from_millis(50));
        assert!(
            !asleep.is_finished(),
            "woken before the last awaited command"
        );
        let cmd = command(crate::codec::CommandKind::Command, 3);
        assert_eq!(ingress.deliver(&cmd).unwrap(), Delivery::Delivered);
        let slept = asleep.join().unwrap();
        assert!(slept < slice / 4, "the last awaited command woke nobody");
        // A READY wakes it whatever it awaits.
        let asleep = sleeper(world.commands_arrived() + 5);
        std::thread::sleep(Duration::from_millis(50));
        let ready = command(crate::codec::CommandKind::Ready, 4);
        assert_eq!(ingress.deliver(&ready).unwrap(), Delivery::Delivered);
        let slept = asleep.join().unwrap();
        assert!(slept < slice / 4, "a READY did not wake the coordinator");
        let taken = world.receive_commands().unwrap();
        assert_eq!(taken.len(), 4, "all were delivered: {taken:?}");
        drop((ingress, world));
        remove_run_objects(&run);
    }

    /// Twelve remote senders in one phase: each through a publisher of its own, so the
    /// recipient's 8-deep queues lose none of them; and a report is routed by the agent
    /// it names.
    #[test]
    fn more_remote_senders_than_a_queue_holds_lose_nothing() {
        let run = bus("many", 13);
        let k = key();
        let mut local = vec![false; 13];
        local[0] = true;
        let _egress = Egress::host(&run, local.clone()).unwrap();
        let mut ingress = Ingress::open(&run, Side::Host { local }, &k).unwrap();
        let node = run.node("agent-0", Cleaning::Nothing).unwrap();
        let inbox = channel::<PeerMsg>(&node, "peer.0", None)
            .unwrap()
            .0
            .subscriber_builder()
            .create()
            .unwrap();
        for from in 1..13 {
            let f = Frame::Peer {
                to: 0,
                msg: peer_msg(from, &k),
            };
            assert_eq!(ingress.deliver(&f).unwrap(), Delivery::Delivered);
        }
        let mut got = Vec::new();
        while let Some(m) = inbox.receive().unwrap() {
            got.push(m.header.sender);
        }
        got.sort_unstable();
        assert_eq!(got, (1..13).collect::<Vec<u32>>());
        let t = coverage_link::traffic::StepTraffic {
            step: 9,
            agent: 7,
            ..Default::default()
        };
        assert_eq!(
            crate::codec::report_sender(&crate::codec::encode(&t, &k)),
            Some(7)
        );
        assert_eq!(crate::codec::report_sender(&[]), None);
        drop((inbox, node, ingress));
        remove_run_objects(&run);
    }
}
