//! Message traffic: what each agent sends and receives, per peer and per message
//! kind, each step, and what it drops and why.
//!
//! Contract:
//! - An agent counts every message it sends (to each recipient: peer messages are
//!   unicast) and every message it takes off its inboxes, with the payload's size in
//!   bytes. Dropped messages are counted as received and, in addition, as dropped with
//!   a [`DropReason`]; so "what i sent to j" equals "what j received from i", and the
//!   difference is only what never arrived (j died, or its queue overflowed).
//! - Each step the agent sends its [`StepTraffic`] to the coordinator (the transport's codec encodes it), which writes `traffic.csv` and accumulates [`TrafficTotals`] into
//!   `traffic.json`.
//! - The coordinator is peer [`COORDINATOR_PEER`].

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The peer id that stands for the coordinator.
pub const COORDINATOR_PEER: u32 = u32::MAX;

/// Message kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// Coordinator to agent: own pose and reading.
    Tick,
    /// Agent to agent: position (and filter information).
    State,
    /// Agent to agent: a TVD-Dk round value.
    Round,
    /// Agent to coordinator: the command.
    Command,
}

impl Kind {
    /// Every kind, in the order of their slots in [`ByKind`].
    pub const ALL: [Kind; 4] = [Kind::Tick, Kind::State, Kind::Round, Kind::Command];

    pub fn name(self) -> &'static str {
        match self {
            Kind::Tick => "tick",
            Kind::State => "state",
            Kind::Round => "round",
            Kind::Command => "command",
        }
    }
}

/// Why a received message was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DropReason {
    /// Its MAC under the run's key does not match its bytes: not from a member of the
    /// run (or altered on the way). Checked before anything else is read.
    Unauthenticated,
    /// Sealed by a member, but not newer than the last message taken from its sender
    /// and incarnation (by the sequence number under the MAC): a copy replayed.
    Replayed,
    /// Its run id is not this run's.
    OtherRun,
    /// From a step long over (older than the one before the current), or more than a
    /// step ahead: no honest peer sends it.
    StaleTick,
    /// Arrived after its phase had closed without it (this step or the one before):
    /// an honest message the receiver stopped waiting for.
    Late,
    /// From an incarnation older than one already heard from that sender.
    StaleIncarnation,
    /// From an incarnation newer than any the world has started (the tick says which
    /// is the newest): no process of the run can be it.
    UnknownIncarnation,
    /// A value is NaN or infinite.
    NonFinite,
    /// A position outside the arena.
    OutsideArena,
    /// The sender id is not an agent of the run (or is the receiver itself).
    UnknownSender,
    /// The sender is not linked to the receiver this tick (dead or out of range).
    Unlinked,
    /// A second message of the same kind and round from one sender in one tick.
    Duplicate,
    /// An unknown kind, or a round the controller does not have.
    Malformed,
    /// Dropped because of a network fault the scenario injects at the receiving end:
    /// lost, a fault's copy, or held and overtaken by a later message of its sender
    /// (not a degradation: the scenario says so).
    Injected,
}

impl DropReason {
    pub fn name(self) -> &'static str {
        match self {
            DropReason::Unauthenticated => "unauthenticated",
            DropReason::Replayed => "replayed",
            DropReason::OtherRun => "other_run",
            DropReason::StaleTick => "stale_tick",
            DropReason::Late => "late",
            DropReason::StaleIncarnation => "stale_incarnation",
            DropReason::UnknownIncarnation => "unknown_incarnation",
            DropReason::NonFinite => "non_finite",
            DropReason::OutsideArena => "outside_arena",
            DropReason::UnknownSender => "unknown_sender",
            DropReason::Unlinked => "unlinked",
            DropReason::Duplicate => "duplicate",
            DropReason::Malformed => "malformed",
            DropReason::Injected => "injected",
        }
    }
}

/// Messages and bytes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Count {
    pub messages: u64,
    pub bytes: u64,
}

impl Count {
    pub fn add(&mut self, other: Count) {
        self.messages += other.messages;
        self.bytes += other.bytes;
    }
}

/// One (peer, kind) line of a step's traffic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Flow {
    pub peer: u32,
    pub kind: Kind,
    pub count: Count,
}

/// One (peer, reason) line of a step's drops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dropped {
    pub peer: u32,
    pub reason: DropReason,
    pub messages: u64,
}

/// What one agent sent, received and dropped during one step, and whom it presumed
/// dead or saw come back.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StepTraffic {
    pub step: u64,
    pub agent: u32,
    pub incarnation: u32,
    pub sent: Vec<Flow>,
    pub received: Vec<Flow>,
    pub dropped: Vec<Dropped>,
    /// Peers presumed dead this step.
    pub lost: Vec<u32>,
    /// Presumed-dead peers heard again this step.
    pub rejoined: Vec<u32>,
}

