//! Network faults between agents: what happens to each peer message on its way, decided
//! at the receiving end.
//!
//! Contract:
//! - A [`NetFaults`] is the scenario's `[[faults.network]]` list and a seed. Its
//!   [`fate`](NetFaults::fate) for one message (sender, receiver, step, phase) is a pure
//!   function of those and the seed: the reference engine and the agent processes decide
//!   the same, whatever order messages arrive in, so a run with network faults still
//!   equals `simulate` bit for bit.
//! - Faults act between agents only: the world's ticks and the agents' commands never
//!   pass through here.
//! - A fault never leaves a receiver waiting: the receiver sees every message that was
//!   sent to it and learns its fate, so a phase always closes. A lost message is known
//!   lost; a held one is known late and used at the step it is due (see
//!   [`crate::driver`] for how receivers use what they have).
//! - Windows are `[start, end)` in steps of the message (the step it was sent at).

use crate::proto::AgentId;

/// What a fault does to the messages it covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultKind {
    /// Held for `ticks` steps (plus a seeded `0..=jitter`).
    Delay,
    /// Lost with `probability`.
    Loss,
    /// Delivered twice with `probability` (the copy is a duplicate to the receiver).
    Duplicate,
    /// With `probability`, held a seeded `1..=ticks` steps, so a later message of the
    /// same sender may come first (the older one is then late).
    Reorder,
    /// Lost, every one (one way, `from` -> `to`, unless symmetric).
    Partition,
    /// The agents of `from` are paused: they neither step nor send (their robots stand
    /// still), and what is sent to them in the window is dropped.
    Pause,
}

impl FaultKind {
    pub fn name(self) -> &'static str {
        match self {
            FaultKind::Delay => "delay",
            FaultKind::Loss => "loss",
            FaultKind::Duplicate => "duplicate",
            FaultKind::Reorder => "reorder",
            FaultKind::Partition => "partition",
            FaultKind::Pause => "pause",
        }
    }
}

/// One `[[faults.network]]` entry, validated (or one `coordinator net` added to a live
/// run).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NetFault {
    pub kind: FaultKind,
    /// Senders covered (`None`: every agent).
    pub from: Option<Vec<AgentId>>,
    /// Receivers covered (`None`: every agent).
    pub to: Option<Vec<AgentId>>,
    /// `[start, end)` in steps.
    pub steps: [u64; 2],
    /// Delay in steps (delay), or the reorder window.
    pub ticks: u32,
    /// Extra delay, seeded, `0..=jitter` steps (delay).
    pub jitter: u32,
    /// Per message (loss, duplicate, reorder).
    pub probability: f64,
    /// Also `to` -> `from`.
    pub symmetric: bool,
}

impl NetFault {
    /// Whether it covers a message from `sender` to `receiver` sent at `step`.
    pub fn covers(&self, sender: AgentId, receiver: AgentId, step: u64) -> bool {
        let within =
            |set: &Option<Vec<AgentId>>, a: AgentId| set.as_ref().is_none_or(|s| s.contains(&a));
        (self.steps[0]..self.steps[1]).contains(&step)
            && ((within(&self.from, sender) && within(&self.to, receiver))
                || (self.symmetric && within(&self.from, receiver) && within(&self.to, sender)))
    }

    /// A one-line description, for the events log: `delay 3 (+0..=2) steps, 0,1 -> all`.
    pub fn describe(&self) -> String {
        let set = |s: &Option<Vec<AgentId>>| match s {
            None => "all".to_string(),
            Some(v) => v
                .iter()
                .map(|a| a.to_string())
                .collect::<Vec<_>>()
                .join(","),
        };
        let what = match self.kind {
            FaultKind::Delay if self.jitter > 0 => {
                format!("delay {} (+0..={}) steps", self.ticks, self.jitter)
            }
            FaultKind::Delay => format!("delay {} steps", self.ticks),
            FaultKind::Reorder => {
                format!("reorder p={} within {} steps", self.probability, self.ticks)
            }
            FaultKind::Loss | FaultKind::Duplicate => {
                format!("{} p={}", self.kind.name(), self.probability)
            }
            FaultKind::Partition => "partition".to_string(),
            FaultKind::Pause => return format!("pause of {}", set(&self.from)),
        };
        let arrow = if self.symmetric { "<->" } else { "->" };
        format!("{what}, {} {arrow} {}", set(&self.from), set(&self.to))
    }
}

/// What happens to one message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    Deliver,
    /// Lost on the way: the receiver knows, and does not wait for it.
    Lose,
    /// Arrives late: usable from step `until` on.
    Hold {
        until: u64,
    },
    /// Delivered, and a copy after it.
    Duplicate,
}

