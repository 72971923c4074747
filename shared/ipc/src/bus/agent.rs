//! An agent's end of a run over iceoryx2: its tick and inbox, its ways to its peers
//! (unicast or multicast, see [`PeerRoute`]), and its command and report channels,
//! behind [`AgentLink`].
//!
//! Liveness: the agent notices the coordinator is gone from its node's state (and,
//! when the coordinator started it, from its parent process). It never concludes from
//! silence that a peer is gone: it waits until the peer's message comes or the
//! coordinator, which sees every agent process, says the peer is out
//! ([`ToAgent::Gone`](coverage_link::proto::ToAgent::Gone) on the tick service). While
//! it waits it tells the coordinator, every [`HEARTBEAT`], that it is alive, so the
//! coordinator can tell it from an agent that hangs.

use super::board::AgentBoards;
use super::doorbell::{Backoff, Doorbells};
use super::*;
use crate::codec::{self, Header, Sealed};
use coverage_link::auth::RunKey;
use coverage_link::link::{AgentLink, Inbound, Wait};
use coverage_link::netfault::NetFaults;
use coverage_link::proto::{AgentId, FromAgent, PeerMessage, ToAgent};
use coverage_link::traffic::{COORDINATOR_PEER, Kind};
use std::collections::VecDeque;
use std::time::Instant;

/// How peer messages travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerRoute {
    /// Into each recipient's inbox `peer.j`: what an agent receives grows with the
    /// agents it is linked to. For runs with a communication radius.
    Unicast,
    /// One publish on `peer` reaches every agent, and each linked recipient's doorbell
    /// is rung: N - 1 times cheaper to send when everyone is linked anyway (no radius).
    Multicast,
    /// Written once to the sender's own board `board.i` (its newest state, its newest
    /// round value of each parity, see [`PeerMsg::board_entry`]), each recipient's
    /// doorbell rung; a recipient reads the entry of the phase it collects from each
    /// peer it awaits, in place, and takes it if it is newer than all it has taken
    /// from that peer. No queue, no per-pair port on the sending side, no walk over
    /// connections on receipt. The newest value is all a board keeps, which is all a
    /// lockstep step needs: a sender overwrites an entry only after every recipient has
    /// read it (a next state only after every command of the step; a round two rounds
    /// on only after every neighbour's round in between). So lockstep on one host
    /// only. The inbox is still drained: whatever comes there is judged and counted,
    /// and a restarted agent sends there (a board's entries take one writing process
    /// in the board's life). The ticks come on the agent's tick board (`tickboard.i`,
    /// written by the coordinator alone), not on `tick.i`.
    Board,
}

struct Multicast {
    publisher: Pub<PeerMsg>,
    subscriber: Sub<PeerMsg>,
}

/// How long without a tick before the agent checks that the coordinator is alive.
const TICK_PATIENCE: Duration = Duration::from_millis(250);

/// How often an agent on the wall clock drains its queues between turns: well within
/// the time a few messages of one sender take to come (at most a few per physics
/// step), so none is overwritten unread.
const WALL_DRAIN: Duration = Duration::from_millis(10);

/// How often a waiting agent tells the coordinator it is alive (and checks that the
/// coordinator is).
pub const HEARTBEAT: Duration = Duration::from_secs(1);

/// An agent's end: opens the run's services.
pub struct AgentBus {
    run: RunBus,
    id: u32,
    incarnation: u32,
    key: RunKey,
    /// Where every message received is checked: MAC, run, replay.
    gate: codec::Gate,
    node: Node<ipc::Service>,
    /// Ticks, and the inbox; the agent sleeps on its doorbell, whatever it waits for.
    tick: Sub<TickMsg>,
    inbox: Sub<PeerMsg>,
    /// Publishers into other agents' inboxes, opened the first time they are needed
    /// (unicast).
    outboxes: std::collections::BTreeMap<usize, Pub<PeerMsg>>,
    /// Wakes peers and the coordinator on their doorbells, and through their events
    /// the ones a relay stands in for (on another host; see [`super::doorbell`]).
    waker: Waker,
    multicast: Option<Multicast>,
    /// With [`PeerRoute::Board`]: its boards (see [`super::board`]).
    boards: Option<AgentBoards>,
    /// Every agent's wake-up counters: a peer is notified once per wait of its, not
    /// once per message (see [`super::doorbell`]).
    bells: Doorbells,
    /// How this agent's recent waits for its ticks and for its peers went: whether
    /// the next polls before it sleeps (see [`super::doorbell::Backoff`]).
    tick_pace: Backoff,
    peer_pace: Backoff,
    cmd: Pub<CommandMsg>,
    report: SlicePub,
    coordinator_node: u128,
    /// The parent process at start, when the coordinator started this agent.
    parent: Option<u32>,
    seq: u64,
    /// When this agent last told the coordinator anything.
    last_beat: Instant,
    /// The step of the last tick taken (what a heartbeat is about).
    step: u64,
    /// The agents that tick linked this one to: a message to all of them goes out by
    /// multicast (when the route has it), one to fewer (the rounds of TVD-Dk, to the
    /// Voronoi neighbours alone) into each recipient's inbox.
    linked: Vec<AgentId>,
    /// Decoded messages not yet handed out.
    pending: VecDeque<Inbound>,
    /// Raw messages drained, reused.
    buf_ticks: Vec<TickMsg>,
    /// Where the run's network faults stand once added live, and the epoch last read.
    network_file: Option<std::path::PathBuf>,
    network_epoch: u32,
    /// The wall clock: the turn whose last drain is done.
    drained_for: Option<Instant>,
    /// The peers' wait this agent last drained for without sleeping since: its step,
    /// phase and the doorbell's count read before that drain. While the count has not
    /// moved, another drain for the same wait finds nothing that drain did not (every
    /// sender counts after it writes), so the wait goes back to sleep without one.
    drained_at: Option<(u64, u32, u64)>,
    /// The next step and this agent's doorbell count read as it sent its command of the
    /// step before: no peer's state of that next step was counted before it (a peer
    /// sends one only after that step's tick, which the world sends once it has this
    /// command), so the states' wait may sleep at once until every awaited state is
    /// counted after it, without a first drain that would find only some.
    quiet: Option<(u64, u64)>,
    /// Drains made for peers' waits (for the tests).
    drains: u64,
}

