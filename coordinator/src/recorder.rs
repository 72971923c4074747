//! A run's files from its step records, the same for `simulate` and `run`: the
//! per-step CSVs, the events, the traffic (for a run over a transport), the running
//! totals. Written as the run goes, so a crash keeps every completed step (`run` writes
//! on a thread of its own, [`Behind`]: a coordinator killed outright loses the few
//! records still queued for it).

use crate::events::{EventLog, EventRow};
use crate::output::RunWriter;
use crate::traffic_log::TrafficLog;
use anyhow::{Context, Result};
use coverage_link::link::LinkStats;
use coverage_link::traffic::{DropReason, TrafficTotals};
use coverage_sim::engine::RunTotals;
use coverage_sim::membership::{Event, EventKind};
use coverage_sim::scenario::Scenario;
use coverage_sim::stepper::{FinalState, StepRecord};
use std::path::Path;
use std::sync::mpsc::TryRecvError;

pub struct Recorder {
    pub writer: RunWriter,
    pub events: EventLog,
    pub traffic: Option<TrafficLog>,
    pub totals: RunTotals,
    /// Steps of live agents, summed over the steps recorded.
    pub agent_steps: usize,
    /// What broke exactness so far (late messages are added from the traffic at the
    /// end).
    pub degraded: crate::output::Degraded,
    dt: f64,
    /// Whether the scenario promises certain cells (adaptive discovery): an uncertain
    /// one then breaks exactness.
    promises_certain_cells: bool,
    /// Messages the world's end refused as not sealed under the run's key, and as
    /// replayed.
    unauthenticated: u64,
    replayed: u64,
    /// Print membership changes on stderr as they happen.
    announce: bool,
    /// For the true costs the stepper left to the recorder.
    scenario: Scenario,
}

impl Recorder {
    /// Opens the run's files of `scenario` in `out`; `traffic.csv` only `with_traffic`.
    pub fn create(
        out: &Path,
        scenario: &Scenario,
        with_traffic: bool,
        announce: bool,
    ) -> Result<Recorder> {
        Ok(Recorder {
            writer: RunWriter::create(out)?,
            events: EventLog::create(out)?,
            traffic: with_traffic.then(|| TrafficLog::create(out)).transpose()?,
            totals: RunTotals::default(),
            agent_steps: 0,
            degraded: Default::default(),
            unauthenticated: 0,
            replayed: 0,
            dt: scenario.dt,
            // Network faults make cells stale by design (reported per agent-step).
            promises_certain_cells: scenario.discovery.is_adaptive()
                && scenario.faults.network.is_empty(),
            announce,
            scenario: scenario.clone(),
        })
    }

    /// One step: its events, its traffic, its rows.
    pub fn record(&mut self, r: &StepRecord) -> Result<()> {
        self.record_events(&r.events, Some(&r.alive))?;
        self.agent_steps += r.alive.iter().filter(|&&a| a).count();
        if let Some(t) = &mut self.traffic {
            for &(i, bytes) in &r.world_traffic.ticks {
                t.tick_sent(i, bytes);
            }
            for &(j, bytes) in &r.world_traffic.commands {
                t.command_received(j, bytes);
            }
            for &j in &r.world_traffic.dropped {
                t.command_dropped(j);
            }
            for st in &r.traffic {
                t.report(st)?;
            }
            t.end_step(r.step)?;
        }
        if self.promises_certain_cells {
            let uncertain = r
                .reports
                .iter()
                .filter(|(_, rep)| !rep.cell_certain)
                .count();
            self.degraded.uncertain_cells += uncertain as u64;
        }
        let cost = r.cost.resolve(&self.scenario, r.step)?;
        let positions: Vec<_> = r.positions.iter().copied().enumerate().collect();
        self.writer
            .write_step(r.step, r.t, cost, r.target, &positions, &r.reports)?;
        if let Some(e) = &r.estimation {
            self.writer.write_estimation(r.step, r.t, e)?;
        }
        self.totals.add_step(cost, self.dt);
        Ok(())
    }

