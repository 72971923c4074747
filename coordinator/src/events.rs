//! `events.csv`: kills, deaths, restarts, joins, and what the survivors noticed, one
//! flushed row each as it happens; and, at the end of a run, per kill, how many steps
//! the cost took to settle within 5% of its new level (`summary.json`'s `faults`).
//!
//! Events:
//! - `kill`: the coordinator killed the agent's process (cause: schedule, chaos,
//!   command);
//! - `dead`: the agent's process exited on its own or was killed from outside (for
//!   example `kill -9`), or it missed its command deadline and was killed (cause
//!   external);
//! - `restart`: the coordinator started the agent again, with a new incarnation;
//! - `join`: an agent started by hand joined the run; `refused`: one that could not;
//! - `lost`: agent `agent` presumed `peer` dead (heard last step, silent now);
//! - `rejoined`: agent `agent` heard the presumed-dead `peer` again.

use crate::csv_file::CsvFile;
use anyhow::Result;
use coverage_sim::faults::{Cause, SettleTime, settle_steps};
use coverage_sim::membership::{Event, EventKind};
use serde::Serialize;
use std::path::Path;

/// One row of `events.csv`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EventRow {
    pub step: usize,
    pub t: f64,
    pub event: EventKind,
    pub agent: usize,
    pub peer: Option<usize>,
    pub incarnation: Option<u32>,
    pub cause: Option<Cause>,
    pub detail: String,
}

impl EventRow {
    /// The row of `e`, in a run of step length `dt`.
    pub fn of(e: &Event, dt: f64) -> EventRow {
        EventRow {
            step: e.step,
            t: e.step as f64 * dt,
            event: e.kind,
            agent: e.agent,
            peer: e.peer,
            incarnation: e.incarnation,
            cause: e.cause,
            detail: e.detail.clone(),
        }
    }
}

/// The relative band of "settled".
pub const SETTLE_TOLERANCE: f64 = 0.05;

/// One kill or death, as the summary reports it.
#[derive(Debug, Clone, Serialize)]
pub struct FaultSummary {
    pub step: usize,
    pub agent: usize,
    pub event: EventKind,
    pub cause: Option<Cause>,
    /// Survivors that reported the agent lost, and the first step one did.
    pub detected_by: usize,
    pub first_detection: Option<usize>,
    /// The cost just before the kill.
    pub cost_before: Option<f64>,
    /// Steps until the cost stayed within 5% of its new level (before the next fault
    /// or the end of the run).
    pub settle: Option<SettleTime>,
}

/// The streaming writer, with every row kept for the summary.
pub struct EventLog {
    writer: CsvFile,
    pub rows: Vec<EventRow>,
}

impl EventLog {
    pub fn create(dir: &Path) -> Result<EventLog> {
        let writer = CsvFile::create(
            dir,
            "events.csv",
            &[
                "step",
                "t",
                "event",
                "agent",
                "peer",
                "incarnation",
                "cause",
                "detail",
            ],
        )?;
        Ok(EventLog {
            writer,
            rows: Vec::new(),
        })
    }

    /// Writes and flushes one row.
    pub fn record(&mut self, row: EventRow) -> Result<()> {
        self.writer.serialize(&row)?;
        self.writer.flush()?;
        self.rows.push(row);
        Ok(())
    }

    /// Per kill or death: who noticed, and how the cost settled within at most
    /// `window` steps. `costs[n]` is the cost of step `n`.
    pub fn fault_summary(&self, costs: &[f64], window: usize) -> Vec<FaultSummary> {
        let changes: Vec<usize> = self
            .rows
            .iter()
            .filter(|r| r.event.is_membership())
            .map(|r| r.step)
            .collect();
        self.rows
            .iter()
            .filter(|r| matches!(r.event, EventKind::Kill | EventKind::Dead))
            .map(|k| {
                let end = changes
                    .iter()
                    .copied()
                    .filter(|&s| s > k.step)
                    .min()
                    .unwrap_or(costs.len())
                    .min(k.step + window);
                let detections: Vec<&EventRow> = self
                    .rows
                    .iter()
                    .filter(|r| {
                        r.event == EventKind::Lost && r.peer == Some(k.agent) && r.step >= k.step
                    })
                    .filter(|r| r.step < end.max(k.step + 1))
                    .collect();
                let mut by: Vec<usize> = detections.iter().map(|r| r.agent).collect();
                by.sort_unstable();
                by.dedup();
                FaultSummary {
                    step: k.step,
                    agent: k.agent,
                    event: k.event,
                    cause: k.cause,
                    detected_by: by.len(),
                    first_detection: detections.iter().map(|r| r.step).min(),
                    cost_before: k.step.checked_sub(1).and_then(|s| costs.get(s)).copied(),
                    settle: settle_steps(costs, k.step, end, SETTLE_TOLERANCE),
                }
            })
            .collect()
    }
}