const PEER_BYTES: usize = std::mem::size_of::<PeerMsg>();
const TICK_BYTES: usize = std::mem::size_of::<TickMsg>();
const COMMAND_BYTES: usize = std::mem::size_of::<CommandMsg>();

/// Where an agent joins a run, and how it behaves on it.
#[derive(Debug, Clone)]
pub struct AgentEndpoint {
    pub id: usize,
    pub incarnation: u32,
    /// The coordinator's node id (from the run file): lets the agent notice it is gone.
    pub coordinator_node: u128,
    /// The coordinator's pid when it started this agent (checked every wait slice).
    pub parent: Option<u32>,
    pub route: PeerRoute,
    /// The run's key: every message is sealed and checked under it.
    pub key: RunKey,
    /// Where the run's network faults stand when faults are added live (read when a
    /// tick names an epoch this agent has not seen).
    pub network_file: Option<std::path::PathBuf>,
}

impl AgentBus {
    /// Opens the run's services as agent `at.id`.
    pub fn open(run: &RunBus, at: &AgentEndpoint) -> Result<Self, BusError> {
        let id = at.id;
        // The first incarnation of a spawned agent starts with the run: no dead node
        // can be there before it.
        let cleaning = if at.incarnation == 0 && at.parent.is_some() {
            Cleaning::Nothing
        } else {
            Cleaning::DeadNodes
        };
        let node = run.node(&format!("agent-{id}"), cleaning)?;
        let multicast = match at.route {
            PeerRoute::Unicast | PeerRoute::Board => None,
            PeerRoute::Multicast => {
                let svc = pubsub::<PeerMsg>(&node, "peer", None)?;
                Some(Multicast {
                    publisher: svc.publisher_builder().create().map_err(ipc("publisher"))?,
                    subscriber: svc
                        .subscriber_builder()
                        .create()
                        .map_err(ipc("subscriber"))?,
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
            tick: pubsub::<TickMsg>(&node, &format!("tick.{id}"), None)?
                .subscriber_builder()
                .create()
                .map_err(ipc("tick subscriber"))?,
            inbox: inbox_subscriber(&node, id)?,
            outboxes: Default::default(),
            waker: Waker::default(),
            multicast,
            // Only the first incarnation writes its board (see `super::board`); a
            // restarted one sends into its recipients' inboxes, which every agent
            // drains anyway.
            boards: match at.route {
                PeerRoute::Board => Some(AgentBoards::open(&node, id, at.incarnation, run.agents)?),
                _ => None,
            },
            bells: Doorbells::open(&run.prefix(), run.agents)?,
            tick_pace: Backoff::default(),
            peer_pace: Backoff::yielding(),
            cmd: command_publisher(&node)?,
            report,
            run: run.clone(),
            id: id as u32,
            incarnation: at.incarnation,
            key: at.key.clone(),
            gate: codec::Gate::new(run.id(), at.key.clone()),
            node,
            coordinator_node: at.coordinator_node,
            parent: at.parent,
            seq: 0,
            last_beat: Instant::now(),
            step: 0,
            linked: Vec::new(),
            pending: VecDeque::new(),
            buf_ticks: Vec::new(),
            drained_for: None,
            drained_at: None,
            quiet: None,
            drains: 0,
            network_file: at.network_file.clone(),
            network_epoch: 0,
        })
    }

    /// Agents in the run.
    pub fn agents(&self) -> usize {
        self.run.agents
    }

    fn header(&mut self, tick: u64) -> Header {
        self.seq += 1;
        Header {
            run: self.run.id(),
            tick,
            seq: self.seq,
            sender: self.id,
            incarnation: self.incarnation,
            mac: [0; 32],
        }
    }

    /// On boards, opens the boards of `peers` now rather than the first time a phase
    /// awaits each (when an agent will hear them all from its first step: everyone
    /// hearing everyone), so the first step does not open them one by one; nothing
    /// otherwise.
    pub fn open_boards_of(
        &mut self,
        peers: impl IntoIterator<Item = usize>,
    ) -> Result<(), BusError> {
        let Some(boards) = self.boards.as_mut() else {
            return Ok(());
        };
        for j in peers {
            boards.peer(&self.node, j)?;
        }
        Ok(())
    }

    /// Tells the coordinator this process is up and takes ticks.
    pub fn announce(&mut self) -> Result<(), BusError> {
        let msg = CommandMsg::ready(self.header(0), std::process::id()).seal(&self.key);
        self.cmd.send_copy(msg).map_err(ipc("send ready"))?;
        let world = self.bells.world();
        self.waker.nudge(&self.node, &self.bells, world)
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

    /// Whether the coordinator's node is still alive. A spawned agent knows from its
    /// parent process (checked every wait slice, a system call); listing the run's
    /// nodes costs a file operation per node, so only an agent started by hand does it.
    fn coordinator_alive(&self) -> bool {
        if self.parent.is_some() {
            return true;
        }
        let Ok(cfg) = self.run.config() else {
            return true;
        };
        let mut alive = false;
        let _ = Node::<ipc::Service>::list(&cfg, |s| {
            if s.node_id().value() == self.coordinator_node {
                alive = matches!(s, NodeState::Alive(_));
                return CallbackProgression::Stop;
            }
            CallbackProgression::Continue
        });
        alive
    }

    /// Opens the publishers into the inboxes of `peers` not opened yet (unicast).
    fn open_outboxes(&mut self, peers: &[AgentId]) -> Result<(), BusError> {
        let me = self.id as usize;
        for &to in peers.iter().filter(|&&to| to != me) {
            if self.outboxes.contains_key(&to) {
                continue;
            }
            // Opening takes most of a millisecond each, and a first step may open dozens
            // on a busy machine: keep telling the coordinator this agent is alive.
            self.beat_if_due()?;
            self.outboxes.insert(to, peer_publisher(&self.node, to)?);
        }
        Ok(())
    }

    /// Drains the tick inbox into `pending`, decoded.
    fn drain_ticks(&mut self) -> Result<(), BusError> {
        self.buf_ticks.clear();
        match &mut self.boards {
            Some(b) => b.ticks.fresh(&mut self.buf_ticks),
            None => {
                while let Some(s) = self.tick.receive().map_err(ipc("receive tick"))? {
                    self.buf_ticks.push(*s);
                }
            }
        }
        for k in 0..self.buf_ticks.len() {
            let decoded = self.gate.tick(&self.buf_ticks[k]);
            self.pending.push_back(match decoded {
                Ok(ToAgent::Tick(mut t)) => {
                    if t.network_epoch > self.network_epoch {
                        t.network = Some(self.read_network()?);
                        self.network_epoch = t.network_epoch;
                    }
                    Inbound::World(ToAgent::Tick(t), TICK_BYTES)
                }
                Ok(msg) => Inbound::World(msg, TICK_BYTES),
                Err(reason) => Inbound::Rejected {
                    from: COORDINATOR_PEER,
                    kind: Kind::Tick,
                    reason,
                    bytes: TICK_BYTES,
                },
            });
        }
        Ok(())
    }

    /// The run's network faults from its `network.json`: without them this agent cannot
    /// follow the run, and says why.
    fn read_network(&self) -> Result<std::sync::Arc<NetFaults>, BusError> {
        let path = self.network_file.as_ref().ok_or_else(|| BusError::Transport {
            what: "the run added network faults, but this agent has no run folder to read them from".into(),
            source: "no network file".into(),
        })?;
        let text = std::fs::read_to_string(path).map_err(BusError::transport(format!(
            "cannot read {}",
            path.display()
        )))?;
        let faults: NetFaults = serde_json::from_str(&text).map_err(BusError::transport(
            format!("{}: not the run's network faults", path.display()),
        ))?;
        Ok(std::sync::Arc::new(faults))
    }

    /// Drains the peer inbox (and the multicast service) into `pending`, each message
    /// judged at the gate where it lies in shared memory (a state is some 300 bytes:
    /// not copied out first).
    fn drain_peers(&mut self) -> Result<(), BusError> {
        while let Some(sample) = self.inbox.receive().map_err(ipc("receive"))? {
            let m = admit(&mut self.gate, &sample, PeerMsg::UNICAST);
            self.pending.push_back(m);
        }
        if let Some(m) = &self.multicast {
            while let Some(sample) = m.subscriber.receive().map_err(ipc("receive"))? {
                // Multicast echoes the agent's own messages back: not traffic.
                if sample.header.sender != self.id {
                    let m = admit(&mut self.gate, &sample, PeerMsg::MULTICAST);
                    self.pending.push_back(m);
                }
            }
        }
        Ok(())
    }

    /// Reads, from the board of each peer in `expected` (opened the first time), the
    /// entry of `phase` of `step` into `pending` if it is fresh ([`PeerBoard::fresh`]), judged at
    /// the gate. Every board is there from the run's start (the coordinator makes them).
    fn drain_boards(
        &mut self,
        step: u64,
        phase: u32,
        expected: &[AgentId],
    ) -> Result<(), BusError> {
        if self.boards.is_none() {
            return Ok(());
        }
        for &j in expected {
            if !self.boards.as_ref().is_some_and(|b| b.has(j)) {
                // Opening takes a fraction of a millisecond, and a first step opens
                // one per peer heard: keep telling the coordinator this agent is alive.
                self.beat_if_due()?;
            }
            let b = self
                .boards
                .as_mut()
                .expect("on boards")
                .peer(&self.node, j)?;
            let Some(m) = b.fresh(step, phase) else {
                continue;
            };
            let taken = admit(&mut self.gate, &m, PeerMsg::BOARD);
            if matches!(taken, Inbound::Peer(..)) {
                b.newest = (m.header.incarnation, m.header.seq);
            }
            self.pending.push_back(taken);
        }
        Ok(())
    }

    /// Waits for a tick, asleep on the ticks' doorbell (the world nudges it once a
    /// step's ticks are all out); gives up with `CoordinatorGone` when none came for a
    /// while and the coordinator's node is not alive.
    fn wait_tick(&mut self) -> Result<Inbound, BusError> {
        let ticks = self.bells.ticks();
        let mut quiet_since = Instant::now();
        loop {
            // Before the drain: a tick sent after it is counted after this.
            let seen = self.bells.arrivals(ticks);
            self.drain_ticks()?;
            if let Some(m) = self.pending.pop_front() {
                // A step begins: the coordinator counts silence from here.
                self.last_beat = Instant::now();
                self.note_tick(&m);
                return Ok(m);
            }
            self.check()?;
            if quiet_since.elapsed() >= TICK_PATIENCE {
                if !self.coordinator_alive() {
                    return Err(BusError::CoordinatorGone(self.run.name.clone()));
                }
                quiet_since = Instant::now();
            }
            self.bells.sleep_while(
                ticks,
                seen,
                WAIT_SLICE.min(TICK_PATIENCE),
                &mut self.tick_pace,
            );
        }
    }

    /// What a tick handed out tells the bus: the step heartbeats are about, and whom
    /// this agent is linked to (see `linked`).
    fn note_tick(&mut self, m: &Inbound) {
        if let Inbound::World(ToAgent::Tick(t), _) = m {
            self.step = t.step;
            self.linked.clone_from(&t.linked);
        }
    }

    /// Tells the coordinator this agent is alive, if a heartbeat is due.
    fn beat_if_due(&mut self) -> Result<(), BusError> {
        if self.last_beat.elapsed() >= HEARTBEAT {
            let beat = CommandMsg::alive(self.header(self.step)).seal(&self.key);
            // Not woken for: the coordinator reads heartbeats at least every wait slice,
            // well within the health timeout (256 waiting agents would otherwise wake it
            // 256 times a second, each a check of every awaited process).
            self.cmd.send_copy(beat).map_err(ipc("send heartbeat"))?;
            self.last_beat = Instant::now();
        }
        Ok(())
    }

    /// Waits for a peer message, or the coordinator's word (a peer gone, the run
    /// stopped), within step `step`, while `missing` messages are awaited; sleeps until
    /// the last of them lands (see [`super::doorbell`]); tells the coordinator it is
    /// alive every [`HEARTBEAT`] meanwhile.
    fn wait_peers(
        &mut self,
        step: u64,
        phase: u32,
        expected: &[AgentId],
    ) -> Result<Inbound, BusError> {
        let me = self.id as usize;
        let missing = expected.len();
        if let Some((next, count)) = self.quiet.take()
            && phase == 0
            && next == step
            && self.pending.is_empty()
        {
            // Whatever counted since `count` only wakes it early; after the sleep it
            // drains as after any.
            self.sleep_for_peers(step, count + missing.max(1) as u64)?;
        }
        loop {
            if let Some(m) = self.pending.pop_front() {
                return Ok(m);
            }
            // Before the drain: whatever is missing after it lands after this count.
            let seen = self.bells.arrivals(me);
            if self.drained_at != Some((step, phase, seen)) {
                self.drained_at = Some((step, phase, seen));
                self.drains += 1;
                self.drain_ticks()?;
                let word = self.pending.len();
                self.drain_peers()?;
                self.drain_boards(step, phase, expected)?;
                // The world's word after the peers' messages drained with it: whatever
                // a peer sent before the world said it is gone (or done with the step)
                // is in the inbox by now, and is taken first.
                self.pending.rotate_left(word);
                if let Some(m) = self.pending.pop_front() {
                    return Ok(m);
                }
            }
            self.sleep_for_peers(step, seen + missing.max(1) as u64)?;
        }
    }

    /// Sleeps on this agent's doorbell until its count reaches `target` (the sender of
    /// the last awaited message wakes it, and the world with its word: a peer gone, the
    /// run stopped), after telling the coordinator it is alive if due. After a sleep the
    /// wait drains again whatever the count says: a sender killed between its write and
    /// its count leaves a message the count never tells.
    fn sleep_for_peers(&mut self, step: u64, target: u64) -> Result<(), BusError> {
        self.step = step;
        self.stay_in_touch()?;
        let me = self.id as usize;
        self.bells
            .sleep_until(me, target, WAIT_SLICE, &mut self.peer_pace);
        self.drained_at = None;
        Ok(())
    }

    /// Between waits: SIGINT/SIGTERM and the parent checked, the coordinator's node at
    /// each heartbeat, and a heartbeat sent if one is due.
    fn stay_in_touch(&mut self) -> Result<(), BusError> {
        self.check()?;
        if self.last_beat.elapsed() >= HEARTBEAT && !self.coordinator_alive() {
            return Err(BusError::CoordinatorGone(self.run.name.clone()));
        }
        self.beat_if_due()
    }

    /// The wall clock: what has come (ticks first), one event at a time, until `turn`;
    /// `None` once it passes (what comes after is for the next turn). It sleeps between
    /// drains without asking to be woken (the loop acts at its turn, not at a message),
    /// but drains every [`WALL_DRAIN`], so a queue of a few messages per sender never
    /// overflows between turns; it checks for SIGINT/SIGTERM and the coordinator and
    /// tells the coordinator it is alive every [`HEARTBEAT`] (its commands are signs of
    /// life too), whatever comes.
    fn wait_until(&mut self, turn: Instant) -> Result<Option<Inbound>, BusError> {
        loop {
            if let Some(m) = self.pending.pop_front() {
                self.note_tick(&m);
                return Ok(Some(m));
            }
            self.stay_in_touch()?;
            let now = Instant::now();
            if now >= turn {
                // One last drain for this turn, so it acts on what came until now.
                if self.drained_for == Some(turn) {
                    return Ok(None);
                }
                self.drained_for = Some(turn);
            }
            self.drain_ticks()?;
            self.drain_peers()?;
            if self.pending.is_empty() && now < turn {
                std::thread::sleep((turn - now).min(WALL_DRAIN));
            }
        }
    }
}

impl AgentBus {
    /// Sends `wire` (sealed here) by multicast when it goes to every linked agent and
    /// the route has it, else into each recipient's inbox.
    fn send_queued(&mut self, to: &[AgentId], mut wire: PeerMsg) -> Result<(), BusError> {
        let everyone = !to.is_empty() && to == self.linked.as_slice();
        if let Some(m) = self.multicast.as_ref().filter(|_| everyone) {
            wire.route = PeerMsg::MULTICAST;
            let wire = wire.seal(&self.key);
            return m.publisher.send_copy(wire).map(|_| ()).map_err(ipc("send"));
        }
        let wire = wire.seal(&self.key);
        self.open_outboxes(to)?;
        for &j in to {
            self.outboxes[&j].send_copy(wire).map_err(ipc("send"))?;
        }
        Ok(())
    }
}

/// One peer message that came by `route` through the gate: decoded, or why it was
/// refused.
fn admit(gate: &mut codec::Gate, m: &PeerMsg, route: u32) -> Inbound {
    match gate.peer(m, route) {
        Ok(msg) => Inbound::Peer(msg, PEER_BYTES),
        Err(reason) => Inbound::Rejected {
            from: m.header.sender,
            kind: m.traffic_kind(),
            reason,
            bytes: PEER_BYTES,
        },
    }
}

impl AgentLink for AgentBus {
    fn send_peers(&mut self, to: &[AgentId], msg: &PeerMessage) -> Result<(), BusError> {
        self.step = msg.step;
        let mut wire = PeerMsg::encode(self.header(msg.step), msg);
        if let Some(own) = self.boards.as_ref().and_then(|b| b.own.as_ref()) {
            wire.route = PeerMsg::BOARD;
            let wire = wire.seal(&self.key);
            own.write(PeerMsg::board_entry(wire.phase()) as usize, wire);
        } else {
            self.send_queued(to, wire)?;
        }
        for &j in to {
            self.waker.ring(&self.node, &self.bells, j)?;
        }
        Ok(())
    }

    /// The step report (bincode bytes) first, then the command, so the coordinator has
    /// the report once it has the command.
    fn send_world(&mut self, msg: &FromAgent) -> Result<(), BusError> {
        let FromAgent::Output(out) = msg else {
            return Err(BusError::Unsupported("the centralised law's requests"));
        };
        if let Some(t) = &out.traffic {
            let mut report = t.clone();
            report.lost = out.lost.iter().map(|&j| j as u32).collect();
            report.rejoined = out.rejoined.iter().map(|&j| j as u32).collect();
            send_bytes(&self.report, &codec::encode(&report, &self.key))?;
        }
        let header = self.header(out.step);
        self.last_beat = Instant::now();
        self.quiet = Some((out.step + 1, self.bells.arrivals(self.id as usize)));
        let command = CommandMsg::encode(header, out, std::process::id()).seal(&self.key);
        self.cmd.send_copy(command).map_err(ipc("send command"))?;
        // The coordinator is woken once, by the last command it awaits (see
        // `super::doorbell`); a READY wakes it each time, a heartbeat never.
        let world = self.bells.world();
        self.waker.ring(&self.node, &self.bells, world)
    }

    fn recv(&mut self, wait: Wait<'_>) -> Result<Option<Inbound>, BusError> {
        match wait {
            Wait::Tick => self.wait_tick().map(Some),
            Wait::Peers {
                step,
                phase,
                expected,
            } => self.wait_peers(step, phase, expected).map(Some),
            Wait::World => Err(BusError::Unsupported("the centralised law's velocities")),
            Wait::Until(turn) => self.wait_until(turn),
        }
    }

    fn wire_size(&self, kind: Kind) -> usize {
        match kind {
            Kind::Tick => TICK_BYTES,
            Kind::State | Kind::Round => PEER_BYTES,
            Kind::Command => COMMAND_BYTES,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::CoordinatorBus;
    use coverage_core::agent::RoundMsg;
    use coverage_core::geom::Vec2;
    use coverage_link::proto::PeerBody;
    use std::sync::mpsc;

    /// A run of `agents` agents named after `tag`, its key, and its coordinator's end.
    fn world_of(tag: &str, agents: usize) -> (RunBus, RunKey, CoordinatorBus) {
        let run = RunBus {
            name: format!("{tag}{}", std::process::id()),
            agents,
        };
        let key = RunKey::derive(&RunKey::fresh().unwrap(), tag, 1);
        let world = CoordinatorBus::create(&run, &key).unwrap();
        (run, key, world)
    }

    /// A tick of `step` for an agent linked to `linked`.
    fn tick_of(step: u64, linked: Vec<AgentId>) -> coverage_link::proto::Tick {
        coverage_link::proto::Tick {
            step,
            t: step as f64 * 0.033,
            pose: coverage_core::agent::OwnPose {
                point: Vec2::new(0.1, -0.2),
                heading: 1.5,
            },
            reading: coverage_core::agent::Reading::Sensor(None),
            linked,
            range: None,
            incarnation: 0,
            pid: 0,
            newest_incarnation: 0,
            network_epoch: 0,
            network: None,
        }
    }

    /// Where agent `id` (unicast, first incarnation, started by hand) joins `world`.
    fn endpoint(world: &CoordinatorBus, key: &RunKey, id: usize) -> AgentEndpoint {
        AgentEndpoint {
            id,
            incarnation: 0,
            coordinator_node: world.node_id(),
            parent: None,
            route: PeerRoute::Unicast,
            key: key.clone(),
            network_file: None,
        }
    }

    /// Agent `id` as `incarnation`, on boards, joined to `world`.
    fn on_boards(
        run: &RunBus,
        world: &CoordinatorBus,
        key: &RunKey,
        id: usize,
        incarnation: u32,
    ) -> AgentBus {
        let at = AgentEndpoint {
            route: PeerRoute::Board,
            incarnation,
            ..endpoint(world, key, id)
        };
        AgentBus::open(run, &at).unwrap()
    }

    /// On the multicast route a message to every linked agent goes out once on
    /// `peer`, one to fewer (a round to the Voronoi neighbours alone) into each of
    /// their inboxes; a receiver takes both ways in any order (each way's sequence
    /// numbers counted apart), and the peers' messages drained with the world's word
    /// before the word.
    #[test]
    fn fewer_than_every_linked_agent_get_it_in_their_inboxes_before_the_word() {
        let (run, key, world) = world_of("mr", 3);
        let open = |id| {
            let at = AgentEndpoint {
                route: PeerRoute::Multicast,
                ..endpoint(&world, &key, id)
            };
            AgentBus::open(&run, &at).unwrap()
        };
        let (mut zero, mut one, mut two) = (open(0), open(1), open(2));
        world.send_tick(0, &tick_of(0, vec![1, 2])).unwrap();
        world.wake_ticked();
        assert!(matches!(
            zero.recv(Wait::Tick).unwrap(),
            Some(Inbound::World(ToAgent::Tick(_), _))
        ));
        let state = PeerMessage {
            step: 0,
            incarnation: 0,
            body: PeerBody::State(std::sync::Arc::new(coverage_core::agent::StateMsg {
                sender: 0,
                position: Vec2::new(0.1, -0.2),
                filter: None,
            })),
        };
        let round = PeerMessage {
            step: 0,
            incarnation: 0,
            body: PeerBody::Round(RoundMsg {
                sender: 0,
                round: 0,
                value: Vec2::new(0.3, 0.4),
            }),
        };
        zero.send_peers(&[1, 2], &state).unwrap();
        zero.send_peers(&[1], &round).unwrap();
        // Agent 0 is done with the step: the world says so to agent 1.
        world.send_gone(1, 0, &[0]).unwrap();
        let expected = [0];
        let wait = Wait::Peers {
            step: 0,
            phase: 0,
            expected: &expected,
        };
        let got: Vec<String> = (0..3)
            .map(|_| match one.recv(wait).unwrap() {
                Some(Inbound::Peer(m, _)) => format!("{:?} {}", m.kind(), m.sender()),
                Some(Inbound::World(ToAgent::Gone { peers, .. }, _)) => format!("gone {peers:?}"),
                other => format!("{other:?}"),
            })
            .collect();
        assert_eq!(got, ["Round 0", "State 0", "gone [0]"]);
        // Agent 2 gets the state, and no round.
        let mut theirs = Vec::new();
        while let Some(m) = two.recv(Wait::Until(Instant::now())).unwrap() {
            theirs.push(format!("{m:?}"));
        }
        assert_eq!(theirs.len(), 1, "{theirs:?}");
        assert!(theirs[0].contains("State"), "{theirs:?}");
        drop((zero, one, two, world));
        remove_run_objects(&run);
    }

    /// The states' wait after a command sleeps before any drain: every state of the
    /// next step is counted after the command, so one drain, once all are counted,
    /// takes them all (a drain as the wait began would find none of the states, sent
    /// a moment later, and a second would take them); states counted before the
    /// command (no run sends them so) are still taken, after the slice the sleep ends
    /// with.
    #[test]
    fn the_states_after_a_command_are_taken_in_one_drain() {
        let (run, key, mut world) = world_of("qt", 3);
        world.create_boards().unwrap();
        let node = world.node_id();
        let at = move |id| AgentEndpoint {
            id,
            incarnation: 0,
            coordinator_node: node,
            parent: None,
            route: PeerRoute::Board,
            key: key.clone(),
            network_file: None,
        };
        let state = |sender, step| PeerMessage {
            step,
            incarnation: 0,
            body: PeerBody::State(std::sync::Arc::new(coverage_core::agent::StateMsg {
                sender,
                position: Vec2::new(0.1 * sender as f64, -0.2),
                filter: None,
            })),
        };
        let output = |step| {
            FromAgent::Output(Box::new(coverage_link::proto::StepOutput {
                step,
                incarnation: 0,
                command: coverage_core::agent::Command {
                    velocity: Vec2::zeros(),
                    unicycle: None,
                },
                report: coverage_link::proto::StepReport::paused(None),
                lost: Vec::new(),
                rejoined: Vec::new(),
                traffic: None,
            }))
        };
        let mut one = AgentBus::open(&run, &at(1)).unwrap();
        // Agents 0 and 2 send their states of each step told, a moment after it is.
        let (tell, told) = mpsc::channel::<u64>();
        let (peers_run, peers_at) = (run.clone(), at.clone());
        let peers = std::thread::spawn(move || {
            let mut others = [0, 2].map(|id| AgentBus::open(&peers_run, &peers_at(id)).unwrap());
            for step in told {
                std::thread::sleep(Duration::from_millis(20));
                for (bus, id) in others.iter_mut().zip([0, 2]) {
                    bus.send_peers(&[1], &state(id, step)).unwrap();
                }
            }
        });
        let expected = [0, 2];
        let take = |bus: &mut AgentBus, step| -> (Vec<usize>, u64) {
            let before = bus.drains;
            let mut got: Vec<usize> = (0..2)
                .map(|_| {
                    let wait = Wait::Peers {
                        step,
                        phase: 0,
                        expected: &expected,
                    };
                    match bus.recv(wait).unwrap() {
                        Some(Inbound::Peer(m, _)) => m.sender(),
                        other => panic!("{other:?}"),
                    }
                })
                .collect();
            got.sort_unstable();
            (got, bus.drains - before)
        };
        one.send_world(&output(0)).unwrap();
        tell.send(1).unwrap();
        assert_eq!(take(&mut one, 1), (vec![0, 2], 1));
        // Counted before the command.
        tell.send(2).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        one.send_world(&output(1)).unwrap();
        assert_eq!(take(&mut one, 2).0, [0, 2]);
        drop(tell);
        peers.join().unwrap();
        drop((one, world));
        remove_run_objects(&run);
    }

    /// On boards a message is written once and read in place by each peer that awaits
    /// it: a state reaches both its recipients and a round the one it is for; an
    /// unchanged entry is not taken twice; an entry of an earlier step (written then,
    /// for others) is not taken in a later one; a restarted sender (its sequence
    /// numbers start again under its next incarnation) sends into the inboxes, and is
    /// heard there.
    #[test]
    fn on_boards_each_awaiting_peer_takes_the_newest_of_its_phase_once() {
        let (run, key, mut world) = world_of("bd", 3);
        world.create_boards().unwrap();
        let open = |id, incarnation| on_boards(&run, &world, &key, id, incarnation);
        let (mut zero, mut one, mut two) = (open(0, 0), open(1, 0), open(2, 0));
        let state = |step, incarnation, x| PeerMessage {
            step,
            incarnation,
            body: PeerBody::State(std::sync::Arc::new(coverage_core::agent::StateMsg {
                sender: 0,
                position: Vec2::new(x, -0.2),
                filter: None,
            })),
        };
        let round = PeerMessage {
            step: 0,
            incarnation: 0,
            body: PeerBody::Round(RoundMsg {
                sender: 0,
                round: 0,
                value: Vec2::new(0.3, 0.4),
            }),
        };
        // What `bus` takes from agent 0 for `phase` of `step`, now: from its board and
        // its own inbox.
        let take = |bus: &mut AgentBus, step, phase| -> Vec<String> {
            bus.drain_peers().unwrap();
            bus.drain_boards(step, phase, &[0]).unwrap();
            bus.pending
                .drain(..)
                .map(|m| match m {
                    Inbound::Peer(m, _) => match &m.body {
                        PeerBody::State(s) => format!("state {} at {}", m.step, s.position.x),
                        PeerBody::Round(r) => format!("round {} of {}", r.round, m.step),
                    },
                    other => format!("{other:?}"),
                })
                .collect()
        };
        zero.send_peers(&[1, 2], &state(0, 0, 0.1)).unwrap();
        zero.send_peers(&[1], &round).unwrap();
        assert_eq!(take(&mut one, 0, 0), ["state 0 at 0.1"]);
        assert!(take(&mut one, 0, 0).is_empty(), "taken twice");
        assert_eq!(take(&mut one, 0, 1), ["round 0 of 0"]);
        assert_eq!(take(&mut two, 0, 0), ["state 0 at 0.1"]);
        // Step 1's state goes to agent 1 alone; in step 2 agent 2 finds it, and takes
        // nothing until agent 0 writes step 2's.
        zero.send_peers(&[1], &state(1, 0, 0.2)).unwrap();
        assert_eq!(take(&mut one, 1, 0), ["state 1 at 0.2"]);
        assert!(
            take(&mut two, 2, 0).is_empty(),
            "an earlier step's entry taken"
        );
        // Agent 0 restarts: its next incarnation sends step 2's state, by the inboxes.
        drop(zero);
        let mut zero = open(0, 1);
        assert!(zero.boards.as_ref().is_some_and(|b| b.own.is_none()));
        zero.send_peers(&[2], &state(2, 1, 0.3)).unwrap();
        assert_eq!(take(&mut two, 2, 0), ["state 2 at 0.3"]);
        drop((zero, one, two, world));
        remove_run_objects(&run);
    }

    /// On boards the coordinator writes each agent's tick (and its word within a step)
    /// to the agent's tick board: the agent takes each once, the newest word when two
    /// came before it looked (each names everyone named before it), and a restarted
    /// agent does not take what was written for its predecessor.
    #[test]
    fn on_boards_ticks_come_once_and_a_restarted_agent_skips_its_predecessors() {
        let (run, key, mut world) = world_of("tb", 2);
        world.create_boards().unwrap();
        let open = |incarnation| on_boards(&run, &world, &key, 0, incarnation);
        let mut zero = open(0);
        let now = |bus: &mut AgentBus| -> Vec<String> {
            bus.drain_ticks().unwrap();
            bus.pending
                .drain(..)
                .map(|m| match m {
                    Inbound::World(ToAgent::Tick(t), _) => format!("tick {}", t.step),
                    Inbound::World(ToAgent::Gone { peers, .. }, _) => format!("gone {peers:?}"),
                    other => format!("{other:?}"),
                })
                .collect()
        };
        world.send_tick(0, &tick_of(0, vec![1])).unwrap();
        assert_eq!(now(&mut zero), ["tick 0"]);
        assert!(now(&mut zero).is_empty(), "a tick taken twice");
        world.send_gone(0, 0, &[1]).unwrap();
        world.send_gone(0, 0, &[1]).unwrap();
        world.send_tick(0, &tick_of(1, vec![1])).unwrap();
        assert_eq!(now(&mut zero), ["gone [1]", "tick 1"]);
        // Killed, and started again: step 1's tick was its predecessor's.
        drop(zero);
        let mut again = open(1);
        assert!(now(&mut again).is_empty(), "took its predecessor's tick");
        world.send_tick(0, &tick_of(2, vec![1])).unwrap();
        assert_eq!(now(&mut again), ["tick 2"]);
        drop((again, world));
        remove_run_objects(&run);
    }

    /// An agent waiting for its tick sleeps on the ticks' doorbell and is woken once
    /// the coordinator's ticks are out, not by the end of its slice (100 ms): with the
    /// coordinator pausing 30 ms before each tick, a lost wake-up delivers it tens of
    /// milliseconds late.
    #[test]
    fn an_agent_waiting_for_its_tick_is_woken_by_the_tick_not_by_its_slice() {
        let (run, key, world) = world_of("tw", 1);
        let at = endpoint(&world, &key, 0);
        let steps = 9;
        let (sent_at, sent) = mpsc::channel::<Instant>();
        let (ready, up) = mpsc::channel::<()>();
        let agent = {
            let run = run.clone();
            std::thread::spawn(move || {
                let mut bus = AgentBus::open(&run, &at).unwrap();
                ready.send(()).unwrap();
                let mut late = Vec::new();
                for step in 0..steps {
                    let got = bus.recv(Wait::Tick).unwrap();
                    let came = Instant::now();
                    match got {
                        Some(Inbound::World(ToAgent::Tick(t), _)) => assert_eq!(t.step, step),
                        other => panic!("not a tick: {other:?}"),
                    }
                    late.push(came - sent.recv().unwrap());
                }
                late.sort();
                late[late.len() / 2]
            })
        };
        up.recv().unwrap();
        for step in 0..steps {
            std::thread::sleep(Duration::from_millis(30));
            world.send_tick(0, &tick_of(step, vec![])).unwrap();
            world.wake_ticked();
            sent_at.send(Instant::now()).unwrap();
        }
        let median = agent.join().unwrap();
        drop(world);
        remove_run_objects(&run);
        assert!(
            median < Duration::from_millis(15),
            "ticks came {median:?} after they were sent (median): the tick did not wake the agent"
        );
    }

    /// An agent waiting for the last message of a phase is woken by its sender, on its
    /// doorbell, not by the end of its wait slice: with the sender pausing 30 ms before
    /// each message, a lost wake-up delivers it tens of milliseconds late (the rest of
    /// the 100 ms slice: a median of 49 ms, measured with the wake taken out), a
    /// wake-up within tens of microseconds here.
    #[test]
    fn a_peer_waiting_for_its_last_message_is_woken_by_the_sender_not_by_its_slice() {
        let (run, key, world) = world_of("aw", 2);
        let endpoint = |id| endpoint(&world, &key, id);
        let rounds = 9;
        let (sent_at, sent) = mpsc::channel::<Instant>();
        let (ready, up) = mpsc::channel::<()>();
        let receiver = {
            let (run, at) = (run.clone(), endpoint(1));
            std::thread::spawn(move || {
                let mut bus = AgentBus::open(&run, &at).unwrap();
                ready.send(()).unwrap();
                let mut late = Vec::new();
                for round in 0..rounds {
                    let wait = Wait::Peers {
                        step: 0,
                        phase: round,
                        expected: &[0],
                    };
                    let got = bus.recv(wait).unwrap();
                    let came = Instant::now();
                    assert!(matches!(got, Some(Inbound::Peer(..))), "{got:?}");
                    late.push(came - sent.recv().unwrap());
                }
                late.sort();
                late[late.len() / 2]
            })
        };
        let sender = {
            let (run, at) = (run.clone(), endpoint(0));
            std::thread::spawn(move || {
                let mut bus = AgentBus::open(&run, &at).unwrap();
                up.recv().unwrap();
                for round in 0..rounds {
                    std::thread::sleep(Duration::from_millis(30));
                    let msg = PeerMessage {
                        step: 0,
                        incarnation: 0,
                        body: PeerBody::Round(RoundMsg {
                            sender: 0,
                            round,
                            value: Vec2::new(0.1, 0.2),
                        }),
                    };
                    bus.send_peers(&[1], &msg).unwrap();
                    sent_at.send(Instant::now()).unwrap();
                }
            })
        };
        sender.join().unwrap();
        let median = receiver.join().unwrap();
        drop(world);
        remove_run_objects(&run);
        assert!(
            median < Duration::from_millis(15),
            "messages came {median:?} after they were sent (median): the sender did not wake the agent"
        );
    }
}
