//! What a driver takes from the world and its peers: the tick's linked agents as a
//! clean set, a peer message's phase (or why it is unusable), and whether a tick's
//! fields can be acted on. Shared by the lockstep and the wall-clock drivers.

use crate::proto::{AgentId, PeerBody, Tick};
use crate::traffic::DropReason;
use coverage_core::agent::Reading;
use coverage_core::geom::Arena;

/// The tick's linked agents: others (than `me`) of the run of `agents`, ascending,
/// once each.
pub(crate) fn linked_of(t: &Tick, me: AgentId, agents: usize) -> Vec<AgentId> {
    let mut linked: Vec<AgentId> = t
        .linked
        .iter()
        .copied()
        .filter(|&j| j != me && j < agents)
        .collect();
    linked.sort_unstable();
    linked.dedup();
    linked
}

/// The phase a peer message's body is for (0: its state; `1 + r`: round `r`), or why
/// it is unusable: a value not finite, a position outside `arena`, a round the
/// controller (of `rounds` rounds) does not have.
pub(crate) fn body_phase(body: &PeerBody, arena: &Arena, rounds: u32) -> Result<u32, DropReason> {
    match body {
        PeerBody::State(st) => {
            let finite = st.position.iter().all(|v| v.is_finite())
                && st.filter.is_none_or(|f| f.is_finite());
            if !finite {
                return Err(DropReason::NonFinite);
            }
            if !arena.contains(st.position, 1e-9) {
                return Err(DropReason::OutsideArena);
            }
            Ok(0)
        }
        PeerBody::Round(r) => {
            if r.round >= rounds {
                return Err(DropReason::Malformed);
            }
            if !r.value.iter().all(|v| v.is_finite()) {
                return Err(DropReason::NonFinite);
            }
            Ok(1 + r.round)
        }
    }
}

/// Whether the fields an agent acts on are usable: finite, the pose inside `arena`.
pub(crate) fn tick_is_well_formed(t: &Tick, arena: &Arena) -> bool {
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    let reading = match &t.reading {
        Reading::Told(b) => {
            finite(b.position.as_slice())
                && finite(b.velocity.as_slice())
                && finite(b.cov.as_slice())
                && finite(b.cov_rate.as_slice())
        }
        Reading::Sensor(Some(m)) => finite(m.z.as_slice()) && finite(m.r.as_slice()),
        Reading::Sensor(None) => true,
    };
    t.t.is_finite()
        && t.pose.heading.is_finite()
        && reading
        && arena.contains(t.pose.point, 1e-9)
        && t.pose.point.iter().all(|v| v.is_finite())
}
