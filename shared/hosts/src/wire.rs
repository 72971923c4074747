//! What the coordinator and the host daemons say to each other (the data plane is
//! relayed frames, [`coverage_ipc::bus::relay::Frame`]): serde values in bincode,
//! sealed with a keyed BLAKE3 MAC.
//!
//! Contract:
//! - Before a run names it, a host proves it holds the base key (`--key FILE`): its
//!   [`Hello`] and the coordinator's [`ToHost::Welcome`] are sealed under that key.
//!   Within a run, every message is sealed under the run's key (derived from the base
//!   key, the run's name and a salt the welcome carries).
//! - A refusal is the one message sent in the clear (a host with the wrong key could
//!   check nothing else): it only tells the host to give up, which is what anyone who
//!   can drop its traffic could make it do anyway.
//! - Every sealed message carries a sequence number that rises, and its route (who
//!   sent it to whom, [`route`]); a receiver takes only its own route, and numbers
//!   above the last it took on it (no replays, and no message copied onto another
//!   host's key).
//! - Nothing is decoded beyond [`LIMIT`] bytes, whatever a length on the wire says.

use coverage_link::auth::{RunKey, Tag};
use serde::{Deserialize, Serialize, de::DeserializeOwned};

/// A host asks to take part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub name: String,
    pub pid: u32,
    /// Fresh per hello: the welcome names it, so an old welcome is not taken.
    pub nonce: u64,
    /// The daemon's version: a coordinator of another version refuses it.
    pub version: String,
}

/// The run, as a host needs it (it has no run folder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    /// The hello it answers.
    pub nonce: u64,
    /// The run's bus name and size.
    pub run: String,
    pub agents: usize,
    /// The salt the run's key is derived with (with the run's name).
    pub salt: u64,
    /// Which host runs each agent (names).
    pub placement: Vec<String>,
    /// The run's `run.json` as the coordinator wrote it, and its `scenario.toml`.
    pub run_json: String,
    pub scenario: String,
}

/// The coordinator to one host.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ToHost {
    Welcome(Box<Welcome>),
    /// Not admitted (sent in the clear).
    Refused {
        why: String,
    },
    /// Start agent `id` as `incarnation`.
    Start {
        id: u32,
        incarnation: u32,
    },
    /// SIGKILL the current process of agent `id`.
    Kill {
        id: u32,
    },
    /// The run's network faults as they stand (`network.json`), the `epoch`-th time
    /// they changed: written before any agent sees a tick of that epoch.
    Network {
        epoch: u32,
        json: String,
    },
    /// The run is over: stop the agents (they have had their stop tick), clean up.
    Stop,
}

/// One host to the coordinator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum FromHost {
    /// The run's services exist on the host and its relay runs: agents may start.
    Ready,
    /// The host could not set up the run (why); it keeps nothing of it.
    Unready {
        why: String,
    },
    Started {
        id: u32,
        incarnation: u32,
        pid: u32,
    },
    Failed {
        id: u32,
        incarnation: u32,
        why: String,
    },
    Killed {
        id: u32,
        was_running: bool,
    },
    /// The network faults of `epoch` are in the run's folder on the host.
    NetworkSet {
        epoch: u32,
    },
    /// An agent's process ended (how).
    Exited {
        id: u32,
        incarnation: u32,
        status: String,
    },
    /// Leaving: the run's end (or the coordinator gone); what it relayed, and the
    /// objects it removed and left on its host.
    Bye(Bye),
}

/// A host's last word.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Bye {
    pub relay: RelayStats,
    /// Shared-memory objects of the run removed at the end, and still there after.
    pub removed: usize,
    pub left: usize,
    /// Agents that had to be killed at the end.
    pub killed: Vec<u32>,
}

/// What one side's relay carried.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RelayStats {
    pub frames_out: u64,
    pub bytes_out: u64,
    pub frames_in: u64,
    pub bytes_in: u64,
    /// Frames refused at the door (not under the run's key, not for this host,
    /// undecodable).
    pub refused: u64,
}

/// A line of an agent's log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogLine {
    pub id: u32,
    pub incarnation: u32,
    pub line: String,
}

/// The route of a message from `from` to `to` (host names, or `coordinator`), with
/// its kind (`ctl`, `ev`, `log`, `hello`).
pub fn route(from: &str, to: &str, kind: &str) -> String {
    format!("{from}>{to}:{kind}")
}

/// The largest value decoded: a welcome carries a scenario file and a run file.
pub const LIMIT: usize = 4 << 20;

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<LIMIT>()
}

/// Why bytes were not taken.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    #[error("not sealed under the key")]
    Unauthenticated,
    #[error("for {got}, not {want}")]
    Misrouted { got: String, want: String },
    #[error("a copy of a message already taken (sequence {0})")]
    Replayed(u64),
    #[error("malformed: {0}")]
    Malformed(String),
}

const SEALED: u8 = 0;
const PLAIN: u8 = 1;

/// `msg` with sequence number `seq` on `route`, sealed under `key`.
pub fn seal<T: Serialize>(msg: &T, seq: u64, route: &str, key: &RunKey) -> Vec<u8> {
    let mut bytes = vec![SEALED];
    bytes.extend(
        bincode::serde::encode_to_vec((seq, route, msg), config())
            .expect("wire values always encode"),
    );
    let tag = key.tag(&bytes);
    bytes.extend_from_slice(&tag);
    bytes
}

