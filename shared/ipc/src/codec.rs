//! The codec between the domain types of `coverage_link::proto` and what crosses
//! iceoryx2: the fixed-size `#[repr(C)]` zero-copy payloads of the run's services, and
//! the variable-length step reports. One module, so a message's wire form is defined
//! once and nothing outside it sees a wire type's fields.
//!
//! Contract: every payload starts with a [`Header`] (run id, step, sequence number,
//! sender, the sender's incarnation, and the MAC). Every message is sealed under the
//! run's key ([`Sealed::seal`]: keyed BLAKE3 over its bytes but the MAC's, up to where
//! only fields its other fields declare absent follow, such as a peer message's
//! filter information when it carries none: never read, they need no MAC, and a round
//! message costs one BLAKE3 block instead of five; the payloads derive
//! `bytemuck::Pod`, which proves they have no padding the MAC would leave loose).
//! Decoding checks the MAC before anything else (what fails is
//! [`DropReason::Unauthenticated`] and is never read further), then what only the wire
//! knows (the run id, the sender's kind, the message kind, the shape of the fields),
//! and names what is wrong as a [`DropReason`]; everything else (staleness, membership,
//! finiteness) is judged by the agent's driver on the domain value.
//!
//! Step reports are variable-length, bincode 2 with their MAC after it: see
//! [`report`].

use bitflags::bitflags;
use coverage_core::agent::{Command, OwnPose, Reading, RoundMsg, StateMsg};
use coverage_core::discovery;
use coverage_core::geom::{Mat2, Vec2};
use coverage_core::kcf::{FilterInfo, Measurement};
use coverage_core::target::TargetBelief;
use coverage_link::auth::{RunKey, Tag};
use coverage_link::netfault::{FaultKind, NetFault};
use coverage_link::proto::{
    AgentId, BarrierOutcome, Estimate, PeerBody, PeerMessage, StepOutput, StepReport, Tick, ToAgent,
};
use coverage_link::traffic::DropReason;
use iceoryx2::prelude::*;

mod report;
pub use report::{DecodeError, decode, encode, report_sender};

/// The sender id of the coordinator.
pub const COORDINATOR: u32 = u32::MAX;
/// Agents a run's bus can address (the size of the link bitmask).
pub const MAX_BUS_AGENTS: usize = 1024;

/// What every message starts with.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[repr(C)]
#[type_name("coverage::bus::Header")]
pub struct Header {
    pub run: u64,
    pub tick: u64,
    pub seq: u64,
    pub sender: u32,
    pub incarnation: u32,
    /// Keyed BLAKE3 of the message's covered bytes but this field's (see [`Sealed`]).
    pub mac: Tag,
}

/// Where the MAC lies in a message (its header comes first).
const MAC_AT: std::ops::Range<usize> =
    std::mem::offset_of!(Header, mac)..std::mem::offset_of!(Header, mac) + 32;

/// A wire payload under the run's MAC.
pub trait Sealed: bytemuck::Pod {
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;

    /// How many of its bytes the MAC covers: beyond them lie only fields its covered
    /// fields declare absent, which decoding never reads. All of them unless a
    /// message's type says otherwise.
    fn covered_len(&self) -> usize {
        std::mem::size_of::<Self>()
    }

    /// What the MAC is over: its covered bytes but the MAC's own, in two parts.
    fn covered_parts(&self) -> [&[u8]; 2] {
        let bytes = &bytemuck::bytes_of(self)[..self.covered_len()];
        [&bytes[..MAC_AT.start], &bytes[MAC_AT.end..]]
    }

    /// The message with its MAC under `key` set.
    fn seal(mut self, key: &RunKey) -> Self {
        self.header_mut().mac = key.tag_parts(&self.covered_parts());
        self
    }

    /// Whether its MAC is that of its covered bytes under `key` (in constant time).
    fn authentic(&self, key: &RunKey) -> bool {
        key.verify_parts(&self.covered_parts(), &self.header().mac)
    }
}

macro_rules! sealed {
    ($($t:ty $(=> $covered:expr)?),+) => {$(
        const _: () = assert!(std::mem::offset_of!($t, header) == 0);
        impl Sealed for $t {
            fn header(&self) -> &Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
            $(fn covered_len(&self) -> usize {
                let covered: fn(&Self) -> usize = $covered;
                covered(self)
            })?
        }
    )+};
}

/// `TickMsg::kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum TickKind {
    Step = 0,
    Stop = 1,
    /// Within step `header.tick`: the agents in `links` are out of the run.
    Gone = 2,
}

/// `TickMsg::reading`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ReadingKind {
    /// The told belief (`target`, `target_velocity`, `cov`, `cov_rate`).
    Told = 0,
    /// A measurement (`z`, `r`).
    Sensor = 1,
    /// The sensor saw nothing.
    Nothing = 2,
}

/// `PeerMsg::kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PeerKind {
    State = 0,
    Round = 1,
}

/// `CommandMsg::kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum CommandKind {
    /// "I am up", with the pid.
    Ready = 0,
    /// The step's command and digest.
    Command = 1,
    /// "Still here, waiting": sent while an agent waits long for its peers, so the
    /// coordinator can tell a waiting agent from a hung one.
    Alive = 2,
}