impl StepTraffic {
    fn total(flows: &[Flow], kind: Option<Kind>) -> Count {
        let mut c = Count::default();
        for f in flows.iter().filter(|f| kind.is_none_or(|k| f.kind == k)) {
            c.add(f.count);
        }
        c
    }

    pub fn sent_total(&self, kind: Option<Kind>) -> Count {
        Self::total(&self.sent, kind)
    }

    pub fn received_total(&self, kind: Option<Kind>) -> Count {
        Self::total(&self.received, kind)
    }

    pub fn dropped_total(&self) -> u64 {
        self.dropped.iter().map(|d| d.messages).sum()
    }

    /// Messages dropped for `reason`, from any peer.
    pub fn dropped_by(&self, reason: DropReason) -> u64 {
        self.dropped
            .iter()
            .filter(|d| d.reason == reason)
            .map(|d| d.messages)
            .sum()
    }

    /// Distinct agent peers (not the coordinator) sent to.
    pub fn peers_sent(&self) -> usize {
        let mut p: Vec<u32> = self
            .sent
            .iter()
            .filter(|f| f.peer != COORDINATOR_PEER)
            .map(|f| f.peer)
            .collect();
        p.sort_unstable();
        p.dedup();
        p.len()
    }
}

/// Peers counted in dense per-peer slots (agent ids below this); others (the
/// coordinator, forged ids) go to a map.
const DENSE_PEERS: usize = 4096;

/// Counts per peer and kind: a slot per agent id (the hot path, once per message),
/// a map for the rest; the step's report walks only the slots counted in this step
/// (`touched`), not one per agent of the run.
#[derive(Debug, Clone, Default)]
struct PerPeer {
    dense: Vec<[Count; 4]>,
    /// The dense slots counted since the last [`PerPeer::take`], each once.
    touched: Vec<u32>,
    other: BTreeMap<(u32, Kind), Count>,
}

impl PerPeer {
    fn add(&mut self, peer: u32, kind: Kind, bytes: usize) {
        let c = match usize::try_from(peer).ok().filter(|&p| p < DENSE_PEERS) {
            Some(p) => {
                if self.dense.len() <= p {
                    self.dense.resize(p + 1, [Count::default(); 4]);
                }
                let slot = &mut self.dense[p];
                if slot.iter().all(|c| c.messages == 0) {
                    self.touched.push(peer);
                }
                &mut slot[kind as usize]
            }
            None => self.other.entry((peer, kind)).or_default(),
        };
        c.messages += 1;
        c.bytes += bytes as u64;
    }

    /// The flows counted, by kind then peer, leaving the counts empty.
    fn take(&mut self) -> Vec<Flow> {
        let mut flows = Vec::new();
        self.touched.sort_unstable();
        for kind in Kind::ALL {
            for &peer in &self.touched {
                let count = &mut self.dense[peer as usize][kind as usize];
                if count.messages > 0 {
                    flows.push(Flow {
                        peer,
                        kind,
                        count: std::mem::take(count),
                    });
                }
            }
            flows.extend(
                self.other
                    .iter()
                    .filter(|((_, k), _)| *k == kind)
                    .map(|(&(peer, kind), &count)| Flow { peer, kind, count }),
            );
        }
        self.touched.clear();
        self.other.clear();
        flows
    }
}

/// The running count of one agent's current step.
#[derive(Debug, Clone, Default)]
pub struct TrafficCounter {
    sent: PerPeer,
    received: PerPeer,
    dropped: BTreeMap<(u32, DropReason), u64>,
    /// Counts nothing (a link without a wire: nothing to count, nobody to report to).
    off: bool,
}

impl TrafficCounter {
    /// A counter that counts nothing.
    pub fn off() -> TrafficCounter {
        TrafficCounter {
            off: true,
            ..TrafficCounter::default()
        }
    }

    pub fn is_off(&self) -> bool {
        self.off
    }

    pub fn sent(&mut self, peer: u32, kind: Kind, bytes: usize) {
        if !self.off {
            self.sent.add(peer, kind, bytes);
        }
    }

    pub fn received(&mut self, peer: u32, kind: Kind, bytes: usize) {
        if !self.off {
            self.received.add(peer, kind, bytes);
        }
    }

    pub fn dropped(&mut self, peer: u32, reason: DropReason) {
        if !self.off {
            *self.dropped.entry((peer, reason)).or_default() += 1;
        }
    }

