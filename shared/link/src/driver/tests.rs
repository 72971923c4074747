//! The driver's tests (the in-memory link's and the wall clock's use its helpers).

use super::*;
use crate::netfault::{FaultKind, NetFault};
use coverage_core::agent::{AgentConfig, Estimation, OwnPose};
use coverage_core::controller::Controller;
use coverage_core::geom::{Mat2, Vec2};
use coverage_core::quadrature::Tolerance;
use coverage_core::target::TargetBelief;
use std::collections::VecDeque;

/// An agent in the Robotarium arena, told the target, under `controller` (the
/// in-memory link's tests use it too).
pub(crate) fn config(controller: Controller) -> AgentConfig {
    AgentConfig {
        arena: Arena::ROBOTARIUM,
        controller,
        gain: 0.9,
        v_max: 0.2,
        density_height: 1.0,
        density_floor: 1e-5,
        tolerance: Tolerance::default(),
        discovery: coverage_core::discovery::Discovery::Everyone,
        estimation: Estimation::Told,
        safety: None,
        projection: None,
        dt: 0.033,
    }
}

fn driver(id: AgentId, controller: Controller) -> AgentDriver {
    faulty_driver(id, controller, NetFaults::default())
}

fn faulty_driver(id: AgentId, controller: Controller, network: NetFaults) -> AgentDriver {
    driver_of(id, config(controller), network)
}

/// Agent `id` of 4 with `config`, under `network`, counting its traffic.
fn driver_of(id: AgentId, config: AgentConfig, network: NetFaults) -> AgentDriver {
    AgentDriver::new(
        DriverConfig {
            id,
            incarnation: 0,
            pid: 0,
            agents: 4,
            arena: Arena::ROBOTARIUM,
            count_traffic: true,
            network: std::sync::Arc::new(network),
        },
        AgentCore::new(id, config),
    )
}

/// `kind` on every message from `from` to agent 0 in steps `steps`.
fn from_to_0(kind: FaultKind, from: AgentId, steps: [u64; 2], ticks: u32) -> NetFaults {
    NetFaults {
        seed: 1,
        faults: vec![NetFault {
            kind,
            from: Some(vec![from]),
            to: Some(vec![0]),
            steps,
            ticks,
            jitter: 0,
            probability: 1.0,
            symmetric: false,
        }],
    }
}

pub(crate) fn tick(step: u64, me: AgentId, incarnation: u32) -> Tick {
    Tick {
        step,
        t: 0.0,
        pose: OwnPose {
            point: Vec2::new(-1.0 + 0.5 * me as f64, 0.1 * me as f64),
            heading: 0.0,
        },
        reading: Reading::Told(TargetBelief {
            position: Vec2::new(1.2, 0.0),
            velocity: Vec2::zeros(),
            cov: Mat2::identity() * 0.05,
            cov_rate: Mat2::zeros(),
        }),
        linked: (0..4).filter(|&j| j != me).collect(),
        range: None,
        incarnation,
        pid: 0,
        newest_incarnation: 3,
        network_epoch: 0,
        network: None,
    }
}

pub(crate) fn state(sender: AgentId, step: u64) -> PeerMessage {
    PeerMessage {
        step,
        incarnation: 0,
        body: PeerBody::State(std::sync::Arc::new(StateMsg {
            sender,
            position: Vec2::new(-1.0 + 0.5 * sender as f64, 0.1 * sender as f64),
            filter: None,
        })),
    }
}

/// A link fed by a script; what is sent is recorded. Returns `None` when the script
/// is used up, as the in-memory link does when its queues are empty.
#[derive(Default)]
pub(crate) struct Script {
    pub(crate) inbound: VecDeque<Inbound>,
    pub(crate) peers: Vec<(Vec<AgentId>, PeerMessage)>,
    pub(crate) world: Vec<FromAgent>,
}

impl AgentLink for Script {
    fn send_peers(&mut self, to: &[AgentId], msg: &PeerMessage) -> Result<(), LinkError> {
        self.peers.push((to.to_vec(), msg.clone()));
        Ok(())
    }
    fn send_world(&mut self, msg: &FromAgent) -> Result<(), LinkError> {
        self.world.push(msg.clone());
        Ok(())
    }
    fn recv(&mut self, _wait: Wait<'_>) -> Result<Option<Inbound>, LinkError> {
        Ok(self.inbound.pop_front())
    }
    fn wire_size(&self, _kind: Kind) -> usize {
        10
    }
}

pub(crate) fn world(t: Tick) -> Inbound {
    Inbound::World(ToAgent::Tick(Box::new(t)), 10)
}