/// `ControlMsg::kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ControlKind {
    Kill = 1,
    /// Add a network fault (the `net_*` fields).
    Net = 2,
}

macro_rules! wire_enum {
    ($t:ty { $($v:ident),+ }) => {
        impl TryFrom<u32> for $t {
            type Error = DropReason;
            fn try_from(raw: u32) -> Result<Self, DropReason> {
                $(if raw == <$t>::$v as u32 { return Ok(<$t>::$v); })+
                Err(DropReason::Malformed)
            }
        }
    };
}
wire_enum!(TickKind { Step, Stop, Gone });
wire_enum!(ReadingKind {
    Told,
    Sensor,
    Nothing
});
wire_enum!(PeerKind { State, Round });
wire_enum!(CommandKind {
    Ready,
    Command,
    Alive
});
wire_enum!(ControlKind { Kill, Net });

bitflags! {
    /// `CommandMsg::flags`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct CommandFlags: u32 {
        const CELL_CERTAIN = 1;
        /// `wheels` holds the unicycle's `(v, omega)`.
        const UNICYCLE = 4;
        /// The barrier certificates changed the command.
        const BARRIER_FILTERED = 8;
        /// The barrier constraints conflicted and the robot stops.
        const BARRIER_FALLBACK = 16;
        /// `estimate` holds the consensus filter's position estimate.
        const ESTIMATE = 32;
        /// Paused by a network fault: it did not step.
        const PAUSED = 64;
    }
}

/// Coordinator to one agent: its own pose and reading, and which agents it is linked
/// to this step.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("coverage::bus::TickMsg")]
pub struct TickMsg {
    pub header: Header,
    /// A [`TickKind`].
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
    /// A [`ReadingKind`].
    pub reading: u32,
    /// The incarnation the coordinator expects of the recipient, and its process id.
    pub incarnation: u32,
    pub pid: u32,
    /// The newest incarnation started of any agent.
    pub newest_incarnation: u32,
    /// The measured target position and its noise covariance (row-major).
    pub z: [f64; 2],
    pub r: [f64; 4],
    /// The range the recipient hears within this step (m; anything but a positive
    /// number: everyone).
    pub range: f64,
    /// How many times network faults were added live (the agent reads the run's
    /// `network.json` when it changes).
    pub network_epoch: u32,
    pub _pad: u32,
}

/// Agent to agents: its state, or a TVD-Dk round value.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("coverage::bus::PeerMsg")]
pub struct PeerMsg {
    pub header: Header,
    /// A [`PeerKind`].
    pub kind: u32,
    pub round: u32,
    pub value: [f64; 2],
    /// 1 when `filter` carries the sender's consensus-filter information.
    pub has_filter: u32,
    /// The way it was sent: [`PeerMsg::UNICAST`] into the recipient's inbox,
    /// [`PeerMsg::MULTICAST`] to everyone, or [`PeerMsg::BOARD`] on the sender's board;
    /// a receiver takes it only from that way (so a copy moved to another is refused),
    /// and counts sequence numbers per way.
    pub route: u32,
    /// `u` (4), `U` (16, row-major) and `xbar` (4) of the state round.
    pub filter: [f64; 24],
}

impl Default for PeerMsg {
    fn default() -> Self {
        PeerMsg {
            header: Header::default(),
            kind: PeerKind::State as u32,
            round: 0,
            value: [0.0; 2],
            has_filter: 0,
            route: PeerMsg::UNICAST,
            filter: [0.0; 24],
        }
    }
}

/// Agent to coordinator: the velocity command and what the agent computed, for logs.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[repr(C)]
#[type_name("coverage::bus::CommandMsg")]
pub struct CommandMsg {
    pub header: Header,
    /// A [`CommandKind`].
    pub kind: u32,
    pub neighbours: u32,
    pub heard: u32,
    /// [`CommandFlags`] bits.
    pub flags: u32,
    pub pid: u32,
    /// The age (steps) of the oldest neighbour state used (network faults).
    pub state_age_max: u32,
    pub command: [f64; 2],
    /// `(v, omega)` for a unicycle (see [`CommandFlags::UNICYCLE`]).
    pub wheels: [f64; 2],
    pub u: [f64; 2],
    pub mass: f64,
    pub centroid: [f64; 2],
    pub cost: f64,
    pub mass_rate: f64,
    pub centroid_rate: [f64; 2],
    pub quadrature_error: f64,
    /// The consensus filter's position estimate (see [`CommandFlags::ESTIMATE`]).
    pub estimate: [f64; 2],
    /// Its position covariance `(xx, xy, yy)`.
    pub estimate_covariance: [f64; 3],
    /// The range heard within, and the one asked for the next step (m; anything but
    /// a positive number: everyone).
    pub range: f64,
    pub next_range: f64,
    /// The mean age of the neighbour states used.
    pub state_age_mean: f64,
}

sealed!(
    TickMsg,
    CommandMsg,
    ControlMsg,
    // Without filter information (every round message; a state message of a run
    // without the filter) the MAC stops before `filter`, which decoding reads only when
    // the covered `has_filter` says it is there.
    PeerMsg => |m| if m.has_filter != 0 {
        std::mem::size_of::<PeerMsg>()
    } else {
        std::mem::offset_of!(PeerMsg, filter)
    }
);

