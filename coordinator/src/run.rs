//! `coordinator run`: one OS process per agent over iceoryx2. The coordinator owns
//! the clock, delivers each agent only its own pose and reading, waits for commands
//! with a deadline, steps the physics and logs the true cost. It never computes a
//! cell or a control; the cost metric partitions the arena among the live agents
//! with the true density, for the log only.
//!
//! Lockstep: tick, state round, the controller's extra rounds (agent to agent),
//! command, so a run repeats exactly and reproduces `simulate` bit for bit, including
//! the scenario's scheduled and chaos faults (they are played at the start of a step,
//! the same way in both).
//!
//! Faults: at the start of each step the coordinator applies the fault plan (kills and
//! restarts), the requests of `coordinator kill`, agents started by hand that asked to
//! join, and the deaths it notices (a process that exited). An agent that misses its
//! command deadline is killed, so it cannot come back as a zombie; its robot stops
//! where it is and the cost is over the live agents. Each tick tells an agent whom it
//! is linked to (alive, and within the communication radius by the positions the
//! agents are handed), so nobody waits for the dead. Every fault and every survivor's
//! detection goes to `events.csv`.

use crate::events::{EventLog, EventRow};
use crate::fleet::{Fleet, agent_binary};
use crate::output::{AgentRow, RunWriter, Summary, write_json_atomically};
use crate::simulate::{finish_run, progress};
use crate::traffic_log::TrafficLog;
use anyhow::{Context, Result, bail};
use coverage_core::agent::Command;
use coverage_core::agent::Reading;
use coverage_core::controller::Controller;
use coverage_core::geom::Vec2;
use coverage_ipc::bus::{
    BusError, CMD_COMMAND, CMD_READY, CTL_KILL, CommandMsg, CoordinatorBus, FLAG_BARRIER_FALLBACK,
    FLAG_BARRIER_FILTERED, FLAG_CELL_CERTAIN, FLAG_ESTIMATE, FLAG_UNICYCLE, MAX_BUS_AGENTS,
    NO_RESTART, READING_NONE, READING_SENSOR, READING_TOLD, RunBus, TICK_STEP, TICK_STOP, TickMsg,
    clean_up_run,
};
use coverage_ipc::runfile::RunFile;
use coverage_sim::engine::{
    CentralReference, EstimationRecord, RunTotals, live, readings, true_cost,
};
use coverage_sim::faults::{Action, Cause, FaultPlan};
use coverage_sim::scenario::Scenario;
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

/// How long a started or restarted agent has to announce itself.
const READY_TIMEOUT: Duration = Duration::from_secs(30);

/// A short name unique to this run on this machine (pid and clock), used for the
/// shared-memory prefix; short because iceoryx2 object names are long already.
fn run_name() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    format!("r{:x}{:x}", std::process::id(), nanos & 0xff_ffff)
}

fn matrix(m: coverage_core::geom::Mat2) -> [f64; 4] {
    [m[(0, 0)], m[(0, 1)], m[(1, 0)], m[(1, 1)]]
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

/// The run's membership as the coordinator sees it, and its logs of it.
struct Members<'a> {
    bus: &'a CoordinatorBus,
    fleet: Fleet,
    plan: FaultPlan,
    events: EventLog,
    out: PathBuf,
    dt: f64,
    /// READY messages of agents started by hand, seen while waiting for others.
    joins: Vec<CommandMsg>,
    /// Commands of a finished step, or of an old incarnation.
    stale: usize,
    changed: bool,
}

