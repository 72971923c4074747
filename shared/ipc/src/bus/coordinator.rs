//! The coordinator's end of a run (it creates every service), and the tools' ends:
//! [`ControlSender`] for requests against a live run, [`Injector`] for feeding it bad
//! input.

use super::board::{BoardFactory, WriteBoard, board, tick_board};
use super::doorbell::Doorbells;
use super::*;
use crate::codec::{
    COORDINATOR, CommandKind, ControlKind, DecodeError, Header, NO_RESTART, Sealed,
};
use coverage_link::auth::RunKey;
use coverage_link::link::{JoinRequest, LinkEvent};
use coverage_link::proto::{StepOutput, Tick};
use coverage_link::traffic::DropReason;

/// A command-channel message, decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum Received {
    /// An agent process is up, as this incarnation and pid: either the one the
    /// coordinator started, or one started by hand asking to join.
    Ready(JoinRequest),
    /// A step's command and digest (without its traffic report, which comes apart).
    Output {
        agent: usize,
        output: Box<StepOutput>,
    },
    /// An agent (this incarnation of it) is alive and waiting for its peers.
    Alive { agent: usize, incarnation: u32 },
}

/// Every service of a run on one host, created with its limits: the agents' inboxes
/// and ticks, the multicast service, commands, reports, control requests and the
/// doorbells. The coordinator's end holds them; so does a host's relay
/// ([`super::relay`]) on a host of a run that spans machines, where the coordinator is
/// elsewhere.
pub(super) struct RunServices {
    pub(super) node: Node<ipc::Service>,
    pub(super) ticks: Vec<Pub<TickMsg>>,
    pub(super) commands: Sub<CommandMsg>,
    pub(super) reports: SliceSub,
    pub(super) control: Sub<ControlMsg>,
    // Kept so the agents' inboxes and the multicast service exist for the whole run.
    _peers: Vec<(PubSubFactory<PeerMsg>, EventFactory)>,
    _multicast: PubSubFactory<PeerMsg>,
    /// The agents' boards, when their peer messages go there
    /// ([`CoordinatorBus::create_boards`]): kept for the whole run, so that a
    /// restarted agent writes the board its peers already read.
    boards: Vec<BoardFactory>,
    /// With boards, each agent's ticks too: (its step tick, the world's word), written
    /// here alone.
    tick_boards: Vec<WriteBoard<TickMsg>>,
    _commands_event: EventFactory,
    /// The agents' wake-up counters, mapped for the run's length (the file is removed
    /// with the run's other objects).
    pub(super) bells: Doorbells,
}

impl RunServices {
    /// Creates them, on a node named `node_name`.
    pub(super) fn create(run: &RunBus, node_name: &str) -> Result<Self, BusError> {
        let node = run.node(node_name, Cleaning::Nothing)?;
        let bells = Doorbells::create(&run.prefix(), run.agents)?;
        let n = run.agents;
        let nodes = run.max_nodes();
        // Every agent twice, plus tools and a relay, may publish into any inbox or to
        // the coordinator.
        let many = 2 * n + 4;
        let peers = (0..n)
            .map(|i| channel::<PeerMsg>(&node, &format!("peer.{i}"), Some(((many, 4), nodes))))
            .collect::<Result<Vec<_>, _>>()?;
        // Publishers: the coordinator (or a relay) and a tool; subscribers: the agent
        // twice while a dead one awaits cleanup, and two tools (or a relay).
        let ticks = (0..n)
            .map(|i| tick_publisher(&node, i, Some((2, 2 + 2, nodes))))
            .collect::<Result<Vec<_>, _>>()?;
        let multicast = pubsub::<PeerMsg>(&node, "peer", Some((many, many, nodes)))?;
        // The event `cmd.ev` is for a relay (on an agents' host) to wait on.
        let (commands, commands_event) =
            channel::<CommandMsg>(&node, "cmd", Some(((many, 4), nodes)))?;
        let commands = commands
            .subscriber_builder()
            .create()
            .map_err(ipc("command subscriber"))?;
        let reports = report_service(&node, Some((many, 4, nodes)))?
            .subscriber_builder()
            .create()
            .map_err(ipc("report subscriber"))?;
        let control = pubsub::<ControlMsg>(&node, "ctl", Some((4, 2, nodes)))?
            .subscriber_builder()
            .create()
            .map_err(ipc("control subscriber"))?;
        Ok(RunServices {
            node,
            ticks,
            commands,
            reports,
            control,
            _peers: peers,
            _commands_event: commands_event,
            _multicast: multicast,
            boards: Vec::new(),
            tick_boards: Vec::new(),
            bells,
        })
    }
}

