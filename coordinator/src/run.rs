//! `coordinator run`: one OS process per agent over iceoryx2. The world-side stepper
//! (the same one `simulate` runs, see `coverage_sim::stepper`) on the process link
//! ([`crate::process_link`]): the coordinator owns the clock, delivers each agent only
//! its own pose and reading, waits for every live agent's command, steps the physics and
//! logs the true cost. It never computes a cell or a control.
//!
//! Lockstep: tick, state round, the controller's extra rounds (agent to agent),
//! command, so a run repeats exactly and reproduces `simulate` bit for bit, including
//! the scenario's scheduled and chaos faults. Every fault and every survivor's
//! detection goes to `events.csv`.

use crate::fleet::{Fleet, agent_binary};
use crate::output::{Summary, write_json_atomically};
use crate::process_link::ProcessLink;
use crate::recorder::{Behind, Recorder};
use crate::simulate::{ProgressLines, finish_run, progress};
use anyhow::{Context, Result, bail};
use coverage_core::controller::Controller;
use coverage_core::discovery::Discovery;
use coverage_ipc::bus::{CoordinatorBus, RunBus, clean_up_run};
use coverage_ipc::codec::MAX_BUS_AGENTS;
use coverage_ipc::guard;
use coverage_ipc::runfile::{PeerPlane, RunClock, RunFile, Transport};
use coverage_link::auth::RunKey;
use coverage_link::link::{Clock, CoordinatorLink, Lockstep, WallClock};
use coverage_sim::scenario::Scenario;
use coverage_sim::stepper::WorldStepper;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Options of `coordinator run`.
pub struct RunOptions {
    pub controller: Option<Controller>,
    pub out: Option<PathBuf>,
    /// Replace the run `out` holds, if any.
    pub force: bool,
    /// How long an agent may show no sign of life within a step before it is taken
    /// as hung and killed (the bound on every wait; see [`MIN_HEALTH_TIMEOUT`]).
    pub health_timeout: Duration,
    /// A base key (`--key FILE`): the run's key is derived from it, the run's name and
    /// a fresh salt. Without one the run's key is fresh.
    pub base_key: Option<PathBuf>,
    /// `--clock wall [--rate HZ]`: physics steps per second of wall time, no barrier
    /// (`None`: lockstep).
    pub wall_rate: Option<f64>,
    /// `--listen ENDPOINT --hosts K`: every agent on one of `K` hosts.
    pub hosts: Option<HostsOptions>,
    /// `--peers`: how agents hand each other their peer messages (`None`: the best
    /// the run allows, see [`peer_plane`]).
    pub peers: Option<PeerPlane>,
}

/// Where the hosts of a run that spans machines join it.
pub struct HostsOptions {
    /// zenoh locators to listen on.
    pub listen: Vec<String>,
    /// How many hosts to wait for.
    pub count: usize,
    /// How long to wait for them.
    pub wait: Duration,
    /// `--place`: the host of each agent, by name (default: round-robin over the hosts
    /// sorted by name).
    pub place: Option<Vec<String>>,
}

/// The hosts of a run, joined, and where each agent runs.
struct Joined {
    hosts: coverage_hosts::world::Hosts,
    placement: Vec<String>,
}

/// The health timeout's floor: several heartbeats, so a waiting agent is never taken
/// for a hung one on a busy machine.
pub const MIN_HEALTH_TIMEOUT: Duration = Duration::from_secs(5);

/// The health timeout by default.
pub const HEALTH_TIMEOUT: Duration = Duration::from_secs(10);

/// How long the coordinator may take to end after SIGINT/SIGTERM before its watchdog
/// ends it (and its agents): an orderly stop takes well under a second per hundred
/// agents.
const SIGNAL_GRACE: Duration = Duration::from_secs(8);

