//! What a receiver keeps of its peers: per sender, the freshest state and round value
//! it has had (with the step it was sent at), the messages a network fault holds, and
//! the ages of the states a step used. A driver falls back on these when a fault keeps
//! a phase's message from it (see the driver's contract).

use crate::proto::{AgentId, PeerMessage};
use coverage_core::agent::{RoundMsg, StateMsg};

/// The freshest message had from one sender (under network faults).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Fresh<T> {
    /// The step it was sent at.
    pub(crate) step: u64,
    pub(crate) incarnation: u32,
    pub(crate) msg: T,
}

/// What a receiver has had from its peers, for when a fault keeps the current message
/// from it.
#[derive(Debug, Clone, Default)]
pub(super) struct Memory {
    /// Per sender.
    pub(super) states: Vec<Option<Fresh<std::sync::Arc<StateMsg>>>>,
    /// Per sender and round (`sender * rounds + round`).
    pub(super) rounds: Vec<Option<Fresh<RoundMsg>>>,
    /// Messages a fault holds, with the step from which they are usable.
    pub(super) held: Vec<(u64, PeerMessage)>,
    /// The ages (steps) of the states used this step.
    pub(super) ages: Vec<u64>,
}

impl Memory {
    pub(super) fn state_slot(
        &mut self,
        sender: AgentId,
    ) -> &mut Option<Fresh<std::sync::Arc<StateMsg>>> {
        if self.states.len() <= sender {
            self.states.resize(sender + 1, None);
        }
        &mut self.states[sender]
    }

    pub(super) fn round_slot(
        &mut self,
        sender: AgentId,
        round: usize,
        rounds: usize,
    ) -> &mut Option<Fresh<RoundMsg>> {
        let k = sender * rounds + round;
        if self.rounds.len() <= k {
            self.rounds.resize(k + 1, None);
        }
        &mut self.rounds[k]
    }
}

impl<T> Fresh<T> {
    /// Whether `(step, incarnation)` is newer than this.
    fn older_than(&self, step: u64, incarnation: u32) -> bool {
        (self.incarnation, self.step) < (incarnation, step)
    }
}

/// Files `msg` of `step` in `slot` if it is fresher than what is there.
pub(crate) fn keep_fresher<T>(
    slot: &mut Option<Fresh<T>>,
    step: u64,
    incarnation: u32,
    msg: T,
) -> bool {
    let fresher = slot
        .as_ref()
        .is_none_or(|f| f.older_than(step, incarnation));
    if fresher {
        *slot = Some(Fresh {
            step,
            incarnation,
            msg,
        });
    }
    fresher
}
