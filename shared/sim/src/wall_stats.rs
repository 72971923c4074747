//! What a wall-clock run measures about itself (`summary.json`'s `wall`): the physics
//! rate it achieved against the one asked for, and per agent its loop period as the
//! world saw it (between its outputs), the ages of the neighbour states it used and of
//! the commands its robot moved on, in physics steps; and how often a robot moved on a
//! command older than one step, or on none.
//!
//! Ages are kept as counts per age (capped at [`AGE_CAP`] steps: an older one counts
//! as that), periods as they come; spreads are nearest-rank percentiles.

use coverage_link::proto::AgentId;
use serde::Serialize;
use std::time::Instant;

/// Ages at or beyond this many steps are counted as this.
pub const AGE_CAP: usize = 4096;

/// p50, p99 and the largest value of a sample (all 0 for an empty one).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Spread {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    /// How many values.
    pub count: u64,
}

impl Spread {
    /// Of `values` (sorted here).
    pub fn of(values: &mut [f64]) -> Spread {
        values.sort_by(f64::total_cmp);
        let n = values.len();
        if n == 0 {
            return Spread::default();
        }
        let rank = |q: f64| values[((q * n as f64).ceil() as usize).clamp(1, n) - 1];
        Spread {
            p50: rank(0.5),
            p99: rank(0.99),
            max: values[n - 1],
            count: n as u64,
        }
    }

    /// Of a histogram (`counts[a]`: how many had value `a`).
    pub fn of_counts(counts: &[u64]) -> Spread {
        let n: u64 = counts.iter().sum();
        if n == 0 {
            return Spread::default();
        }
        let rank = |q: f64| {
            let want = ((q * n as f64).ceil() as u64).clamp(1, n);
            let mut seen = 0;
            for (a, &c) in counts.iter().enumerate() {
                seen += c;
                if seen >= want {
                    return a as f64;
                }
            }
            (counts.len() - 1) as f64
        };
        Spread {
            p50: rank(0.5),
            p99: rank(0.99),
            max: counts.iter().rposition(|&c| c > 0).unwrap_or(0) as f64,
            count: n,
        }
    }
}

#[derive(Debug, Clone, Default)]
struct AgentWall {
    outputs: u64,
    last: Option<(u32, Instant)>,
    periods_ms: Vec<f64>,
    state_ages: Vec<u64>,
    command_ages: Vec<u64>,
}

fn count(hist: &mut Vec<u64>, age: u64) {
    let a = (age as usize).min(AGE_CAP);
    if hist.len() <= a {
        hist.resize(a + 1, 0);
    }
    hist[a] += 1;
}

/// Accumulates a wall-clock run's measures, step by step.
#[derive(Debug, Clone)]
pub struct WallStats {
    period: f64,
    started: Option<Instant>,
    ended: Option<Instant>,
    steps: u64,
    /// Steps whose instant had passed before their ticks went out.
    late_steps: u64,
    agents: Vec<AgentWall>,
    robot_steps: u64,
    stale: u64,
    without: u64,
}

/// One agent's measures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AgentWallReport {
    pub agent: AgentId,
    pub outputs: u64,
    /// Between its consecutive outputs (of one incarnation), as the world got them.
    pub loop_period_ms: Spread,
    /// The oldest neighbour state each of its outputs was built on.
    pub state_age_steps: Spread,
    /// Of the command its robot moved on, at each physics step it had one.
    pub command_age_steps: Spread,
}

/// `summary.json`'s `wall`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WallReport {
    pub rate_hz_target: f64,
    /// Physics steps per second of wall time, from the clock's first step's start to
    /// the last one's physics.
    pub physics_rate_hz: f64,
    /// Steps on the clock: all but the first, which waits for every agent.
    pub steps: u64,
    /// Steps whose instant had already passed when they began (the world fell behind).
    pub late_steps: u64,
    /// Live robots times steps.
    pub robot_steps: u64,
    /// Robot-steps moved on a command computed from a tick more than one step old.
    pub moved_on_stale_command: u64,
    pub stale_command_fraction: f64,
    /// Robot-steps of a live agent that had sent no command yet (its robot stood).
    pub without_command: u64,
    pub agents: Vec<AgentWallReport>,
}

impl WallStats {
    pub fn new(agents: usize, period: f64) -> WallStats {
        WallStats {
            period,
            started: None,
            ended: None,
            steps: 0,
            late_steps: 0,
            agents: vec![AgentWall::default(); agents],
            robot_steps: 0,
            stale: 0,
            without: 0,
        }
    }

    /// A step begins at `now`; its physics is due at `physics_at`.
    pub fn begin_step(&mut self, now: Instant, physics_at: Instant) {
        self.started.get_or_insert(now);
        self.late_steps += u64::from(now >= physics_at);
    }