/// The coordinator's end: creates every service of the run.
pub struct CoordinatorBus {
    run: RunBus,
    key: RunKey,
    /// Where commands and control requests are checked: MAC, run, replay.
    gate: std::cell::RefCell<crate::codec::Gate>,
    services: RunServices,
    /// Wakes agents whose ticks a relay forwards (it waits on their events).
    waker: std::cell::RefCell<Waker>,
    seq: std::cell::Cell<u64>,
    /// Command messages dropped: other run, unknown sender, not finite.
    pub dropped_commands: std::cell::Cell<usize>,
    /// Commands, reports and control requests not sealed under the run's key:
    /// dropped unread.
    pub unauthenticated: std::cell::Cell<usize>,
    /// Sealed commands and requests refused as copies of ones already taken.
    pub replayed: std::cell::Cell<usize>,
    /// How the recent waits for the step's commands went: whether the next polls
    /// before it sleeps (see [`super::doorbell::Backoff`]).
    pace: std::cell::Cell<super::doorbell::Backoff>,
}

impl CoordinatorBus {
    /// Creates the run's services; every message is sealed and checked under `key`.
    pub fn create(run: &RunBus, key: &RunKey) -> Result<Self, BusError> {
        Ok(CoordinatorBus {
            run: run.clone(),
            key: key.clone(),
            gate: std::cell::RefCell::new(crate::codec::Gate::new(run.id(), key.clone())),
            services: RunServices::create(run, "coordinator")?,
            waker: Default::default(),
            seq: std::cell::Cell::new(0),
            dropped_commands: std::cell::Cell::new(0),
            unauthenticated: std::cell::Cell::new(0),
            replayed: std::cell::Cell::new(0),
            pace: Default::default(),
        })
    }

