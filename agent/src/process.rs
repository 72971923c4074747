//! One agent process in a distributed run: the agent-side step driver
//! (`coverage_link::driver`, the same one the reference engine runs) on this agent's
//! iceoryx2 link; on the wall clock, the wall-clock driver (`coverage_link::wall`) at
//! the agent's own period. The loop ends on a stop tick, on SIGINT/SIGTERM, when the coordinator
//! is gone, or when the run addresses a newer incarnation of this agent.

use anyhow::{Context, Result};
use coverage_core::agent::AgentCore;
use coverage_core::controller::Controller;
use coverage_core::discovery::Discovery;
use coverage_ipc::bus::{AgentBus, AgentEndpoint, PeerRoute, RunBus, clean_up_run};
use coverage_ipc::guard;
use coverage_ipc::runfile::{PeerPlane, RunClock, RunFile};
use coverage_link::auth::RunKey;
use coverage_link::driver::{AgentDriver, DriverConfig, DriverError, advance};
use coverage_link::link::LinkError;
use coverage_link::wall::{Pacer, WallDriver, run_on_wall_clock};
use coverage_sim::scenario::Scenario;
use std::path::Path;
use std::time::Duration;

/// How long an agent may take to end by itself once its coordinator is gone, or after
/// SIGINT/SIGTERM, before its watchdog ends it (a wait inside the transport on a
/// damaged segment never ends by itself).
const ORPHAN_GRACE: Duration = Duration::from_secs(3);

/// How often an agent's watchdog looks (see `guard::Watchdog::every`). It is a
/// backstop: the step loop itself notices a gone coordinator and the signals. Every
/// 100 ms, 256 agents' watchdogs took 3.5% of a 256-agent run's samples.
const WATCHDOG_EVERY: Duration = Duration::from_millis(375);

/// How long a superseded agent stays on the bus before it leaves, so that the
/// coordinator, which drains its commands at least every wait slice (100 ms), has read
/// its READY.
const SUPERSEDED_LINGER: Duration = Duration::from_millis(300);

/// How the loop ended.
pub enum Exit {
    Stopped,
    Terminated,
    CoordinatorGone,
}

