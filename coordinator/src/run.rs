//! `coordinator run`: one OS process per agent over iceoryx2. The coordinator owns
//! the clock, delivers each agent only its own pose and reading, waits for commands
//! with a deadline, steps the physics and logs the true cost. It never computes a
//! cell or a control; the cost metric partitions the arena among the live agents
//! with the true density, for the log only.
//!
//! Lockstep: tick, state round, the controller's extra rounds (agent to agent),
//! command, so a run repeats exactly and reproduces `simulate` bit for bit.

use crate::fleet::{Fleet, agent_binary};
use crate::output::{AgentRow, RunWriter, Summary, write_json_atomically};
use crate::simulate::{finish_run, progress};
use anyhow::{Context, Result, bail};
use coverage::agent::Reading;
use coverage::bus::{
    BusError, CMD_COMMAND, CMD_READY, CommandMsg, CoordinatorBus, FLAG_BARRIER_FALLBACK,
    FLAG_BARRIER_FILTERED, FLAG_CELL_CERTAIN, FLAG_ESTIMATE, FLAG_UNICYCLE, MAX_BUS_AGENTS,
    READING_NONE, READING_SENSOR, READING_TOLD, RunBus, TICK_STEP, TICK_STOP, TickMsg,
    clean_up_run,
};
use coverage::controller::Controller;
use coverage::engine::{CentralReference, EstimationRecord, RunTotals, readings, true_cost};
use coverage::geom::Vec2;
use coverage::physics::Command;
use coverage::runfile::RunFile;
use coverage::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Options of `coordinator run`.
pub struct RunOptions {
    pub controller: Option<Controller>,
    pub out: Option<PathBuf>,
    /// How long to wait for all commands of one step.
    pub deadline: Duration,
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

fn matrix(m: coverage::geom::Mat2) -> [f64; 4] {
    [m[(0, 0)], m[(0, 1)], m[(1, 0)], m[(1, 1)]]
}

/// Runs `scenario` (whose text is `text`) with one process per agent; returns the
/// summary and the run's folder.
pub fn run(scenario: &Scenario, text: &str, opts: &RunOptions) -> Result<(Summary, PathBuf)> {
    let controller = opts.controller.unwrap_or(scenario.controller);
    if controller == Controller::TvdCentral {
        bail!(
            "tvd-central needs every agent's Jacobian at once; it is a centralised reference: use `coordinator simulate`"
        );
    }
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
    let result = drive(scenario, controller, &out, &bus_id, opts);
    // Whatever happened, nothing of the run may stay in shared memory.
    let _ = clean_up_run(&bus_id);
    result.map(|s| (s, out))
}

fn drive(
    scenario: &Scenario,
    controller: Controller,
    out: &Path,
    bus_id: &RunBus,
    opts: &RunOptions,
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
            coordinator_node: bus.node_id().to_string(),
            round_timeout_ms: opts.round_timeout.as_millis() as u64,
        },
    )?;
    let mut fleet = Fleet::new(agent_binary()?, out);
    for i in 0..n {
        fleet.spawn(i, 0)?;
    }
    write_json_atomically(&out.join("agents.json"), &fleet.info())?;

    let everyone = vec![true; n];
    let mut dropped = 0usize;
    // Agents announce themselves once their ports exist.
    let ready_deadline =
        Instant::now() + Duration::from_secs(30).max(Duration::from_millis(200) * n as u32);
    let ready = bus.collect_commands(0, CMD_READY, &everyone, ready_deadline, &mut dropped)?;
    if let Some(i) = ready.iter().position(Option::is_none) {
        let exited = fleet.exited();
        bail!(
            "agent {i} did not start within {:?}{}; see {}",
            ready_deadline.saturating_duration_since(started),
            if exited.is_empty() {
                String::new()
            } else {
                format!(" (exited: {exited:?})")
            },
            out.join("logs").display()
        );
    }

    let mut writer = RunWriter::create(out)?;
    let mut totals = RunTotals::default();
    let mut world = scenario.world();
    let mut central = CentralReference::for_scenario(scenario);
    let bar = progress(scenario.steps, &controller.to_string());
    let stepping = Instant::now();
    let outcome = (|| -> Result<()> {
        for step in 0..scenario.steps {
            let t = scenario.time(step);
            let positions = world.points();
            let cost = true_cost(scenario, step, &positions)?;
            let readings = readings(scenario, step, &positions);
            let central_estimate = central
                .as_mut()
                .map(|c| c.update(&readings))
                .transpose()
                .with_context(|| format!("step {step}: centralised Kalman filter"))?;
            let header = bus.header(step as u64);
            for (i, reading) in readings.iter().enumerate() {
                let own = world.own_pose(step, i);
                let mut msg = TickMsg {
                    t,
                    pose: [own.point.x, own.point.y, own.heading],
                    ..TickMsg::new(header, TICK_STEP, n as u32)
                };
                match reading {
                    Reading::Told(told) => {
                        msg.reading = READING_TOLD;
                        msg.target = [told.position.x, told.position.y];
                        msg.target_velocity = [told.velocity.x, told.velocity.y];
                        msg.cov = matrix(told.cov);
                        msg.cov_rate = matrix(told.cov_rate);
                    }
                    Reading::Sensor(Some(m)) => {
                        msg.reading = READING_SENSOR;
                        msg.z = [m.z.x, m.z.y];
                        msg.r = matrix(m.r);
                    }
                    Reading::Sensor(None) => msg.reading = READING_NONE,
                }
                for j in 0..n {
                    msg.set_alive(j);
                }
                bus.send_tick(i, msg)?;
            }
            let commands = bus.collect_commands(
                step as u64,
                CMD_COMMAND,
                &everyone,
                Instant::now() + opts.deadline,
                &mut dropped,
            )?;
            let mut rows = Vec::with_capacity(n);
            let mut applied: Vec<Option<Command>> = vec![None; n];
            for (i, c) in commands.iter().enumerate() {
                match c {
                    Some(c) => {
                        applied[i] = Some(Command {
                            velocity: Vec2::new(c.command[0], c.command[1]),
                            unicycle: (c.flags & FLAG_UNICYCLE != 0)
                                .then_some((c.wheels[0], c.wheels[1])),
                        });
                        rows.push(row(i, c, scenario.target.truth(t).position));
                    }
                    // A silent agent's robot stops where it is.
                    None => eprintln!(
                        "step {step}: agent {i} missed the {:?} deadline; its robot stops",
                        opts.deadline
                    ),
                }
            }
            if let Some(c) = central_estimate {
                let estimates: Vec<Vec2> = commands
                    .iter()
                    .flatten()
                    .filter(|m| m.flags & FLAG_ESTIMATE != 0)
                    .map(|m| Vec2::new(m.estimate[0], m.estimate[1]))
                    .collect();
                let record = EstimationRecord::from_estimates(
                    scenario.target.truth(t).position,
                    &estimates,
                    c,
                );
                writer.write_estimation(step, t, &record)?;
            }
            let indexed: Vec<_> = positions.iter().copied().enumerate().collect();
            writer.write_step(
                step,
                t,
                cost,
                scenario.target.truth(t).position,
                &indexed,
                &rows,
            )?;
            totals.add_step(cost, scenario.dt);
            world.apply(step, &applied);
            bar.inc(1);
        }
        Ok(())
    })();
    let step_seconds = stepping.elapsed().as_secs_f64();
    bar.finish_and_clear();
    // Stop the agents first, whatever happened.
    let stop = TickMsg::new(bus.header(u64::MAX), TICK_STOP, n as u32);
    for i in 0..n {
        let _ = bus.send_tick(i, stop);
    }
    let killed = fleet.shut_down(Duration::from_secs(2));
    if killed > 0 {
        eprintln!("{killed} agent(s) did not stop within 2 s and were killed");
    }
    drop(bus);

    let interrupted = match &outcome {
        Err(e) => match e.downcast_ref::<BusError>() {
            Some(BusError::Terminated) => true,
            _ => return Err(outcome.unwrap_err()),
        },
        Ok(()) => false,
    };
    let steps_done = totals.steps;
    let positions = world.points();
    let final_cost = true_cost(scenario, steps_done, &positions)?;
    if !interrupted {
        let t = scenario.time(steps_done);
        let indexed: Vec<_> = positions.iter().copied().enumerate().collect();
        writer.write_final(
            steps_done,
            t,
            final_cost,
            scenario.target.truth(t).position,
            &indexed,
        )?;
    }
    totals.finish(final_cost);
    let mut summary = Summary::new(
        &scenario.name,
        &controller.to_string(),
        n,
        scenario.dt,
        &totals,
        started.elapsed().as_secs_f64(),
    );
    summary.completed_steps = steps_done;
    summary.step_seconds = step_seconds;
    summary.steps = scenario.steps;
    finish_run(
        out,
        &scenario.name,
        &controller.to_string(),
        &writer,
        &mut summary,
    )?;
    if interrupted {
        bail!(
            "interrupted after {steps_done} of {} steps; files in {} hold every completed step",
            scenario.steps,
            out.display()
        );
    }
    if dropped > 0 {
        eprintln!("{dropped} malformed or stale command message(s) dropped");
    }
    Ok(summary)
}

fn row(i: usize, c: &CommandMsg, target: Vec2) -> AgentRow {
    let v = |a: [f64; 2]| Vec2::new(a[0], a[1]);
    AgentRow {
        id: i,
        mass: c.mass,
        centroid: v(c.centroid),
        cost: c.cost,
        mass_rate: c.mass_rate,
        centroid_rate: v(c.centroid_rate),
        u: v(c.u),
        command: v(c.command),
        neighbours: c.neighbours as usize,
        quadrature_error: c.quadrature_error,
        cell_certain: c.flags & FLAG_CELL_CERTAIN != 0,
        heard: c.heard as usize,
        barrier_filtered: c.flags & FLAG_BARRIER_FILTERED != 0,
        barrier_fallback: c.flags & FLAG_BARRIER_FALLBACK != 0,
        estimate_error: (c.flags & FLAG_ESTIMATE != 0).then(|| (v(c.estimate) - target).norm()),
    }
}