    /// Creates every agent's board, for a run whose peer messages go there
    /// ([`PeerRoute::Board`](super::PeerRoute::Board)): read by any agent, its
    /// restarted self and a tool, before dead readers are cleaned.
    pub fn create_boards(&mut self) -> Result<(), BusError> {
        let (n, nodes) = (self.run.agents, self.run.max_nodes());
        let readers = 2 * n + 4;
        self.services.boards = (0..n)
            .map(|i| board(&self.services.node, i, Some((readers, nodes))))
            .collect::<Result<Vec<_>, _>>()?;
        self.services.tick_boards = (0..n)
            .map(|i| {
                let service = tick_board(&self.services.node, i, Some((readers, nodes)))?;
                WriteBoard::open(service, 2)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(())
    }

    /// The coordinator node's id, for agents to check it is alive.
    pub fn node_id(&self) -> u128 {
        self.services.node.id().value()
    }

    fn header(&self, tick: u64) -> Header {
        let seq = self.seq.get() + 1;
        self.seq.set(seq);
        Header {
            run: self.run.id(),
            tick,
            seq,
            sender: COORDINATOR,
            incarnation: 0,
            mac: [0; 32],
        }
    }

    fn count_unauthenticated(&self) {
        self.unauthenticated.set(self.unauthenticated.get() + 1);
    }

    /// `m` through the gate; what is unsealed or replayed is counted here (`Err(None)`),
    /// any other refusal is the caller's to count.
    fn through_gate<T: Sealed>(&self, m: &T) -> Result<(), Option<DropReason>> {
        match self.gate.borrow_mut().admit(m) {
            Ok(()) => Ok(()),
            Err(DropReason::Unauthenticated) => {
                self.count_unauthenticated();
                Err(None)
            }
            Err(DropReason::Replayed) => {
                self.replayed.set(self.replayed.get() + 1);
                Err(None)
            }
            Err(reason) => Err(Some(reason)),
        }
    }

    /// Sends agent `agent` its tick; returns its size on the wire. The agent is woken
    /// once the step's ticks are all out ([`CoordinatorBus::wake_ticked`]).
    pub fn send_tick(&self, agent: usize, tick: &Tick) -> Result<usize, BusError> {
        let msg = TickMsg::encode(self.header(tick.step), tick, self.run.agents);
        self.send_to(agent, msg)?;
        Ok(std::mem::size_of::<TickMsg>())
    }

    /// Wakes every agent waiting for its tick, with one call: the step's ticks (or the
    /// stop ticks) are all out (see [`super::doorbell::Doorbells::ticks`]).
    pub fn wake_ticked(&self) {
        let bells = &self.services.bells;
        bells.nudge(bells.ticks());
    }

    /// Tells agent `agent`, within step `step`, that `peers` are out of the run; wakes
    /// it on its own doorbell, where it sleeps while it waits for its peers.
    pub fn send_gone(&self, agent: usize, step: u64, peers: &[usize]) -> Result<(), BusError> {
        self.send_to(
            agent,
            TickMsg::gone(self.header(step), peers, self.run.agents),
        )?;
        self.services.bells.nudge(agent);
        Ok(())
    }

    /// Sends agent `agent` the stop tick, and wakes it on its own doorbell (as
    /// `send_gone`); one waiting for its tick is woken by
    /// [`CoordinatorBus::wake_ticked`].
    pub fn send_stop(&self, agent: usize) -> Result<(), BusError> {
        self.send_to(agent, TickMsg::stop(self.header(u64::MAX), self.run.agents))?;
        self.services.bells.nudge(agent);
        Ok(())
    }

    /// Seals `msg` and sends it on agent `agent`'s tick channel (notifying its event
    /// when a relay forwards its ticks). iceoryx2 asserts (it panics) on a damaged
    /// connection segment: that is this agent's channel only, and is
    /// [`BusError::Damaged`], so the world can declare the agent dead and go on.
    fn send_to(&self, agent: usize, msg: TickMsg) -> Result<(), BusError> {
        let msg = msg.seal(&self.key);
        if let Some(b) = self.services.tick_boards.get(agent) {
            let k = usize::from(msg.kind != crate::codec::TickKind::Step as u32);
            b.write(k, msg);
            return Ok(());
        }
        let publisher = &self.services.ticks[agent];
        let (node, bells) = (&self.services.node, &self.services.bells);
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            publisher.send_copy(msg).map_err(ipc("send tick"))?;
            self.waker
                .borrow_mut()
                .notify_if_by_event(node, bells, agent)
        }))
        .unwrap_or_else(|panic| {
            Err(BusError::Damaged {
                agent,
                what: crate::guard::panic_text(&*panic),
            })
        })
    }

    /// Every command message waiting that is sealed under the run's key, of this run,
    /// from an agent of it, of a known kind and finite, decoded; the rest is dropped and
    /// counted in `unauthenticated` or `dropped_commands`.
    pub fn receive_commands(&self) -> Result<Vec<Received>, BusError> {
        let mut buf = Vec::new();
        drain(&self.services.commands, &mut buf)?;
        let mut out = Vec::with_capacity(buf.len());
        for m in &buf {
            match self.through_gate(m) {
                Ok(()) => {}
                Err(None) => continue,
                Err(Some(_)) => {
                    self.dropped_commands.set(self.dropped_commands.get() + 1);
                    continue;
                }
            }
            let agent = m.header.sender as usize;
            let kind = CommandKind::try_from(m.kind);
            let ours = agent < self.run.agents;
            match kind {
                Ok(CommandKind::Ready) if ours => out.push(Received::Ready(JoinRequest {
                    agent,
                    incarnation: m.header.incarnation,
                    pid: m.pid,
                })),
                Ok(CommandKind::Alive) if ours => out.push(Received::Alive {
                    agent,
                    incarnation: m.header.incarnation,
                }),
                Ok(CommandKind::Command) if ours && m.is_finite() => {
                    let (command, report) = m.decode();
                    out.push(Received::Output {
                        agent,
                        output: Box::new(StepOutput {
                            step: m.header.tick,
                            incarnation: m.header.incarnation,
                            command,
                            report,
                            lost: Vec::new(),
                            rejoined: Vec::new(),
                            traffic: None,
                        }),
                    });
                }
                _ => self.dropped_commands.set(self.dropped_commands.get() + 1),
            }
        }
        Ok(out)
    }

    /// Commands counted into the coordinator's doorbell so far: read before
    /// [`CoordinatorBus::receive_commands`], so that a command still awaited after it
    /// is counted later (see [`super::doorbell`]).
    pub fn commands_arrived(&self) -> u64 {
        let bells = &self.services.bells;
        bells.arrivals(bells.world())
    }

    /// Sleeps until the command count reaches `wake_at` (the count read before the
    /// last drain plus the commands still awaited), a READY arrives, or `slice` passes
    /// (heartbeats wake nobody: they are read after the slice); fails on SIGINT/SIGTERM.
    pub fn wait_commands(&self, wake_at: u64, slice: Duration) -> Result<(), BusError> {
        crate::guard::pet();
        check_termination(&self.services.node)?;
        let bells = &self.services.bells;
        let mut pace = self.pace.get();
        bells.sleep_until(bells.world(), wake_at, slice.min(WAIT_SLICE), &mut pace);
        self.pace.set(pace);
        Ok(())
    }

    /// Fails on SIGINT/SIGTERM.
    pub fn check_termination(&self) -> Result<(), BusError> {
        crate::guard::pet();
        check_termination(&self.services.node)
    }

    /// Every step report waiting and sealed under the run's key, decoded (or why not);
    /// the unsealed ones are dropped and counted in `unauthenticated`.
    pub fn receive_reports(
        &self,
    ) -> Result<Vec<Result<coverage_link::traffic::StepTraffic, DecodeError>>, BusError> {
        let mut out = Vec::new();
        while let Some(s) = self
            .services
            .reports
            .receive()
            .map_err(ipc("receive report"))?
        {
            match crate::codec::decode(s.payload(), &self.key, self.run.agents) {
                Err(DecodeError::Unauthenticated) => self.count_unauthenticated(),
                r => out.push(r),
            }
        }
        Ok(out)
    }

    /// Every control request of this run waiting, as link events.
    pub fn receive_control(&self) -> Result<Vec<LinkEvent>, BusError> {
        let mut out = Vec::new();
        while let Some(s) = self
            .services
            .control
            .receive()
            .map_err(ipc("receive control"))?
        {
            match self.through_gate(&*s) {
                Ok(()) => {}
                Err(None) => continue,
                Err(Some(reason)) => {
                    out.push(LinkEvent::BadRequest {
                        agent: u64::from(s.agent),
                        detail: format!("a request refused as {}", reason.name()),
                    });
                    continue;
                }
            }
            out.push(match ControlKind::try_from(s.kind) {
                Ok(ControlKind::Kill) => LinkEvent::KillRequest {
                    agent: u64::from(s.agent),
                    restart_after: (s.restart_after != NO_RESTART).then_some(s.restart_after),
                },
                Ok(ControlKind::Net) => match s.net_fault() {
                    Ok(f) => LinkEvent::NetRequest(f),
                    Err(why) => LinkEvent::BadRequest {
                        agent: u64::from(s.agent),
                        detail: format!("a network fault refused: {why}"),
                    },
                },
                Err(_) => LinkEvent::BadRequest {
                    agent: u64::from(s.agent),
                    detail: format!("unknown request kind {} for agent {}", s.kind, s.agent),
                },
            });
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
    run: u64,
    key: RunKey,
}

impl ControlSender {
    /// Opens the run's control service; requests are sealed under `key`.
    pub fn open(run: &RunBus, key: &RunKey) -> Result<Self, BusError> {
        let node = run.node("tool", Cleaning::DeadNodes)?;
        let publisher = publisher::<ControlMsg>(&node, "ctl", None)?;
        Ok(ControlSender {
            _node: node,
            publisher,
            run: run.id(),
            key: key.clone(),
        })
    }

    /// Asks the coordinator to kill `agent`, restarting it `restart_after` steps later
    /// if given.
    pub fn kill(&self, agent: u32, restart_after: Option<u32>) -> Result<(), BusError> {
        self.send(ControlMsg {
            header: self.header(),
            kind: ControlKind::Kill as u32,
            agent,
            restart_after: restart_after.unwrap_or(NO_RESTART),
            ..ControlMsg::default()
        })
    }

    /// Asks the coordinator to add network fault `f` from its next step on, for
    /// `f.steps[1] - f.steps[0]` steps.
    pub fn net(&self, f: &coverage_link::netfault::NetFault) -> Result<(), BusError> {
        self.send(ControlMsg::net(self.header(), f))
    }

    fn header(&self) -> Header {
        Header {
            run: self.run,
            sender: crate::codec::COORDINATOR - 1,
            // Tools come and go: the clock keeps their requests' numbers rising, so a
            // request copied off the bus and sent again is refused.
            seq: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64),
            ..Header::default()
        }
    }

    fn send(&self, msg: ControlMsg) -> Result<(), BusError> {
        let msg = msg.seal(&self.key);
        self.publisher.send_copy(msg).map_err(ipc("send control"))?;
        Ok(())
    }
}

