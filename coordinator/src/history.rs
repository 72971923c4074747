//! A run read back from its folder, for the tools that draw or export it (`view`,
//! `export`, the `arena.svg` every run writes): the scenario (`scenario.toml`), per
//! step the cost, the target and every robot's position (`costs.csv`,
//! `trajectories.csv`), who took part and what it believed (`agents.csv`), and the
//! events (`events.csv`).
//!
//! Contract: it reads only what a run writes as it goes, so it works on a finished
//! run, on one still going, and on one that crashed: up to its last step whose rows
//! are whole in every file (a line being written, or a step whose later files did not
//! get their rows, is not read). Rows naming an agent the run does not have are an
//! error naming the file and row.
//! A robot is live at a step when it reported that step (it has an `agents.csv`
//! row); the final state (after the last step, with no reports) keeps the last
//! step's live robots. Cells are rebuilt with the agents' own code
//! ([`Cell::build_canonical`]) from the live robots each one heard: everyone, or
//! those within the larger of the two logged ranges.
//!
//! Errors name the file and the row.

use anyhow::{Context, Result, bail};
use coverage_core::cell::Cell;
use coverage_core::discovery;
use coverage_core::geom::Vec2;
use coverage_link::proto::Estimate;
use coverage_sim::scenario::Scenario;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// What one live robot's agent said at one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentState {
    pub id: usize,
    /// The range it heard within (`None`: everyone).
    pub range: Option<f64>,
    pub estimate: Option<Estimate>,
}

/// One step of a run.
#[derive(Debug, Clone)]
pub struct StepState {
    pub step: usize,
    pub t: f64,
    /// `None` when no agent was live.
    pub cost: Option<f64>,
    pub target: Vec2,
    /// Every robot, live or not, by id.
    pub positions: Vec<Vec2>,
    /// The live robots' agents, in id order.
    pub live: Vec<AgentState>,
}

/// One row of `events.csv`, as the tools need it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct LoggedEvent {
    pub step: usize,
    pub t: f64,
    pub event: String,
    pub agent: usize,
    pub peer: Option<usize>,
}

/// A run's folder, read.
pub struct RunHistory {
    pub dir: PathBuf,
    pub scenario: Scenario,
    pub controller: String,
    pub steps: Vec<StepState>,
    pub events: Vec<LoggedEvent>,
}

#[derive(Deserialize)]
struct CostRow {
    step: usize,
    t: f64,
    cost: Option<f64>,
    target_x: f64,
    target_y: f64,
}

#[derive(Deserialize)]
struct TrajectoryRow {
    step: usize,
    agent: usize,
    x: f64,
    y: f64,
}

#[derive(Deserialize)]
struct AgentRow {
    step: usize,
    agent: usize,
    range: Option<f64>,
    estimate_x: Option<f64>,
    estimate_y: Option<f64>,
    estimate_cov_xx: Option<f64>,
    estimate_cov_xy: Option<f64>,
    estimate_cov_yy: Option<f64>,
}

impl AgentRow {
    fn state(&self) -> AgentState {
        let estimate = match (
            self.estimate_x,
            self.estimate_y,
            self.estimate_cov_xx,
            self.estimate_cov_xy,
            self.estimate_cov_yy,
        ) {
            (Some(x), Some(y), Some(xx), Some(xy), Some(yy)) => Some(Estimate {
                position: Vec2::new(x, y),
                covariance: [xx, xy, yy],
            }),
            _ => None,
        };
        AgentState {
            id: self.agent,
            range: self.range,
            estimate,
        }
    }
}

#[derive(Deserialize)]
struct SummaryHead {
    controller: String,
}

/// The CSV file at `path` up to its last whole line: a run still going may be
/// appending a step's rows as it is read, and a coordinator killed outright (SIGKILL)
/// in the middle of a write leaves its last line cut where the kernel stopped copying
/// (at a page boundary of the file). Every reader of a run's CSV files reads through
/// this.
pub fn csv_reader(path: &Path) -> Result<csv::Reader<std::io::Cursor<Vec<u8>>>> {
    let mut bytes =
        std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let whole = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |k| k + 1);
    bytes.truncate(whole);
    Ok(csv::Reader::from_reader(std::io::Cursor::new(bytes)))
}