    /// A message the transport refused before any driver saw it (see
    /// [`Inbound::Rejected`](crate::link::Inbound::Rejected)): received, and dropped
    /// for `reason`.
    pub fn rejected(&mut self, peer: u32, kind: Kind, reason: DropReason, bytes: usize) {
        self.received(peer, kind, bytes);
        self.dropped(peer, reason);
    }

    /// The step's counts, leaving the counter empty for the next step.
    pub fn take(&mut self, step: u64, agent: u32, incarnation: u32) -> StepTraffic {
        StepTraffic {
            step,
            agent,
            incarnation,
            sent: self.sent.take(),
            received: self.received.take(),
            dropped: std::mem::take(&mut self.dropped)
                .into_iter()
                .map(|((peer, reason), messages)| Dropped {
                    peer,
                    reason,
                    messages,
                })
                .collect(),
            lost: Vec::new(),
            rejoined: Vec::new(),
        }
    }
}

/// Counts by kind, a slot per [`Kind`] (added to once per flow of every step report,
/// so no names or allocations); serialized as `kind name -> count`, leaving out the
/// kinds never counted.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ByKind([Count; 4]);

impl ByKind {
    pub fn add(&mut self, kind: Kind, count: Count) {
        self.0[kind as usize].add(count);
    }

    /// The count of `kind`.
    pub fn get(&self, kind: Kind) -> Count {
        self.0[kind as usize]
    }

    /// Messages of `kind` (every kind when `None`).
    pub fn messages(&self, kind: Option<Kind>) -> u64 {
        Kind::ALL
            .iter()
            .filter(|k| kind.is_none_or(|kk| kk == **k))
            .map(|k| self.get(*k).messages)
            .sum()
    }
}

impl Serialize for ByKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_map(
            Kind::ALL
                .iter()
                .map(|k| (k.name(), self.get(*k)))
                .filter(|(_, c)| c.messages > 0),
        )
    }
}

/// Values by peer id, kept in id order; serialized as `peer name -> value` (see
/// [`peer_name`]), the names made only then.
#[derive(Debug, Clone, PartialEq)]
pub struct ByPeer<V>(pub BTreeMap<u32, V>);

impl<V> Default for ByPeer<V> {
    fn default() -> Self {
        ByPeer(BTreeMap::new())
    }
}

impl<V: Default> ByPeer<V> {
    /// The value of `peer`, made if it has none yet.
    pub fn entry(&mut self, peer: u32) -> &mut V {
        self.0.entry(peer).or_default()
    }
}

impl<V: Serialize> Serialize for ByPeer<V> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_map(self.0.iter().map(|(p, v)| (peer_name(*p), v)))
    }
}

/// Totals over a run, per agent: by kind, by peer and kind, drops by reason.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct AgentTotals {
    pub steps: u64,
    /// Incarnations seen.
    pub incarnations: Vec<u32>,
    pub sent: ByKind,
    pub received: ByKind,
    /// `peer -> kind -> count` ("coordinator" for the coordinator).
    pub sent_to: ByPeer<ByKind>,
    pub received_from: ByPeer<ByKind>,
    pub dropped: BTreeMap<&'static str, u64>,
    pub dropped_from: ByPeer<u64>,
}

/// `traffic.json`: per-agent totals, and the coordinator's own counts.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TrafficTotals {
    pub agents: BTreeMap<u32, AgentTotals>,
    /// What the coordinator sent to (ticks) and received from (commands) each agent.
    pub coordinator: AgentTotals,
    /// Step reports that could not be decoded.
    pub malformed_reports: u64,
    /// Step reports refused: from a dead agent or an old incarnation, for another
    /// step, or a second one for the same step.
    pub stale_reports: u64,
}

/// How a peer is named in `traffic.json`.
pub fn peer_name(peer: u32) -> String {
    if peer == COORDINATOR_PEER {
        "coordinator".to_string()
    } else {
        peer.to_string()
    }
}

impl AgentTotals {
    /// Adds `count` of `kind` to or from `peer` to `by_kind` and `by_peer`.
    pub fn count(
        by_kind: &mut ByKind,
        by_peer: &mut ByPeer<ByKind>,
        peer: u32,
        kind: Kind,
        count: Count,
    ) {
        by_kind.add(kind, count);
        by_peer.entry(peer).add(kind, count);
    }

    pub fn add(&mut self, t: &StepTraffic) {
        self.steps += 1;
        if !self.incarnations.contains(&t.incarnation) {
            self.incarnations.push(t.incarnation);
        }
        for f in &t.sent {
            Self::count(&mut self.sent, &mut self.sent_to, f.peer, f.kind, f.count);
        }
        for f in &t.received {
            Self::count(
                &mut self.received,
                &mut self.received_from,
                f.peer,
                f.kind,
                f.count,
            );
        }
        for d in &t.dropped {
            *self.dropped.entry(d.reason.name()).or_default() += d.messages;
            *self.dropped_from.entry(d.peer) += d.messages;
        }
    }

