//! One agent process in a distributed run: the transport loop around
//! `coverage_core::agent::AgentCore`, the same per-agent code the reference engine steps.
//!
//! Per tick: wait for the coordinator's tick (own pose, reading, and the agents it is
//! linked to), send the state to each linked agent, collect theirs, run the
//! controller's rounds (each a send and a collect, skipping peers already silent this
//! tick), then send the step's traffic report and the command. Every wait has a
//! deadline; the loop ends on a stop tick, on SIGINT/SIGTERM, when the coordinator is
//! gone, or when the run has moved on to a newer incarnation of this agent.

use anyhow::{Context, Result};
use coverage_core::agent::OwnPose;
use coverage_core::agent::{AgentCore, Reading, RoundMsg, StateMsg};
use coverage_core::barrier::Safety;
use coverage_core::controller::Controller;
use coverage_core::geom::{Mat2, Vec2};
use coverage_core::kcf::{FilterInfo, Measurement};
use coverage_core::target::TargetBelief;
use coverage_ipc::bus::{
    AgentBus, BusError, CMD_COMMAND, CMD_READY, CommandMsg, FLAG_BARRIER_FALLBACK,
    FLAG_BARRIER_FILTERED, FLAG_CELL_CERTAIN, FLAG_CONVERGED, FLAG_ESTIMATE, FLAG_UNICYCLE,
    PEER_ROUND, PEER_STATE, PeerMsg, PeerRoute, READING_NONE, READING_SENSOR, RunBus, TickEvent,
    clean_up_run,
};
use coverage_ipc::runfile::RunFile;
use coverage_sim::scenario::Scenario;
use std::path::Path;
use std::time::{Duration, Instant};

/// How long without a tick before the agent checks the coordinator is alive.
const TICK_PATIENCE: Duration = Duration::from_millis(250);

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
    let controller: Controller = file.controller.parse()?;
    let mut core = AgentCore::new(id, scenario.agent_config(controller));
    let bus_id = RunBus {
        name: file.name.clone(),
        agents: file.agents,
    };
    let parent = spawned.then(std::os::unix::process::parent_id);
    // Without a radius every agent talks to every other: multicast, and connect to all
    // of them before the first step. With one, unicast to the linked agents, connecting
    // as neighbours appear.
    let route = match scenario.comm_radius {
        None => PeerRoute::Multicast,
        Some(_) => PeerRoute::Unicast,
    };
    let Some(coordinator_node) = file.coordinator_node() else {
        anyhow::bail!(
            "agent {id}: {}: `coordinator_node` is not a node id: {:?}",
            dir.join(RunFile::NAME).display(),
            file.coordinator_node
        );
    };
    let bus = AgentBus::open(
        &bus_id,
        id,
        incarnation,
        Some(coordinator_node),
        parent,
        scenario.arena,
        controller.rounds(),
        route,
    );
    let bus = match bus {
        Ok(b) => b,
        Err(e) => {
            // The run is over (or was never started): opening made a node under its
            // prefix, so leave nothing behind.
            let _ = clean_up_run(&bus_id);
            return Err(e).with_context(|| format!("agent {id}: cannot join run `{}`", file.name));
        }
    };
    let round_timeout = Duration::from_millis(file.round_timeout_ms);
    if route == PeerRoute::Multicast {
        bus.open_outboxes(0..file.agents)?;
    }
    bus.send_command(
        CommandMsg {
            header: bus.header(0),
            kind: CMD_READY,
            pid: std::process::id(),
            ..Default::default()
        },
        &[],
        &[],
    )?;
    let mut last = None;
    let mut early = Vec::new();
    loop {
        let tick = match bus.wait_tick(last, TICK_PATIENCE) {
            Ok(TickEvent::Step(t)) => *t,
            Ok(TickEvent::Stop) => return Ok(Exit::Stopped),
            Err(BusError::Terminated) => return Ok(Exit::Terminated),
            Err(BusError::CoordinatorGone(_)) => return Ok(gone(bus, &bus_id)),
            Err(e) => return Err(e).with_context(|| format!("agent {id}")),
        };
        let n = tick.header.tick;
        last = Some(n);
        match step(&bus, &mut core, &tick, round_timeout, &mut early) {
            Ok(()) => {}
            Err(BusError::Terminated) => return Ok(Exit::Terminated),
            Err(BusError::CoordinatorGone(_)) => return Ok(gone(bus, &bus_id)),
            Err(e) => return Err(e).with_context(|| format!("agent {id}: tick {n}")),
        }
    }
}