#[test]
fn a_step_closes_when_every_linked_peer_is_heard_and_not_before() {
    let mut d = driver(0, Controller::Lloyd);
    let mut link = Script::default();
    link.inbound.extend([
        world(tick(0, 0, 0)),
        Inbound::Peer(state(1, 0), 10),
        Inbound::Peer(state(2, 0), 10),
    ]);
    advance(&mut d, &mut link).unwrap();
    assert_eq!(link.peers.len(), 1, "the state went out once");
    assert_eq!(link.peers[0].0, vec![1, 2, 3]);
    assert!(link.world.is_empty(), "agent 3 is still awaited");
    assert_eq!(
        d.wait(),
        Wait::Peers {
            step: 0,
            phase: 0,
            expected: &[3]
        }
    );
    link.inbound.push_back(Inbound::Peer(state(3, 0), 10));
    advance(&mut d, &mut link).unwrap();
    let [FromAgent::Output(out)] = link.world.as_slice() else {
        panic!("one output: {:?}", link.world);
    };
    assert_eq!(out.report.heard, 3);
    let t = out.traffic.as_ref().unwrap();
    assert_eq!(t.sent_total(Some(Kind::State)).messages, 3);
    assert_eq!(t.received_total(Some(Kind::State)).messages, 3);
    assert_eq!(t.sent_total(Some(Kind::Command)).bytes, 10);
    assert!(d.is_idle());
}

#[test]
fn a_peer_the_link_calls_gone_is_not_waited_for_in_later_phases() {
    let mut d = driver(0, Controller::TvdD(2));
    let mut link = Script::default();
    link.inbound.extend([
        world(tick(0, 0, 0)),
        Inbound::Peer(state(1, 0), 10),
        Inbound::Peer(state(2, 0), 10),
        Inbound::Gone(vec![3]),
    ]);
    advance(&mut d, &mut link).unwrap();
    // Round 0 goes to every linked agent, but only 1 and 2 are awaited.
    assert_eq!(link.peers.len(), 2);
    assert_eq!(link.peers[1].0, vec![1, 2, 3]);
    assert_eq!(
        d.wait(),
        Wait::Peers {
            step: 0,
            phase: 1,
            expected: &[1, 2]
        }
    );
}

/// A script of agent `me`'s tick of `step` and every other agent's state of it.
fn every_state_in(me: AgentId, step: u64) -> Script {
    let mut link = Script::default();
    link.inbound.push_back(world(tick(step, me, 0)));
    for j in (0..4).filter(|&j| j != me) {
        link.inbound.push_back(Inbound::Peer(state(j, step), 10));
    }
    link
}

fn round(sender: AgentId, step: u64, r: u32) -> PeerMessage {
    PeerMessage {
        step,
        incarnation: 0,
        body: PeerBody::Round(RoundMsg {
            sender,
            round: r,
            value: Vec2::new(0.01, 0.0),
        }),
    }
}

#[test]
fn with_every_state_in_the_rounds_go_to_the_voronoi_neighbours_alone() {
    // The four sites lie nearly on a line: agent 1's cell borders 0 and 2 only.
    let mut d = driver(1, Controller::TvdD(2));
    let mut link = every_state_in(1, 0);
    advance(&mut d, &mut link).unwrap();
    assert_eq!(link.peers[0].0, vec![0, 2, 3], "the state goes to everyone");
    assert_eq!(link.peers[1].0, vec![0, 2], "round 0 to the neighbours");
    assert_eq!(
        d.wait(),
        Wait::Peers {
            step: 0,
            phase: 1,
            expected: &[0, 2]
        }
    );
    link.inbound.extend([
        Inbound::Peer(round(0, 0, 0), 10),
        Inbound::Peer(round(2, 0, 0), 10),
    ]);
    advance(&mut d, &mut link).unwrap();
    assert_eq!(link.peers[2].0, vec![0, 2], "round 1 too");
    link.inbound.extend([
        Inbound::Peer(round(2, 0, 1), 10),
        Inbound::Peer(round(0, 0, 1), 10),
    ]);
    advance(&mut d, &mut link).unwrap();
    let out = output(&link);
    let t = out.traffic.as_ref().unwrap();
    assert_eq!(t.sent_total(Some(Kind::Round)).messages, 4);
    assert_eq!(t.received_total(Some(Kind::Round)).messages, 4);
    assert!(t.dropped.is_empty(), "{:?}", t.dropped);
    assert!(d.is_idle());
}