    /// Messages of `kind` sent to `peer` (all kinds when `None`).
    pub fn sent_to(&self, peer: u32, kind: Option<Kind>) -> u64 {
        self.sent_to.0.get(&peer).map_or(0, |k| k.messages(kind))
    }

    pub fn received_from(&self, peer: u32, kind: Option<Kind>) -> u64 {
        self.received_from
            .0
            .get(&peer)
            .map_or(0, |k| k.messages(kind))
    }
}

impl TrafficTotals {
    pub fn add(&mut self, t: &StepTraffic) {
        self.agents.entry(t.agent).or_default().add(t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> StepTraffic {
        let mut c = TrafficCounter::default();
        c.received(COORDINATOR_PEER, Kind::Tick, 400);
        for peer in [1, 2, 2] {
            c.sent(peer, Kind::State, 256);
            c.received(peer, Kind::State, 256);
        }
        c.dropped(2, DropReason::Duplicate);
        c.sent(COORDINATOR_PEER, Kind::Command, 200);
        let mut t = c.take(7, 0, 3);
        t.lost = vec![5];
        t
    }

    #[test]
    fn a_step_is_counted_per_peer_and_kind() {
        let t = sample();
        assert_eq!(t.sent_total(Some(Kind::State)).messages, 3);
        assert_eq!(t.sent_total(None).bytes, 3 * 256 + 200);
        assert_eq!(t.received_total(None).messages, 4);
        assert_eq!(t.dropped_total(), 1);
        assert_eq!(t.peers_sent(), 2);
        let two = t.sent.iter().find(|f| f.peer == 2).unwrap();
        assert_eq!(two.count.messages, 2);
    }

    #[test]
    fn a_step_reports_its_flows_by_kind_then_peer_and_the_next_starts_empty() {
        let mut c = TrafficCounter::default();
        for (peer, kind) in [
            (9, Kind::Round),
            (3, Kind::State),
            (9, Kind::State),
            (3, Kind::Round),
            (0, Kind::State),
            (9, Kind::State),
        ] {
            c.sent(peer, kind, 10);
        }
        let flows = |t: &StepTraffic| -> Vec<(Kind, u32, u64)> {
            t.sent
                .iter()
                .map(|f| (f.kind, f.peer, f.count.messages))
                .collect()
        };
        let first = c.take(1, 0, 0);
        use Kind::{Round, State};
        assert_eq!(
            flows(&first),
            vec![
                (State, 0, 1),
                (State, 3, 1),
                (State, 9, 2),
                (Round, 3, 1),
                (Round, 9, 1)
            ]
        );
        c.sent(5, Kind::Round, 10);
        c.sent(3, Kind::Round, 10);
        assert_eq!(flows(&c.take(2, 0, 0)), vec![(Round, 3, 1), (Round, 5, 1)]);
        assert!(c.take(3, 0, 0).sent.is_empty());
    }

    #[test]
    fn totals_accumulate_by_peer_and_kind() {
        let mut totals = TrafficTotals::default();
        totals.add(&sample());
        totals.add(&sample());
        let a = &totals.agents[&0];
        assert_eq!(a.steps, 2);
        assert_eq!(a.sent_to(2, Some(Kind::State)), 4);
        assert_eq!(a.received_from(COORDINATOR_PEER, None), 2);
        assert_eq!(a.dropped["duplicate"], 2);
        assert_eq!(a.incarnations, vec![3]);
    }

    #[test]
    fn totals_are_written_by_peer_name_and_kind_name_leaving_out_kinds_never_counted() {
        let mut totals = TrafficTotals::default();
        totals.add(&sample());
        let v = serde_json::to_value(&totals).unwrap();
        let a = &v["agents"]["0"];
        assert_eq!(a["sent"]["state"]["messages"], 3);
        assert_eq!(a["sent"]["state"]["bytes"], 3 * 256);
        assert_eq!(a["sent_to"]["2"]["state"]["messages"], 2);
        assert_eq!(a["sent_to"]["coordinator"]["command"]["bytes"], 200);
        assert_eq!(a["received_from"]["coordinator"]["tick"]["messages"], 1);
        assert_eq!(a["dropped"]["duplicate"], 1);
        assert_eq!(a["dropped_from"]["2"], 1);
        let kinds =
            |m: &serde_json::Value| m.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
        assert_eq!(kinds(&a["sent"]), ["command", "state"]);
        assert_eq!(kinds(&a["sent_to"]["1"]), ["state"]);
        assert_eq!(kinds(&a["sent_to"]), ["1", "2", "coordinator"]);
    }
}