/// The door of one receiving end: a message passes only if it is sealed under the
/// run's key, of this run, and newer (by its sequence number) than the last one that
/// passed from the same sender and incarnation; so nothing unsealed is read, and a
/// sealed message copied off the bus and sent again is refused as replayed. Messages
/// of an older incarnation pass, for the receiver to judge stale.
#[derive(Debug, Clone)]
pub struct Gate {
    run: u64,
    key: RunKey,
    /// Per sender and lane (a peer message's route; 0 for everything else): the
    /// incarnation and sequence number last let through. A sender's messages keep
    /// their order on each way, not across the two.
    last: std::collections::HashMap<(u32, u32), (u32, u64)>,
}

impl Gate {
    pub fn new(run: u64, key: RunKey) -> Gate {
        Gate {
            run,
            key,
            last: Default::default(),
        }
    }

    /// Whether `m` may be read, or why not.
    pub fn admit<T: Sealed>(&mut self, m: &T) -> Result<(), DropReason> {
        self.admit_on(m, 0)
    }

    /// [`Gate::admit`], sequence numbers counted on `lane`.
    fn admit_on<T: Sealed>(&mut self, m: &T, lane: u32) -> Result<(), DropReason> {
        if !m.authentic(&self.key) {
            return Err(DropReason::Unauthenticated);
        }
        let h = m.header();
        if h.run != self.run {
            return Err(DropReason::OtherRun);
        }
        match self.last.get_mut(&(h.sender, lane)) {
            Some((inc, seq)) if h.incarnation == *inc => {
                if h.seq <= *seq {
                    return Err(DropReason::Replayed);
                }
                *seq = h.seq;
            }
            Some((inc, _)) if h.incarnation < *inc => {}
            _ => {
                self.last.insert((h.sender, lane), (h.incarnation, h.seq));
            }
        }
        Ok(())
    }

    /// A tick through the door, decoded.
    pub fn tick(&mut self, m: &TickMsg) -> Result<ToAgent, DropReason> {
        self.admit(m)?;
        m.decode_fields()
    }

    /// A peer message through the door, decoded.
    pub fn peer(&mut self, m: &PeerMsg, route: u32) -> Result<PeerMessage, DropReason> {
        if m.route != route {
            // Its MAC covers the way it was sent: a copy moved to the other way. Judged
            // after the seal, so that junk is counted unauthenticated.
            return Err(if m.authentic(&self.key) {
                DropReason::Replayed
            } else {
                DropReason::Unauthenticated
            });
        }
        self.admit_on(m, route)?;
        m.decode_fields()
    }
}

/// `restart_after` when the killed agent is not to be restarted.
pub const NO_RESTART: u32 = u32::MAX;

/// Tool to coordinator: a request against the live run.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[repr(C)]
#[type_name("coverage::bus::ControlMsg")]
pub struct ControlMsg {
    pub header: Header,
    /// A [`ControlKind`].
    pub kind: u32,
    pub agent: u32,
    /// Steps after the kill at which to restart the agent ([`NO_RESTART`]: never).
    pub restart_after: u32,
    /// `Net`: the fault's kind ([`NET_KINDS`] index), its length in steps, `ticks`,
    /// `jitter`, [`NetFlags`] bits.
    pub net_kind: u32,
    pub net_steps: u32,
    pub net_ticks: u32,
    pub net_jitter: u32,
    pub net_flags: u32,
    pub net_probability: f64,
    /// The senders and receivers covered, as bits (unless `NetFlags` says all).
    pub net_from: [u64; MAX_BUS_AGENTS / 64],
    pub net_to: [u64; MAX_BUS_AGENTS / 64],
}

/// The fault kinds on the wire, by index.
pub const NET_KINDS: [FaultKind; 6] = [
    FaultKind::Delay,
    FaultKind::Loss,
    FaultKind::Duplicate,
    FaultKind::Reorder,
    FaultKind::Partition,
    FaultKind::Pause,
];

bitflags! {
    /// `ControlMsg::net_flags`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct NetFlags: u32 {
        const SYMMETRIC = 1;
        /// `net_from` is everyone.
        const FROM_ALL = 2;
        /// `net_to` is everyone.
        const TO_ALL = 4;
    }
}

fn agent_bits(set: &Option<Vec<AgentId>>) -> [u64; MAX_BUS_AGENTS / 64] {
    let mut bits = [0; MAX_BUS_AGENTS / 64];
    for &a in set.iter().flatten().filter(|&&a| a < MAX_BUS_AGENTS) {
        bits[a / 64] |= 1 << (a % 64);
    }
    bits
}

fn agents_of(bits: &[u64; MAX_BUS_AGENTS / 64]) -> Vec<AgentId> {
    (0..MAX_BUS_AGENTS)
        .filter(|&a| bits[a / 64] & (1 << (a % 64)) != 0)
        .collect()
}

