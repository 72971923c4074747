//! The coordinator's end of a run (it creates every service), and the tools' ends:
//! [`ControlSender`] for requests against a live run, [`Injector`] for feeding it bad
//! input.

use super::*;
use crate::codec::{COORDINATOR, CommandKind, ControlKind, Header, NO_RESTART};
use coverage_link::link::{JoinRequest, LinkEvent};
use coverage_link::proto::{StepOutput, Tick};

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

    fn header(&self, tick: u64) -> Header {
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

    /// Sends agent `agent` its tick; returns its size on the wire.
    pub fn send_tick(&self, agent: usize, tick: &Tick) -> Result<usize, BusError> {
        let msg = TickMsg::encode(self.header(tick.step), tick, self.run.agents);
        self.ticks[agent].send(msg)?;
        Ok(std::mem::size_of::<TickMsg>())
    }

    /// Tells agent `agent`, within step `step`, that `peers` are out of the run.
    pub fn send_gone(&self, agent: usize, step: u64, peers: &[usize]) -> Result<(), BusError> {
        let msg = TickMsg::gone(self.header(step), peers, self.run.agents);
        self.ticks[agent].send(msg)
    }

    /// Sends agent `agent` the stop tick.
    pub fn send_stop(&self, agent: usize) -> Result<(), BusError> {
        self.ticks[agent].send(TickMsg::stop(self.header(u64::MAX), self.run.agents))
    }

    /// Every command message waiting that is of this run, from an agent of it, of a
    /// known kind and finite, decoded; the rest is dropped and counted in
    /// `dropped_commands`.
    pub fn receive_commands(&self) -> Result<Vec<Received>, BusError> {
        let mut buf = Vec::new();
        self.commands.drain(&mut buf)?;
        let mut out = Vec::with_capacity(buf.len());
        for m in &buf {
            let agent = m.header.sender as usize;
            let kind = CommandKind::try_from(m.kind);
            let ours = m.header.run == self.run.id() && agent < self.run.agents;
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
    ) -> Result<Vec<Result<coverage_link::traffic::StepTraffic, crate::codec::DecodeError>>, BusError>
    {
        let mut out = Vec::new();
        while let Some(s) = self.reports.receive().map_err(ipc("receive report"))? {
            out.push(crate::codec::decode(s.payload()));
        }
        Ok(out)
    }

    /// Every control request of this run waiting, as link events.
    pub fn receive_control(&self) -> Result<Vec<LinkEvent>, BusError> {
        let mut out = Vec::new();
        while let Some(s) = self.control.receive().map_err(ipc("receive control"))? {
            if s.header.run != self.run.id() {
                continue;
            }
            out.push(match ControlKind::try_from(s.kind) {
                Ok(ControlKind::Kill) => LinkEvent::KillRequest {
                    agent: u64::from(s.agent),
                    restart_after: (s.restart_after != NO_RESTART).then_some(s.restart_after),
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
            run: run.id(),
        })
    }

    /// Asks the coordinator to kill `agent`, restarting it `restart_after` steps later
    /// if given.
    pub fn kill(&self, agent: u32, restart_after: Option<u32>) -> Result<(), BusError> {
        let msg = ControlMsg {
            header: Header {
                run: self.run,
                sender: crate::codec::COORDINATOR - 1,
                ..Header::default()
            },
            kind: ControlKind::Kill as u32,
            agent,
            restart_after: restart_after.unwrap_or(NO_RESTART),
            _pad: 0,
        };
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