/// How long the coordinator's step loop may make no progress before its watchdog
/// ends it: far beyond any wait of the protocol, which sleeps in slices of 100 ms.
const STUCK: Duration = Duration::from_secs(60);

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
    if opts.health_timeout < MIN_HEALTH_TIMEOUT {
        bail!(
            "--health-timeout-ms {}: must be at least {} (several heartbeats of {} ms, so a waiting agent is never taken for a hung one)",
            opts.health_timeout.as_millis(),
            MIN_HEALTH_TIMEOUT.as_millis(),
            coverage_ipc::bus::HEARTBEAT.as_millis()
        );
    }
    if let Some(rate) = opts.wall_rate {
        if !(rate.is_finite() && rate > 0.0 && rate <= 10_000.0) {
            bail!("--rate {rate}: must be a number of physics steps per second in (0, 10000]");
        }
        if !scenario.faults.network.is_empty() {
            bail!(
                "--clock wall: the scenario has [[faults.network]] entries, which are decided by step and phase in lockstep; run it without --clock wall"
            );
        }
    }
    if opts.peers == Some(PeerPlane::Board) {
        if opts.wall_rate.is_some() {
            bail!(
                "--peers board with --clock wall: a board keeps only each agent's newest message of each kind, which is all a lockstep phase needs but not a wall-clock loop; use --peers queues"
            );
        }
        if opts.hosts.is_some() {
            bail!(
                "--peers board with --hosts: boards are shared memory on one host, and the hosts' relays forward queues; use --peers queues"
            );
        }
    }
    let deadline = opts.health_timeout;
    let n = scenario.agents();
    if n > MAX_BUS_AGENTS {
        bail!("{} agents: the bus addresses at most {MAX_BUS_AGENTS}", n);
    }
    // Across hosts: the options checked before anything is made.
    let named = match &opts.hosts {
        Some(h) => Some(check_hosts(h, opts, n)?),
        None => None,
    };
    let name = run_name();
    let out = opts.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(format!("{}-{controller}-{name}", scenario.name))
    });
    let (key, key_salt) = match &opts.base_key {
        Some(path) => {
            let base = RunKey::load(path).context("--key")?;
            let salt = RunKey::fresh_salt()?;
            (RunKey::derive(&base, &name, salt), Some(salt))
        }
        None => (RunKey::fresh()?, None),
    };
    crate::run_dir::prepare(&out, opts.force)?;
    std::fs::write(out.join(RunFile::SCENARIO), text).context("cannot write scenario.toml")?;
    key.save(&out.join(RunKey::FILE))?;
    let joined = match (&opts.hosts, named) {
        (Some(h), Some(named)) => Some(join_hosts(h, opts, n, named)?),
        _ => None,
    };

    let bus_id = RunBus {
        name: name.clone(),
        agents: n,
    };
    // A transport that panics (iceoryx2 asserts on damaged shared memory) ends the
    // run like any failure: the agents are stopped as the link is dropped, the run's
    // objects removed below, and the error says what the files hold.
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        drive(Plan {
            scenario,
            controller,
            out: &out,
            bus_id: &bus_id,
            key: &key,
            key_salt,
            health_timeout: deadline,
            wall_rate: opts.wall_rate,
            peers: peer_plane(scenario, opts),
            text,
            joined,
        })
    }))
    .unwrap_or_else(|panic| {
        let what = guard::panic_text(&*panic);
        let rows = std::fs::read_to_string(out.join("costs.csv"))
            .map_or(0, |t| t.lines().count().saturating_sub(1));
        Err(anyhow::anyhow!(
            "the run's transport failed ({what}); is its shared memory damaged? {} holds every completed step ({rows} rows in costs.csv); the agents were stopped",
            out.display()
        ))
    });
    // Whatever happened, nothing of the run may stay in shared memory.
    match clean_up_run(&bus_id) {
        Ok(c) if c.gave_up.is_some() => eprintln!(
            "run `{name}`: {}; its {} files were removed by name",
            c.gave_up.unwrap_or_default(),
            c.removed
        ),
        Ok(_) => {}
        Err(e) => eprintln!("run `{name}`: shared memory not cleaned: {e}"),
    }
    result.map(|s| (s, out))
}

/// How the agents of a run hand each other their peer messages: as `--peers` says,
/// else on boards when the run allows them (lockstep, one host), but for everyone
/// hearing everyone only up to [`BOARDS_EVERYONE_MAX`] agents. With queues each
/// recipient has a queue per sender it hears (or, when everyone hears everyone, one
/// multicast subscription whose every receive looks through all N - 1 senders'
/// connections) and each sender a port per recipient. Paired against queues (the same
/// binary, alternated), boards took a median 0.83 of the step time of `swarm-64` (5
/// pairs), 0.77 and 0.84 of that of 256 agents under its radius, 0.88 at N = 16 and
/// 0.97 at N = 4 with everyone hearing everyone (6 and 8 pairs); at N = 64 with
/// everyone hearing everyone 0.66 (5 pairs, against the commit before, whose auto
/// choice there was queues), once each agent opens its peers' boards in its start-up
/// rather than in the first step.
pub fn peer_plane(scenario: &Scenario, opts: &RunOptions) -> PeerPlane {
    if let Some(p) = opts.peers {
        return p;
    }
    let one_host_lockstep = opts.wall_rate.is_none() && opts.hosts.is_none();
    let everyone = scenario.discovery == Discovery::Everyone;
    if one_host_lockstep && !(everyone && scenario.agents() > BOARDS_EVERYONE_MAX) {
        PeerPlane::Board
    } else {
        PeerPlane::Queues
    }
}