impl ControlMsg {
    /// A request to add `f` (its `steps[1] - steps[0]` is its length) to the live run.
    pub fn net(header: Header, f: &NetFault) -> ControlMsg {
        let mut flags = NetFlags::empty();
        flags.set(NetFlags::SYMMETRIC, f.symmetric);
        flags.set(NetFlags::FROM_ALL, f.from.is_none());
        flags.set(NetFlags::TO_ALL, f.to.is_none());
        let len = f.steps[1].saturating_sub(f.steps[0]);
        ControlMsg {
            header,
            kind: ControlKind::Net as u32,
            net_kind: NET_KINDS.iter().position(|k| *k == f.kind).unwrap_or(0) as u32,
            net_steps: u32::try_from(len).unwrap_or(u32::MAX),
            net_ticks: f.ticks,
            net_jitter: f.jitter,
            net_flags: flags.bits(),
            net_probability: f.probability,
            net_from: agent_bits(&f.from),
            net_to: agent_bits(&f.to),
            ..ControlMsg::default()
        }
    }

    /// The fault a `Net` request asks for (steps `[0, length)`), or why it is not one.
    pub fn net_fault(&self) -> Result<NetFault, String> {
        let kind = *NET_KINDS
            .get(self.net_kind as usize)
            .ok_or_else(|| format!("unknown network fault kind {}", self.net_kind))?;
        let flags = NetFlags::from_bits(self.net_flags)
            .ok_or_else(|| format!("unknown network fault flags {:#x}", self.net_flags))?;
        if !(0.0..=1.0).contains(&self.net_probability) {
            return Err(format!(
                "probability {} is not in [0, 1]",
                self.net_probability
            ));
        }
        if self.net_steps == 0 {
            return Err("a fault of 0 steps".into());
        }
        let set = |all: bool, bits| (!all).then(|| agents_of(bits));
        Ok(NetFault {
            kind,
            from: set(flags.contains(NetFlags::FROM_ALL), &self.net_from),
            to: set(flags.contains(NetFlags::TO_ALL), &self.net_to),
            steps: [0, u64::from(self.net_steps)],
            ticks: self.net_ticks,
            jitter: self.net_jitter,
            probability: self.net_probability,
            symmetric: flags.contains(NetFlags::SYMMETRIC),
        })
    }
}

fn v2(a: [f64; 2]) -> Vec2 {
    Vec2::new(a[0], a[1])
}

fn a2(v: Vec2) -> [f64; 2] {
    [v.x, v.y]
}

fn m2(a: [f64; 4]) -> Mat2 {
    Mat2::new(a[0], a[1], a[2], a[3])
}

fn a4(m: Mat2) -> [f64; 4] {
    [m[(0, 0)], m[(0, 1)], m[(1, 0)], m[(1, 1)]]
}

impl TickMsg {
    fn empty(header: Header, kind: TickKind, agents: usize) -> TickMsg {
        TickMsg {
            header,
            kind: kind as u32,
            agents: agents as u32,
            links: [0; MAX_BUS_AGENTS / 64],
            t: 0.0,
            pose: [0.0; 3],
            target: [0.0; 2],
            target_velocity: [0.0; 2],
            cov: [0.0; 4],
            cov_rate: [0.0; 4],
            reading: ReadingKind::Told as u32,
            incarnation: 0,
            pid: 0,
            newest_incarnation: 0,
            z: [0.0; 2],
            r: [0.0; 4],
            range: 0.0,
            network_epoch: 0,
            _pad: 0,
        }
    }

    /// The stop tick.
    pub fn stop(header: Header, agents: usize) -> TickMsg {
        TickMsg::empty(header, TickKind::Stop, agents)
    }

    /// The world's word, within step `step`, that `peers` are out of the run.
    pub fn gone(header: Header, peers: &[AgentId], agents: usize) -> TickMsg {
        let mut m = TickMsg::empty(header, TickKind::Gone, agents);
        m.set_links(peers);
        m
    }

    fn set_links(&mut self, agents: &[AgentId]) {
        for &j in agents.iter().filter(|&&j| j < MAX_BUS_AGENTS) {
            self.links[j / 64] |= 1 << (j % 64);
        }
    }

    fn links(&self) -> Vec<AgentId> {
        let agents = (self.agents as usize).min(MAX_BUS_AGENTS);
        (0..agents)
            .filter(|&j| self.links[j / 64] & (1 << (j % 64)) != 0)
            .collect()
    }

    /// `tick` on the wire.
    pub fn encode(header: Header, tick: &Tick, agents: usize) -> TickMsg {
        let mut m = TickMsg::empty(header, TickKind::Step, agents);
        m.t = tick.t;
        m.pose = [tick.pose.point.x, tick.pose.point.y, tick.pose.heading];
        m.incarnation = tick.incarnation;
        m.pid = tick.pid;
        m.newest_incarnation = tick.newest_incarnation;
        m.network_epoch = tick.network_epoch;
        m.range = tick.range.unwrap_or(0.0);
        match &tick.reading {
            Reading::Told(b) => {
                m.reading = ReadingKind::Told as u32;
                m.target = a2(b.position);
                m.target_velocity = a2(b.velocity);
                m.cov = a4(b.cov);
                m.cov_rate = a4(b.cov_rate);
            }
            Reading::Sensor(Some(r)) => {
                m.reading = ReadingKind::Sensor as u32;
                m.z = a2(r.z);
                m.r = a4(r.r);
            }
            Reading::Sensor(None) => m.reading = ReadingKind::Nothing as u32,
        }
        m.set_links(&tick.linked);
        m
    }

