//! `traffic.csv` (one flushed row per step and agent, from the agents' step reports)
//! and `traffic.json` (totals per agent, per peer and per kind, with the coordinator's
//! own counts), rewritten atomically every [`JSON_EVERY`] steps and at the end, so a
//! crash keeps a recent copy.

use crate::csv_file::CsvFile;
use crate::output::write_json_atomically;
use anyhow::Result;
use coverage_link::traffic::{AgentTotals, Count, DropReason, Kind, StepTraffic, TrafficTotals};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// How often `traffic.json` is rewritten during a run.
pub const JSON_EVERY: usize = 100;

/// One row of `traffic.csv`.
#[derive(Debug, Serialize, Deserialize)]
pub struct TrafficCsv {
    pub step: u64,
    pub agent: u32,
    pub incarnation: u32,
    pub sent_messages: u64,
    pub sent_bytes: u64,
    pub received_messages: u64,
    pub received_bytes: u64,
    pub state_sent: u64,
    pub round_sent: u64,
    pub state_received: u64,
    pub round_received: u64,
    pub peers: usize,
    pub dropped: u64,
    /// Of those, dropped because of a network fault the scenario injects.
    #[serde(default)]
    pub injected: u64,
}

/// The columns of `traffic.csv`.
pub const COLUMNS: [&str; 14] = [
    "step",
    "agent",
    "incarnation",
    "sent_messages",
    "sent_bytes",
    "received_messages",
    "received_bytes",
    "state_sent",
    "round_sent",
    "state_received",
    "round_received",
    "peers",
    "dropped",
    "injected",
];

pub struct TrafficLog {
    csv: CsvFile,
    json: PathBuf,
    pub totals: TrafficTotals,
}

impl TrafficLog {
    pub fn create(dir: &Path) -> Result<TrafficLog> {
        let csv = CsvFile::create(dir, "traffic.csv", &COLUMNS)?;
        Ok(TrafficLog {
            csv,
            json: dir.join("traffic.json"),
            totals: TrafficTotals::default(),
        })
    }

    /// The coordinator sent agent `agent` a tick of `bytes`.
    pub fn tick_sent(&mut self, agent: usize, bytes: usize) {
        let c = &mut self.totals.coordinator;
        AgentTotals::count(
            &mut c.sent,
            &mut c.sent_to,
            agent as u32,
            Kind::Tick,
            one(bytes),
        );
    }

    /// The coordinator took agent `agent`'s command of `bytes`.
    pub fn command_received(&mut self, agent: usize, bytes: usize) {
        let c = &mut self.totals.coordinator;
        AgentTotals::count(
            &mut c.received,
            &mut c.received_from,
            agent as u32,
            Kind::Command,
            one(bytes),
        );
    }

    /// A command the coordinator took off the queue and did not use (a finished step,
    /// an old incarnation, a second one).
    pub fn command_dropped(&mut self, agent: usize) {
        let c = &mut self.totals.coordinator;
        *c.dropped.entry(DropReason::Late.name()).or_default() += 1;
        *c.dropped_from.entry(agent as u32) += 1;
    }

    /// One agent's step report: a row, and into the totals.
    pub fn report(&mut self, t: &StepTraffic) -> Result<()> {
        let sent = t.sent_total(None);
        let received = t.received_total(None);
        self.csv.serialize(TrafficCsv {
            step: t.step,
            agent: t.agent,
            incarnation: t.incarnation,
            sent_messages: sent.messages,
            sent_bytes: sent.bytes,
            received_messages: received.messages,
            received_bytes: received.bytes,
            state_sent: t.sent_total(Some(Kind::State)).messages,
            round_sent: t.sent_total(Some(Kind::Round)).messages,
            state_received: t.received_total(Some(Kind::State)).messages,
            round_received: t.received_total(Some(Kind::Round)).messages,
            peers: t.peers_sent(),
            dropped: t.dropped_total(),
            injected: t.dropped_by(DropReason::Injected),
        })?;
        self.totals.add(t);
        Ok(())
    }

    /// Flushes the step's rows; rewrites `traffic.json` every [`JSON_EVERY`] steps.
    pub fn end_step(&mut self, step: usize) -> Result<()> {
        self.csv.flush()?;
        if step % JSON_EVERY == JSON_EVERY - 1 {
            self.write_json()?;
        }
        Ok(())
    }

    pub fn write_json(&self) -> Result<()> {
        write_json_atomically(&self.json, &self.totals)
    }
}

/// One message of `bytes`.
fn one(bytes: usize) -> Count {
    Count {
        messages: 1,
        bytes: bytes as u64,
    }
}