#[test]
fn under_a_radius_with_every_state_in_the_rounds_go_to_the_pairs_that_use_them() {
    // Radius 1.1 m: agent 1 hears 0, 2 and 3; agent 2 stands on the midpoint of 1 and
    // 3 and takes their whole bisector, so 1 and 3, though linked, are no pair.
    let mut config = config(Controller::TvdD(1));
    config.discovery = coverage_core::discovery::Discovery::Radius(1.1);
    let mut d = driver_of(1, config, NetFaults::default());
    let mut link = every_state_in(1, 0);
    advance(&mut d, &mut link).unwrap();
    assert_eq!(
        link.peers[0].0,
        vec![0, 2, 3],
        "the state goes to every linked agent"
    );
    assert_eq!(link.peers[1].0, vec![0, 2], "the round to the pairs");
    link.inbound.extend([
        Inbound::Peer(round(2, 0, 0), 10),
        Inbound::Peer(round(0, 0, 0), 10),
    ]);
    advance(&mut d, &mut link).unwrap();
    let t = output(&link).traffic.as_ref().unwrap();
    assert_eq!(t.sent_total(Some(Kind::Round)).messages, 2);
    assert!(d.is_idle());
}

#[test]
fn under_network_faults_the_rounds_go_to_every_linked_agent() {
    // A fault that touches nobody here still makes the two ends' pictures unsure.
    let faults = from_to_0(FaultKind::Loss, 3, [100, 200], 0);
    let mut d = faulty_driver(1, Controller::TvdD(1), faults);
    let mut link = every_state_in(1, 0);
    advance(&mut d, &mut link).unwrap();
    assert_eq!(link.peers[1].0, vec![0, 2, 3]);
}

/// The output of the one step `link` closed.
fn output(link: &Script) -> &StepOutput {
    let Some(FromAgent::Output(out)) = link.world.last() else {
        panic!("the step closed: {:?}", link.world);
    };
    out
}

#[test]
fn a_message_lost_by_a_network_fault_is_known_lost_not_waited_for() {
    let mut d = faulty_driver(
        0,
        Controller::Lloyd,
        from_to_0(FaultKind::Partition, 2, [0, 5], 0),
    );
    let mut link = Script::default();
    link.inbound.extend([
        world(tick(0, 0, 0)),
        Inbound::Peer(state(1, 0), 10),
        Inbound::Peer(state(2, 0), 10),
        Inbound::Peer(state(3, 0), 10),
    ]);
    advance(&mut d, &mut link).unwrap();
    let out = output(&link);
    assert_eq!(out.report.heard, 2, "agent 2's state never arrived");
    let traffic = out.traffic.as_ref().unwrap();
    assert_eq!(traffic.dropped_by(DropReason::Injected), 1);
    assert!(out.lost.is_empty(), "a lost message is not a death");
}

#[test]
fn a_delayed_state_is_used_at_the_step_it_is_due_and_the_freshest_otherwise() {
    // Agent 1's states to agent 0 are 2 steps late from step 1 on.
    let mut d = faulty_driver(
        0,
        Controller::Lloyd,
        from_to_0(FaultKind::Delay, 1, [1, 10], 2),
    );
    let mut link = Script::default();
    let mut ages = Vec::new();
    for step in 0..5 {
        link.inbound.extend([
            world(tick(step, 0, 0)),
            Inbound::Peer(state(1, step), 10),
            Inbound::Peer(state(2, step), 10),
            Inbound::Peer(state(3, step), 10),
        ]);
        advance(&mut d, &mut link).unwrap();
        let out = output(&link);
        assert_eq!(out.step, step);
        assert_eq!(
            out.report.heard, 3,
            "step {step}: agent 1 is used, stale or not"
        );
        ages.push((out.report.state_age_max, out.report.cell_certain));
    }
    // Step 0 on time; steps 1 and 2 use step 0's state (ages 1, 2); from step 3 on
    // the state sent 2 steps before is due (age 2).
    assert_eq!(
        ages,
        vec![(0, true), (1, false), (2, false), (2, false), (2, false)]
    );
}

#[test]
fn a_tick_for_another_incarnation_stops_the_driver_naming_both() {
    let mut d = driver(1, Controller::Lloyd);
    let mut link = Script::default();
    link.inbound.push_back(world(tick(0, 1, 4)));
    let e = advance(&mut d, &mut link).unwrap_err();
    assert!(matches!(
        e,
        DriverError::Superseded {
            agent: 1,
            expected: 4,
            mine: 0,
            ..
        }
    ));
    assert_eq!(
        e.to_string(),
        "the run expects incarnation 4 of agent 1; this is incarnation 0"
    );
}

