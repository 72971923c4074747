//! The payloads of a run's services: fixed-size `#[repr(C)]` zero-copy types with
//! explicit type names, defined in one crate so every process opens the same
//! services with the same types. Each starts with a [`Header`].

use coverage_core::geom::Vec2;
use coverage_link::traffic::Kind;
use iceoryx2::prelude::*;

/// The sender id of the coordinator.
pub const COORDINATOR: u32 = u32::MAX;
/// Agents a run's bus can address (the size of the alive bitmask).
pub const MAX_BUS_AGENTS: usize = 1024;

/// What every message starts with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("coverage_ipc::bus::Header")]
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
#[type_name("coverage_ipc::bus::TickMsg")]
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
    pub fn is_well_formed(&self, arena: &coverage_core::geom::Arena) -> bool {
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
#[type_name("coverage_ipc::bus::PeerMsg")]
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
#[type_name("coverage_ipc::bus::CommandMsg")]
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
#[type_name("coverage_ipc::bus::ControlMsg")]
pub struct ControlMsg {
    pub header: Header,
    pub kind: u32,
    pub agent: u32,
    /// Steps after the kill at which to restart the agent ([`NO_RESTART`]: never).
    pub restart_after: u32,
    pub _pad: u32,
}