/// An error naming `file` and its row (`k`-th record, after the header) when
/// `agent` is not one of the run's `n`.
fn known_agent(dir: &Path, file: &str, k: usize, agent: usize, n: usize) -> Result<()> {
    if agent >= n {
        bail!(
            "{}: row {}: agent {agent} of a run of {n}",
            dir.join(file).display(),
            k + 2
        );
    }
    Ok(())
}

/// Every row of the CSV file `dir/name`, each deserialised; the error names the file
/// and the line.
fn rows<T: serde::de::DeserializeOwned>(dir: &Path, name: &str) -> Result<Vec<T>> {
    let path = dir.join(name);
    let mut reader = csv_reader(&path)?;
    let mut out = Vec::new();
    for (k, row) in reader.deserialize().enumerate() {
        out.push(row.with_context(|| format!("{}: row {}", path.display(), k + 2))?);
    }
    Ok(out)
}

impl RunHistory {
    /// The folder of recorded run `run`: a folder holding `costs.csv` (a `simulate` or
    /// a `run`), a folder of that name under `runs/`, or a distributed run by its bus
    /// name.
    pub fn resolve(run: &str) -> Result<PathBuf> {
        let direct = Path::new(run);
        if direct.join("costs.csv").exists() {
            return Ok(direct.to_path_buf());
        }
        if direct.is_dir() {
            bail!("{run}: a folder, but not a run (it has no costs.csv)");
        }
        let under = Path::new("runs").join(run);
        if !run.contains('/') && under.join("costs.csv").exists() {
            return Ok(under);
        }
        crate::tools::resolve_run(run)
    }

    /// Reads the run in `dir`.
    pub fn load(dir: &Path) -> Result<RunHistory> {
        let scenario_path = dir.join("scenario.toml");
        if !scenario_path.exists() {
            bail!(
                "{}: no scenario.toml: not a run folder (or one written before runs kept their scenario)",
                dir.display()
            );
        }
        let scenario = Scenario::load(&scenario_path)?;
        Self::load_with(dir, scenario, None)
    }

    /// Reads the run in `dir` of `scenario` (a run finishing has it in memory);
    /// `controller`, when known, else from `summary.json` or the scenario.
    pub fn load_with(
        dir: &Path,
        scenario: Scenario,
        controller: Option<&str>,
    ) -> Result<RunHistory> {
        let controller = match controller {
            Some(c) => c.to_string(),
            None => std::fs::read_to_string(dir.join("summary.json"))
                .ok()
                .and_then(|t| serde_json::from_str::<SummaryHead>(&t).ok())
                .map_or_else(|| scenario.controller.to_string(), |s| s.controller),
        };
        let n = scenario.agents();
        let costs: Vec<CostRow> = rows(dir, "costs.csv")?;
        let mut steps: Vec<StepState> = costs
            .iter()
            .enumerate()
            .map(|(k, c)| {
                if c.step != k {
                    bail!(
                        "{}: row {}: step {} where step {k} was expected",
                        dir.join("costs.csv").display(),
                        k + 2,
                        c.step
                    );
                }
                Ok(StepState {
                    step: c.step,
                    t: c.t,
                    cost: c.cost,
                    target: Vec2::new(c.target_x, c.target_y),
                    positions: vec![Vec2::new(f64::NAN, f64::NAN); n],
                    live: Vec::new(),
                })
            })
            .collect::<Result<_>>()?;
        let trajectories: Vec<TrajectoryRow> = rows(dir, "trajectories.csv")?;
        for (k, r) in trajectories.iter().enumerate() {
            let Some(s) = steps.get_mut(r.step) else {
                // A step whose cost row did not make it (a crash between the files).
                continue;
            };
            known_agent(dir, "trajectories.csv", k, r.agent, n)?;
            s.positions[r.agent] = Vec2::new(r.x, r.y);
        }
        let agents: Vec<AgentRow> = rows(dir, "agents.csv")?;
        for (k, a) in agents.iter().enumerate() {
            known_agent(dir, "agents.csv", k, a.agent, n)?;
            if let Some(s) = steps.get_mut(a.step) {
                s.live.push(a.state());
            }
        }
        for s in &mut steps {
            s.live.sort_by_key(|a| a.id);
        }
        // The files of one step are written one after the other (costs, trajectories,
        // agents): a run that died between them left a step with a cost but without
        // every position, or with a cost but no reports. Such a step, and anything
        // after it, is not read. The final state (step `steps`) has no reports.
        let final_step = scenario.steps;
        let whole = steps
            .iter()
            .position(|s| {
                let placed = s
                    .positions
                    .iter()
                    .all(|p| p.x.is_finite() && p.y.is_finite());
                let reported = !s.live.is_empty() || s.cost.is_none() || s.step == final_step;
                !(placed && reported)
            })
            .unwrap_or(steps.len());
        steps.truncate(whole);
        // The final state's live robots are the last step's.
        if let [.., before, last] = steps.as_mut_slice()
            && last.step == final_step
            && last.live.is_empty()
        {
            last.live = before.live.clone();
        }
        let events: Vec<LoggedEvent> = if dir.join("events.csv").exists() {
            rows(dir, "events.csv")?
        } else {
            Vec::new()
        };
        for (k, e) in events.iter().enumerate() {
            known_agent(dir, "events.csv", k, e.agent, n)?;
        }
        Ok(RunHistory {
            dir: dir.to_path_buf(),
            scenario,
            controller,
            steps,
            events,
        })
    }