    /// The domain message, or why it cannot be one (not from the coordinator, an
    /// unknown kind), once it passed a [`Gate`].
    fn decode_fields(&self) -> Result<ToAgent, DropReason> {
        if self.header.sender != COORDINATOR {
            return Err(DropReason::UnknownSender);
        }
        match TickKind::try_from(self.kind)? {
            TickKind::Stop => return Ok(ToAgent::Stop),
            TickKind::Gone => {
                return Ok(ToAgent::Gone {
                    step: self.header.tick,
                    peers: self.links(),
                });
            }
            TickKind::Step => {}
        }
        let reading = match ReadingKind::try_from(self.reading)? {
            ReadingKind::Told => Reading::Told(TargetBelief {
                position: v2(self.target),
                velocity: v2(self.target_velocity),
                cov: m2(self.cov),
                cov_rate: m2(self.cov_rate),
            }),
            ReadingKind::Sensor => Reading::Sensor(Some(Measurement {
                z: v2(self.z),
                r: m2(self.r),
            })),
            ReadingKind::Nothing => Reading::Sensor(None),
        };
        let linked = self.links();
        Ok(ToAgent::Tick(Box::new(Tick {
            step: self.header.tick,
            t: self.t,
            pose: OwnPose {
                point: Vec2::new(self.pose[0], self.pose[1]),
                heading: self.pose[2],
            },
            reading,
            linked,
            range: discovery::range_from(self.range),
            incarnation: self.incarnation,
            pid: self.pid,
            newest_incarnation: self.newest_incarnation,
            network_epoch: self.network_epoch,
            network: None,
        })))
    }
}

impl PeerMsg {
    /// Sent into the recipient's inbox (`peer.<j>`).
    pub const UNICAST: u32 = 0;
    /// Sent once on the run's multicast service (`peer`).
    pub const MULTICAST: u32 = 1;
    /// Written once to the sender's board (`board.<i>`), read there by each recipient.
    pub const BOARD: u32 = 2;

    /// The entry of a sender's board that holds a message of `phase` (0: the state,
    /// `1 + r`: round `r`): its state, and its round values by the round's parity. Two
    /// round entries suffice: a sender writes round `r + 2` only after it has every
    /// neighbour's round `r + 1`, which each neighbour sends only after reading round
    /// `r`; and its next state only after every command of the step.
    pub fn board_entry(phase: u32) -> u32 {
        if phase == 0 { 0 } else { 1 + (phase - 1) % 2 }
    }

    /// How many entries a board has ([`PeerMsg::board_entry`]).
    pub const BOARD_ENTRIES: u32 = 3;

    /// The phase this message is of (0: a state, `1 + r`: round `r`).
    pub fn phase(&self) -> u32 {
        if self.kind == PeerKind::State as u32 {
            0
        } else {
            self.round.saturating_add(1)
        }
    }

    /// `msg` on the wire; `header` carries the step, sender and incarnation.
    pub fn encode(header: Header, msg: &PeerMessage) -> PeerMsg {
        match &msg.body {
            PeerBody::State(s) => PeerMsg {
                header,
                kind: PeerKind::State as u32,
                value: a2(s.position),
                has_filter: u32::from(s.filter.is_some()),
                filter: s.filter.map_or([0.0; 24], |f| f.to_array()),
                ..PeerMsg::default()
            },
            PeerBody::Round(r) => PeerMsg {
                header,
                kind: PeerKind::Round as u32,
                round: r.round,
                value: a2(r.value),
                ..PeerMsg::default()
            },
        }
    }

    /// The kind it is counted as, whatever its content (an unknown kind counts as a
    /// state message).
    pub fn traffic_kind(&self) -> coverage_link::traffic::Kind {
        match PeerKind::try_from(self.kind) {
            Ok(PeerKind::Round) => coverage_link::traffic::Kind::Round,
            _ => coverage_link::traffic::Kind::State,
        }
    }

    /// The domain message, or why it cannot be one, once it passed a [`Gate`].
    fn decode_fields(&self) -> Result<PeerMessage, DropReason> {
        let h = self.header;
        if h.sender == COORDINATOR {
            return Err(DropReason::UnknownSender);
        }
        let sender = h.sender as AgentId;
        let body = match PeerKind::try_from(self.kind)? {
            PeerKind::State if self.round != 0 => return Err(DropReason::Malformed),
            PeerKind::State => PeerBody::State(std::sync::Arc::new(StateMsg {
                sender,
                position: v2(self.value),
                filter: (self.has_filter != 0).then(|| FilterInfo::from_array(&self.filter)),
            })),
            PeerKind::Round => PeerBody::Round(RoundMsg {
                sender,
                round: self.round,
                value: v2(self.value),
            }),
        };
        Ok(PeerMessage {
            step: h.tick,
            incarnation: h.incarnation,
            body,
        })
    }
}