/// The network faults of a run.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NetFaults {
    pub seed: u64,
    pub faults: Vec<NetFault>,
}

impl NetFaults {
    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    /// The fate of the message of `phase` (0: states, `1 + r`: round `r`) that `sender`
    /// sent `receiver` at `step`: a loss or partition wins over everything; else the
    /// longest hold; else a duplicate.
    pub fn fate(&self, sender: AgentId, receiver: AgentId, step: u64, phase: u32) -> Fate {
        let mut fate = Fate::Deliver;
        for (k, f) in self.faults.iter().enumerate() {
            if f.kind == FaultKind::Pause || !f.covers(sender, receiver, step) {
                continue;
            }
            let draw = Draw::new(self.seed, k, sender, receiver, step, phase);
            let held = |extra: u64| Fate::Hold {
                until: step + extra,
            };
            let this = match f.kind {
                FaultKind::Partition => Fate::Lose,
                FaultKind::Loss if draw.unit() < f.probability => Fate::Lose,
                FaultKind::Delay => {
                    let extra = u64::from(f.ticks) + draw.below(u64::from(f.jitter) + 1);
                    if extra == 0 {
                        Fate::Deliver
                    } else {
                        held(extra)
                    }
                }
                FaultKind::Reorder if draw.unit() < f.probability => {
                    held(1 + draw.next().below(u64::from(f.ticks.max(1))))
                }
                FaultKind::Duplicate if draw.unit() < f.probability => Fate::Duplicate,
                FaultKind::Loss | FaultKind::Reorder | FaultKind::Duplicate | FaultKind::Pause => {
                    Fate::Deliver
                }
            };
            fate = match (fate, this) {
                (Fate::Lose, _) | (_, Fate::Lose) => Fate::Lose,
                (Fate::Hold { until: a }, Fate::Hold { until: b }) => {
                    Fate::Hold { until: a.max(b) }
                }
                (h @ Fate::Hold { .. }, _) | (_, h @ Fate::Hold { .. }) => h,
                (Fate::Duplicate, _) | (_, Fate::Duplicate) => Fate::Duplicate,
                _ => Fate::Deliver,
            };
        }
        fate
    }

    /// Whether `agent` is paused at `step` (a `pause` fault names it).
    pub fn paused(&self, agent: AgentId, step: u64) -> bool {
        self.faults.iter().any(|f| {
            f.kind == FaultKind::Pause
                && (f.steps[0]..f.steps[1]).contains(&step)
                && f.from.as_ref().is_some_and(|a| a.contains(&agent))
        })
    }

    /// The faults whose window starts (`true`) or ends (`false`) at `step`, with their
    /// index.
    pub fn edges(&self, step: u64) -> impl Iterator<Item = (usize, &NetFault, bool)> {
        self.faults.iter().enumerate().flat_map(move |(k, f)| {
            let start = (f.steps[0] == step).then_some((k, f, true));
            let end = (f.steps[1] == step).then_some((k, f, false));
            start.into_iter().chain(end)
        })
    }
}

/// A seeded draw for one message and one fault: mixed from everything it is for, never
/// from call order.
#[derive(Debug, Clone, Copy)]
struct Draw(u64);

impl Draw {
    fn new(
        seed: u64,
        fault: usize,
        sender: AgentId,
        receiver: AgentId,
        step: u64,
        phase: u32,
    ) -> Draw {
        use coverage_core::seed::splitmix64;
        let mut h = splitmix64(seed ^ 0x6E65_7466_6175_6C74); // "netfault"
        for part in [
            fault as u64,
            sender as u64,
            receiver as u64,
            step,
            u64::from(phase),
        ] {
            h = splitmix64(h ^ part);
        }
        Draw(h)
    }

