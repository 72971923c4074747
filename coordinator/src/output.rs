//! A run's files, written as the run goes: `costs.csv`, `trajectories.csv` and
//! `agents.csv` get one flushed batch of rows per step, so a crash keeps every step
//! completed before it; `summary.json` and the plot are written at the end, the
//! summary through a temporary file and a rename so it is never half-written.

use crate::csv_file::CsvFile;
use anyhow::{Context, Result};
use coverage_core::geom::Vec2;
use coverage_link::proto::{BarrierOutcome, StepReport};
use coverage_sim::engine::RunTotals;
use serde::Serialize;
use std::path::Path;

/// One row of `agents.csv`, in column order.
#[derive(Serialize)]
struct AgentCsv {
    step: usize,
    agent: usize,
    mass: f64,
    centroid_x: f64,
    centroid_y: f64,
    cost: f64,
    mass_dot: f64,
    centroid_dot_x: f64,
    centroid_dot_y: f64,
    u_x: f64,
    u_y: f64,
    command_x: f64,
    command_y: f64,
    neighbours: usize,
    heard: usize,
    cell_certain: bool,
    range: Option<f64>,
    next_range: Option<f64>,
    quadrature_error: f64,
    barrier_filtered: bool,
    barrier_fallback: bool,
    estimate_error: Option<f64>,
    estimate_x: Option<f64>,
    estimate_y: Option<f64>,
    estimate_cov_xx: Option<f64>,
    estimate_cov_xy: Option<f64>,
    estimate_cov_yy: Option<f64>,
    state_age_max: u32,
    state_age_mean: f64,
    paused: bool,
}

/// The streaming CSV writers of one run.
pub struct RunWriter {
    costs: CsvFile,
    trajectories: CsvFile,
    agents: CsvFile,
    /// `estimation.csv`, opened at the first step that has estimates.
    estimation: Option<CsvFile>,
    dir: std::path::PathBuf,
    /// Sums of squared errors for the summary's RMSEs: (agents, central, count).
    squared_errors: (f64, f64, usize),
    /// The smallest distance between two robots over every step written.
    pub min_separation: f64,
    /// Rows whose command the barrier certificates changed.
    pub barrier_interventions: usize,
    /// Rows whose robot the barrier certificates stopped.
    pub barrier_fallbacks: usize,
    /// `(t, H)` kept for the plot.
    pub series: Vec<(f64, f64)>,
    /// `(t, mean agent error)` kept for the estimation plot.
    pub estimate_errors: Vec<(f64, f64)>,
    /// `(t, centralised filter error)` kept for the estimation plot.
    pub central_errors: Vec<(f64, f64)>,
}

fn writer(dir: &Path, name: &str, header: &[&str]) -> Result<CsvFile> {
    CsvFile::create(dir, name, header)
}

