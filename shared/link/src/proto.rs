//! What crosses the seam between the world and the agents, and between agents, as
//! domain values: no wire layout, no transport. A transport's codec maps these to its
//! bytes and back; the in-memory link passes them as they are.
//!
//! Contract: every message names its step and its sender's incarnation; agent ids are
//! `0..agents`; [`COORDINATOR`] stands for the world side in traffic counts.

use coverage_core::agent::{AgentReport, Command, OwnPose, Reading, RoundMsg, StateMsg};
use coverage_core::barrier::Safety;
use coverage_core::geom::Vec2;
use coverage_core::integrals::CellIntegrals;

/// An agent's id in a run: `0..agents`.
pub type AgentId = usize;

/// The peer id that stands for the coordinator in traffic counts.
pub const COORDINATOR: u32 = crate::traffic::COORDINATOR_PEER;

/// World to one agent, at the start of a step: its own pose and reading, and whom it is
/// linked to (alive and, with a communication radius, within it by the positions
/// handed out): whom it sends to and waits for.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    pub step: u64,
    pub t: f64,
    pub pose: OwnPose,
    pub reading: Reading,
    /// Linked agents, ascending, without the recipient.
    pub linked: Vec<AgentId>,
    /// The range the recipient hears within this step, so that it can tell whether
    /// its cell is certain (`None`: everyone; see [`coverage_core::discovery`]).
    pub range: Option<f64>,
    /// The incarnation the world expects of the recipient, and its process id (0: any):
    /// any other process acting as this agent is not part of the run.
    pub incarnation: u32,
    pub pid: u32,
    /// The newest incarnation the world has started of any agent: a peer's message
    /// claiming a newer one is from no process of the run, and is dropped. So a peer's
    /// incarnation moves forward only by the world's word.
    pub newest_incarnation: u32,
    /// How many times faults were added to the run's network faults while it ran
    /// (`coordinator net`): 0 while they are the scenario's.
    pub network_epoch: u32,
    /// The run's network faults as of this tick, when they changed (the link fills it
    /// in: the in-memory link hands them over, a process link reads them from the run);
    /// from this step on they are the ones that hold.
    pub network: Option<std::sync::Arc<crate::netfault::NetFaults>>,
}

/// What the world tells an agent.
#[derive(Debug, Clone, PartialEq)]
pub enum ToAgent {
    Tick(Box<Tick>),
    /// The centralised reference law's velocity (only under `tvd-central`, in process).
    Central(Vec2),
    /// The world's word, within step `step`, that these agents are out of the run (their
    /// process exited, or it hung and was killed): nobody waits for them any more.
    Gone {
        step: u64,
        peers: Vec<AgentId>,
    },
    /// The run is over: exit.
    Stop,
}

/// Agent to agent, within one step.
#[derive(Debug, Clone, PartialEq)]
pub struct PeerMessage {
    pub step: u64,
    pub incarnation: u32,
    pub body: PeerBody,
}

/// The two kinds of peer message.
#[derive(Debug, Clone, PartialEq)]
pub enum PeerBody {
    /// "Here I am" (and the consensus filter's information). Shared, not copied: one
    /// state goes to every linked agent, and with the filter's information it is
    /// large (over 200 bytes), while a message is moved several times on its way.
    State(std::sync::Arc<StateMsg>),
    /// A TVD-Dk round value.
    Round(RoundMsg),
}

impl PeerMessage {
    pub fn sender(&self) -> AgentId {
        match &self.body {
            PeerBody::State(s) => s.sender,
            PeerBody::Round(r) => r.sender,
        }
    }

    /// Its phase within the step: 0 for a state, `1 + r` for round `r`.
    pub fn phase(&self) -> u32 {
        match &self.body {
            PeerBody::State(_) => 0,
            PeerBody::Round(r) => 1 + r.round,
        }
    }

    /// The traffic kind it is counted as.
    pub fn kind(&self) -> crate::traffic::Kind {
        match self.body {
            PeerBody::State(_) => crate::traffic::Kind::State,
            PeerBody::Round(_) => crate::traffic::Kind::Round,
        }
    }
}

/// What the barrier certificates did to a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BarrierOutcome {
    /// Off, or the command was already safe.
    #[default]
    Unchanged,
    /// The command was changed to the nearest safe one.
    Filtered,
    /// The constraints conflicted: the robot stops.
    Fallback,
}