    /// Events, as they happened; `alive`: who took part in their step, when it was
    /// completed (to tell a false presumption of death).
    pub fn record_events(&mut self, events: &[Event], alive: Option<&[bool]>) -> Result<()> {
        if events.iter().any(|e| e.kind == EventKind::NetworkFault) {
            // A fault added live: its stale cells are the fault's, as for the
            // scenario's own (see `create`).
            self.promises_certain_cells = false;
        }
        for e in events {
            if self.announce && (e.kind.is_membership() || e.kind == EventKind::Refused) {
                let detail = if e.detail.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", e.detail)
                };
                eprintln!(
                    "step {}: agent {} {}{detail}",
                    e.step,
                    e.agent,
                    e.kind.name()
                );
            }
            let took_part = |p: usize| alive.is_some_and(|a| a.get(p) == Some(&true));
            match e.kind {
                EventKind::Hung => self.degraded.hung_agents += 1,
                EventKind::Dead => self.degraded.unplanned_deaths += 1,
                EventKind::Stalled => self.degraded.stalled_waits += 1,
                EventKind::Clamped => self.degraded.clamped_commands += 1,
                // A peer presumed dead that took part in this very step.
                EventKind::Lost if e.peer.is_some_and(took_part) => {
                    self.degraded.false_presumptions += 1
                }
                _ => {}
            }
            self.events.record(EventRow::of(e, self.dt))?;
        }
        Ok(())
    }

    /// The final state's rows (no control was computed there).
    pub fn write_final(&mut self, f: &FinalState) -> Result<()> {
        let positions: Vec<_> = f.positions.iter().copied().enumerate().collect();
        self.writer
            .write_final(f.step, f.t, f.cost, f.target, &positions)
    }

    /// `traffic.json` with the link's drop counts, when the run counts traffic; the
    /// late messages and commands into the degradation.
    pub fn finish_traffic(&mut self, stats: LinkStats) -> Result<()> {
        self.unauthenticated = stats.unauthenticated as u64;
        self.replayed = stats.replayed as u64;
        if let Some(t) = &mut self.traffic {
            t.totals.malformed_reports = stats.malformed_reports as u64;
            t.totals.stale_reports = stats.stale_reports as u64;
            t.write_json()?;
            self.degraded.late_messages = count_dropped(&t.totals, DropReason::Late);
            self.degraded.late_commands = t
                .totals
                .coordinator
                .dropped
                .get(DropReason::Late.name())
                .copied()
                .unwrap_or(0);
        }
        Ok(())
    }

    /// Messages refused as not of the protocol, by reason: what the agents dropped
    /// (every drop but a late or an injected one) and what the world's end refused as
    /// unauthenticated.
    pub fn rejected_by_reason(&self) -> std::collections::BTreeMap<String, u64> {
        let mut by = std::collections::BTreeMap::new();
        if let Some(t) = &self.traffic {
            let drops = t.totals.agents.values().flat_map(|a| a.dropped.iter());
            for (reason, n) in drops {
                if *reason != DropReason::Late.name() && *reason != DropReason::Injected.name() {
                    *by.entry(reason.to_string()).or_default() += n;
                }
            }
        }
        for (reason, n) in [
            (DropReason::Unauthenticated, self.unauthenticated),
            (DropReason::Replayed, self.replayed),
        ] {
            if n > 0 {
                *by.entry(reason.name().to_string()).or_default() += n;
            }
        }
        by
    }

    /// Fills the summary's exactness from what was recorded.
    pub fn judge(&self, summary: &mut crate::output::Summary) {
        summary.degraded = self.degraded;
        summary.exact = Some(self.degraded.is_exact());
        summary.rejected_by_reason = self.rejected_by_reason();
        summary.rejected_messages = summary.rejected_by_reason.values().sum();
        summary.injected_messages = self
            .traffic
            .as_ref()
            .map(|t| count_dropped(&t.totals, DropReason::Injected));
    }
}

/// Messages the agents dropped for `reason`.
fn count_dropped(t: &TrafficTotals, reason: DropReason) -> u64 {
    t.agents
        .values()
        .filter_map(|a| a.dropped.get(reason.name()))
        .sum()
}

/// A [`Recorder`] on a thread of its own: the step loop hands it each step's record and
/// goes on to the next step's ticks, so writing the files overlaps the agents' work
/// instead of lying between one step's commands and the next step's ticks.
///
/// Contract: records are written in the order handed over, each as soon as the writer
/// gets a core after its hand-over (a crash of the coordinator loses at most the records
/// in flight, never what was written): [`Behind::record`] wakes the writer, which sleeps
/// whenever it has written everything handed over (an unpark makes a system call only
/// when it sleeps); the first failure ends the writer's thread, so the next
/// [`Behind::record`] gives its record back, and is the one [`Behind::finish`] returns;
/// [`Behind::finish`] writes what is still queued and gives the recorder back.
///
/// Why a wake-up per record: a writer that looked for records every 10 ms instead (one
/// wake-up less a step) wrote 10 ms of records at once (at N = 4 some 70 to 100 steps
/// of 100-150 us), and kept its core 1.2 to 3.4 ms (`perf sched`) whenever a polling
/// agent had yielded that core to it, the agent runnable behind it and the lockstep
/// swarm leaving the other core idle: steps over 300 us were 1.2-2.5% of a run's steps
/// and 17-34% of its step loop. Woken per record, it writes the records as they come
/// (Design 9).
pub struct Behind {
    queue: Option<std::sync::mpsc::SyncSender<StepRecord>>,
    thread: Option<std::thread::JoinHandle<(Recorder, Result<()>)>>,
}

/// How many steps may wait for the writer before the step loop waits for it.
const BEHIND_STEPS: usize = 256;

