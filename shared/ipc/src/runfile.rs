//! `run.json`: what a run's folder tells an agent process joining it — the run's
//! name, its size, the controller, the coordinator's pid, the health timeout, its clock,
//! and how to
//! reach the coordinator on the run's transport (`transport`, one variant per
//! transport). The coordinator writes it before starting any agent; `agent --run DIR
//! --id I` reads it (with the effective scenario beside it, `scenario.toml`).

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The contents of `run.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunFile {
    /// The run's bus name (its shared-memory prefix is derived from it).
    pub name: String,
    pub agents: usize,
    pub controller: String,
    pub coordinator_pid: u32,
    /// How long an agent may show no sign of life within a step before it is taken as
    /// hung, in milliseconds.
    pub health_timeout_ms: u64,
    /// When the run's key (`run.key` beside this file) was derived from a base key:
    /// the salt it was derived with, with the run's name. A machine holding the base
    /// key computes the run's key from these (see `coverage_link::auth`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key_salt: Option<u64>,
    pub transport: Transport,
    /// How the run keeps time (lockstep when absent).
    #[serde(default)]
    pub clock: RunClock,
    /// How agents hand each other their peer messages (queues when absent).
    #[serde(default, skip_serializing_if = "PeerPlane::is_queues")]
    pub peers: PeerPlane,
}

/// How agents hand each other their peer messages on one host.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PeerPlane {
    /// Publish-subscribe queues: into each recipient's inbox, or once to everyone.
    #[default]
    Queues,
    /// Each agent's board: the newest message of each kind, written once however many
    /// read it, read by each recipient in place (lockstep on one host only; see
    /// `coverage_ipc::bus`).
    Board,
}

impl PeerPlane {
    fn is_queues(&self) -> bool {
        *self == PeerPlane::Queues
    }

    /// The name `coordinator run --peers` takes.
    pub fn name(&self) -> &'static str {
        match self {
            PeerPlane::Queues => "queues",
            PeerPlane::Board => "board",
        }
    }
}

/// How a run keeps time: every agent acts on the world's tick, in lockstep, or on its
/// own loop's turns, with the physics on the wall clock (`rate_hz` physics steps per
/// second).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum RunClock {
    #[default]
    Lockstep,
    Wall {
        rate_hz: f64,
    },
}

/// How the coordinator is reached.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 shared memory on this host; the coordinator's node id (decimal), by
    /// which an agent notices it is gone.
    Iceoryx2 { coordinator_node: String },
}

/// The command that starts agent `id` as `incarnation` in the run in folder `dir`, as
/// its starter's child (it exits when its starter is gone): `AGENT --run DIR --id I
/// --incarnation K --spawned`, its stdin and stdout closed. The coordinator and the host
/// daemon start agents with it.
pub fn spawned_agent(
    agent_bin: &Path,
    dir: &Path,
    id: usize,
    incarnation: u32,
) -> std::process::Command {
    let mut cmd = std::process::Command::new(agent_bin);
    cmd.arg("--run")
        .arg(dir)
        .args([
            "--id",
            &id.to_string(),
            "--incarnation",
            &incarnation.to_string(),
            "--spawned",
        ])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null());
    cmd
}

/// Why a run folder cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum RunFileError {
    #[error("{0}: cannot read: {1}")]
    Read(PathBuf, std::io::Error),
    #[error("{0}: not a run file: {1}")]
    Parse(PathBuf, serde_json::Error),
}

impl RunFile {
    pub const NAME: &'static str = "run.json";
    pub const SCENARIO: &'static str = "scenario.toml";
    /// The run's network faults as they stand, once `coordinator net` has added one
    /// (the coordinator writes it before the first tick that names the new epoch).
    pub const NETWORK: &'static str = "network.json";

    pub fn load(dir: &Path) -> Result<RunFile, RunFileError> {
        let path = dir.join(Self::NAME);
        let text =
            std::fs::read_to_string(&path).map_err(|e| RunFileError::Read(path.clone(), e))?;
        serde_json::from_str(&text).map_err(|e| RunFileError::Parse(path, e))
    }

    /// The coordinator's iceoryx2 node id, if it parses.
    pub fn coordinator_node(&self) -> Option<u128> {
        match &self.transport {
            Transport::Iceoryx2 { coordinator_node } => coordinator_node.parse().ok(),
        }
    }
}