/// The most agents for which everyone hearing everyone goes on boards by default: each
/// agent opens a reader on every other's board in its start-up, N (N - 1) in all. At
/// N = 64 the start-up took 0.65-1.0 s against 0.3-0.5 s on queues; at N = 256 (one
/// run of 30 steps each way) 11.2 s against 3.2 s, for a step loop of 2.65 s against
/// 5.87 s (its first step 0.16 s against 2.36 s).
pub const BOARDS_EVERYONE_MAX: usize = 64;

/// Checks the options of a run across hosts: a key, a count that fits the run, and a
/// `--place` that names one host per agent (its host names, if given).
fn check_hosts(
    h: &HostsOptions,
    opts: &RunOptions,
    agents: usize,
) -> Result<Option<std::collections::BTreeSet<String>>> {
    if opts.base_key.is_none() {
        bail!(
            "--hosts needs --key FILE: hosts prove they belong to the run with that key (make one with `coordinator key new FILE` and give it to every host)"
        );
    }
    if h.count == 0 {
        bail!("--hosts 0: give the number of hosts to wait for (at least 1)");
    }
    if h.count > agents {
        bail!(
            "--hosts {}: more hosts than the run's {agents} agents",
            h.count
        );
    }
    match &h.place {
        None => Ok(None),
        Some(place) => check_place(place, agents, h.count).map(Some),
    }
}

/// Listens for the run's hosts and waits until `h.count` have joined (only those
/// `named`, if given); the agents placed as `--place` says, or round-robin.
fn join_hosts(
    h: &HostsOptions,
    opts: &RunOptions,
    agents: usize,
    named: Option<std::collections::BTreeSet<String>>,
) -> Result<Joined> {
    let path = opts.base_key.as_ref().context("--hosts needs --key FILE")?;
    let base = RunKey::load(path).context("--key")?;
    let mut hosts =
        coverage_hosts::world::Hosts::listen(&h.listen, base, coverage_hosts::net::LEASE)?;
    eprintln!(
        "waiting for {} host(s) on {} (start `agent host --connect ENDPOINT --key FILE` on each)",
        h.count,
        h.listen.join(", ")
    );
    if let Some(names) = named {
        hosts.expect(names);
    }
    hosts.wait_for(h.count, h.wait, &h.listen[0])?;
    let placement = match &h.place {
        Some(place) => place.clone(),
        None => hosts.round_robin(agents),
    };
    Ok(Joined { hosts, placement })
}

/// What a run is, once its folder, name and key are made.
struct Plan<'a> {
    scenario: &'a Scenario,
    controller: Controller,
    out: &'a Path,
    bus_id: &'a RunBus,
    key: &'a RunKey,
    key_salt: Option<u64>,
    health_timeout: Duration,
    wall_rate: Option<f64>,
    peers: PeerPlane,
    /// The scenario's text (the run's `scenario.toml`).
    text: &'a str,
    joined: Option<Joined>,
}

/// The host names of `--place` (one per agent, `count` different ones).
fn check_place(
    place: &[String],
    agents: usize,
    count: usize,
) -> Result<std::collections::BTreeSet<String>> {
    if place.len() != agents {
        bail!(
            "--place: {} host names for the run's {agents} agents; give one per agent, in id order",
            place.len()
        );
    }
    for name in place {
        coverage_hosts::net::check_host_name(name).map_err(|e| anyhow::anyhow!("--place: {e}"))?;
    }
    let names: std::collections::BTreeSet<String> = place.iter().cloned().collect();
    if names.len() != count {
        bail!(
            "--place names {} hosts ({}) but --hosts is {count}",
            names.len(),
            names.iter().cloned().collect::<Vec<_>>().join(", ")
        );
    }
    Ok(names)
}