    /// Uniform in `[0, 1)`.
    fn unit(self) -> f64 {
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `0..n` (`n` > 0).
    fn below(self, n: u64) -> u64 {
        ((u128::from(self.0) * u128::from(n)) >> 64) as u64
    }

    /// An independent draw after this one.
    fn next(self) -> Draw {
        Draw(coverage_core::seed::splitmix64(
            self.0 ^ 0x9E37_79B9_7F4A_7C15,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fault(kind: FaultKind) -> NetFault {
        NetFault {
            kind,
            from: None,
            to: None,
            steps: [10, 20],
            ticks: 3,
            jitter: 0,
            probability: 0.3,
            symmetric: false,
        }
    }

    fn faults(f: NetFault) -> NetFaults {
        NetFaults {
            seed: 7,
            faults: vec![f],
        }
    }

    #[test]
    fn a_delay_holds_for_its_ticks_inside_its_window_only() {
        let n = faults(fault(FaultKind::Delay));
        assert_eq!(n.fate(0, 1, 9, 0), Fate::Deliver);
        assert_eq!(n.fate(0, 1, 10, 0), Fate::Hold { until: 13 });
        assert_eq!(n.fate(0, 1, 19, 2), Fate::Hold { until: 22 });
        assert_eq!(n.fate(0, 1, 20, 0), Fate::Deliver);
        let jittered = faults(NetFault {
            jitter: 2,
            ..fault(FaultKind::Delay)
        });
        let holds: std::collections::BTreeSet<u64> = (0..200u64)
            .map(|k| {
                let step = 10 + k % 10;
                match jittered.fate((k % 4) as usize, 4, step, (k / 40) as u32) {
                    Fate::Hold { until } => until - step,
                    other => panic!("{other:?}"),
                }
            })
            .collect();
        assert_eq!(holds.into_iter().collect::<Vec<_>>(), vec![3, 4, 5]);
    }

    #[test]
    fn a_partition_is_one_way_unless_symmetric() {
        let one_way = NetFault {
            from: Some(vec![0, 1]),
            to: Some(vec![2, 3]),
            ..fault(FaultKind::Partition)
        };
        let n = faults(one_way.clone());
        assert_eq!(n.fate(0, 2, 12, 0), Fate::Lose);
        assert_eq!(n.fate(2, 0, 12, 0), Fate::Deliver);
        assert_eq!(n.fate(0, 1, 12, 0), Fate::Deliver);
        let both = faults(NetFault {
            symmetric: true,
            ..one_way
        });
        assert_eq!(both.fate(2, 0, 12, 0), Fate::Lose);
        assert_eq!(both.fate(2, 3, 12, 0), Fate::Deliver);
    }

    #[test]
    fn losses_follow_their_probability_and_the_seed_not_the_call_order() {
        let n = faults(fault(FaultKind::Loss));
        let draws: Vec<Fate> = (0..10_000)
            .map(|k| {
                n.fate(
                    k % 7,
                    7 + k % 5,
                    10 + (k / 35) as u64 % 10,
                    (k / 350) as u32,
                )
            })
            .collect();
        let lost = draws.iter().filter(|f| **f == Fate::Lose).count();
        assert!(
            (2700..3300).contains(&lost),
            "{lost} of 10000 lost at p = 0.3"
        );
        // The same message, asked again (or in another order), has the same fate.
        assert_eq!(n.fate(3, 9, 15, 1), n.fate(3, 9, 15, 1));
        let other_seed = NetFaults {
            seed: 8,
            ..n.clone()
        };
        let differ = (0..1000)
            .filter(|&k| n.fate(k % 7, 9, 12, 0) != other_seed.fate(k % 7, 9, 12, (k / 7) as u32))
            .count();
        assert!(differ > 0);
    }

    #[test]
    fn reorder_holds_within_its_window_and_loss_wins_over_a_delay() {
        let n = faults(fault(FaultKind::Reorder));
        for k in 0..500 {
            match n.fate(k % 3, 5, 10 + k as u64 % 10, 0) {
                Fate::Hold { until } => {
                    let d = until - (10 + k as u64 % 10);
                    assert!((1..=3).contains(&d), "{d}");
                }
                Fate::Deliver => {}
                other => panic!("{other:?}"),
            }
        }
        let both = NetFaults {
            seed: 1,
            faults: vec![
                fault(FaultKind::Delay),
                NetFault {
                    probability: 1.0,
                    ..fault(FaultKind::Loss)
                },
            ],
        };
        assert_eq!(both.fate(0, 1, 12, 0), Fate::Lose);
    }

    #[test]
    fn a_pause_names_its_agents_and_decides_no_message() {
        let n = faults(NetFault {
            from: Some(vec![2]),
            ..fault(FaultKind::Pause)
        });
        assert!(n.paused(2, 10) && n.paused(2, 19));
        assert!(!n.paused(2, 9) && !n.paused(2, 20) && !n.paused(1, 12));
        assert_eq!(n.fate(2, 0, 12, 0), Fate::Deliver);
        assert_eq!(n.faults[0].describe(), "pause of 2");
    }

    #[test]
    fn window_edges_are_listed_at_their_steps() {
        let n = faults(fault(FaultKind::Loss));
        assert_eq!(
            n.edges(10).map(|(k, _, s)| (k, s)).collect::<Vec<_>>(),
            vec![(0, true)]
        );
        assert_eq!(
            n.edges(20).map(|(k, _, s)| (k, s)).collect::<Vec<_>>(),
            vec![(0, false)]
        );
        assert_eq!(n.edges(15).count(), 0);
        assert_eq!(
            fault(FaultKind::Delay).describe(),
            "delay 3 steps, all -> all"
        );
    }
}