impl Behind {
    pub fn start(mut rec: Recorder) -> Result<Behind> {
        let (queue, steps) = std::sync::mpsc::sync_channel::<StepRecord>(BEHIND_STEPS);
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                lowest_priority();
                // Returning drops the queue's end: later hand-overs fail at once.
                loop {
                    match steps.try_recv() {
                        Ok(r) => {
                            if let Err(e) = rec.record(&r) {
                                return (rec, Err(e));
                            }
                        }
                        // Unparked by each hand-over, and when the queue's other
                        // end goes.
                        Err(TryRecvError::Empty) => std::thread::park(),
                        Err(TryRecvError::Disconnected) => return (rec, Ok(())),
                    }
                }
            })
            .context("cannot start the recorder's thread")?;
        Ok(Behind {
            queue: Some(queue),
            thread: Some(thread),
        })
    }

    /// Hands `r` over; gives it back once the writing has failed (see
    /// [`Behind::finish`]).
    pub fn record(&self, r: StepRecord) -> Result<(), Box<StepRecord>> {
        let handed = match &self.queue {
            Some(q) => q.send(r).map_err(|e| Box::new(e.0)),
            None => Err(Box::new(r)),
        };
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
        handed
    }

    /// Waits until everything handed over is written; the recorder, and the first
    /// failure if there was one.
    pub fn finish(mut self) -> (Recorder, Result<()>) {
        drop(self.queue.take());
        let thread = self.thread.take().expect("finish is called once, by value");
        thread.thread().unpark();
        // A panic of the writer is a bug, as it was when the step loop wrote: raised again here.
        thread
            .join()
            .unwrap_or_else(|p| std::panic::resume_unwind(p))
    }
}

/// Puts the calling thread at the lowest scheduling priority (nice 19): the recorder
/// computes the logged true costs and writes the files, which nothing in a step waits
/// for, so it takes what the agents leave idle rather than a core they are waiting
/// for. The queue's bound ([`BEHIND_STEPS`]) keeps it from falling far behind: the
/// step loop waits for it then, and the time it takes is in `step_seconds` (the loop
/// ends when the recorder has written every step). Best effort: the thread runs at
/// the normal priority where it cannot be lowered.
fn lowest_priority() {
    // SAFETY: plain system calls on the calling thread, with no pointers.
    unsafe {
        let thread = libc::syscall(libc::SYS_gettid) as libc::id_t;
        if libc::setpriority(libc::PRIO_PROCESS, thread, 19) != 0 {
            tracing::debug!("the recorder's thread keeps the normal priority");
        }
    }
}

impl Drop for Behind {
    /// Dropped without [`Behind::finish`] (the step loop gave up): the queued records
    /// are still written before the coordinator goes on.
    fn drop(&mut self) {
        drop(self.queue.take());
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use coverage_core::controller::Controller;
    use coverage_sim::engine::Engine;

    /// Past the scenario's kill (step 400) and restart (step 700).
    const STEPS: usize = 720;

    /// A scenario with membership events (a kill and a restart) within its steps.
    fn scenario() -> Scenario {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/faults-kill-restart.toml");
        let mut s = Scenario::load(&path).unwrap();
        s.steps = s.steps.min(STEPS);
        s
    }

    /// The files a recorder wrote, by name.
    fn files(dir: &Path) -> Vec<(String, String)> {
        let mut out: Vec<_> = ["costs.csv", "trajectories.csv", "agents.csv", "events.csv"]
            .iter()
            .map(|f| (f.to_string(), std::fs::read_to_string(dir.join(f)).unwrap()))
            .collect();
        out.sort();
        out
    }

    #[test]
    fn behind_writes_what_the_step_loop_would_have_written_in_order() {
        let s = scenario();
        let (inline, beside) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let mut rec = Recorder::create(inline.path(), &s, false, false).unwrap();
        let behind =
            Behind::start(Recorder::create(beside.path(), &s, false, false).unwrap()).unwrap();
        let mut engine = Engine::new(&s, Controller::TvdD(1));
        while !engine.is_done() {
            let r = engine.step().unwrap();
            rec.record(&r).unwrap();
            assert!(behind.record(r).is_ok());
        }
        let (back, written) = behind.finish();
        written.unwrap();
        assert!(
            !rec.events.rows.is_empty(),
            "the scenario's kill and restart are recorded"
        );
        assert_eq!(back.events.rows.len(), rec.events.rows.len());
        assert_eq!(back.totals.h_tot, rec.totals.h_tot);
        let lines = files(inline.path());
        assert!(lines.iter().all(|(_, text)| !text.is_empty()));
        assert_eq!(files(beside.path()), lines);
    }

    /// The writer, woken by each hand-over, writes each record while the step loop goes
    /// on, without the next record or the end: a crash keeps it.
    #[test]
    fn behind_writes_a_record_without_the_next_one_or_the_end() {
        let s = scenario();
        let dir = tempfile::tempdir().unwrap();
        let behind =
            Behind::start(Recorder::create(dir.path(), &s, false, false).unwrap()).unwrap();
        let mut engine = Engine::new(&s, Controller::TvdD(1));
        let rows = || {
            std::fs::read_to_string(dir.path().join("costs.csv"))
                .unwrap()
                .lines()
                .count()
        };
        let header = rows();
        for step in 1..=2 {
            assert!(behind.record(engine.step().unwrap()).is_ok());
            let since = std::time::Instant::now();
            while rows() < header + step {
                assert!(
                    since.elapsed() < std::time::Duration::from_secs(10),
                    "record {step} not written while the run goes on"
                );
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        }
        let (_, written) = behind.finish();
        written.unwrap();
    }
}