impl RunWriter {
    /// Creates `dir` if needed and opens the per-step files.
    pub fn create(dir: &Path) -> Result<RunWriter> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create output folder {}", dir.display()))?;
        Ok(RunWriter {
            costs: writer(
                dir,
                "costs.csv",
                &[
                    "step",
                    "t",
                    "cost",
                    "target_x",
                    "target_y",
                    "min_separation",
                ],
            )?,
            trajectories: writer(dir, "trajectories.csv", &["step", "agent", "x", "y"])?,
            agents: writer(
                dir,
                "agents.csv",
                &[
                    "step",
                    "agent",
                    "mass",
                    "centroid_x",
                    "centroid_y",
                    "cost",
                    "mass_dot",
                    "centroid_dot_x",
                    "centroid_dot_y",
                    "u_x",
                    "u_y",
                    "command_x",
                    "command_y",
                    "neighbours",
                    "heard",
                    "cell_certain",
                    "range",
                    "next_range",
                    "quadrature_error",
                    "barrier_filtered",
                    "barrier_fallback",
                    "estimate_error",
                    "estimate_x",
                    "estimate_y",
                    "estimate_cov_xx",
                    "estimate_cov_xy",
                    "estimate_cov_yy",
                    "state_age_max",
                    "state_age_mean",
                    "paused",
                ],
            )?,
            series: Vec::new(),
            estimate_errors: Vec::new(),
            central_errors: Vec::new(),
            estimation: None,
            dir: dir.to_path_buf(),
            squared_errors: (0.0, 0.0, 0),
            min_separation: f64::INFINITY,
            barrier_interventions: 0,
            barrier_fallbacks: 0,
        })
    }

    /// One step's estimation row: mean and largest agent error, disagreement, the
    /// centralised filter's error.
    pub fn write_estimation(
        &mut self,
        step: usize,
        t: f64,
        e: &coverage_sim::engine::EstimationRecord,
    ) -> Result<()> {
        if self.estimation.is_none() {
            self.estimation = Some(writer(
                &self.dir,
                "estimation.csv",
                &[
                    "step",
                    "t",
                    "mean_error",
                    "max_error",
                    "disagreement",
                    "central_error",
                ],
            )?);
        }
        let w = self.estimation.as_mut().expect("opened above");
        let max = e.errors.iter().copied().fold(0.0, f64::max);
        w.serialize((
            step,
            t,
            e.mean_error(),
            max,
            e.disagreement,
            e.central_error,
        ))?;
        w.flush()?;
        self.estimate_errors.push((t, e.mean_error()));
        self.central_errors.push((t, e.central_error));
        let (a, c, n) = &mut self.squared_errors;
        *a += e.errors.iter().map(|x| x * x).sum::<f64>();
        *n += e.errors.len();
        *c += e.central_error * e.central_error * e.errors.len() as f64;
        Ok(())
    }

    /// `(estimate_rmse, central_rmse)` over every agent and step so far.
    pub fn rmse(&self) -> Option<(f64, f64)> {
        let (a, c, n) = self.squared_errors;
        (n > 0).then(|| ((a / n as f64).sqrt(), (c / n as f64).sqrt()))
    }

    /// One step's rows: the cost, the positions and (when given) what each agent
    /// reported; `target` is the true target position (for the estimate's error).
    pub fn write_step(
        &mut self,
        step: usize,
        t: f64,
        cost: f64,
        target: Vec2,
        positions: &[(usize, Vec2)],
        rows: &[(usize, StepReport)],
    ) -> Result<()> {
        let points: Vec<Vec2> = positions.iter().map(|&(_, p)| p).collect();
        let closest = coverage_sim::physics::min_separation(&points);
        self.min_separation = self.min_separation.min(closest);
        self.costs.serialize((
            step,
            t,
            // Undefined (no live agent): empty, never 0.
            cost.is_finite().then_some(cost),
            target.x,
            target.y,
            closest.is_finite().then_some(closest),
        ))?;
        for &(id, p) in positions {
            self.trajectories.serialize((step, id, p.x, p.y))?;
        }
        for (id, r) in rows {
            let filtered = r.barrier == BarrierOutcome::Filtered;
            let fallback = r.barrier == BarrierOutcome::Fallback;
            self.barrier_interventions += usize::from(filtered);
            self.barrier_fallbacks += usize::from(fallback);
            self.agents.serialize(AgentCsv {
                step,
                agent: *id,
                mass: r.mass,
                centroid_x: r.centroid.x,
                centroid_y: r.centroid.y,
                cost: r.cost,
                mass_dot: r.mass_rate,
                centroid_dot_x: r.centroid_rate.x,
                centroid_dot_y: r.centroid_rate.y,
                u_x: r.u.x,
                u_y: r.u.y,
                command_x: r.command.x,
                command_y: r.command.y,
                neighbours: r.neighbours,
                heard: r.heard,
                cell_certain: r.cell_certain,
                range: r.range,
                next_range: r.next_range,
                quadrature_error: r.quadrature_error,
                barrier_filtered: filtered,
                barrier_fallback: fallback,
                estimate_error: r.estimate.map(|e| (e.position - target).norm()),
                estimate_x: r.estimate.map(|e| e.position.x),
                estimate_y: r.estimate.map(|e| e.position.y),
                estimate_cov_xx: r.estimate.map(|e| e.covariance[0]),
                estimate_cov_xy: r.estimate.map(|e| e.covariance[1]),
                estimate_cov_yy: r.estimate.map(|e| e.covariance[2]),
                state_age_max: r.state_age_max,
                state_age_mean: r.state_age_mean,
                paused: r.paused,
            })?;
        }
        if cost.is_finite() {
            self.series.push((t, cost));
        }
        self.flush()
    }

    /// The final state's rows (costs and trajectories only: no control was computed).
    pub fn write_final(
        &mut self,
        step: usize,
        t: f64,
        cost: f64,
        target: Vec2,
        positions: &[(usize, Vec2)],
    ) -> Result<()> {
        self.write_step(step, t, cost, target, positions, &[])
    }

    /// One step's batch into every file, or into none: when one file cannot take it,
    /// those that already did are cut back, so the files always end on the same step.
    fn flush(&mut self) -> Result<()> {
        self.costs.flush()?;
        if let Err(e) = self.trajectories.flush() {
            self.costs.undo_last();
            return Err(e);
        }
        if let Err(e) = self.agents.flush() {
            self.costs.undo_last();
            self.trajectories.undo_last();
            return Err(e);
        }
        Ok(())
    }
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub scenario: String,
    pub controller: String,
    pub agents: usize,
    pub steps: usize,
    pub dt: f64,
    #[serde(rename = "H_tot")]
    pub h_tot: f64,
    #[serde(rename = "H_final")]
    pub h_final: f64,
    #[serde(rename = "H_min")]
    pub h_min: f64,
    /// Step at which the run stopped (== steps when complete).
    pub completed_steps: usize,
    /// Steps with no live agent: their cost is undefined (empty in costs.csv) and not
    /// in `H_tot`.
    pub steps_without_agents: usize,
    pub wall_seconds: f64,
    /// Time spent stepping (the step loop only: no start-up, no final plot).
    pub step_seconds: f64,
    /// The first step's part of `step_seconds`. A distributed run opens most of its
    /// links there (a publisher per pair of linked agents, about half a millisecond
    /// each), so the steps after it show what a step costs once running.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_step_seconds: Option<f64>,
    /// A distributed run: from its start to the first step (services created, every
    /// agent process started and announced).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub startup_seconds: Option<f64>,
    /// A distributed run: from the last step to every agent process gone and nothing
    /// of the run left in shared memory.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shutdown_seconds: Option<f64>,
    /// The step loop's processor time: CPU per agent-step, how often agents slept, how
    /// many cores were busy (see [`crate::cpu`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu: Option<crate::cpu::CpuSummary>,
    /// The smallest distance between two robots over the run (m).
    pub min_separation: f64,
    /// Commands the barrier certificates changed, over all agents and steps.
    pub barrier_interventions: usize,
    /// Commands replaced by a stop because the barrier constraints conflicted.
    pub barrier_fallbacks: usize,
    /// RMS of every agent's position-estimate error (consensus estimation only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub estimate_rmse: Option<f64>,
    /// RMS of the centralised Kalman filter's error, for comparison.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub central_rmse: Option<f64>,
    /// Per kill or death: detection and settling (see `events.csv`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<crate::events::FaultSummary>,
    /// Rows of `events.csv`.
    pub events: usize,
    /// Message totals of a distributed run (`traffic.json` has the detail).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub traffic: Option<TrafficSummary>,
    /// Command messages dropped by the coordinator: another run, a finished step, an
    /// old incarnation, not finite.
    pub stale_commands: usize,
    /// Step traffic reports that could not be decoded.
    pub malformed_reports: usize,
    /// Step traffic reports refused (dead agent, old incarnation, other step, repeat).
    pub stale_reports: usize,
    /// Whether the run is what it claims: every message the protocol and the
    /// scenario's own faults say should reach a controller did, and nothing else did
    /// (rejected input is counted apart, in `rejected_messages`). `null` on the wall
    /// clock, which promises no replay to be exact against.
    pub exact: Option<bool>,
    /// "lockstep", or "wall" (`coordinator run --clock wall`).
    pub clock: String,
    /// How the agents handed each other their peer messages: "queues" or "board"
    /// (`coordinator run --peers`); absent for `simulate`, whose agents share memory.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peers: Option<String>,
    /// The wall clock: the physics rate achieved, loop periods, message and command
    /// ages.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wall: Option<coverage_sim::wall_stats::WallReport>,
    /// What broke exactness (all zero when `exact`).
    pub degraded: Degraded,
    /// Messages refused as not of the protocol (not sealed under the run's key,
    /// another run, unknown sender, malformed, not finite, outside the arena, duplicate,
    /// unlinked): counted, never used.
    pub rejected_messages: u64,
    /// `rejected_messages` by reason.
    pub rejected_by_reason: std::collections::BTreeMap<String, u64>,
    /// The scenario's `[[faults.network]]` windows (their effects are the scenario's,
    /// not a degradation).
    pub network_faults: usize,
    /// Peer messages the agents dropped because of those faults (lost, a fault's copy,
    /// or held and overtaken); counted in a distributed run only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub injected_messages: Option<u64>,
    /// A run that spans machines: its hosts, what crossed between them, and who was
    /// refused at the door.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hosts: Option<HostsSummary>,
}