impl CommandMsg {
    /// The "I am up" message of process `pid`.
    pub fn ready(header: Header, pid: u32) -> CommandMsg {
        CommandMsg {
            header,
            kind: CommandKind::Ready as u32,
            pid,
            ..CommandMsg::default()
        }
    }

    /// "Still here, waiting within step `header.tick`".
    pub fn alive(header: Header) -> CommandMsg {
        CommandMsg {
            header,
            kind: CommandKind::Alive as u32,
            ..CommandMsg::default()
        }
    }

    /// The command and digest of `out` on the wire.
    pub fn encode(header: Header, out: &StepOutput, pid: u32) -> CommandMsg {
        let r = &out.report;
        let mut flags = CommandFlags::empty();
        flags.set(CommandFlags::CELL_CERTAIN, r.cell_certain);
        flags.set(CommandFlags::UNICYCLE, out.command.unicycle.is_some());
        flags.set(
            CommandFlags::BARRIER_FILTERED,
            r.barrier == BarrierOutcome::Filtered,
        );
        flags.set(
            CommandFlags::BARRIER_FALLBACK,
            r.barrier == BarrierOutcome::Fallback,
        );
        flags.set(CommandFlags::ESTIMATE, r.estimate.is_some());
        flags.set(CommandFlags::PAUSED, r.paused);
        CommandMsg {
            header,
            kind: CommandKind::Command as u32,
            neighbours: r.neighbours as u32,
            heard: r.heard as u32,
            flags: flags.bits(),
            pid,
            state_age_max: r.state_age_max,
            command: a2(out.command.velocity),
            wheels: out.command.unicycle.map_or([0.0; 2], |(v, w)| [v, w]),
            u: a2(r.u),
            mass: r.mass,
            centroid: a2(r.centroid),
            cost: r.cost,
            mass_rate: r.mass_rate,
            centroid_rate: a2(r.centroid_rate),
            quadrature_error: r.quadrature_error,
            estimate: r.estimate.map_or([0.0; 2], |e| a2(e.position)),
            estimate_covariance: r.estimate.map_or([0.0; 3], |e| e.covariance),
            range: r.range.unwrap_or(0.0),
            next_range: r.next_range.unwrap_or(0.0),
            state_age_mean: r.state_age_mean,
        }
    }

    /// Whether every number the coordinator acts on is finite (the command, and the
    /// law's velocity and estimate it logs); the cell's integrals are logged as they
    /// are, as the in-memory link does.
    pub fn is_finite(&self) -> bool {
        self.command
            .iter()
            .chain(&self.wheels)
            .chain(&self.u)
            .chain(&self.estimate)
            .all(|v| v.is_finite())
    }