#[test]
fn peer_messages_are_judged_and_bad_ones_named() {
    let mut d = driver(0, Controller::TvdD(2));
    let mut link = every_state_in(0, 10);
    advance(&mut d, &mut link).unwrap();
    // Now collecting round 0 of step 10, from agent 0's one Voronoi neighbour (a
    // linked agent's round value is judged all the same).
    assert_eq!(
        d.wait(),
        Wait::Peers {
            step: 10,
            phase: 1,
            expected: &[1]
        }
    );
    let round = |sender, step, round, value: [f64; 2], incarnation| PeerMessage {
        step,
        incarnation,
        body: PeerBody::Round(RoundMsg {
            sender,
            round,
            value: Vec2::new(value[0], value[1]),
        }),
    };
    use DropReason::*;
    assert_eq!(d.judge(&round(1, 10, 0, [0.1, 0.2], 0)), Verdict::Use);
    assert_eq!(
        d.judge(&round(9, 10, 0, [0.1, 0.2], 0)),
        Verdict::Drop(UnknownSender)
    );
    assert_eq!(
        d.judge(&round(0, 10, 0, [0.1, 0.2], 0)),
        Verdict::Drop(UnknownSender)
    );
    assert_eq!(d.judge(&round(2, 9, 0, [0.1, 0.2], 0)), Verdict::Drop(Late));
    assert_eq!(
        d.judge(&round(2, 8, 0, [0.1, 0.2], 0)),
        Verdict::Drop(StaleTick)
    );
    assert_eq!(d.judge(&state(2, 10)), Verdict::Drop(Late));
    assert_eq!(d.judge(&round(2, 10, 1, [0.1, 0.2], 0)), Verdict::Later);
    assert_eq!(d.judge(&state(2, 11)), Verdict::Later);
    assert_eq!(d.judge(&state(2, 12)), Verdict::Drop(StaleTick));
    assert_eq!(d.judge(&state(2, u64::MAX)), Verdict::Drop(StaleTick));
    assert_eq!(
        d.judge(&round(2, 10, 2, [0.1, 0.2], 0)),
        Verdict::Drop(Malformed)
    );
    assert_eq!(
        d.judge(&round(2, 10, 0, [f64::NAN, 0.2], 0)),
        Verdict::Drop(NonFinite)
    );
    let mut far = state(2, 11);
    if let PeerBody::State(s) = &mut far.body {
        std::sync::Arc::make_mut(s).position = Vec2::new(5.0, 0.0);
    }
    assert_eq!(d.judge(&far), Verdict::Drop(OutsideArena));
    // No incarnation newer than the world's newest is taken: a forged one cannot
    // make the real sender's messages stale.
    for forged in [4, u32::MAX] {
        assert_eq!(
            d.judge(&round(2, 10, 0, [0.1, 0.2], forged)),
            Verdict::Drop(UnknownIncarnation)
        );
    }
    // A newer incarnation is taken and makes the older one stale.
    d.handle(Inbound::Peer(round(2, 10, 0, [0.1, 0.2], 3), 10), &mut link)
        .unwrap();
    assert_eq!(
        d.judge(&round(2, 10, 0, [0.1, 0.2], 2)),
        Verdict::Drop(StaleIncarnation)
    );
    assert_eq!(
        d.judge(&round(2, 10, 0, [0.1, 0.2], 3)),
        Verdict::Drop(Duplicate)
    );
}

#[test]
fn a_tick_that_contradicts_the_run_is_dropped_not_obeyed() {
    let mut d = driver(0, Controller::Lloyd);
    let mut link = Script::default();
    let mut sensor = tick(0, 0, 0);
    sensor.reading = Reading::Sensor(None);
    let mut far = tick(1_000_000, 0, 0);
    far.linked = vec![];
    let mut next = tick(1, 0, 0);
    next.linked = vec![];
    let mut first = tick(0, 0, 0);
    first.linked = vec![];
    link.inbound.extend([
        // A sensor reading for an agent that is told the target: dropped.
        world(sensor),
        world(first),
        // A tick a million steps ahead: dropped; the next one is taken.
        world(far),
        world(next),
    ]);
    advance(&mut d, &mut link).unwrap();
    assert_eq!(link.world.len(), 2, "steps 0 and 1 answered, nothing else");
    let FromAgent::Output(out) = &link.world[1] else {
        panic!("an output")
    };
    assert_eq!(out.step, 1);
    let t = out.traffic.as_ref().unwrap();
    assert_eq!(t.dropped_total(), 1, "the far tick, counted in step 1");
}

#[test]
fn a_linked_set_without_a_peer_makes_it_unlinked() {
    let mut d = driver(0, Controller::Lloyd);
    let mut link = Script::default();
    let mut t = tick(0, 0, 0);
    t.linked = vec![1, 2];
    link.inbound.push_back(world(t));
    advance(&mut d, &mut link).unwrap();
    assert_eq!(d.judge(&state(3, 0)), Verdict::Drop(DropReason::Unlinked));
}