/// `msg` in the clear (only [`ToHost::Refused`]).
pub fn plain<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut bytes = vec![PLAIN];
    bytes.extend(
        bincode::serde::encode_to_vec((0u64, "", msg), config())
            .expect("wire values always encode"),
    );
    bytes
}

/// Whether `bytes` were sent in the clear.
pub fn is_plain(bytes: &[u8]) -> bool {
    bytes.first() == Some(&PLAIN)
}

fn decode<T: DeserializeOwned>(body: &[u8]) -> Result<(u64, String, T), WireError> {
    let ((seq, route, msg), used): ((u64, String, T), usize) =
        bincode::serde::decode_from_slice(body, config())
            .map_err(|e| WireError::Malformed(e.to_string()))?;
    if used != body.len() {
        return Err(WireError::Malformed(format!(
            "{} trailing bytes",
            body.len() - used
        )));
    }
    Ok((seq, route, msg))
}

/// The message in `bytes` sealed under `key` on `route`, and its sequence number.
pub fn open<T: DeserializeOwned>(
    bytes: &[u8],
    route: &str,
    key: &RunKey,
) -> Result<(u64, T), WireError> {
    let split = bytes
        .len()
        .checked_sub(std::mem::size_of::<Tag>())
        .filter(|&s| s >= 1 && bytes[0] == SEALED)
        .ok_or(WireError::Unauthenticated)?;
    let (body, tag) = bytes.split_at(split);
    if !key.verify(body, tag.try_into().expect("split at the tag's length")) {
        return Err(WireError::Unauthenticated);
    }
    let (seq, got, msg) = decode(&body[1..])?;
    if got != route {
        return Err(WireError::Misrouted {
            got,
            want: route.to_string(),
        });
    }
    Ok((seq, msg))
}

/// What a message not sealed under the key says it is (a hello's name, to answer it),
/// if it decodes at all; never believed.
pub fn peek<T: DeserializeOwned>(bytes: &[u8]) -> Option<T> {
    let body = bytes.get(1..bytes.len().checked_sub(std::mem::size_of::<Tag>())?)?;
    decode(body).ok().map(|(_, _, m)| m)
}

/// A message sent in the clear.
pub fn open_plain<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    match bytes.split_first() {
        Some((&PLAIN, body)) => decode(body).map(|(_, _, m)| m),
        _ => Err(WireError::Malformed("not a plain message".into())),
    }
}

/// Sequence numbers taken, per sender: refuses what is not above the last.
#[derive(Debug, Default)]
pub struct Replay(std::collections::HashMap<String, u64>);

impl Replay {
    pub fn check(&mut self, sender: &str, seq: u64) -> Result<(), WireError> {
        let last = self.0.entry(sender.to_string()).or_insert(0);
        if seq <= *last {
            return Err(WireError::Replayed(seq));
        }
        *last = seq;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key() -> RunKey {
        RunKey::derive(&RunKey::fresh().unwrap(), "wire-test", 1)
    }

    #[test]
    fn sealed_messages_open_only_under_their_key_on_their_route_and_once() {
        let k = key();
        let msg = ToHost::Start {
            id: 3,
            incarnation: 1,
        };
        let to_h1 = route("coordinator", "h1", "ctl");
        let bytes = seal(&msg, 5, &to_h1, &k);
        assert_eq!(open::<ToHost>(&bytes, &to_h1, &k), Ok((5, msg.clone())));
        assert_eq!(
            open::<ToHost>(&bytes, &to_h1, &key()),
            Err(WireError::Unauthenticated)
        );
        // Copied onto another host's key: refused.
        assert!(matches!(
            open::<ToHost>(&bytes, &route("coordinator", "h0", "ctl"), &k),
            Err(WireError::Misrouted { .. })
        ));
        let mut flipped = bytes.clone();
        flipped[3] ^= 1;
        assert_eq!(
            open::<ToHost>(&flipped, &to_h1, &k),
            Err(WireError::Unauthenticated)
        );
        assert_eq!(
            open::<ToHost>(&[], &to_h1, &k),
            Err(WireError::Unauthenticated)
        );
        // A length on the wire far beyond the limit is an error, not an allocation.
        let mut huge = vec![PLAIN, 0, 0];
        huge.extend([0xfd, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x3f, 0x00]);
        huge.extend([0u8; 40]);
        assert!(open_plain::<ToHost>(&huge).is_err());
        assert!(peek::<Hello>(&huge).is_none());
        let mut r = Replay::default();
        assert!(r.check("h", 5).is_ok());
        assert_eq!(r.check("h", 5), Err(WireError::Replayed(5)));
        assert!(r.check("g", 1).is_ok());
        let refusal = ToHost::Refused { why: "x".into() };
        let p = plain(&refusal);
        assert!(is_plain(&p) && !is_plain(&bytes));
        assert_eq!(open_plain::<ToHost>(&p), Ok(refusal));
        assert_eq!(
            open::<ToHost>(&p, &to_h1, &k),
            Err(WireError::Unauthenticated)
        );
    }
}
