//! The agent side of the wall clock (`coordinator run --clock wall`): no barrier
//! anywhere. Each agent runs its own loop at its own period ([`Pacer`]: the scenario's
//! `[timing]`, with a seeded jitter and a clock skew); at each turn it takes what came
//! since the last one ([`WallDriver::handle`]) and acts on the freshest it has
//! ([`WallDriver::turn`]).
//!
//! Contract of a turn: with a tick newer than the one it last acted on, the agent
//! begins a step from that tick (its own pose and reading; the time since the tick it
//! last acted on is its step length, so an agent slower than the physics predicts over
//! the ticks it skipped), sends its state to the tick's linked agents, builds its cell
//! from the freshest state it has of each linked peer not gone, runs each of its
//! controller's rounds on the freshest round values it has (sending its own), and sends
//! the world its command for the tick's step. Without a new tick it does nothing: its
//! own pose is what it last acted on. A peer's state or round value older than the
//! silence bound (`[timing] silence_ms`) is not used: the core then presumes the peer
//! gone ("heard last step, silent now"), which the world logs as `lost`, apart from
//! any message loss. Every message is judged as in lockstep except for its step (a
//! peer's loop is its own): what is dropped is counted by reason, a message older than
//! what the receiver has of its sender is `late`. The ages of the states used (in
//! physics steps) go in the step's report, and a cell built on a state older than the
//! tick is not certain. Network faults are lockstep's ([`crate::netfault`] decides by
//! step and phase); the wall clock does not take them.

use crate::driver::{
    DriverConfig, DriverError, Fresh, body_phase, keep_fresher, linked_of, send_counted,
    tick_is_well_formed,
};
use crate::link::{AgentLink, Inbound, Wait};
use crate::proto::{
    AgentId, COORDINATOR, FromAgent, PeerBody, PeerMessage, StepOutput, StepReport, Tick, ToAgent,
};
use crate::traffic::{DropReason, Kind, TrafficCounter};
use coverage_core::agent::{AgentCore, Reading, RoundMsg, StateMsg};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How one agent paces its loop on the wall clock.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AgentTiming {
    /// The loop's period on the agent's own clock (s).
    pub period: f64,
    /// A seeded extra delay of each turn, uniform in `[0, jitter]` (s).
    pub jitter: f64,
    /// The agent's clock runs `1 + skew` times as fast as the wall: its real period
    /// is `period / (1 + skew)`.
    pub skew: f64,
}

/// When an agent's loop turns: at `start + k * period / (1 + skew)` plus a seeded
/// jitter; a turn it is too late for is skipped, never run twice in a row to catch up.
#[derive(Debug, Clone)]
pub struct Pacer {
    start: Instant,
    period: Duration,
    jitter: f64,
    seed: u64,
    k: u64,
    /// Turns skipped because the agent was still busy when they came.
    pub overruns: u64,
}

impl Pacer {
    pub fn new(timing: AgentTiming, seed: u64, agent: AgentId, start: Instant) -> Pacer {
        Pacer {
            start,
            period: Duration::from_secs_f64(timing.period / (1.0 + timing.skew)),
            jitter: timing.jitter,
            seed: coverage_core::seed::splitmix64(seed ^ (agent as u64).wrapping_mul(0x9e37)),
            k: 0,
            overruns: 0,
        }
    }

    /// Turn `k`: its nominal instant plus its seeded jitter.
    fn turn(&self, k: u64) -> Instant {
        let draw = coverage_core::seed::splitmix64(self.seed ^ k);
        let u = (draw >> 11) as f64 / (1u64 << 53) as f64;
        self.start + self.period.mul_f64(k as f64) + Duration::from_secs_f64(self.jitter * u)
    }

    /// The next turn not already past at `now` (the turns it is too late for are
    /// skipped and counted).
    pub fn next(&mut self, now: Instant) -> Instant {
        let mut k = self.k + 1;
        if self.turn(k) < now {
            // The first turn whose nominal instant is not past, then on past any
            // whose jitter still leaves it behind.
            let behind = now.saturating_duration_since(self.start).as_secs_f64()
                / self.period.as_secs_f64().max(1e-9);
            k = k.max(behind.ceil() as u64);
            while self.turn(k) < now {
                k += 1;
            }
        }
        self.overruns += k - self.k - 1;
        self.k = k;
        self.turn(k)
    }
}

