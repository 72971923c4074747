//! Step reports on the wire: an agent's [`StepTraffic`] for one step (and whom it lost
//! and saw rejoin), bincode 2 (pinned `=2.0.1`: 3.0.0 on the registry is an empty
//! release that does not build) with its standard configuration, then its MAC.
//!
//! Contract:
//! - A report's flows go as runs: for each kind, peers of consecutive ids with the same
//!   count make one [`PeerRun`]. With everyone hearing everyone an agent sends its
//!   state to, and hears one from, each of the N - 1 others: 2 (N - 1) flows of one
//!   count, here two runs or so whatever N. At N = 64 a report took 838 bytes (100 now),
//!   3.9 us to decode and 4.1 us to encode (1.1 and 1.2 now); the coordinator decodes
//!   a step's 64 between the last command and the next ticks, with every agent waiting
//!   (0.3-0.46 ms a step before, as the machine went).
//! - [`decode`] gives back the flows by kind, then peer, as [`TrafficCounter::take`]
//!   makes them, so a report round-trips to itself; it checks the MAC first, and refuses
//!   (as [`DecodeError::Malformed`]) trailing bytes, a (peer, kind) twice, and more flows
//!   than a run of `agents` can have (a run of peers claiming billions is not expanded).
//! - The report's first fields are its step and its sender ([`report_sender`] reads
//!   them without the MAC, to route a report; whoever acts on one decodes it).
//!
//! [`TrafficCounter::take`]: coverage_link::traffic::TrafficCounter::take

use coverage_link::auth::{RunKey, Tag};
use coverage_link::traffic::{Count, Dropped, Flow, Kind, StepTraffic};
use serde::{Deserialize, Serialize};

/// Why a step report could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("traffic report not sealed under the run's key")]
    Unauthenticated,
    #[error("malformed traffic report: {0}")]
    Malformed(String),
}

/// A report as it goes: [`StepTraffic`] with each direction's flows as runs of peers,
/// per kind.
#[derive(Serialize, Deserialize)]
struct Wire {
    step: u64,
    agent: u32,
    incarnation: u32,
    sent: Runs,
    received: Runs,
    dropped: Vec<Dropped>,
    lost: Vec<u32>,
    rejoined: Vec<u32>,
}

/// One direction's flows: for each kind (in [`Kind::ALL`]'s order), its runs, peers
/// ascending and apart.
type Runs = [Vec<PeerRun>; Kind::ALL.len()];

/// Peers `first ..= first + more`, each with one kind of message `count`.
#[derive(Serialize, Deserialize)]
struct PeerRun {
    first: u32,
    more: u32,
    count: Count,
}

/// `flows` as runs: they must come by kind, then peer, as a counter takes them (a
/// report in another order encodes, but is refused when decoded).
fn runs(flows: &[Flow]) -> Runs {
    let mut out: Runs = Default::default();
    for f in flows {
        let runs = &mut out[f.kind as usize];
        match runs.last_mut() {
            Some(r)
                if r.count == f.count
                    && u64::from(r.first) + u64::from(r.more) + 1 == u64::from(f.peer) =>
            {
                r.more += 1
            }
            _ => runs.push(PeerRun {
                first: f.peer,
                more: 0,
                count: f.count,
            }),
        }
    }
    out
}

/// The flows of `runs`, by kind then peer; at most `limit` of them.
fn expand(runs: &Runs, limit: usize) -> Result<Vec<Flow>, DecodeError> {
    let claimed = runs
        .iter()
        .flatten()
        .fold(0u64, |n, r| n.saturating_add(u64::from(r.more) + 1));
    if claimed > limit as u64 {
        return Err(DecodeError::Malformed(format!(
            "{claimed} flows, more than the {limit} a report can have"
        )));
    }
    // By kind, then peer: each kind's runs ascending and apart (so no (peer, kind) is
    // there twice).
    let mut flows: Vec<Flow> = Vec::with_capacity(claimed as usize);
    for (kind, runs) in Kind::ALL.into_iter().zip(runs) {
        let mut after: Option<u32> = None;
        for r in runs {
            let last = r.first.checked_add(r.more).ok_or_else(|| {
                DecodeError::Malformed(format!("peers {} + {} past the last id", r.first, r.more))
            })?;
            if after.is_some_and(|a| a >= r.first) {
                return Err(DecodeError::Malformed(format!(
                    "{} peer {} out of order or twice",
                    kind.name(),
                    r.first
                )));
            }
            after = Some(last);
            flows.extend((r.first..=last).map(|peer| Flow {
                peer,
                kind,
                count: r.count,
            }));
        }
    }
    Ok(flows)
}