/// The coordinator died without cleaning up: leave the bus, and let the last agent
/// out remove what is left of the run (the others are still in it and say so).
fn gone(bus: AgentBus, run: &RunBus) -> Exit {
    drop(bus);
    for _ in 0..10 {
        match clean_up_run(run) {
            Ok(0) | Err(_) => break,
            Ok(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    }
    Exit::CoordinatorGone
}

fn belief(t: &coverage_ipc::bus::TickMsg) -> TargetBelief {
    let m = |a: [f64; 4]| Mat2::new(a[0], a[1], a[2], a[3]);
    TargetBelief {
        position: Vec2::new(t.target[0], t.target[1]),
        velocity: Vec2::new(t.target_velocity[0], t.target_velocity[1]),
        cov: m(t.cov),
        cov_rate: m(t.cov_rate),
    }
}

fn step(
    bus: &AgentBus,
    core: &mut AgentCore,
    tick: &coverage_ipc::bus::TickMsg,
    round_timeout: Duration,
    early: &mut Vec<PeerMsg>,
) -> Result<(), BusError> {
    let n = tick.header.tick;
    let me = core.id();
    let own = OwnPose {
        point: Vec2::new(tick.pose[0], tick.pose[1]),
        heading: tick.pose[2],
    };
    let agents = bus.agents();
    let linked = |j: usize| j != me && j < agents && tick.is_linked(j);
    // Whom this agent sends to this tick (every linked agent, so what it sent to j is
    // what j could receive), and whom it waits for: a peer silent in one phase is not
    // waited for in the later ones.
    let peers: Vec<usize> = tick
        .linked(agents)
        .into_iter()
        .filter(|&j| j != me)
        .collect();
    let mut talk = peers.clone();
    let reading = match tick.reading {
        READING_SENSOR => Reading::Sensor(Some(Measurement {
            z: Vec2::new(tick.z[0], tick.z[1]),
            r: Mat2::new(tick.r[0], tick.r[1], tick.r[2], tick.r[3]),
        })),
        READING_NONE => Reading::Sensor(None),
        _ => Reading::Told(belief(tick)),
    };
    let failed = |e: coverage_core::agent::AgentError| BusError::Ipc(format!("agent step: {e}"));
    let state = core.begin_step(own, &reading).map_err(failed)?;
    let msg = PeerMsg {
        header: bus.header(n),
        kind: PEER_STATE,
        round: 0,
        value: [state.position.x, state.position.y],
        has_filter: u32::from(state.filter.is_some()),
        filter: state.filter.map_or([0.0; 24], |f| f.to_array()),
        ..Default::default()
    };
    bus.send_peers(&peers, msg)?;
    let heard = bus.collect_peers(
        n,
        PEER_STATE,
        0,
        &talk,
        &linked,
        Instant::now() + round_timeout,
        early,
    )?;
    talk.retain(|&j| heard.iter().any(|m| m.header.sender as usize == j));
    let states: Vec<StateMsg> = heard
        .iter()
        .map(|m| StateMsg {
            sender: m.header.sender as usize,
            position: Vec2::new(m.value[0], m.value[1]),
            filter: (m.has_filter != 0).then(|| FilterInfo::from_array(&m.filter)),
        })
        .collect();
    let mut next = core.receive_states(&states).map_err(failed)?;
    while let Some(m) = next {
        let msg = PeerMsg {
            header: bus.header(n),
            kind: PEER_ROUND,
            round: m.round,
            value: [m.value.x, m.value.y],
            ..Default::default()
        };
        bus.send_peers(&peers, msg)?;
        let heard = bus.collect_peers(
            n,
            PEER_ROUND,
            m.round,
            &talk,
            &linked,
            Instant::now() + round_timeout,
            early,
        )?;
        talk.retain(|&j| heard.iter().any(|p| p.header.sender as usize == j));
        let rounds: Vec<RoundMsg> = heard
            .iter()
            .map(|p| RoundMsg {
                sender: p.header.sender as usize,
                round: p.round,
                value: Vec2::new(p.value[0], p.value[1]),
            })
            .collect();
        next = core.receive_round(&rounds).map_err(failed)?;
    }
    let command = core.command().map_err(failed)?;
    let report = core.report().expect("a complete step has a report");
    let i = &report.integrals;
    let d = core.dropped();
    let mut flags = 0;
    if report.cell_certain {
        flags |= FLAG_CELL_CERTAIN;
    }
    if i.converged {
        flags |= FLAG_CONVERGED;
    }
    if command.unicycle.is_some() {
        flags |= FLAG_UNICYCLE;
    }
    match report.safety {
        Some(Safety::Filtered(_)) => flags |= FLAG_BARRIER_FILTERED,
        Some(Safety::Fallback) => flags |= FLAG_BARRIER_FALLBACK,
        _ => {}
    }
    let wheels = command.unicycle.map_or([0.0; 2], |(v, w)| [v, w]);
    if report.estimate.is_some() {
        flags |= FLAG_ESTIMATE;
    }
    let estimate = report
        .estimate
        .map_or([0.0; 2], |e| [e.position().x, e.position().y]);
    let dropped = bus.dropped_this_step() as usize
        + d.non_finite
        + d.wrong_round
        + d.unknown_sender
        + d.duplicate;
    bus.send_command(
        CommandMsg {
            header: bus.header(n),
            kind: CMD_COMMAND,
            neighbours: report.cell.neighbours().len() as u32,
            heard: report.heard as u32,
            flags,
            dropped: dropped as u32,
            pid: std::process::id(),
            command: [command.velocity.x, command.velocity.y],
            wheels,
            u: [report.u.x, report.u.y],
            mass: i.mass,
            centroid: [i.centroid.x, i.centroid.y],
            cost: i.cost,
            mass_rate: i.mass_rate,
            centroid_rate: [i.centroid_rate.x, i.centroid_rate.y],
            quadrature_error: i.area_error.max(i.edge_error),
            estimate,
        },
        &report.lost,
        &report.rejoined,
    )
}