/// One agent's driver on the wall clock.
#[derive(Debug, Clone)]
pub struct WallDriver {
    config: DriverConfig,
    core: AgentCore,
    /// The physics step (s).
    dt: f64,
    /// A state or round value older than this many steps is not used.
    silence: u64,
    /// The newest tick not acted on yet.
    tick: Option<Tick>,
    /// The step of the newest tick taken (acted on or pending).
    newest_tick: Option<u64>,
    /// The step of the tick last acted on.
    acted: Option<u64>,
    states: Vec<Option<Fresh<Arc<StateMsg>>>>,
    /// Per sender and round (`sender * rounds + round`).
    rounds: Vec<Option<Fresh<RoundMsg>>>,
    incarnations: Vec<u32>,
    newest_incarnation: u32,
    /// Said gone by the world (until heard from a newer incarnation).
    gone: Vec<bool>,
    traffic: TrafficCounter,
    stopped: bool,
}

impl WallDriver {
    /// `dt` is the physics step (s, of the world's time); `silence` the bound (in
    /// physics steps) past which a peer's messages are not used.
    pub fn new(config: DriverConfig, core: AgentCore, dt: f64, silence: u64) -> WallDriver {
        let n = config.agents;
        let rounds = core.config().controller.rounds() as usize;
        let traffic = if config.count_traffic {
            TrafficCounter::default()
        } else {
            TrafficCounter::off()
        };
        WallDriver {
            silence: silence.max(1),
            dt,
            tick: None,
            newest_tick: None,
            acted: None,
            states: vec![None; n],
            rounds: vec![None; n * rounds],
            incarnations: vec![0; n],
            newest_incarnation: 0,
            gone: vec![false; n],
            traffic,
            stopped: false,
            config,
            core,
        }
    }

    pub fn is_stopped(&self) -> bool {
        self.stopped
    }

    /// The bound on silence, in physics steps.
    pub fn silence_steps(&self) -> u64 {
        self.silence
    }

    /// Takes one inbound event (nothing is sent).
    pub fn handle(&mut self, event: Inbound) -> Result<(), DriverError> {
        match event {
            Inbound::World(msg, bytes) => {
                let kind = match msg {
                    ToAgent::Central(_) => Kind::Command,
                    _ => Kind::Tick,
                };
                self.traffic.received(COORDINATOR, kind, bytes);
                match msg {
                    ToAgent::Stop => self.stopped = true,
                    ToAgent::Tick(t) => self.take_tick(*t)?,
                    ToAgent::Gone { peers, .. } => self.peers_gone(&peers),
                    ToAgent::Central(_) => self.traffic.dropped(COORDINATOR, DropReason::Malformed),
                }
            }
            Inbound::Peer(m, bytes) => {
                let from = m.sender() as u32;
                self.traffic.received(from, m.kind(), bytes);
                if let Err(reason) = self.take_peer(m) {
                    self.traffic.dropped(from, reason);
                }
            }
            Inbound::Rejected {
                from,
                kind,
                reason,
                bytes,
            } => self.traffic.rejected(from, kind, reason, bytes),
            Inbound::Gone(peers) => self.peers_gone(&peers),
        }
        Ok(())
    }

    fn peers_gone(&mut self, peers: &[AgentId]) {
        let rounds = self.core.config().controller.rounds() as usize;
        for &j in peers.iter().filter(|&&j| j < self.config.agents) {
            self.gone[j] = true;
            self.states[j] = None;
            self.rounds[j * rounds..(j + 1) * rounds].fill(None);
        }
    }

    fn take_tick(&mut self, t: Tick) -> Result<(), DriverError> {
        let c = &self.config;
        if t.incarnation != c.incarnation || (t.pid != 0 && c.pid != 0 && t.pid != c.pid) {
            return Err(DriverError::Superseded {
                agent: c.id,
                expected: t.incarnation,
                expected_pid: t.pid,
                mine: c.incarnation,
                my_pid: c.pid,
            });
        }
        let consensus = matches!(
            self.core.config().estimation,
            coverage_core::agent::Estimation::Consensus(_)
        );
        let reason = if !tick_is_well_formed(&t, &c.arena) {
            Some(DropReason::NonFinite)
        } else if self.newest_tick.is_some_and(|n| t.step <= n) {
            Some(DropReason::StaleTick)
        } else if matches!(t.reading, Reading::Sensor(_)) != consensus {
            Some(DropReason::Malformed)
        } else {
            None
        };
        if let Some(reason) = reason {
            self.traffic.dropped(COORDINATOR, reason);
            return Ok(());
        }
        self.newest_tick = Some(t.step);
        self.newest_incarnation = t.newest_incarnation;
        // A newer tick replaces one not acted on: the agent acts on where it is.
        self.tick = Some(t);
        Ok(())
    }