pub fn run(dir: &Path, id: usize, incarnation: u32, spawned: bool) -> Result<Exit> {
    let file = RunFile::load(dir)?;
    let scenario = Scenario::load(&dir.join(RunFile::SCENARIO))?;
    if id >= file.agents {
        anyhow::bail!(
            "agent {id}: run `{}` has only {} agents",
            file.name,
            file.agents
        );
    }
    // Without the run's key nothing this process sends is taken, nor anything it
    // receives believed: fail at the door.
    let key = RunKey::load(&dir.join(RunKey::FILE))
        .with_context(|| format!("agent {id}: cannot join run `{}`", file.name))?;
    let controller: Controller = file.controller.parse()?;
    let config = scenario.agent_config(controller);
    let run = RunBus {
        name: file.name.clone(),
        agents: file.agents,
    };
    let Some(coordinator_node) = file.coordinator_node() else {
        anyhow::bail!(
            "agent {id}: {}: the coordinator's node id does not parse",
            dir.join(RunFile::NAME).display(),
        );
    };
    // When everyone hears everyone: multicast (one publish reaches them all). With a
    // radius or adaptive discovery, unicast to the linked agents, connecting as
    // neighbours appear.
    // Or, when the run says so, on each agent's board (lockstep only: a board keeps
    // the newest message of each kind, which is all a lockstep phase needs).
    let route = match (file.peers, scenario.discovery) {
        (PeerPlane::Board, _) => {
            if file.clock != RunClock::Lockstep {
                anyhow::bail!(
                    "agent {id}: {}: peer messages on boards need a lockstep run, and this one is on the wall clock",
                    dir.join(RunFile::NAME).display(),
                );
            }
            PeerRoute::Board
        }
        (PeerPlane::Queues, Discovery::Everyone) => PeerRoute::Multicast,
        (PeerPlane::Queues, Discovery::Radius(_) | Discovery::Adaptive { .. }) => {
            PeerRoute::Unicast
        }
    };
    let endpoint = AgentEndpoint {
        id,
        incarnation,
        coordinator_node,
        parent: spawned.then(std::os::unix::process::parent_id),
        route,
        key,
        network_file: Some(dir.join(RunFile::NETWORK)),
    };
    let mut link = match AgentBus::open(&run, &endpoint) {
        Ok(b) => b,
        Err(e) => {
            // The run is over (or was never started): opening made a node under its
            // prefix, so leave nothing behind.
            let _ = clean_up_run(&run);
            // Opening fails when the run's services are gone: say that in words.
            let live = crate::coordinator_pid_alive(file.coordinator_pid);
            let why = if live {
                format!("agent {id}: cannot join run `{}`", file.name)
            } else {
                format!(
                    "agent {id}: cannot join run `{}`: it is not live (its coordinator, pid {}, is gone)",
                    file.name, file.coordinator_pid
                )
            };
            return Err(e).context(why);
        }
    };
    // After the node: iceoryx2's termination handler exists, and ours chains to it.
    guard::install(&format!("agent {id}"));
    let coordinator_pid = file.coordinator_pid;
    let parent = endpoint.parent;
    guard::Watchdog {
        grace: ORPHAN_GRACE,
        stuck: None,
        orphaned: Some(Box::new(move || match parent {
            Some(p) => std::os::unix::process::parent_id() != p,
            None => !crate::coordinator_pid_alive(coordinator_pid),
        })),
        every: WATCHDOG_EVERY,
    }
    .start();
    if scenario.discovery == Discovery::Everyone {
        // Everyone hears everyone from the first step: open the peers' boards now, in
        // the start-up, not one by one in the first step.
        link.open_boards_of((0..file.agents).filter(|&j| j != id))
            .with_context(|| format!("agent {id}: cannot open its peers' boards"))?;
    }
    link.announce()?;
    tracing::info!(agent = id, incarnation, run = %file.name, "joined");
    let driver_config = DriverConfig {
        id,
        incarnation,
        pid: std::process::id(),
        agents: file.agents,
        arena: config.arena,
        count_traffic: true,
        network: std::sync::Arc::new(scenario.faults.network.clone()),
    };
    let ended = match file.clock {
        RunClock::Lockstep => {
            let mut driver = AgentDriver::new(driver_config, AgentCore::new(id, config));
            advance(&mut driver, &mut link).map(|_| ())
        }
        RunClock::Wall { rate_hz } => {
            let timing = scenario.timing.agents[id];
            // The bound is wall time; the world's steps come at `rate_hz`.
            let silence = (scenario.timing.silence * rate_hz).floor() as u64;
            let mut driver = WallDriver::new(
                driver_config,
                AgentCore::new(id, config),
                scenario.dt,
                silence,
            );
            let mut pacer = Pacer::new(timing, scenario.seed, id, std::time::Instant::now());
            tracing::info!(
                agent = id,
                period_ms = timing.period * 1e3,
                jitter_ms = timing.jitter * 1e3,
                skew = timing.skew,
                "on the wall clock"
            );
            let ended = run_on_wall_clock(&mut driver, &mut link, &mut pacer);
            if pacer.overruns > 0 {
                tracing::warn!(
                    agent = id,
                    overruns = pacer.overruns,
                    "turns skipped: the agent was still busy when they came"
                );
            }
            ended
        }
    };
    match ended {
        Ok(()) => {
            // The run is over and its coordinator removes every object of it by name
            // once all agents are gone: leaving without iceoryx2's own tear-down of
            // this node (a scan of every service it used, contended by every other
            // agent doing the same) is what lets a large swarm stop in time.
            std::mem::forget(link);
            Ok(Exit::Stopped)
        }
        Err(e @ DriverError::Superseded { .. }) => {
            // Another incarnation is the run's. The coordinator reads this process's
            // READY, and logs the refusal, only while its publisher is up: one that
            // left within a millisecond of it could leave no trace.
            std::thread::sleep(SUPERSEDED_LINGER);
            drop(link);
            Err(e.into())
        }
        Err(DriverError::Link(LinkError::Terminated)) => Ok(Exit::Terminated),
        Err(DriverError::Link(LinkError::CoordinatorGone(_))) => Ok(gone(link, &run)),
        // The agent's own errors name it already; a transport's does not.
        Err(e @ DriverError::Link(_)) => Err(e).with_context(|| format!("agent {id}")),
        Err(e) => Err(e.into()),
    }
}

/// The coordinator died without cleaning up: leave the bus, and let the last agent
/// out remove what is left of the run (the others are still in it and say so).
fn gone(link: AgentBus, run: &RunBus) -> Exit {
    drop(link);
    for _ in 0..10 {
        match clean_up_run(run) {
            Ok(c) if c.alive > 0 && c.gave_up.is_none() => {
                std::thread::sleep(Duration::from_millis(50))
            }
            Ok(_) | Err(_) => break,
        }
    }
    Exit::CoordinatorGone
}