    /// The index in `steps` of step `step`, or an error naming the steps there are.
    pub fn index_of(&self, step: usize) -> Result<usize> {
        if step < self.steps.len() {
            Ok(step)
        } else {
            bail!(
                "step {step}: the run in {} holds steps 0 to {}",
                self.dir.display(),
                self.steps.len().saturating_sub(1)
            )
        }
    }

    /// The live robots' cells at `steps[k]`, rebuilt from the logged positions as the
    /// agents build them; a robot whose cell cannot be built is left out.
    pub fn cells_at(&self, k: usize) -> Vec<Cell> {
        let s = &self.steps[k];
        let arena = &self.scenario.arena;
        let live: Vec<(usize, Vec2, Option<f64>)> = s
            .live
            .iter()
            .map(|a| (a.id, s.positions[a.id], a.range))
            .collect();
        live.iter()
            .filter_map(|&(i, site, range)| {
                let known: Vec<(usize, Vec2)> = live
                    .iter()
                    .filter(|&&(j, p, range_j)| {
                        j != i && discovery::linked(site, range, p, range_j)
                    })
                    .map(|&(j, p, _)| (j, p))
                    .collect();
                Cell::build_canonical(i, site, &known, arena).ok()
            })
            .collect()
    }

    /// The mean of the live agents' estimates at `steps[k]` and the mean of their
    /// covariances, if they estimate.
    pub fn mean_estimate(&self, k: usize) -> Option<Estimate> {
        let est: Vec<Estimate> = self.steps[k]
            .live
            .iter()
            .filter_map(|a| a.estimate)
            .collect();
        if est.is_empty() {
            return None;
        }
        let m = est.len() as f64;
        let position = est.iter().map(|e| e.position).sum::<Vec2>() / m;
        let mut covariance = [0.0; 3];
        for e in &est {
            for (c, v) in covariance.iter_mut().zip(e.covariance) {
                *c += v / m;
            }
        }
        Some(Estimate {
            position,
            covariance,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_being_written_is_not_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("costs.csv");
        std::fs::write(&path, "step,t\n0,0.0\n1,0.03\n2,0.0").unwrap();
        let rows: Vec<(usize, f64)> = csv_reader(&path)
            .unwrap()
            .deserialize()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(rows, vec![(0, 0.0), (1, 0.03)]);
    }

    #[test]
    fn a_folder_without_a_scenario_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let err = RunHistory::load(dir.path()).err().unwrap().to_string();
        assert!(err.contains("no scenario.toml"), "{err}");
    }
}
