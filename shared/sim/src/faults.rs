//! Faults: which agents are killed and restarted when, and how long the cost takes to
//! settle after a kill.
//!
//! Contract:
//! - A [`FaultSchedule`] comes from the scenario's `[faults]` table: scheduled kills
//!   (`[[faults.kill]]`: agent, step, optional restart step) and seeded chaos
//!   (`[faults.chaos]`: a kill probability per live agent and step, optional restart
//!   delay, a floor on live agents).
//! - A [`FaultPlan`] turns the schedule into the events due at the start of each step.
//!   It is deterministic: the same schedule, seed and history give the same events, so
//!   the reference engine and `coordinator run` kill and restart the same agents at the
//!   same steps. Kills that come from outside the plan (a `coordinator kill` request, a
//!   `kill -9`) are told to the plan, which then knows who is alive.
//! - [`settle_steps`] measures, after a kill, how many steps the cost takes to come
//!   within a tolerance of its new level.

use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::collections::BTreeMap;

/// One scheduled kill.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScheduledKill {
    pub agent: usize,
    pub step: usize,
    /// The step at which the agent is started again, with a new incarnation.
    pub restart: Option<usize>,
}

/// Random kills, seeded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chaos {
    /// Probability that a live agent is killed at a given step.
    pub kill_rate: f64,
    /// Steps after a chaos kill at which the agent is restarted (`None`: never).
    pub restart_after: Option<usize>,
    /// Chaos never kills below this many live agents.
    pub min_alive: usize,
    pub seed: u64,
}

/// The faults of a scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultSchedule {
    pub kills: Vec<ScheduledKill>,
    pub chaos: Option<Chaos>,
    /// At most this many steps after a kill are used to measure how the cost settles
    /// (fewer when another fault comes first): with a moving target the cost keeps
    /// changing long after the swarm has recovered.
    pub settle_window: usize,
    /// Faults on the messages between agents (`[[faults.network]]`), applied by every
    /// receiving agent.
    pub network: coverage_link::netfault::NetFaults,
}

/// The default [`FaultSchedule::settle_window`]: 300 steps (about 10 s at dt = 0.033).
pub const SETTLE_WINDOW: usize = 300;

impl Default for FaultSchedule {
    fn default() -> Self {
        FaultSchedule {
            kills: Vec::new(),
            chaos: None,
            settle_window: SETTLE_WINDOW,
            network: Default::default(),
        }
    }
}

impl FaultSchedule {
    pub fn is_empty(&self) -> bool {
        self.kills.is_empty() && self.chaos.is_none()
    }
}

/// Who or what caused a fault event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Cause {
    /// The scenario's `[[faults.kill]]` schedule.
    Schedule,
    /// The scenario's or the command line's chaos.
    Chaos,
    /// A `coordinator kill` request against the live run.
    Command,
    /// Something outside the run: the process exited or missed its deadline.
    External,
    /// An agent started by hand joined the run.
    Hand,
    /// The machine the agent ran on was lost (a run across hosts).
    #[serde(rename = "host-lost")]
    HostLost,
}

impl std::fmt::Display for Cause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Cause::Schedule => "schedule",
            Cause::Chaos => "chaos",
            Cause::Command => "command",
            Cause::External => "external",
            Cause::Hand => "hand",
            Cause::HostLost => "host-lost",
        })
    }
}

/// What happens to an agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Kill,
    Restart,
}

/// One fault event due at the start of a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FaultEvent {
    pub step: usize,
    pub agent: usize,
    pub action: Action,
    pub cause: Cause,
}

/// The schedule played out step by step.
#[derive(Debug, Clone)]
pub struct FaultPlan {
    schedule: FaultSchedule,
    alive: Vec<bool>,
    /// Restarts due, by step.
    restarts: BTreeMap<usize, Vec<(usize, Cause)>>,
}

