//! An agent's end of a run: its tick and inbox, its ways to its peers (unicast or
//! multicast, see [`PeerRoute`]), its command and report channels, and what it
//! counts of all of them.

use super::*;
use coverage_link::traffic::{DropReason, Kind, TrafficCounter};
use std::time::Instant;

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
    arena: coverage_core::geom::Arena,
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
        arena: coverage_core::geom::Arena,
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
                    traffic.received(
                        coverage_link::traffic::COORDINATOR_PEER,
                        Kind::Tick,
                        TICK_BYTES,
                    );
                    let coordinator = coverage_link::traffic::COORDINATOR_PEER;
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
                        traffic.dropped(
                            coverage_link::traffic::COORDINATOR_PEER,
                            DropReason::StaleTick,
                        );
                    } else {
                        if next.is_some() {
                            // A newer tick supersedes one not yet acted on.
                            traffic.dropped(
                                coverage_link::traffic::COORDINATOR_PEER,
                                DropReason::StaleTick,
                            );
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
                    coverage_link::traffic::COORDINATOR_PEER,
                    Kind::Command,
                    COMMAND_BYTES,
                );
                t.take(msg.header.tick, self.id, self.incarnation)
            };
            report.lost = lost.iter().map(|&j| j as u32).collect();
            report.rejoined = rejoined.iter().map(|&j| j as u32).collect();
            send_bytes(&self.report, &crate::codec::encode(&report))?;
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