/// What one agent computed in one step, as the logs need it: a flat, copyable digest
/// of [`AgentReport`] (the cell's polygon stays with the agent).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    pub mass: f64,
    pub centroid: Vec2,
    pub cost: f64,
    pub mass_rate: f64,
    pub centroid_rate: Vec2,
    /// The law's velocity before normalisation.
    pub u: Vec2,
    /// The command's velocity (after the barrier certificates).
    pub command: Vec2,
    /// Voronoi neighbours of its cell.
    pub neighbours: usize,
    /// Agents whose state it used.
    pub heard: usize,
    pub cell_certain: bool,
    /// The range it heard within (`None`: everyone).
    pub range: Option<f64>,
    /// The range it asks for at the next step (adaptive discovery; `None`: everyone).
    pub next_range: Option<f64>,
    /// The larger of the area and edge quadrature error estimates.
    pub quadrature_error: f64,
    pub barrier: BarrierOutcome,
    /// The consensus filter's position estimate and its covariance, if it runs one.
    pub estimate: Option<Estimate>,
    /// How old (in steps) the oldest neighbour state it used was: above 0 only under
    /// network faults, when it used what it had last heard (then the cell is not
    /// certain).
    pub state_age_max: u32,
    /// The mean age of the states it used.
    pub state_age_mean: f64,
    /// Paused by a network fault this step: it did not step, and the rest is what it
    /// last computed (zero before it computed anything).
    pub paused: bool,
}

/// The consensus filter's belief about the target's position, as logged: the mean and
/// the position block of the posterior covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    pub position: Vec2,
    /// `(xx, xy, yy)` of the symmetric 2x2 covariance, in m^2.
    pub covariance: [f64; 3],
}

impl Estimate {
    /// The mean and position covariance of a posterior.
    pub fn of(p: &coverage_core::kcf::Posterior) -> Estimate {
        let c = p.position_cov();
        Estimate {
            position: p.position(),
            covariance: [c[(0, 0)], 0.5 * (c[(0, 1)] + c[(1, 0)]), c[(1, 1)]],
        }
    }
}

impl StepReport {
    /// What a paused agent reports: `last` (its last step's digest, if any) with the
    /// robot standing still and nothing heard.
    pub fn paused(last: Option<&StepReport>) -> StepReport {
        let zero = Vec2::zeros();
        let base = last.copied().unwrap_or(StepReport {
            mass: 0.0,
            centroid: zero,
            cost: 0.0,
            mass_rate: 0.0,
            centroid_rate: zero,
            u: zero,
            command: zero,
            neighbours: 0,
            heard: 0,
            cell_certain: false,
            range: None,
            next_range: None,
            quadrature_error: 0.0,
            barrier: BarrierOutcome::Unchanged,
            estimate: None,
            state_age_max: 0,
            state_age_mean: 0.0,
            paused: true,
        });
        StepReport {
            u: zero,
            command: zero,
            heard: 0,
            barrier: BarrierOutcome::Unchanged,
            state_age_max: 0,
            state_age_mean: 0.0,
            paused: true,
            ..base
        }
    }

    /// The digest of `r`: the one mapping from an agent's report to what is logged.
    pub fn of(r: &AgentReport) -> StepReport {
        let i = &r.integrals;
        StepReport {
            mass: i.mass,
            centroid: i.centroid,
            cost: i.cost,
            mass_rate: i.mass_rate,
            centroid_rate: i.centroid_rate,
            u: r.u,
            command: r.command,
            neighbours: r.cell.neighbours().len(),
            heard: r.heard,
            cell_certain: r.cell_certain,
            range: r.range,
            next_range: r.next_range,
            quadrature_error: i.area_error.max(i.edge_error),
            barrier: match r.safety {
                Some(Safety::Filtered(_)) => BarrierOutcome::Filtered,
                Some(Safety::Fallback) => BarrierOutcome::Fallback,
                _ => BarrierOutcome::Unchanged,
            },
            estimate: r.estimate.as_ref().map(Estimate::of),
            state_age_max: 0,
            state_age_mean: 0.0,
            paused: false,
        }
    }
}

/// What an agent hands the world at the end of its step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    pub step: u64,
    pub incarnation: u32,
    pub command: Command,
    pub report: StepReport,
    /// Peers it presumed dead this step, and presumed-dead peers it heard again.
    pub lost: Vec<AgentId>,
    pub rejoined: Vec<AgentId>,
    /// What it sent, received and dropped this step (`None` when the transport lost
    /// the report but not the command).
    pub traffic: Option<crate::traffic::StepTraffic>,
}

/// Under `tvd-central` only: an agent's `w_i` and integrals, for the world side to
/// solve the centralised law.
#[derive(Debug, Clone, PartialEq)]
pub struct CentralRequest {
    pub step: u64,
    pub position: Vec2,
    pub w: Vec2,
    pub integrals: CellIntegrals,
}

/// What an agent tells the world.
#[derive(Debug, Clone, PartialEq)]
pub enum FromAgent {
    Output(Box<StepOutput>),
    Central(Box<CentralRequest>),
}