/// A raw sender into a live run's services, and an eavesdropper on them, for tools and
/// for tests that feed a run bad input: whatever it sends (forged, unsealed, or copied
/// off the bus), the agents and the coordinator must drop and count, never trust.
pub struct Injector {
    node: Node<ipc::Service>,
    report: SlicePub,
    peers: std::collections::BTreeMap<usize, Pub<PeerMsg>>,
    ticks: std::collections::BTreeMap<usize, Pub<TickMsg>>,
    cmd: Pub<CommandMsg>,
    ctl: Pub<ControlMsg>,
    /// Whoever it sends to is woken there, as by a real sender.
    bells: Doorbells,
    waker: Waker,
}

/// A subscriber on one of a live run's services: copies of what its members send.
pub struct Eavesdropper<T: std::fmt::Debug + ZeroCopySend + 'static> {
    subscriber: Sub<T>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> Eavesdropper<T> {
    /// The next message sent on the service, waiting up to `timeout`.
    pub fn next(&self, timeout: Duration) -> Result<Option<T>, BusError> {
        let end = std::time::Instant::now() + timeout;
        loop {
            if let Some(s) = self.subscriber.receive().map_err(ipc("receive"))? {
                return Ok(Some(*s));
            }
            if std::time::Instant::now() >= end {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

impl Injector {
    pub fn open(run: &RunBus) -> Result<Self, BusError> {
        let node = run.node("injector", Cleaning::DeadNodes)?;
        let report = report_service(&node, None)?
            .publisher_builder()
            .initial_max_slice_len(4096)
            .create()
            .map_err(ipc("report publisher"))?;
        let cmd = command_publisher(&node)?;
        let ctl = publisher::<ControlMsg>(&node, "ctl", None)?;
        Ok(Injector {
            node,
            report,
            peers: Default::default(),
            ticks: Default::default(),
            cmd,
            ctl,
            bells: Doorbells::open(&run.prefix(), run.agents)?,
            waker: Waker::default(),
        })
    }

    /// Sends `msg` into agent `to`'s inbox as is, and wakes the agent.
    pub fn send_peer(&mut self, to: usize, msg: PeerMsg) -> Result<(), BusError> {
        open_once(&mut self.peers, to, || peer_publisher(&self.node, to))?;
        self.peers[&to].send_copy(msg).map_err(ipc("send"))?;
        self.waker.nudge(&self.node, &self.bells, to)
    }

    /// Sends `msg` on agent `to`'s tick service as is, and wakes the agent, whether it
    /// waits for its tick or for its peers.
    pub fn send_tick(&mut self, to: usize, msg: TickMsg) -> Result<(), BusError> {
        open_once(&mut self.ticks, to, || tick_publisher(&self.node, to, None))?;
        self.ticks[&to].send_copy(msg).map_err(ipc("send tick"))?;
        self.bells.nudge(self.bells.ticks());
        self.waker.nudge(&self.node, &self.bells, to)
    }

    /// Sends `msg` to the coordinator's command service as is, and wakes it.
    pub fn send_command(&mut self, msg: CommandMsg) -> Result<(), BusError> {
        self.cmd.send_copy(msg).map_err(ipc("send command"))?;
        let world = self.bells.world();
        self.waker.nudge(&self.node, &self.bells, world)
    }

    /// Sends `msg` to the coordinator's control service as is.
    pub fn send_control(&self, msg: ControlMsg) -> Result<(), BusError> {
        self.ctl.send_copy(msg).map_err(ipc("send control"))?;
        Ok(())
    }

    /// Sends `bytes` as a step report.
    pub fn send_report(&self, bytes: &[u8]) -> Result<(), BusError> {
        send_bytes(&self.report, bytes)
    }

    /// Listens on service `name` (`tick.3`, `peer.0`, `cmd`, ...) of payload `T`.
    pub fn eavesdrop<T: std::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        name: &str,
    ) -> Result<Eavesdropper<T>, BusError> {
        let subscriber = pubsub::<T>(&self.node, name, None)?
            .subscriber_builder()
            .create()
            .map_err(ipc("subscriber"))?;
        Ok(Eavesdropper { subscriber })
    }
}