/// The run itself, between creating its services and removing them.
fn drive(plan: Plan<'_>) -> Result<Summary> {
    let Plan {
        scenario,
        controller,
        out,
        bus_id,
        key,
        key_salt,
        health_timeout,
        wall_rate,
        peers,
        text,
        joined,
    } = plan;
    let started = Instant::now();
    let n = bus_id.agents;
    let mut bus =
        CoordinatorBus::create(bus_id, key).context("cannot create the run's services")?;
    if peers == PeerPlane::Board {
        bus.create_boards()
            .context("cannot create the agents' boards")?;
    }
    tracing::info!(
        seconds = started.elapsed().as_secs_f64(),
        "services created"
    );
    // After the node: iceoryx2's termination handler exists, and ours chains to it.
    guard::install("coordinator");
    guard::watch_children();
    guard::Watchdog {
        grace: SIGNAL_GRACE,
        stuck: Some(STUCK),
        orphaned: None,
        every: Duration::from_millis(100),
    }
    .start();
    write_json_atomically(
        &out.join(RunFile::NAME),
        &RunFile {
            name: bus_id.name.clone(),
            agents: n,
            controller: controller.to_string(),
            coordinator_pid: std::process::id(),
            health_timeout_ms: health_timeout.as_millis() as u64,
            key_salt,
            transport: Transport::Iceoryx2 {
                coordinator_node: bus.node_id().to_string(),
            },
            clock: match wall_rate {
                None => RunClock::Lockstep,
                Some(rate_hz) => RunClock::Wall { rate_hz },
            },
            peers,
        },
    )?;
    let fleet = match joined {
        None => Fleet::new(agent_binary()?, out),
        Some(Joined {
            mut hosts,
            placement,
        }) => {
            let run_json = std::fs::read_to_string(out.join(RunFile::NAME))
                .context("cannot read back run.json")?;
            hosts.welcome(
                bus_id,
                key,
                key_salt.context("a run across hosts derives its key from --key")?,
                placement,
                run_json,
                text.to_string(),
                out.join("logs"),
            )?;
            tracing::info!(seconds = started.elapsed().as_secs_f64(), "hosts ready");
            // Agents are started through their hosts: no local agent binary needed.
            Fleet::new(PathBuf::from("agent"), out).with_hosts(hosts)
        }
    };
    let link = ProcessLink::new(bus, fleet, out.to_path_buf());
    let clock: Box<dyn Clock> = match wall_rate {
        None => Box::new(Lockstep {
            deadline: health_timeout,
        }),
        Some(rate) => Box::new(WallClock {
            period: Duration::from_secs_f64(1.0 / rate),
            health: health_timeout,
            start: None,
        }),
    };
    let mut stepper = WorldStepper::new(scenario, controller, link, clock);
    // The recorder computes the true costs, at low priority (see `recorder::Behind`).
    stepper.defer_costs();
    let rec = Recorder::create(out, scenario, true, true)?;
    if let Err(e) = stepper.start() {
        let _ = stepper.shut_down();
        return Err(e).context("the run could not start");
    }
    tracing::info!(seconds = started.elapsed().as_secs_f64(), "agents up");
    let bar = progress(scenario.steps, &controller.to_string());
    let mut lines =
        ProgressLines::new(scenario.steps, &format!("{} / {controller}", scenario.name));
    let cpu_before = crate::cpu::Before::read(&stepper.link().local_agent_pids());
    let stepping = Instant::now();
    let mut failure = None;
    let mut interrupted = false;
    // The files are written beside the step loop (see `Behind`).
    let behind = Behind::start(rec)?;
    let mut events = 0;
    let mut refused_events = Vec::new();
    let mut first_step = None;
    while !stepper.is_done() {
        match stepper.step() {
            Ok(r) => {
                first_step.get_or_insert_with(|| stepping.elapsed().as_secs_f64());
                let step = r.step;
                events += r.events.len();
                if let Err(refused) = behind.record(r) {
                    // The writer failed: this step's events (its kills and restarts did
                    // happen) are still logged below, as an unfinished step's are.
                    refused_events = refused.events;
                    break;
                }
                bar.inc(1);
                lines.step(step + 1, events);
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
    let (mut rec, written) = behind.finish();
    if let Err(e) = written {
        // The writer's failure is about an earlier step than any of the loop's.
        failure = Some(e);
    }
    let step_seconds = stepping.elapsed().as_secs_f64();
    let startup_seconds = stepping.duration_since(started).as_secs_f64();
    let stepped = Instant::now();
    let cpu = cpu_before.summary(rec.agent_steps, rec.totals.steps, step_seconds);
    bar.finish_and_clear();
    // What the unfinished step had already changed (kills, restarts, joins) is logged.
    let mut pending = refused_events;
    pending.extend(stepper.take_pending_events());
    if let Err(e) = rec.record_events(&pending, None) {
        failure.get_or_insert(e);
    }
    // Stop the agents first, whatever happened; the first failure is the one told
    // (after a full disk every later write fails too).
    match stepper.shut_down() {
        Ok(killed) if !killed.is_empty() => {
            eprintln!("agent(s) {killed:?} did not stop within 2 s of the end and were killed")
        }
        Ok(_) => {}
        Err(e) => {
            failure.get_or_insert(e.into());
        }
    }
    let stats = stepper.link().stats();
    let hosts = stepper
        .link()
        .hosts()
        .and_then(crate::output::HostsSummary::of);
    if let Err(e) = rec.finish_traffic(stats) {
        failure.get_or_insert(e);
    }
    if let Some(e) = failure {
        return Err(e);
    }
    let f = stepper.final_state()?;
    // The scenario's network faults and those added live.
    let network_faults = stepper.network().faults.len();
    let wall_report = stepper.wall_report();
    // Every agent process is gone (the fleet reaped or killed each one), and the run's
    // objects go by name, in one listing of /dev/shm. iceoryx2's own tear-down of the
    // coordinator's node is skipped (the link is forgotten, not dropped): with the
    // agents' nodes gone unannounced it would clean each dead node's ports from every
    // service, minutes at 256 agents.
    std::mem::forget(stepper);
    let removed = coverage_ipc::bus::remove_run_objects(bus_id);
    let shutdown_seconds = stepped.elapsed().as_secs_f64();
    tracing::debug!(removed, shutdown_seconds, "run objects removed");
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
    summary.first_step_seconds = first_step;
    summary.startup_seconds = Some(startup_seconds);
    summary.shutdown_seconds = Some(shutdown_seconds);
    summary.cpu = Some(cpu);
    summary.steps = scenario.steps;
    summary.traffic = rec
        .traffic
        .as_ref()
        .map(|t| crate::output::TrafficSummary::of(&t.totals));
    rec.degraded.damaged_memory_pages = guard::damaged_pages();
    summary.stale_commands = stats.stale_commands;
    summary.malformed_reports = stats.malformed_reports;
    summary.stale_reports = stats.stale_reports;
    summary.network_faults = network_faults;
    summary.hosts = hosts;
    summary.peers = Some(peers.name().to_string());
    rec.judge(&mut summary);
    if let Some(wall) = wall_report {
        // Not a replay of anything: there is nothing for it to be exact against.
        summary.exact = None;
        summary.clock = "wall".into();
        summary.wall = Some(wall);
    }
    finish_run(out, scenario, &controller.to_string(), &rec, &mut summary)?;
    if interrupted {
        let done = match steps_done {
            0 => "before step 0 completed".to_string(),
            n => format!(
                "after step {} ({n} of {} steps completed, the last row of costs.csv)",
                n - 1,
                scenario.steps
            ),
        };
        bail!(
            "interrupted {done}; files in {} hold every completed step",
            out.display()
        );
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options() -> RunOptions {
        RunOptions {
            controller: None,
            out: None,
            force: false,
            health_timeout: Duration::from_secs(1),
            base_key: None,
            wall_rate: None,
            hosts: None,
            peers: None,
        }
    }

    fn scenario(agents: usize, communication: &str) -> Scenario {
        let text = format!(
            "steps = 5\n[agents]\ncount = {agents}\nplacement = \"random\"\n{communication}"
        );
        Scenario::parse(&text, Path::new("test.toml")).unwrap()
    }

    /// Boards by default in lockstep on one host; with everyone hearing everyone only
    /// up to `BOARDS_EVERYONE_MAX` agents (each opens every other's board); queues on
    /// the wall clock, and whatever `--peers` says.
    #[test]
    fn peers_go_on_boards_where_the_run_allows_and_the_opens_stay_few() {
        let radius = "[communication]\nradius = 0.6\n";
        let most = BOARDS_EVERYONE_MAX;
        for (agents, comm, want) in [
            (4, "", PeerPlane::Board),
            (most, "", PeerPlane::Board),
            (most + 1, "", PeerPlane::Queues),
            (most + 1, radius, PeerPlane::Board),
        ] {
            let s = scenario(agents, comm);
            assert_eq!(
                peer_plane(&s, &options()),
                want,
                "{agents} agents, {comm:?}"
            );
        }
        let s = scenario(4, "");
        let wall = RunOptions {
            wall_rate: Some(30.0),
            ..options()
        };
        assert_eq!(peer_plane(&s, &wall), PeerPlane::Queues);
        let asked = RunOptions {
            peers: Some(PeerPlane::Board),
            ..options()
        };
        assert_eq!(
            peer_plane(&scenario(most + 1, ""), &asked),
            PeerPlane::Board
        );
    }
}