/// A step report's bytes, then their MAC under `key`.
pub fn encode(t: &StepTraffic, key: &RunKey) -> Vec<u8> {
    sealed(
        &Wire {
            step: t.step,
            agent: t.agent,
            incarnation: t.incarnation,
            sent: runs(&t.sent),
            received: runs(&t.received),
            dropped: t.dropped.clone(),
            lost: t.lost.clone(),
            rejoined: t.rejoined.clone(),
        },
        key,
    )
}

/// `wire`'s bytes, then their MAC under `key`.
fn sealed(wire: &Wire, key: &RunKey) -> Vec<u8> {
    let mut bytes = bincode::serde::encode_to_vec(wire, bincode::config::standard())
        .expect("a report always encodes");
    let tag = key.tag(&bytes);
    bytes.extend_from_slice(&tag);
    bytes
}

/// The agent a step report says it is from, read off its first fields without its MAC
/// checked (for routing only: whoever acts on a report decodes it with [`decode`]).
pub fn report_sender(bytes: &[u8]) -> Option<u32> {
    let cfg = bincode::config::standard().with_limit::<64>();
    let ((_step, agent), _): ((u64, u32), usize) =
        bincode::serde::decode_from_slice(bytes, cfg).ok()?;
    Some(agent)
}

/// Decodes a report of a run of `agents` agents after checking its MAC; trailing
/// bytes, a truncated report, a repeated (peer, kind) or more flows than the run can
/// have are an error.
pub fn decode(bytes: &[u8], key: &RunKey, agents: usize) -> Result<StepTraffic, DecodeError> {
    let Some(split) = bytes.len().checked_sub(std::mem::size_of::<Tag>()) else {
        return Err(DecodeError::Unauthenticated);
    };
    let (body, tag) = bytes.split_at(split);
    let tag: &Tag = tag.try_into().expect("split at the tag's length");
    if !key.verify(body, tag) {
        return Err(DecodeError::Unauthenticated);
    }
    let (w, used): (Wire, usize) =
        bincode::serde::decode_from_slice(body, bincode::config::standard())
            .map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if used != body.len() {
        return Err(DecodeError::Malformed(format!(
            "{} trailing bytes after the report",
            body.len() - used
        )));
    }
    // Every kind with every agent and the coordinator, and what is left: a flow with an
    // id no agent has comes only from a peer message (a state or a round) its receiver
    // dropped, and each such sender has a drop entry of its own in the report, at least
    // three bytes for its two flows at most.
    let limit = Kind::ALL.len() * (agents + 1) + body.len();
    Ok(StepTraffic {
        step: w.step,
        agent: w.agent,
        incarnation: w.incarnation,
        sent: expand(&w.sent, limit)?,
        received: expand(&w.received, limit)?,
        dropped: w.dropped,
        lost: w.lost,
        rejoined: w.rejoined,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use coverage_link::traffic::{COORDINATOR_PEER, DropReason, TrafficCounter};
    use proptest::prelude::*;

    fn key() -> RunKey {
        RunKey::derive(&RunKey::fresh().unwrap(), "report-test", 0)
    }

    /// Agent 0's step with everyone hearing everyone among `n`: a tick, its state to
    /// and from each other agent, rounds with a few, a command.
    fn everyone(n: u32) -> StepTraffic {
        let mut c = TrafficCounter::default();
        c.received(COORDINATOR_PEER, Kind::Tick, 400);
        for j in 1..n {
            c.sent(j, Kind::State, 296);
            c.received(j, Kind::State, 296);
        }
        for j in [1, 5, 9] {
            c.sent(j, Kind::Round, 104);
            c.received(j, Kind::Round, 104);
        }
        c.sent(COORDINATOR_PEER, Kind::Command, 200);
        c.take(7, 0, 1)
    }

    #[test]
    fn reports_round_trip_and_malformed_bytes_are_refused() {
        let mut c = TrafficCounter::default();
        c.received(COORDINATOR_PEER, Kind::Tick, 400);
        for peer in [1, 2, 2] {
            c.sent(peer, Kind::State, 256);
        }
        c.dropped(2, DropReason::Duplicate);
        let mut t = c.take(7, 0, 3);
        t.lost = vec![5];
        let k = key();
        let bytes = encode(&t, &k);
        assert_eq!(decode(&bytes, &k, 4).unwrap(), t);
        assert_eq!(report_sender(&bytes), Some(0));
        assert!(decode(&bytes[..bytes.len() - 1], &k, 4).is_err());
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(decode(&longer, &k, 4).is_err());
        assert!(decode(&[0xff; 5], &k, 4).is_err());
        assert!(matches!(
            decode(&bytes, &key(), 4),
            Err(DecodeError::Unauthenticated)
        ));
        // Well sealed but not a report.
        let mut junk = vec![0xff; 5];
        junk.extend_from_slice(&k.tag(&junk));
        assert!(matches!(
            decode(&junk, &k, 4),
            Err(DecodeError::Malformed(_))
        ));
    }

    /// The flows of everyone hearing everyone go as a few runs: the report's size no
    /// longer grows with the peers.
    #[test]
    fn a_report_of_everyone_is_a_few_runs_whatever_n() {
        let k = key();
        let (small, large) = (everyone(8), everyone(256));
        assert_eq!(large.sent.len(), 255 + 3 + 1);
        assert_eq!(decode(&encode(&large, &k), &k, 256).unwrap(), large);
        let (a, b) = (encode(&small, &k).len(), encode(&large, &k).len());
        assert!(b <= a + 8, "{a} bytes at N = 8, {b} at N = 256");
        assert_eq!(runs(&large.received)[Kind::State as usize].len(), 1);
        assert_eq!(runs(&large.sent)[Kind::State as usize].len(), 1);
    }

    /// Sealed under the run's key but claiming more flows than a run can have, or a
    /// (peer, kind) twice: refused, nothing expanded.
    #[test]
    fn a_sealed_report_claiming_too_much_is_refused() {
        let k = key();
        let sealed = |w: &Wire| sealed(w, &k);
        let with = |peers: Vec<PeerRun>| Wire {
            step: 1,
            agent: 0,
            incarnation: 0,
            sent: [Vec::new(), peers, Vec::new(), Vec::new()],
            received: Default::default(),
            dropped: Vec::new(),
            lost: Vec::new(),
            rejoined: Vec::new(),
        };
        let one = Count {
            messages: 1,
            bytes: 1,
        };
        let huge = with(vec![PeerRun {
            first: 0,
            more: u32::MAX - 1,
            count: one,
        }]);
        let err = decode(&sealed(&huge), &k, 64).unwrap_err().to_string();
        assert!(err.contains("more than"), "{err}");
        let past = with(vec![PeerRun {
            first: u32::MAX,
            more: 1,
            count: one,
        }]);
        assert!(matches!(
            decode(&sealed(&past), &k, 64),
            Err(DecodeError::Malformed(_))
        ));
        let twice = with(vec![
            PeerRun {
                first: 3,
                more: 2,
                count: one,
            },
            PeerRun {
                first: 5,
                more: 0,
                count: one,
            },
        ]);
        let err = decode(&sealed(&twice), &k, 64).unwrap_err().to_string();
        assert!(err.contains("twice"), "{err}");
    }

    /// A (peer, kind, times, bytes) to count: mostly one message of a usual size, so
    /// that neighbouring peers often share a count and make runs.
    fn flow() -> impl Strategy<Value = (u32, usize, u64, u64)> {
        (
            0u32..40,
            0usize..4,
            prop_oneof![3 => Just(1u64), 1 => 1u64..4],
            prop_oneof![3 => Just(296u64), 1 => 0u64..600],
        )
    }

    proptest! {
        /// Any report an agent can make comes back as it went.
        #[test]
        fn any_report_round_trips(
            sent in proptest::collection::vec(flow(), 0..120),
            received in proptest::collection::vec(flow(), 0..120),
            coordinator in any::<bool>(),
            stranger in proptest::option::of(1000u32..u32::MAX - 2),
        ) {
            let mut c = TrafficCounter::default();
            for &(peer, kind, times, bytes) in &sent {
                for _ in 0..times {
                    c.sent(peer, Kind::ALL[kind], bytes as usize);
                }
            }
            for &(peer, kind, times, bytes) in &received {
                for _ in 0..times {
                    c.received(peer, Kind::ALL[kind], bytes as usize);
                }
            }
            if coordinator {
                c.received(COORDINATOR_PEER, Kind::Tick, 400);
            }
            if let Some(s) = stranger {
                c.received(s, Kind::State, 296);
                c.dropped(s, DropReason::UnknownSender);
            }
            let t = c.take(3, 2, 1);
            let k = key();
            prop_assert_eq!(decode(&encode(&t, &k), &k, 40).unwrap(), t);
        }
    }
}