/// The hosts of a run that spans machines.
#[derive(Debug, Clone, Serialize)]
pub struct HostsSummary {
    pub hosts: Vec<HostSummary>,
    /// What the coordinator's own relay carried (every tick out, every command and
    /// report in).
    pub coordinator_relay: coverage_hosts::wire::RelayStats,
    /// Hosts refused at the door, and why.
    pub refused: Vec<RefusedHost>,
}

#[derive(Debug, Clone, Serialize)]
pub struct HostSummary {
    pub name: String,
    pub agents: Vec<usize>,
    /// Lost mid-run (its daemon died, or its network was cut for a lease).
    pub lost: bool,
    /// What its relay carried, as it said on leaving (absent when lost).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relay: Option<coverage_hosts::wire::RelayStats>,
    /// Shared-memory objects of the run it removed at the end, and still there after.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub removed_objects: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub left_objects: Option<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RefusedHost {
    pub name: String,
    pub why: String,
}

impl HostsSummary {
    pub fn of(hosts: &coverage_hosts::world::Hosts) -> Option<HostsSummary> {
        let (byes, lost) = hosts.report()?;
        let placement = hosts.placement()?;
        let mut names: Vec<&String> = placement.iter().collect();
        names.sort_unstable();
        names.dedup();
        Some(HostsSummary {
            hosts: names
                .into_iter()
                .map(|name| {
                    let bye = byes.get(name);
                    HostSummary {
                        name: name.clone(),
                        agents: (0..placement.len())
                            .filter(|&i| &placement[i] == name)
                            .collect(),
                        lost: lost.contains(name),
                        relay: bye.map(|b| b.relay),
                        removed_objects: bye.map(|b| b.removed),
                        left_objects: bye.map(|b| b.left),
                    }
                })
                .collect(),
            coordinator_relay: hosts.relay_stats().unwrap_or_default(),
            refused: hosts
                .refused()
                .iter()
                .map(|r| RefusedHost {
                    name: r.name.clone(),
                    why: r.why.clone(),
                })
                .collect(),
        })
    }
}