/// A 64-bit mix of the seed and the step (SplitMix64's finaliser), so each step's
/// chaos draws are independent of how many were drawn before.
fn mix(seed: u64, step: usize) -> u64 {
    crate::seed::splitmix64(seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

impl FaultPlan {
    /// Every one of `agents` agents alive at the start.
    pub fn new(schedule: &FaultSchedule, agents: usize) -> FaultPlan {
        FaultPlan {
            schedule: schedule.clone(),
            alive: vec![true; agents],
            restarts: BTreeMap::new(),
        }
    }

    pub fn is_alive(&self, agent: usize) -> bool {
        self.alive.get(agent).copied().unwrap_or(false)
    }

    pub fn alive(&self) -> &[bool] {
        &self.alive
    }

    /// An agent died outside the plan (`restart_at`: when to start it again).
    pub fn note_dead(&mut self, agent: usize, restart_at: Option<(usize, Cause)>) {
        if let Some(a) = self.alive.get_mut(agent) {
            *a = false;
        }
        if let Some((step, cause)) = restart_at {
            self.restarts.entry(step).or_default().push((agent, cause));
        }
    }

    /// An agent joined outside the plan (started by hand).
    pub fn note_alive(&mut self, agent: usize) {
        if let Some(a) = self.alive.get_mut(agent) {
            *a = true;
        }
    }

    /// The events due at the start of `step`, in order: restarts, scheduled kills,
    /// then chaos over the live agents in id order. The plan's view of who is alive
    /// is updated as if every event took effect.
    pub fn due(&mut self, step: usize) -> Vec<FaultEvent> {
        let mut events = Vec::new();
        for (agent, cause) in self.restarts.remove(&step).unwrap_or_default() {
            if !self.alive[agent] {
                self.alive[agent] = true;
                events.push(FaultEvent {
                    step,
                    agent,
                    action: Action::Restart,
                    cause,
                });
            }
        }
        let kills: Vec<ScheduledKill> = self
            .schedule
            .kills
            .iter()
            .filter(|k| k.step == step)
            .copied()
            .collect();
        for k in kills {
            if self.alive[k.agent] {
                self.kill(step, k.agent, Cause::Schedule, k.restart, &mut events);
            }
        }
        if let Some(chaos) = self.schedule.chaos {
            let mut rng = rand::rngs::StdRng::seed_from_u64(mix(chaos.seed, step));
            for agent in 0..self.alive.len() {
                // One draw per agent whether or not it is alive, so draws do not
                // depend on history.
                let draw: f64 = rng.random();
                let live = self.alive.iter().filter(|a| **a).count();
                if self.alive[agent] && draw < chaos.kill_rate && live > chaos.min_alive {
                    let restart = chaos.restart_after.map(|d| step + d.max(1));
                    self.kill(step, agent, Cause::Chaos, restart, &mut events);
                }
            }
        }
        events
    }

    fn kill(
        &mut self,
        step: usize,
        agent: usize,
        cause: Cause,
        restart: Option<usize>,
        events: &mut Vec<FaultEvent>,
    ) {
        self.alive[agent] = false;
        if let Some(r) = restart {
            self.restarts.entry(r).or_default().push((agent, cause));
        }
        events.push(FaultEvent {
            step,
            agent,
            action: Action::Kill,
            cause,
        });
    }
}

/// Steps from `kill` until the cost stays within `tolerance` (relative) of its new
/// level, where the level is the mean cost over the last tenth (at least one step)
/// of the window `kill..end` (`end`: the next fault, the end of the run, or the
/// settle window). `None` when the window is empty.
pub fn settle_steps(costs: &[f64], kill: usize, end: usize, tolerance: f64) -> Option<SettleTime> {
    let end = end.min(costs.len());
    if kill >= end {
        return None;
    }
    let window = &costs[kill..end];
    let tail = (window.len() / 10).max(1);
    let level = window[window.len() - tail..].iter().sum::<f64>() / tail as f64;
    let band = tolerance * level.abs();
    // The last step outside the band; the cost has settled from the step after it.
    let settled_from = window
        .iter()
        .rposition(|c| (c - level).abs() > band)
        .map_or(0, |i| i + 1);
    Some(SettleTime {
        steps: settled_from,
        level,
        window: window.len(),
        // Within the band for the last fifth of the window at least: the level's own
        // tail and as long again before it.
        settled: settled_from + 2 * tail <= window.len(),
    })
}

/// What [`settle_steps`] measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SettleTime {
    /// Steps after the kill until the cost stays within the band.
    pub steps: usize,
    /// The cost's new level.
    pub level: f64,
    /// Steps in the window the level was measured over.
    pub window: usize,
    /// Whether it stayed within the band for at least the last fifth of the window
    /// (a cost still drifting is not settled, however wide the band).
    pub settled: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kill(agent: usize, step: usize, restart: Option<usize>) -> ScheduledKill {
        ScheduledKill {
            agent,
            step,
            restart,
        }
    }

    #[test]
    fn scheduled_kills_and_restarts_fire_at_their_steps() {
        let s = FaultSchedule {
            kills: vec![kill(1, 3, Some(5)), kill(2, 4, None)],
            ..Default::default()
        };
        let mut p = FaultPlan::new(&s, 3);
        let mut seen = Vec::new();
        for step in 0..8 {
            for e in p.due(step) {
                seen.push((e.step, e.agent, e.action));
            }
        }
        assert_eq!(
            seen,
            vec![
                (3, 1, Action::Kill),
                (4, 2, Action::Kill),
                (5, 1, Action::Restart)
            ]
        );
        assert_eq!(p.alive(), &[true, true, false]);
    }

    #[test]
    fn chaos_is_seeded_and_respects_the_floor() {
        let s = FaultSchedule {
            kills: vec![],
            settle_window: SETTLE_WINDOW,
            chaos: Some(Chaos {
                kill_rate: 0.05,
                restart_after: Some(10),
                min_alive: 3,
                seed: 9,
            }),
            ..FaultSchedule::default()
        };
        let play = || {
            let mut p = FaultPlan::new(&s, 6);
            let mut events = Vec::new();
            for step in 0..2000 {
                events.extend(p.due(step));
                assert!(p.alive().iter().filter(|a| **a).count() >= 3);
            }
            events
        };
        let a = play();
        assert_eq!(a, play());
        let kills = a.iter().filter(|e| e.action == Action::Kill).count();
        let restarts = a.iter().filter(|e| e.action == Action::Restart).count();
        assert!(kills > 50, "{kills} kills");
        assert!(
            restarts + 3 >= kills,
            "{restarts} restarts for {kills} kills"
        );
        // Every restart comes 10 steps after a kill of the same agent.
        for r in a.iter().filter(|e| e.action == Action::Restart) {
            assert!(
                a.iter().any(|k| k.action == Action::Kill
                    && k.agent == r.agent
                    && k.step + 10 == r.step)
            );
        }
    }

    #[test]
    fn kills_from_outside_the_plan_are_restarted_when_asked() {
        let mut p = FaultPlan::new(&FaultSchedule::default(), 2);
        p.note_dead(0, Some((7, Cause::Command)));
        assert!(!p.is_alive(0));
        assert!(p.due(6).is_empty());
        let e = p.due(7);
        assert_eq!(e.len(), 1);
        assert_eq!(
            (e[0].agent, e[0].action, e[0].cause),
            (0, Action::Restart, Cause::Command)
        );
    }

    #[test]
    fn settling_is_measured_against_the_new_level() {
        // A jump at the kill, then an exponential approach to 2.0.
        let mut costs = vec![1.0; 10];
        costs.extend((0..90).map(|k| 2.0 + 1.0 * (-(k as f64) / 5.0).exp()));
        let s = settle_steps(&costs, 10, 100, 0.05).unwrap();
        // |c - level| <= 0.05 * 2 once exp(-k/5) <= 0.1: k >= 11.5.
        assert_eq!(s.steps, 12);
        assert!((s.level - 2.0).abs() < 1e-3);
        assert_eq!(s.window, 90);
        assert!(s.settled);
        // Already settled: zero steps.
        assert_eq!(settle_steps(&[1.0; 20], 5, 20, 0.05).unwrap().steps, 0);
        // Still climbing at the end of the window: not settled.
        let ramp: Vec<f64> = (0..100).map(|k| 1.0 + k as f64 * 0.05).collect();
        assert!(!settle_steps(&ramp, 0, 100, 0.05).unwrap().settled);
        assert!(settle_steps(&costs, 100, 100, 0.05).is_none());
    }
}