    /// An output of `agent`'s incarnation arrived at `at`, built on states at most
    /// `state_age` steps old.
    pub fn output(&mut self, agent: AgentId, incarnation: u32, at: Instant, state_age: u64) {
        let a = &mut self.agents[agent];
        a.outputs += 1;
        if let Some((inc, last)) = a.last
            && inc == incarnation
        {
            a.periods_ms
                .push(at.saturating_duration_since(last).as_secs_f64() * 1e3);
        }
        a.last = Some((incarnation, at));
        count(&mut a.state_ages, state_age);
    }

    /// At a step's physics, a live agent's robot moved on a command `age` steps old,
    /// or on none.
    pub fn moved(&mut self, agent: AgentId, age: Option<u64>) {
        self.robot_steps += 1;
        match age {
            Some(age) => {
                count(&mut self.agents[agent].command_ages, age);
                self.stale += u64::from(age > 1);
            }
            None => self.without += 1,
        }
    }

    /// A step's physics is done at `now` (counted once the clock has begun: the first
    /// step, which waits for every agent, is not on it).
    pub fn end_step(&mut self, now: Instant) {
        if self.started.is_some() {
            self.steps += 1;
            self.ended = Some(now);
        }
    }

    pub fn report(&self) -> WallReport {
        let seconds = match (self.started, self.ended) {
            (Some(a), Some(b)) => b.saturating_duration_since(a).as_secs_f64(),
            _ => 0.0,
        };
        WallReport {
            rate_hz_target: 1.0 / self.period,
            physics_rate_hz: if seconds > 0.0 {
                self.steps as f64 / seconds
            } else {
                0.0
            },
            steps: self.steps,
            late_steps: self.late_steps,
            robot_steps: self.robot_steps,
            moved_on_stale_command: self.stale,
            stale_command_fraction: if self.robot_steps > 0 {
                self.stale as f64 / self.robot_steps as f64
            } else {
                0.0
            },
            without_command: self.without,
            agents: self
                .agents
                .iter()
                .enumerate()
                .map(|(agent, a)| AgentWallReport {
                    agent,
                    outputs: a.outputs,
                    loop_period_ms: Spread::of(&mut a.periods_ms.clone()),
                    state_age_steps: Spread::of_counts(&a.state_ages),
                    command_age_steps: Spread::of_counts(&a.command_ages),
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles_of_values_and_of_counts_agree() {
        let mut v: Vec<f64> = (1..=200).map(f64::from).collect();
        let s = Spread::of(&mut v);
        assert_eq!((s.p50, s.p99, s.max, s.count), (100.0, 198.0, 200.0, 200));
        // 0 x90, 1 x9, 7 x1.
        let counts = [90, 9, 0, 0, 0, 0, 0, 1];
        let c = Spread::of_counts(&counts);
        let mut flat: Vec<f64> = counts
            .iter()
            .enumerate()
            .flat_map(|(a, &n)| std::iter::repeat_n(a as f64, n as usize))
            .collect();
        assert_eq!(c, Spread::of(&mut flat));
        assert_eq!((c.p50, c.p99, c.max), (0.0, 1.0, 7.0));
        assert_eq!(Spread::of_counts(&[]), Spread::default());
    }

    #[test]
    fn stale_commands_periods_and_rate_are_counted_as_they_happen() {
        let t0 = Instant::now();
        let ms = |k: u64| t0 + std::time::Duration::from_millis(k);
        let mut w = WallStats::new(2, 0.01);
        w.begin_step(t0, ms(10));
        w.output(0, 0, ms(1), 0);
        w.output(0, 0, ms(11), 1);
        // A new incarnation starts a new series of periods.
        w.output(0, 1, ms(15), 0);
        w.output(0, 1, ms(35), 3);
        w.moved(0, Some(0));
        w.moved(0, Some(2));
        w.moved(1, None);
        for k in 1..=10 {
            w.end_step(ms(10 * k));
        }
        let r = w.report();
        assert_eq!(r.steps, 10);
        assert!((r.physics_rate_hz - 100.0).abs() < 1e-9);
        assert_eq!(
            (r.robot_steps, r.moved_on_stale_command, r.without_command),
            (3, 1, 1)
        );
        let a = &r.agents[0];
        assert_eq!(a.outputs, 4);
        assert_eq!(a.loop_period_ms.count, 2);
        assert!((a.loop_period_ms.max - 20.0).abs() < 1e-9);
        assert_eq!((a.state_age_steps.max, a.command_age_steps.max), (3.0, 2.0));
        assert_eq!(r.agents[1].outputs, 0);
    }
}