/// What made a run differ from the protocol's promise.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Degraded {
    /// Peer messages that arrived after their phase had closed without them.
    pub late_messages: u64,
    /// Commands that arrived after their step, or from an incarnation already out.
    pub late_commands: u64,
    /// Agents whose process died by no fault of the scenario (`dead` events).
    pub unplanned_deaths: u64,
    /// Agents killed for making no progress (`hung` events).
    pub hung_agents: u64,
    /// Times an agent presumed a peer dead that was alive and taking part.
    pub false_presumptions: u64,
    /// Waits broken because a message never came (`stalled` events).
    pub stalled_waits: u64,
    /// Commands bounded to what the robot can do (`clamped` events).
    pub clamped_commands: u64,
    /// Pages of the coordinator's shared memory found damaged (their file truncated)
    /// and read as zeros from then on.
    pub damaged_memory_pages: u64,
    /// Agent-steps whose cell was not certain under adaptive discovery (a neighbour
    /// was not heard: the range asked for fell short).
    pub uncertain_cells: u64,
}

impl Degraded {
    pub fn is_exact(&self) -> bool {
        *self == Degraded::default()
    }

    /// The degradation in words, e.g. "1 hung agent, 5 late messages".
    pub fn describe(&self) -> String {
        let parts = [
            (self.hung_agents, "hung agent"),
            (self.unplanned_deaths, "unplanned death"),
            (self.false_presumptions, "false presumption of death"),
            (self.stalled_waits, "stalled wait"),
            (self.clamped_commands, "clamped command"),
            (self.damaged_memory_pages, "page of damaged shared memory"),
            (self.uncertain_cells, "uncertain cell"),
            (self.late_messages, "late message"),
            (self.late_commands, "late command"),
        ];
        parts
            .iter()
            .filter(|(n, _)| *n > 0)
            .map(|(n, what)| format!("{n} {what}{}", if *n == 1 { "" } else { "s" }))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// Totals over every agent of a distributed run.
#[derive(Debug, Clone, Serialize)]
pub struct TrafficSummary {
    /// Peer messages (state and round) sent, and received.
    pub peer_messages_sent: u64,
    pub peer_messages_received: u64,
    pub peer_bytes_sent: u64,
    /// Received messages that were dropped (malformed, stale, unlinked, ...).
    pub dropped: u64,
    /// Sent but never taken off the recipient's inbox (it died before reading them):
    /// over every ordered pair of agents and kind, what `i` sent `j` beyond what `j`
    /// received from `i`. Never negative.
    pub undelivered: u64,
    /// Received but never reported sent: the sender died before its step report went
    /// out (what `j` received from `i` beyond what `i` reported sending `j`).
    pub unreported: u64,
}

impl TrafficSummary {
    pub fn of(t: &coverage_link::traffic::TrafficTotals) -> Self {
        use coverage_link::traffic::Kind;
        let peer = |m: &coverage_link::traffic::ByKind| {
            [Kind::State, Kind::Round]
                .iter()
                .map(|k| m.get(*k))
                .fold((0, 0), |(a, b), c| (a + c.messages, b + c.bytes))
        };
        let (sent, sent_bytes) = t
            .agents
            .values()
            .map(|a| peer(&a.sent))
            .fold((0, 0), |x, y| (x.0 + y.0, x.1 + y.1));
        let received: u64 = t.agents.values().map(|a| peer(&a.received).0).sum();
        let pairs = Self::pairs(t);
        TrafficSummary {
            peer_messages_sent: sent,
            peer_messages_received: received,
            peer_bytes_sent: sent_bytes,
            dropped: t
                .agents
                .values()
                .map(|a| a.dropped.values().sum::<u64>())
                .sum(),
            undelivered: pairs.0,
            unreported: pairs.1,
        }
    }

    /// `(undelivered, unreported)` over every ordered pair of agents and peer kind.
    fn pairs(t: &coverage_link::traffic::TrafficTotals) -> (u64, u64) {
        use coverage_link::traffic::Kind;
        let (mut undelivered, mut unreported) = (0, 0);
        for (&i, a) in &t.agents {
            for (&j, b) in &t.agents {
                for kind in [Kind::State, Kind::Round] {
                    let sent = a.sent_to(j, Some(kind));
                    let received = b.received_from(i, Some(kind));
                    undelivered += sent.saturating_sub(received);
                    unreported += received.saturating_sub(sent);
                }
            }
        }
        (undelivered, unreported)
    }
}

impl Summary {
    pub fn new(
        scenario: &str,
        controller: &str,
        agents: usize,
        dt: f64,
        totals: &RunTotals,
        wall: f64,
    ) -> Self {
        Summary {
            scenario: scenario.to_string(),
            controller: controller.to_string(),
            agents,
            steps: totals.steps,
            dt,
            h_tot: totals.h_tot,
            h_final: totals.h_final,
            h_min: totals.h_min,
            completed_steps: totals.steps,
            steps_without_agents: totals.steps_without_agents,
            wall_seconds: wall,
            step_seconds: wall,
            first_step_seconds: None,
            startup_seconds: None,
            shutdown_seconds: None,
            cpu: None,
            min_separation: f64::INFINITY,
            barrier_interventions: 0,
            barrier_fallbacks: 0,
            estimate_rmse: None,
            central_rmse: None,
            faults: Vec::new(),
            events: 0,
            traffic: None,
            stale_commands: 0,
            malformed_reports: 0,
            stale_reports: 0,
            exact: Some(true),
            clock: "lockstep".into(),
            peers: None,
            wall: None,
            degraded: Degraded::default(),
            rejected_messages: 0,
            rejected_by_reason: Default::default(),
            network_faults: 0,
            injected_messages: None,
            hosts: None,
        }
    }
}

/// Writes `value` as pretty JSON to `path` through a temporary file and a rename.
pub fn write_json_atomically<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).context("cannot encode JSON")?;
    write_atomically(path, (text + "\n").as_bytes())
}

