//! `coordinator run`: one OS process per agent over iceoryx2. The world-side stepper
//! (the same one `simulate` runs, see `coverage_sim::stepper`) on the process link
//! ([`crate::process_link`]): the coordinator owns the clock, delivers each agent only
//! its own pose and reading, waits for commands with a deadline, steps the physics and
//! logs the true cost. It never computes a cell or a control.
//!
//! Lockstep: tick, state round, the controller's extra rounds (agent to agent),
//! command, so a run repeats exactly and reproduces `simulate` bit for bit, including
//! the scenario's scheduled and chaos faults. Every fault and every survivor's
//! detection goes to `events.csv`.

use crate::fleet::{Fleet, agent_binary};
use crate::output::{Summary, write_json_atomically};
use crate::process_link::ProcessLink;
use crate::recorder::Recorder;
use crate::simulate::{finish_run, progress};
use anyhow::{Context, Result, bail};
use coverage_core::controller::Controller;
use coverage_ipc::bus::{CoordinatorBus, RunBus, clean_up_run};
use coverage_ipc::codec::MAX_BUS_AGENTS;
use coverage_ipc::runfile::{RunFile, Transport};
use coverage_link::link::{CoordinatorLink, Lockstep};
use coverage_sim::scenario::Scenario;
use coverage_sim::stepper::WorldStepper;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Options of `coordinator run`.
pub struct RunOptions {
    pub controller: Option<Controller>,
    pub out: Option<PathBuf>,
    /// How long to wait for all commands of one step (default: every phase's round
    /// timeout plus a second).
    pub deadline: Option<Duration>,
    /// How long agents wait for their peers in one round.
    pub round_timeout: Duration,
}

/// A short name unique to this run on this machine (pid and clock), used for the
/// shared-memory prefix; short because iceoryx2 object names are long already.
fn run_name() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    format!("r{:x}{:x}", std::process::id(), nanos & 0xff_ffff)
}

/// Runs `scenario` with one process per agent; returns the summary and the run's
/// folder. `text` states `scenario` (after any command-line overrides): it is the
/// run's `scenario.toml`, which every agent reads.
pub fn run(scenario: &Scenario, text: &str, opts: &RunOptions) -> Result<(Summary, PathBuf)> {
    let controller = opts.controller.unwrap_or(scenario.controller);
    if controller == Controller::TvdCentral {
        bail!(
            "tvd-central needs every agent's Jacobian at once; it is a centralised reference: use `coordinator simulate`"
        );
    }
    // A survivor may wait out a round timeout in each phase (a peer dying in each):
    // a shorter deadline would kill survivors for waiting.
    let worst = opts.round_timeout * (controller.rounds() + 1);
    let deadline = match opts.deadline {
        None => worst + Duration::from_secs(1),
        Some(d) if d <= worst => bail!(
            "--deadline-ms {} is not longer than the {} phases' round timeouts ({} ms): agents waiting for a dead peer would miss it",
            d.as_millis(),
            controller.rounds() + 1,
            worst.as_millis()
        ),
        Some(d) => d,
    };
    let n = scenario.agents();
    if n > MAX_BUS_AGENTS {
        bail!("{} agents: the bus addresses at most {MAX_BUS_AGENTS}", n);
    }
    let name = run_name();
    let out = opts.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(format!("{}-{controller}-{name}", scenario.name))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join(RunFile::SCENARIO), text).context("cannot write scenario.toml")?;

    let bus_id = RunBus {
        name: name.clone(),
        agents: n,
    };
    let result = drive(scenario, controller, &out, &bus_id, opts, deadline);
    // Whatever happened, nothing of the run may stay in shared memory.
    let _ = clean_up_run(&bus_id);
    result.map(|s| (s, out))
}

/// The run itself, between creating its services and removing them.
fn drive(
    scenario: &Scenario,
    controller: Controller,
    out: &Path,
    bus_id: &RunBus,
    opts: &RunOptions,
    deadline: Duration,
) -> Result<Summary> {
    let started = Instant::now();
    let n = bus_id.agents;
    let bus = CoordinatorBus::create(bus_id).context("cannot create the run's services")?;
    write_json_atomically(
        &out.join(RunFile::NAME),
        &RunFile {
            name: bus_id.name.clone(),
            agents: n,
            controller: controller.to_string(),
            coordinator_pid: std::process::id(),
            round_timeout_ms: opts.round_timeout.as_millis() as u64,
            transport: Transport::Iceoryx2 {
                coordinator_node: bus.node_id().to_string(),
            },
        },
    )?;
    let link = ProcessLink::new(
        bus,
        Fleet::new(agent_binary()?, out),
        out.to_path_buf(),
        deadline,
    );
    let mut stepper = WorldStepper::new(scenario, controller, link, Lockstep { deadline });
    let mut rec = Recorder::create(out, scenario.dt, true, true)?;
    if let Err(e) = stepper.start() {
        let _ = stepper.shut_down();
        return Err(e).context("the run could not start");
    }
    let bar = progress(scenario.steps, &controller.to_string());
    let stepping = Instant::now();
    let mut failure = None;
    let mut interrupted = false;
    while !stepper.is_done() {
        match stepper.step() {
            Ok(r) => {
                if let Err(e) = rec.record(&r) {
                    failure = Some(e);
                    break;
                }
                bar.inc(1);
            }
            Err(e) if e.is_termination() => {
                interrupted = true;
                break;
            }
            Err(e) => {
                failure = Some(e.into());
                break;
            }
        }
    }
    let step_seconds = stepping.elapsed().as_secs_f64();
    bar.finish_and_clear();
    // Stop the agents first, whatever happened.
    let killed = stepper.shut_down()?;
    if !killed.is_empty() {
        eprintln!("agent(s) {killed:?} did not stop within 2 s of the end and were killed");
    }
    rec.finish_traffic(stepper.link().stats())?;
    if let Some(e) = failure {
        return Err(e);
    }
    let f = stepper.final_state()?;
    if !interrupted {
        rec.write_final(&f)?;
    }
    rec.totals.finish(f.cost);
    let steps_done = rec.totals.steps;
    let mut summary = Summary::new(
        &scenario.name,
        &controller.to_string(),
        n,
        scenario.dt,
        &rec.totals,
        started.elapsed().as_secs_f64(),
    );
    summary.completed_steps = steps_done;
    summary.step_seconds = step_seconds;
    summary.steps = scenario.steps;
    summary.traffic = rec
        .traffic
        .as_ref()
        .map(|t| crate::output::TrafficSummary::of(&t.totals));
    let stats = stepper.link().stats();
    summary.stale_commands = stats.stale_commands;
    summary.malformed_reports = stats.malformed_reports;
    summary.stale_reports = stats.stale_reports;
    finish_run(out, scenario, &controller.to_string(), &rec, &mut summary)?;
    if interrupted {
        bail!(
            "interrupted after {steps_done} of {} steps; files in {} hold every completed step",
            scenario.steps,
            out.display()
        );
    }
    Ok(summary)
}