impl Members<'_> {
    fn event(
        &mut self,
        step: usize,
        event: &'static str,
        agent: usize,
        peer: Option<usize>,
        cause: Option<Cause>,
        detail: String,
    ) -> Result<()> {
        let incarnation = self.fleet.current(agent).map(|m| m.incarnation);
        if matches!(event, "kill" | "dead" | "restart" | "join" | "refused") {
            eprintln!(
                "step {step}: agent {agent} {event}{}",
                if detail.is_empty() {
                    String::new()
                } else {
                    format!(" ({detail})")
                }
            );
        }
        self.events.record(EventRow {
            step,
            t: step as f64 * self.dt,
            event,
            agent,
            peer,
            incarnation,
            cause,
            detail,
        })
    }

    fn incarnation(&self, agent: usize) -> u32 {
        self.fleet.current(agent).map_or(0, |m| m.incarnation)
    }

    /// Waits until each `(agent, incarnation)` in `wanted` has announced itself from
    /// the process the coordinator started, or `deadline`; returns those that did not
    /// (stopping early for one that exited).
    fn wait_ready(&mut self, wanted: &[(usize, u32)], deadline: Instant) -> Result<Vec<usize>> {
        let mut missing: Vec<(usize, u32)> = wanted.to_vec();
        loop {
            for m in self.bus.receive_commands()? {
                let j = m.header.sender as usize;
                if m.kind == CMD_READY {
                    let pid = self.fleet.current(j).map(|c| c.pid);
                    if let Some(k) = missing.iter().position(|&(a, inc)| {
                        a == j && inc == m.header.incarnation && pid == Some(m.pid)
                    }) {
                        missing.swap_remove(k);
                    } else {
                        self.joins.push(m);
                    }
                } else {
                    self.stale += 1;
                }
            }
            let fleet = &mut self.fleet;
            missing.retain(|&(a, _)| fleet.exit_status(a).is_none());
            let exited: Vec<usize> = wanted
                .iter()
                .map(|&(a, _)| a)
                .filter(|&a| self.fleet.exit_status(a).is_some())
                .collect();
            if missing.is_empty() {
                return Ok(exited);
            }
            let now = Instant::now();
            if now >= deadline {
                let mut late: Vec<usize> = missing.iter().map(|&(a, _)| a).collect();
                late.extend(exited);
                return Ok(late);
            }
            self.bus.wait_commands(deadline - now)?;
        }
    }

    /// Kills agent `agent` (by the coordinator's hand) and logs it; `restart`: when to
    /// start it again, for kills from outside the plan (the plan schedules its own).
    fn kill(
        &mut self,
        step: usize,
        agent: usize,
        cause: Cause,
        restart: Option<usize>,
    ) -> Result<()> {
        let was_running = self.fleet.kill(agent, step);
        // The plan already knows of its own kills (and their restarts).
        self.plan.note_dead(agent, restart.map(|s| (s, cause)));
        self.changed = true;
        let detail = match (was_running, restart) {
            (true, Some(r)) => format!("restart at step {r}"),
            (true, None) => String::new(),
            (false, _) => "had already exited".to_string(),
        };
        self.event(step, "kill", agent, None, Some(cause), detail)
    }

    /// Starts agent `agent` again with a new incarnation and waits for it.
    fn restart(&mut self, step: usize, agent: usize, cause: Cause) -> Result<()> {
        let incarnation = self
            .fleet
            .members
            .iter()
            .filter(|m| m.id == agent)
            .map(|m| m.incarnation + 1)
            .max()
            .unwrap_or(0);
        let pid = self.fleet.spawn(agent, incarnation, step)?;
        self.changed = true;
        let late = self.wait_ready(&[(agent, incarnation)], Instant::now() + READY_TIMEOUT)?;
        if late.is_empty() {
            self.event(
                step,
                "restart",
                agent,
                None,
                Some(cause),
                format!("pid {pid}"),
            )
        } else {
            let why = format!(
                "restart failed: did not start within {READY_TIMEOUT:?}; see {}",
                self.out.join("logs").display()
            );
            self.declare_dead(step, agent, why)
        }
    }

    /// Agent `agent` is out of the run, by no one's plan: its process is killed if it
    /// still runs (so it cannot come back as a zombie), and it is logged `dead`.
    fn declare_dead(&mut self, step: usize, agent: usize, why: String) -> Result<()> {
        self.fleet.kill(agent, step);
        self.plan.note_dead(agent, None);
        self.changed = true;
        self.event(step, "dead", agent, None, Some(Cause::External), why)
    }

    /// Everything that changes who is alive at the start of `step`.
    fn start_step(&mut self, step: usize) -> Result<()> {
        for e in self.plan.due(step) {
            match e.action {
                Action::Kill => self.kill(step, e.agent, e.cause, None)?,
                Action::Restart => self.restart(step, e.agent, e.cause)?,
            }
        }
        for c in self.bus.receive_control()? {
            let j = c.agent as usize;
            if c.kind != CTL_KILL || j >= self.plan.alive().len() {
                self.event(
                    step,
                    "refused",
                    j.min(self.plan.alive().len()),
                    None,
                    Some(Cause::Command),
                    format!("unknown request {} for agent {}", c.kind, c.agent),
                )?;
            } else if !self.plan.is_alive(j) {
                self.event(
                    step,
                    "refused",
                    j,
                    None,
                    Some(Cause::Command),
                    "kill: the agent is not alive".into(),
                )?;
            } else {
                let restart =
                    (c.restart_after != NO_RESTART).then(|| step + c.restart_after.max(1) as usize);
                self.kill(step, j, Cause::Command, restart)?;
            }
        }
        for m in std::mem::take(&mut self.joins) {
            let j = m.header.sender as usize;
            let inc = m.header.incarnation;
            let newer = self.fleet.current(j).is_none_or(|c| inc > c.incarnation);
            if !crate::fleet::is_agent_process(m.pid, j) {
                self.event(
                    step,
                    "refused",
                    j,
                    None,
                    Some(Cause::Hand),
                    format!("pid {} is not an `agent --id {j}` process", m.pid),
                )?;
            } else if !self.plan.is_alive(j) && newer {
                self.fleet.adopt(j, inc, m.pid, step);
                self.plan.note_alive(j);
                self.changed = true;
                self.event(
                    step,
                    "join",
                    j,
                    None,
                    Some(Cause::Hand),
                    format!("pid {}", m.pid),
                )?;
            } else {
                let why = if self.plan.is_alive(j) {
                    format!("agent {j} is alive (incarnation {})", self.incarnation(j))
                } else {
                    format!(
                        "incarnation {inc} is not newer than {}",
                        self.incarnation(j)
                    )
                };
                self.event(
                    step,
                    "refused",
                    j,
                    None,
                    Some(Cause::Hand),
                    format!("pid {}: {why}", m.pid),
                )?;
            }
        }
        for j in 0..self.plan.alive().len() {
            if self.plan.is_alive(j)
                && let Some(status) = self.fleet.exit_status(j)
            {
                self.declare_dead(step, j, format!("process exited: {status}"))?;
            }
        }
        self.write_agents()
    }

    fn write_agents(&mut self) -> Result<()> {
        if self.changed {
            write_json_atomically(&self.out.join("agents.json"), &self.fleet.info())?;
            self.changed = false;
        }
        Ok(())
    }

    /// Collects the commands of `step` from the live agents until all have answered,
    /// the deadline passes, or the missing ones' processes have exited.
    fn collect(
        &mut self,
        step: usize,
        deadline: Instant,
        traffic: &mut TrafficLog,
    ) -> Result<Vec<Option<CommandMsg>>> {
        let n = self.plan.alive().len();
        let mut got: Vec<Option<CommandMsg>> = vec![None; n];
        let incarnations: Vec<u32> = (0..n).map(|j| self.incarnation(j)).collect();
        loop {
            for m in self.bus.receive_commands()? {
                let j = m.header.sender as usize;
                if m.kind == CMD_READY {
                    self.joins.push(m);
                    continue;
                }
                traffic.command_received(j, std::mem::size_of::<CommandMsg>());
                if m.kind == CMD_COMMAND
                    && m.header.tick == step as u64
                    && self.plan.is_alive(j)
                    && m.header.incarnation == incarnations[j]
                    && got[j].is_none()
                {
                    got[j] = Some(m);
                } else {
                    traffic.command_dropped(j);
                    self.stale += 1;
                }
            }
            let waiting: Vec<usize> = (0..n)
                .filter(|&j| self.plan.is_alive(j) && got[j].is_none())
                .collect();
            if waiting.is_empty() {
                return Ok(got);
            }
            let now = Instant::now();
            let all_exited = waiting.iter().all(|&j| self.fleet.exit_status(j).is_some());
            if now >= deadline || all_exited {
                return Ok(got);
            }
            self.bus.wait_commands(deadline - now)?;
        }
    }
}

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
            coordinator_node: bus.node_id().to_string(),
            round_timeout_ms: opts.round_timeout.as_millis() as u64,
        },
    )?;
    let mut m = Members {
        bus: &bus,
        fleet: Fleet::new(agent_binary()?, out),
        plan: FaultPlan::new(&scenario.faults, n),
        events: EventLog::create(out)?,
        out: out.to_path_buf(),
        dt: scenario.dt,
        joins: Vec::new(),
        stale: 0,
        changed: true,
    };
    for i in 0..n {
        m.fleet.spawn(i, 0, 0)?;
    }
    m.write_agents()?;

    // Agents announce themselves once their ports exist.
    let wanted: Vec<(usize, u32)> = (0..n).map(|i| (i, 0)).collect();
    let ready_timeout = READY_TIMEOUT.max(Duration::from_millis(200) * n as u32);
    let late = m.wait_ready(&wanted, Instant::now() + ready_timeout)?;
    if let Some(&i) = late.first() {
        let exited = m.fleet.exited();
        bail!(
            "agent {i} did not start within {:?}{}; see {}",
            ready_timeout,
            if exited.is_empty() {
                String::new()
            } else {
                format!(" (exited: {exited:?})")
            },
            out.join("logs").display()
        );
    }

    let mut writer = RunWriter::create(out)?;
    let mut traffic = TrafficLog::create(out)?;
    let mut totals = RunTotals::default();
    let mut world = scenario.world();
    let mut central = CentralReference::for_scenario(scenario);
    let bar = progress(scenario.steps, &controller.to_string());
    let stepping = Instant::now();
    let mut malformed_reports = 0usize;
    let mut stale_reports = 0usize;
    let outcome = (|| -> Result<()> {
        for step in 0..scenario.steps {
            m.start_step(step)?;
            let alive = m.plan.alive().to_vec();
            let t = scenario.time(step);
            let positions = world.points();
            let cost = true_cost(scenario, step, &live(&positions, &alive))?;
            let readings = readings(scenario, step, &positions);
            let central_estimate = central
                .as_mut()
                .map(|c| c.update(&readings, &alive))
                .transpose()
                .with_context(|| format!("step {step}: centralised Kalman filter"))?;
            let own: Vec<_> = (0..n).map(|i| world.own_pose(step, i)).collect();
            let header = bus.header(step as u64);
            for (i, reading) in readings.iter().enumerate() {
                if !alive[i] {
                    continue;
                }
                let current = m.fleet.current(i);
                let mut msg = TickMsg {
                    t,
                    pose: [own[i].point.x, own[i].point.y, own[i].heading],
                    incarnation: current.map_or(0, |c| c.incarnation),
                    pid: current.map_or(0, |c| c.pid),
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
                    Reading::Sensor(Some(r)) => {
                        msg.reading = READING_SENSOR;
                        msg.z = [r.z.x, r.z.y];
                        msg.r = matrix(r.r);
                    }
                    Reading::Sensor(None) => msg.reading = READING_NONE,
                }
                // The radio: alive agents within the radius, by the positions the
                // agents are handed (the agents apply the same test to what they hear).
                for j in (0..n).filter(|&j| j != i && alive[j]) {
                    let near = scenario
                        .comm_radius
                        .is_none_or(|r| (own[j].point - own[i].point).norm() <= r);
                    if near {
                        msg.set_linked(j);
                    }
                }
                bus.send_tick(i, msg)?;
                traffic.tick_sent(i, std::mem::size_of::<TickMsg>());
            }
            let commands = m.collect(step, Instant::now() + deadline, &mut traffic)?;
            let mut reports = bus.receive_reports()?;
            // In agent order, so the log does not depend on arrival order.
            reports.sort_by_key(|r| r.as_ref().map_or(u32::MAX, |t| t.agent));
            let mut reported = vec![false; n];
            for r in reports {
                match r {
                    // A report counts only from a live agent's current incarnation, for
                    // this step, once.
                    Ok(report)
                        if (report.agent as usize) < n
                            && report.step == step as u64
                            && m.plan.is_alive(report.agent as usize)
                            && report.incarnation == m.incarnation(report.agent as usize)
                            && !reported[report.agent as usize] =>
                    {
                        reported[report.agent as usize] = true;
                        for &p in &report.lost {
                            m.event(
                                step,
                                "lost",
                                report.agent as usize,
                                Some(p as usize),
                                None,
                                String::new(),
                            )?;
                        }
                        for &p in &report.rejoined {
                            m.event(
                                step,
                                "rejoined",
                                report.agent as usize,
                                Some(p as usize),
                                None,
                                String::new(),
                            )?;
                        }
                        traffic.report(&report)?;
                    }
                    Ok(_) => {
                        stale_reports += 1;
                        traffic.stale_report();
                    }
                    Err(_) => {
                        malformed_reports += 1;
                        traffic.malformed();
                    }
                }
            }
            traffic.end_step(step)?;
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
                    None if alive[i] => {
                        // Silent: its robot stops where it is, and it is out of the run.
                        let why = match m.fleet.exit_status(i) {
                            Some(status) => format!("process exited: {status}"),
                            None => {
                                format!("missed the {deadline:?} command deadline; killed")
                            }
                        };
                        m.declare_dead(step, i, why)?;
                    }
                    None => {}
                }
            }
            m.write_agents()?;
            if let Some(c) = central_estimate {
                let estimates: Vec<Vec2> = commands
                    .iter()
                    .flatten()
                    .filter(|c| c.flags & FLAG_ESTIMATE != 0)
                    .map(|c| Vec2::new(c.estimate[0], c.estimate[1]))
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
    let _ = write_json_atomically(&out.join("agents.json"), &m.fleet.info());
    let killed = m.fleet.shut_down(Duration::from_secs(2));
    if killed > 0 {
        eprintln!("{killed} agent(s) did not stop within 2 s and were killed");
    }
    traffic.write_json()?;

    let interrupted = match &outcome {
        Err(e) => match e.downcast_ref::<BusError>() {
            Some(BusError::Terminated) => true,
            _ => return Err(outcome.unwrap_err()),
        },
        Ok(()) => false,
    };
    let steps_done = totals.steps;
    let positions = world.points();
    let final_cost = true_cost(scenario, steps_done, &live(&positions, m.plan.alive()))?;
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
    summary.traffic = Some(crate::output::TrafficSummary::of(&traffic.totals));
    summary.stale_commands = m.stale + bus.dropped_commands.get();
    summary.malformed_reports = malformed_reports;
    summary.stale_reports = stale_reports;
    finish_run(
        out,
        scenario,
        &controller.to_string(),
        &writer,
        &m.events,
        &mut summary,
    )?;
    if interrupted {
        bail!(
            "interrupted after {steps_done} of {} steps; files in {} hold every completed step",
            scenario.steps,
            out.display()
        );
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