/// Writes `bytes` to `path` through a temporary file and a rename, so the file is
/// never half-written. On failure (a full disk) the half-written temporary goes, and
/// the error names the file meant, not the temporary.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let written = std::fs::write(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path));
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("cannot write {}", path.display()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use coverage_link::traffic::{Kind, TrafficCounter, TrafficTotals};

    #[test]
    fn traffic_balances_per_pair_and_never_goes_negative() {
        let mut totals = TrafficTotals::default();
        // Agent 1 sends 3 states to 2, and agent 2 took 5 from it: 2 were sent by an
        // incarnation of 1 whose report never came. Agent 2 sends 4 to 1, who took 1.
        let mut one = TrafficCounter::default();
        for _ in 0..3 {
            one.sent(2, Kind::State, 10);
        }
        one.received(2, Kind::State, 10);
        let mut two = TrafficCounter::default();
        for _ in 0..5 {
            two.received(1, Kind::State, 10);
        }
        for _ in 0..4 {
            two.sent(1, Kind::State, 10);
        }
        totals.add(&one.take(0, 1, 0));
        totals.add(&two.take(0, 2, 0));
        let t = TrafficSummary::of(&totals);
        assert_eq!((t.peer_messages_sent, t.peer_messages_received), (7, 6));
        assert_eq!(t.undelivered, 3, "2 sent 4 to 1, who took 1");
        assert_eq!(t.unreported, 2, "2 took 5 from 1, who reported 3");
    }
}