    /// The command and digest (for a [`CommandKind::Command`] message).
    pub fn decode(&self) -> (Command, StepReport) {
        let flags = CommandFlags::from_bits_truncate(self.flags);
        let barrier = if flags.contains(CommandFlags::BARRIER_FALLBACK) {
            BarrierOutcome::Fallback
        } else if flags.contains(CommandFlags::BARRIER_FILTERED) {
            BarrierOutcome::Filtered
        } else {
            BarrierOutcome::Unchanged
        };
        let command = Command {
            velocity: v2(self.command),
            unicycle: flags
                .contains(CommandFlags::UNICYCLE)
                .then_some((self.wheels[0], self.wheels[1])),
        };
        let report = StepReport {
            mass: self.mass,
            centroid: v2(self.centroid),
            cost: self.cost,
            mass_rate: self.mass_rate,
            centroid_rate: v2(self.centroid_rate),
            u: v2(self.u),
            command: command.velocity,
            neighbours: self.neighbours as usize,
            heard: self.heard as usize,
            cell_certain: flags.contains(CommandFlags::CELL_CERTAIN),
            range: discovery::range_from(self.range),
            next_range: discovery::range_from(self.next_range),
            quadrature_error: self.quadrature_error,
            barrier,
            estimate: flags.contains(CommandFlags::ESTIMATE).then(|| Estimate {
                position: v2(self.estimate),
                covariance: self.estimate_covariance,
            }),
            state_age_max: self.state_age_max,
            state_age_mean: self.state_age_mean,
            paused: flags.contains(CommandFlags::PAUSED),
        };
        (command, report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(sender: u32) -> Header {
        Header {
            run: 42,
            tick: 7,
            seq: 1,
            sender,
            incarnation: 2,
            mac: [0; 32],
        }
    }

    fn key() -> RunKey {
        RunKey::derive(&RunKey::fresh().unwrap(), "codec-test", 0)
    }

    /// A TVD-Dk round value of `sender`, step 7, incarnation 2.
    fn round_msg(sender: AgentId, round: u32, value: [f64; 2]) -> PeerMessage {
        PeerMessage {
            step: 7,
            incarnation: 2,
            body: PeerBody::Round(RoundMsg {
                sender,
                round,
                value: Vec2::new(value[0], value[1]),
            }),
        }
    }

    /// A state message of `sender`, step 7, incarnation 2, with filter information.
    fn state_with_filter(sender: AgentId) -> PeerMessage {
        let numbers: [f64; 24] = std::array::from_fn(|i| 0.25 + i as f64);
        PeerMessage {
            step: 7,
            incarnation: 2,
            body: PeerBody::State(std::sync::Arc::new(StateMsg {
                sender,
                position: Vec2::new(0.1, -0.2),
                filter: Some(FilterInfo::from_array(&numbers)),
            })),
        }
    }

    /// `m` through a new door of run 42 under `k`.
    fn tick_through(k: &RunKey, m: TickMsg) -> Result<ToAgent, DropReason> {
        Gate::new(42, k.clone()).tick(&m)
    }

    fn peer_through(k: &RunKey, m: PeerMsg) -> Result<PeerMessage, DropReason> {
        Gate::new(42, k.clone()).peer(&m, PeerMsg::UNICAST)
    }

    #[test]
    fn a_message_is_authentic_only_whole_and_under_its_key() {
        let k = key();
        let round = round_msg(5, 1, [0.3, 0.4]);
        let sealed = PeerMsg::encode(header(5), &round).seal(&k);
        assert!(sealed.authentic(&k));
        assert_eq!(peer_through(&k, sealed), Ok(round.clone()));
        assert_eq!(
            peer_through(&key(), sealed),
            Err(DropReason::Unauthenticated)
        );
        // Every byte counts, the header's and the padding fields' too, but those of
        // the filter information a round message does not carry: altered, they are
        // still not read.
        let filter = std::mem::offset_of!(PeerMsg, filter);
        let bytes = bytemuck::bytes_of(&sealed);
        for i in 0..bytes.len() {
            let mut b = bytes.to_vec();
            b[i] ^= 0x10;
            let altered: PeerMsg = bytemuck::pod_read_unaligned(&b);
            if i < filter {
                assert!(!altered.authentic(&k), "byte {i} is not covered");
            } else {
                assert_eq!(peer_through(&k, altered), Ok(round.clone()), "byte {i}");
            }
        }
        // A state message with the filter's information: every byte counts.
        let state = state_with_filter(5);
        let sealed = PeerMsg::encode(header(5), &state).seal(&k);
        assert_eq!(peer_through(&k, sealed), Ok(state));
        let bytes = bytemuck::bytes_of(&sealed);
        for i in 0..bytes.len() {
            let mut b = bytes.to_vec();
            b[i] ^= 0x10;
            let altered: PeerMsg = bytemuck::pod_read_unaligned(&b);
            assert!(!altered.authentic(&k), "byte {i} of a state is not covered");
        }
        // Saying it carries none leaves the MAC short of the filter: refused.
        let mut stripped = sealed;
        stripped.has_filter = 0;
        assert_eq!(peer_through(&k, stripped), Err(DropReason::Unauthenticated));
        // A real header (and its MAC) on other content: the stolen-header forgery.
        let mut forged = PeerMsg::encode(header(5), &round);
        forged.value = [1e6, 1e6];
        forged.header = sealed.header;
        assert_eq!(peer_through(&k, forged), Err(DropReason::Unauthenticated));
        // Unsealed (a zero MAC) is refused.
        let bare = PeerMsg::encode(header(5), &round);
        assert_eq!(peer_through(&k, bare), Err(DropReason::Unauthenticated));
    }

    #[test]
    fn a_peer_message_is_taken_only_by_the_way_it_was_sent_each_way_in_order() {
        let k = key();
        let mut gate = Gate::new(42, k.clone());
        let on = |seq: u64, route: u32| {
            let mut m = PeerMsg::encode(Header { seq, ..header(5) }, &round_msg(5, 0, [0.3, 0.4]));
            m.route = route;
            m.seal(&k)
        };
        // A state by multicast, then a round value into the inbox, then the next
        // state: drained inbox first, the later multicast one is still taken.
        assert!(
            gate.peer(&on(2, PeerMsg::UNICAST), PeerMsg::UNICAST)
                .is_ok()
        );
        assert!(
            gate.peer(&on(1, PeerMsg::MULTICAST), PeerMsg::MULTICAST)
                .is_ok()
        );
        assert!(
            gate.peer(&on(3, PeerMsg::MULTICAST), PeerMsg::MULTICAST)
                .is_ok()
        );
        // Copied to the other way: refused, whatever its number.
        assert_eq!(
            gate.peer(&on(9, PeerMsg::MULTICAST), PeerMsg::UNICAST),
            Err(DropReason::Replayed)
        );
        assert_eq!(
            gate.peer(&on(9, PeerMsg::UNICAST), PeerMsg::MULTICAST),
            Err(DropReason::Replayed)
        );
        // Rewriting the way breaks the seal.
        let mut moved = on(10, PeerMsg::MULTICAST);
        moved.route = PeerMsg::UNICAST;
        assert_eq!(
            gate.peer(&moved, PeerMsg::UNICAST),
            Err(DropReason::Unauthenticated)
        );
        // Each way still refuses its own copies.
        assert_eq!(
            gate.peer(&on(2, PeerMsg::UNICAST), PeerMsg::UNICAST),
            Err(DropReason::Replayed)
        );
    }

    #[test]
    fn a_gate_refuses_copies_and_lets_newer_incarnations_through() {
        let k = key();
        let mut gate = Gate::new(42, k.clone());
        let round = |h: Header| PeerMsg::encode(h, &round_msg(5, 0, [0.3, 0.4])).seal(&k);
        let first = round(header(5));
        assert!(gate.peer(&first, PeerMsg::UNICAST).is_ok());
        assert_eq!(
            gate.peer(&first, PeerMsg::UNICAST),
            Err(DropReason::Replayed)
        );
        let next = round(Header {
            seq: 2,
            ..header(5)
        });
        assert!(gate.peer(&next, PeerMsg::UNICAST).is_ok());
        assert_eq!(
            gate.peer(&first, PeerMsg::UNICAST),
            Err(DropReason::Replayed)
        );
        // A restarted sender counts from 1 again; its old incarnation's messages pass
        // the door, for the driver to judge stale.
        let reborn = round(Header {
            seq: 1,
            incarnation: 3,
            ..header(5)
        });
        assert!(gate.peer(&reborn, PeerMsg::UNICAST).is_ok());
        assert!(gate.peer(&next, PeerMsg::UNICAST).is_ok());
        // Other senders are apart; another run is refused.
        assert!(gate.peer(&round(header(6)), PeerMsg::UNICAST).is_ok());
        let other = round(Header {
            run: 41,
            ..header(7)
        });
        assert_eq!(
            gate.peer(&other, PeerMsg::UNICAST),
            Err(DropReason::OtherRun)
        );
        // An unsealed message does not move the sequence on.
        let bare = PeerMsg::encode(
            Header {
                seq: 99,
                ..header(6)
            },
            &round_msg(6, 0, [0.0, 0.0]),
        );
        assert_eq!(
            gate.peer(&bare, PeerMsg::UNICAST),
            Err(DropReason::Unauthenticated)
        );
        assert!(
            gate.peer(
                &round(Header {
                    seq: 2,
                    ..header(6)
                }),
                PeerMsg::UNICAST
            )
            .is_ok()
        );
    }

    #[test]
    fn ticks_and_peer_messages_round_trip() {
        let tick = Tick {
            step: 7,
            t: 0.231,
            pose: OwnPose {
                point: Vec2::new(0.1, -0.2),
                heading: 1.5,
            },
            reading: Reading::Sensor(Some(Measurement {
                z: Vec2::new(1.0, 0.5),
                r: Mat2::new(0.1, 0.01, 0.01, 0.2),
            })),
            linked: vec![0, 3, 70, 1000],
            range: Some(0.8),
            incarnation: 2,
            pid: 99,
            newest_incarnation: 4,
            network_epoch: 3,
            network: None,
        };
        let k = key();
        let wire = TickMsg::encode(header(COORDINATOR), &tick, 1001);
        assert_eq!(
            tick_through(&k, wire.seal(&k)),
            Ok(ToAgent::Tick(Box::new(tick)))
        );
        let mut other_run = wire;
        other_run.header.run = 41;
        assert_eq!(
            tick_through(&k, other_run.seal(&k)),
            Err(DropReason::OtherRun)
        );
        let mut bad = wire;
        bad.kind = 9;
        assert_eq!(tick_through(&k, bad.seal(&k)), Err(DropReason::Malformed));
        let mut forged = wire;
        forged.header.sender = 3;
        assert_eq!(
            tick_through(&k, forged.seal(&k)),
            Err(DropReason::UnknownSender)
        );

        let round = round_msg(5, 1, [0.3, 0.4]);
        let wire = PeerMsg::encode(header(5), &round).seal(&k);
        assert_eq!(peer_through(&k, wire), Ok(round.clone()));
        let mut state_with_round = PeerMsg::encode(header(5), &round);
        state_with_round.kind = PeerKind::State as u32;
        assert_eq!(
            peer_through(&k, state_with_round.seal(&k)),
            Err(DropReason::Malformed)
        );
    }

    #[test]
    fn commands_round_trip_with_their_flags() {
        let report = StepReport {
            mass: 0.5,
            centroid: Vec2::new(0.1, 0.2),
            cost: 0.01,
            mass_rate: -0.2,
            centroid_rate: Vec2::new(0.0, 0.1),
            u: Vec2::new(1.0, 2.0),
            command: Vec2::new(0.05, 0.1),
            neighbours: 3,
            heard: 4,
            cell_certain: true,
            range: Some(0.75),
            next_range: None,
            quadrature_error: 1e-12,
            barrier: BarrierOutcome::Filtered,
            estimate: Some(Estimate {
                position: Vec2::new(1.1, 0.0),
                covariance: [0.01, -0.002, 0.02],
            }),
            state_age_max: 3,
            state_age_mean: 1.25,
            paused: true,
        };
        let out = StepOutput {
            step: 7,
            incarnation: 2,
            command: Command {
                velocity: report.command,
                unicycle: Some((0.1, -0.5)),
            },
            report,
            lost: vec![],
            rejoined: vec![],
            traffic: None,
        };
        let (command, back) = CommandMsg::encode(header(1), &out, 5).decode();
        assert_eq!(command, out.command);
        assert_eq!(back, report);
    }
}
