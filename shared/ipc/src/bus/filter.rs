//! How an agent judges a peer message: use it now, keep it for a later phase, or drop
//! it with a [`DropReason`]. Pure, so every reason is tested without a bus.

use super::messages::{PEER_ROUND, PEER_STATE, PeerMsg};
use coverage_core::geom::Vec2;
use coverage_link::traffic::DropReason;

/// What to do with a peer message (see [`PeerFilter::classify`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It is for the phase being collected.
    Use,
    /// It is for a later phase or tick: keep it.
    Later,
    Drop(DropReason),
}

/// The phase being collected, and what an agent knows to judge a peer message.
#[derive(Debug, Clone, Copy)]
pub struct PeerFilter<'a> {
    pub run: u64,
    pub me: usize,
    pub agents: usize,
    pub tick: u64,
    pub kind: u32,
    pub round: u32,
    /// The controller's number of extra rounds.
    pub rounds: u32,
    pub arena: &'a coverage_core::geom::Arena,
}

fn phase(kind: u32, round: u32) -> u64 {
    if kind == PEER_STATE {
        0
    } else {
        1 + round as u64
    }
}

impl PeerFilter<'_> {
    /// Judges `m`. `incarnations` holds the newest incarnation heard from each
    /// sender (raised by a newer one); `linked` is who the agent is linked to this
    /// tick; `got` what it already took in this phase.
    pub fn classify(
        &self,
        m: &PeerMsg,
        incarnations: &mut [u32],
        linked: &dyn Fn(usize) -> bool,
        got: &[PeerMsg],
    ) -> Verdict {
        let h = m.header;
        let j = h.sender as usize;
        if h.run != self.run {
            return Verdict::Drop(DropReason::OtherRun);
        }
        if j >= self.agents || j == self.me {
            return Verdict::Drop(DropReason::UnknownSender);
        }
        if h.incarnation < incarnations[j] {
            return Verdict::Drop(DropReason::StaleIncarnation);
        }
        let known_kind = m.kind == PEER_STATE || (m.kind == PEER_ROUND && m.round < self.rounds);
        if !known_kind || (m.kind == PEER_STATE && m.round != 0) {
            return Verdict::Drop(DropReason::Malformed);
        }
        if !m.value.iter().chain(&m.filter).all(|v| v.is_finite()) {
            return Verdict::Drop(DropReason::NonFinite);
        }
        if m.kind == PEER_STATE && !self.arena.contains(Vec2::new(m.value[0], m.value[1]), 1e-9) {
            return Verdict::Drop(DropReason::OutsideArena);
        }
        let (mine, theirs) = (phase(self.kind, self.round), phase(m.kind, m.round));
        if h.tick < self.tick || (h.tick == self.tick && theirs < mine) {
            return Verdict::Drop(DropReason::StaleTick);
        }
        // Nobody can be more than one tick ahead: the next tick starts only after
        // every command of this one.
        if h.tick > self.tick + 1 {
            return Verdict::Drop(DropReason::StaleTick);
        }
        if h.tick > self.tick || theirs > mine {
            return Verdict::Later;
        }
        if !linked(j) {
            return Verdict::Drop(DropReason::Unlinked);
        }
        if got.iter().any(|g| g.header.sender == h.sender) {
            return Verdict::Drop(DropReason::Duplicate);
        }
        incarnations[j] = h.incarnation;
        Verdict::Use
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::Header;
    use coverage_core::geom::Arena;

    fn msg(sender: u32, incarnation: u32, tick: u64, kind: u32, round: u32) -> PeerMsg {
        PeerMsg {
            header: Header {
                run: 42,
                tick,
                seq: 1,
                sender,
                incarnation,
            },
            kind,
            round,
            value: [0.1, 0.2],
            ..Default::default()
        }
    }

    #[test]
    fn peer_messages_are_judged_and_bad_ones_named() {
        let arena = Arena::ROBOTARIUM;
        let f = PeerFilter {
            run: 42,
            me: 0,
            agents: 4,
            tick: 10,
            kind: PEER_ROUND,
            round: 0,
            rounds: 2,
            arena: &arena,
        };
        let mut inc = vec![0, 1, 0, 0];
        let linked = |j: usize| j != 3;
        let mut judge = |m: PeerMsg| f.classify(&m, &mut inc, &linked, &[]);
        use DropReason::*;
        assert_eq!(judge(msg(1, 1, 10, PEER_ROUND, 0)), Verdict::Use);
        let mut other = msg(1, 1, 10, PEER_ROUND, 0);
        other.header.run = 7;
        assert_eq!(judge(other), Verdict::Drop(OtherRun));
        assert_eq!(
            judge(msg(9, 0, 10, PEER_ROUND, 0)),
            Verdict::Drop(UnknownSender)
        );
        assert_eq!(
            judge(msg(0, 0, 10, PEER_ROUND, 0)),
            Verdict::Drop(UnknownSender)
        );
        assert_eq!(
            judge(msg(1, 0, 10, PEER_ROUND, 0)),
            Verdict::Drop(StaleIncarnation)
        );
        assert_eq!(judge(msg(2, 0, 9, PEER_ROUND, 0)), Verdict::Drop(StaleTick));
        assert_eq!(
            judge(msg(2, 0, 10, PEER_STATE, 0)),
            Verdict::Drop(StaleTick)
        );
        assert_eq!(judge(msg(2, 0, 10, PEER_ROUND, 1)), Verdict::Later);
        assert_eq!(judge(msg(2, 0, 11, PEER_STATE, 0)), Verdict::Later);
        assert_eq!(
            judge(msg(2, 0, 12, PEER_STATE, 0)),
            Verdict::Drop(StaleTick)
        );
        assert_eq!(
            judge(msg(2, 0, u64::MAX, PEER_STATE, 0)),
            Verdict::Drop(StaleTick)
        );
        assert_eq!(
            judge(msg(2, 0, 10, PEER_ROUND, 2)),
            Verdict::Drop(Malformed)
        );
        assert_eq!(judge(msg(2, 0, 10, 7, 0)), Verdict::Drop(Malformed));
        assert_eq!(judge(msg(3, 0, 10, PEER_ROUND, 0)), Verdict::Drop(Unlinked));
        let mut nan = msg(2, 0, 10, PEER_ROUND, 0);
        nan.filter[5] = f64::NAN;
        assert_eq!(judge(nan), Verdict::Drop(NonFinite));
        let mut far = msg(2, 0, 11, PEER_STATE, 0);
        far.value = [5.0, 0.0];
        assert_eq!(judge(far), Verdict::Drop(OutsideArena));
        // A newer incarnation is accepted and makes the older one stale.
        assert_eq!(judge(msg(2, 3, 10, PEER_ROUND, 0)), Verdict::Use);
        assert_eq!(
            judge(msg(2, 2, 10, PEER_ROUND, 0)),
            Verdict::Drop(StaleIncarnation)
        );
        let got = [msg(1, 1, 10, PEER_ROUND, 0)];
        assert_eq!(
            f.classify(&msg(1, 1, 10, PEER_ROUND, 0), &mut inc, &linked, &got),
            Verdict::Drop(Duplicate)
        );
    }
}