    /// Judges `m` (as lockstep does, but for its step) and files it as the freshest
    /// from its sender, or says why not.
    fn take_peer(&mut self, m: PeerMessage) -> Result<(), DropReason> {
        let j = m.sender();
        let c = &self.config;
        if j >= c.agents || j == c.id {
            return Err(DropReason::UnknownSender);
        }
        if m.incarnation < self.incarnations[j] {
            return Err(DropReason::StaleIncarnation);
        }
        if m.incarnation > self.newest_incarnation {
            return Err(DropReason::UnknownIncarnation);
        }
        let rounds = self.core.config().controller.rounds();
        body_phase(&m.body, &c.arena, rounds)?;
        let rounds = rounds as usize;
        if m.incarnation > self.incarnations[j] {
            self.incarnations[j] = m.incarnation;
            self.gone[j] = false;
        }
        if self.gone[j] {
            // The world said this incarnation is out.
            return Err(DropReason::StaleIncarnation);
        }
        let fresher = match m.body {
            PeerBody::State(st) => keep_fresher(&mut self.states[j], m.step, m.incarnation, st),
            PeerBody::Round(r) => {
                let k = j * rounds + r.round as usize;
                keep_fresher(&mut self.rounds[k], m.step, m.incarnation, r)
            }
        };
        if fresher {
            Ok(())
        } else {
            Err(DropReason::Late)
        }
    }

    /// Whether `f`, from `j`, may be used at step `step`.
    fn usable<T>(&self, f: &Fresh<T>, j: AgentId, step: u64) -> bool {
        !self.gone[j]
            && f.incarnation >= self.incarnations[j]
            && step.saturating_sub(f.step) <= self.silence
    }

    /// One turn of the loop (see the module doc); whether it acted.
    pub fn turn<L: AgentLink + ?Sized>(&mut self, link: &mut L) -> Result<bool, DriverError> {
        let Some(t) = self.tick.take() else {
            return Ok(false);
        };
        let skipped = self.acted.map_or(1, |a| t.step.saturating_sub(a).max(1));
        self.core.set_dt(skipped as f64 * self.dt);
        self.acted = Some(t.step);
        let c = &self.config;
        let linked = linked_of(&t, c.id, c.agents);
        let state = self.core.begin_step(t.pose, &t.reading, t.range)?;
        let msg = PeerMessage {
            step: t.step,
            incarnation: c.incarnation,
            body: PeerBody::State(Arc::new(state)),
        };
        send_counted(link, &mut self.traffic, &linked, &msg)?;
        let mut states = Vec::with_capacity(linked.len());
        let mut ages = Vec::with_capacity(linked.len());
        for &j in &linked {
            if let Some(f) = &self.states[j]
                && self.usable(f, j, t.step)
            {
                states.push(f.msg.clone());
                ages.push(t.step.saturating_sub(f.step));
            }
        }
        let rounds = self.core.config().controller.rounds() as usize;
        let mut next = self.core.receive_states(&states)?;
        while let Some(round) = next {
            let r = round.round as usize;
            let msg = PeerMessage {
                step: t.step,
                incarnation: self.config.incarnation,
                body: PeerBody::Round(round),
            };
            send_counted(link, &mut self.traffic, &linked, &msg)?;
            let values: Vec<RoundMsg> = linked
                .iter()
                .filter_map(|&j| {
                    let f = self.rounds[j * rounds + r].as_ref()?;
                    self.usable(f, j, t.step).then_some(f.msg)
                })
                .collect();
            next = self.core.receive_round(&values)?;
        }
        let command = self.core.command()?;
        let report = self.core.report().expect("a complete step has a report");
        for &p in &report.lost {
            tracing::info!(
                step = t.step,
                peer = p,
                "presumed peer {p} gone: silent for more than {} steps",
                self.silence
            );
        }
        let mut digest = StepReport::of(&report);
        if !ages.is_empty() {
            let max = ages.iter().copied().max().unwrap_or(0);
            digest.state_age_max = u32::try_from(max).unwrap_or(u32::MAX);
            digest.state_age_mean = ages.iter().sum::<u64>() as f64 / ages.len() as f64;
            digest.cell_certain &= max == 0;
        }
        self.traffic
            .sent(COORDINATOR, Kind::Command, link.wire_size(Kind::Command));
        let (id, incarnation) = (self.config.id as u32, self.config.incarnation);
        let traffic = (!self.traffic.is_off()).then(|| self.traffic.take(t.step, id, incarnation));
        let output = StepOutput {
            step: t.step,
            incarnation,
            command,
            report: digest,
            lost: report.lost.clone(),
            rejoined: report.rejoined.clone(),
            traffic,
        };
        link.send_world(&FromAgent::Output(Box::new(output)))?;
        Ok(true)
    }
}

/// Runs `driver` on `link` at the turns of `pacer` until the run stops: between turns
/// it takes what comes, at each turn it acts.
pub fn run_on_wall_clock<L: AgentLink + ?Sized>(
    driver: &mut WallDriver,
    link: &mut L,
    pacer: &mut Pacer,
) -> Result<(), DriverError> {
    loop {
        let turn = pacer.next(Instant::now());
        while let Some(event) = link.recv(Wait::Until(turn))? {
            driver.handle(event)?;
            if driver.is_stopped() {
                return Ok(());
            }
        }
        driver.turn(link)?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::driver::tests::{Script, config, state, tick, world};
    use coverage_core::controller::Controller;

    const DT: f64 = 0.033;

    fn wall_driver(controller: Controller, silence: u64) -> WallDriver {
        WallDriver::new(
            DriverConfig {
                id: 0,
                incarnation: 0,
                pid: 0,
                agents: 4,
                arena: coverage_core::geom::Arena::ROBOTARIUM,
                count_traffic: true,
                network: Arc::new(crate::netfault::NetFaults::default()),
            },
            AgentCore::new(0, config(controller)),
            DT,
            silence,
        )
    }

    fn feed(d: &mut WallDriver, events: impl IntoIterator<Item = Inbound>) {
        for e in events {
            d.handle(e).unwrap();
        }
    }

    fn outputs(link: &Script) -> Vec<&StepOutput> {
        link.world
            .iter()
            .map(|m| match m {
                FromAgent::Output(o) => &**o,
                other => panic!("not an output: {other:?}"),
            })
            .collect()
    }

    fn peer(m: PeerMessage) -> Inbound {
        Inbound::Peer(m, 10)
    }

    #[test]
    fn a_turn_acts_on_the_newest_tick_with_the_freshest_state_of_each_peer() {
        let mut d = wall_driver(Controller::Lloyd, 30);
        let mut link = Script::default();
        feed(
            &mut d,
            [
                world(tick(2, 0, 0)),
                peer(state(1, 3)),
                peer(state(2, 1)),
                // Older than what it has of agent 1: late, not used.
                peer(state(1, 2)),
                // A newer tick replaces the one not acted on.
                world(tick(3, 0, 0)),
            ],
        );
        assert!(d.turn(&mut link).unwrap());
        let out = outputs(&link);
        assert_eq!(out.len(), 1);
        let o = out[0];
        assert_eq!(o.step, 3, "acted on the newest tick");
        assert_eq!(o.report.heard, 2, "agent 3 was never heard");
        assert_eq!(o.report.state_age_max, 2, "agent 2's state is from step 1");
        assert!((o.report.state_age_mean - 1.0).abs() < 1e-12);
        assert!(!o.report.cell_certain, "built on where agent 2 was");
        let t = o.traffic.as_ref().unwrap();
        assert_eq!(t.dropped_by(DropReason::Late), 1);
        assert_eq!(t.received_total(Some(Kind::Tick)).messages, 2);
        // The state went to the tick's linked agents, once.
        assert_eq!(link.peers.len(), 1);
        assert_eq!(link.peers[0].0, vec![1, 2, 3]);
        // Nothing new: the next turn does nothing.
        assert!(!d.turn(&mut link).unwrap());
        assert_eq!(link.world.len(), 1);
    }

    #[test]
    fn an_agent_slower_than_the_physics_steps_over_the_ticks_it_skipped() {
        let mut d = wall_driver(Controller::Lloyd, 30);
        let mut link = Script::default();
        feed(&mut d, [world(tick(0, 0, 0))]);
        d.turn(&mut link).unwrap();
        assert!((d.core.config().dt - DT).abs() < 1e-15);
        feed(&mut d, (1..=5).map(|k| world(tick(k, 0, 0))));
        d.turn(&mut link).unwrap();
        assert!((d.core.config().dt - 5.0 * DT).abs() < 1e-15);
        // A tick not newer than one taken is stale, and not acted on.
        feed(&mut d, [world(tick(4, 0, 0))]);
        assert!(!d.turn(&mut link).unwrap());
        let last = outputs(&link)[1].traffic.clone().unwrap();
        assert_eq!(last.step, 5);
        let stale = d.traffic.take(6, 0, 0);
        assert_eq!(stale.dropped_by(DropReason::StaleTick), 1);
    }

    #[test]
    fn a_peer_silent_past_the_bound_is_not_used_and_is_presumed_gone() {
        let mut d = wall_driver(Controller::Lloyd, 3);
        assert_eq!(d.silence_steps(), 3);
        let mut link = Script::default();
        feed(
            &mut d,
            [
                world(tick(0, 0, 0)),
                peer(state(1, 0)),
                peer(state(2, 0)),
                peer(state(3, 0)),
            ],
        );
        d.turn(&mut link).unwrap();
        assert_eq!(outputs(&link)[0].report.heard, 3);
        // Three steps on, every state is still usable; at four, only agent 1's.
        feed(&mut d, [world(tick(3, 0, 0))]);
        d.turn(&mut link).unwrap();
        assert_eq!(outputs(&link)[1].report.heard, 3);
        assert_eq!(outputs(&link)[1].report.state_age_max, 3);
        feed(&mut d, [peer(state(1, 4)), world(tick(4, 0, 0))]);
        d.turn(&mut link).unwrap();
        let o = outputs(&link)[2];
        assert_eq!(o.report.heard, 1);
        assert_eq!(o.lost, vec![2, 3], "silent past the bound: presumed gone");
        // Heard again: back.
        feed(
            &mut d,
            [peer(state(2, 5)), peer(state(1, 5)), world(tick(5, 0, 0))],
        );
        d.turn(&mut link).unwrap();
        assert_eq!(outputs(&link)[3].rejoined, vec![2]);
    }

    #[test]
    fn a_peer_the_world_calls_gone_is_forgotten_until_a_newer_incarnation_speaks() {
        let mut d = wall_driver(Controller::TvdD(1), 30);
        let mut link = Script::default();
        feed(
            &mut d,
            [
                world(tick(0, 0, 0)),
                peer(state(1, 0)),
                peer(state(2, 0)),
                Inbound::World(
                    ToAgent::Gone {
                        step: 0,
                        peers: vec![2],
                    },
                    10,
                ),
                // Its old incarnation again: refused.
                peer(state(2, 0)),
            ],
        );
        d.turn(&mut link).unwrap();
        let o = outputs(&link)[0];
        assert_eq!(o.report.heard, 1);
        assert_eq!(
            o.traffic
                .as_ref()
                .unwrap()
                .dropped_by(DropReason::StaleIncarnation),
            1
        );
        // The state and the round went out, each to every linked agent.
        assert_eq!(link.peers.len(), 2);
        assert!(matches!(link.peers[1].1.body, PeerBody::Round(_)));
        let mut back = state(2, 1);
        back.incarnation = 1;
        feed(&mut d, [peer(back), world(tick(1, 0, 0))]);
        d.turn(&mut link).unwrap();
        assert_eq!(
            outputs(&link)[1].report.heard,
            2,
            "its new incarnation is heard"
        );
    }

    #[test]
    fn the_pacer_keeps_its_period_on_the_skewed_clock_jitters_within_bounds_and_skips_missed_turns()
    {
        let t0 = Instant::now();
        let timing = AgentTiming {
            period: 0.010,
            jitter: 0.002,
            skew: 0.25,
        };
        let mut p = Pacer::new(timing, 7, 3, t0);
        // The agent's 10 ms are 8 ms of the wall's.
        for k in 1..=50u64 {
            let at = p.next(t0).saturating_duration_since(t0).as_secs_f64();
            let nominal = k as f64 * 0.008;
            assert!(
                at >= nominal - 1e-9 && at <= nominal + 0.002 + 1e-9,
                "turn {k} at {at}"
            );
        }
        assert_eq!(p.overruns, 0);
        // Busy for 83 ms past turn 50 (at 400 ms): turns 51 to 60 are skipped, not run,
        // and 61 too if its jitter leaves it before 483 ms.
        let late = t0 + Duration::from_secs_f64(0.483);
        let at = p.next(late);
        assert!(at >= late && at <= late + Duration::from_millis(10));
        assert!(p.overruns == 10 || p.overruns == 11, "{}", p.overruns);
        // A turn whose jitter alone makes it later than the next nominal one is not
        // an overrun.
        let mut q = Pacer::new(
            AgentTiming {
                period: 0.010,
                jitter: 0.009,
                skew: 0.0,
            },
            1,
            0,
            t0,
        );
        for _ in 0..100 {
            let at = q.next(t0);
            q.next(at);
        }
        assert_eq!(q.overruns, 0);
        // Seeded: the same agent and seed turn at the same instants.
        let turns = |seed| {
            let mut p = Pacer::new(timing, seed, 3, t0);
            (0..5).map(|_| p.next(t0)).collect::<Vec<_>>()
        };
        assert_eq!(turns(7), turns(7));
        assert_ne!(turns(7), turns(8));
    }
}
