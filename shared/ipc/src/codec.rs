//! The codec between the domain types of `coverage_link` and the bytes that cross
//! iceoryx2: one module, so a message's wire form is defined once.
//!
//! Step reports are variable-length: bincode 2 (pinned `=2.0.1`: 3.0.0 on the registry
//! is an empty release that does not build) with its standard configuration
//! (variable-length integers, so a report of a few peers is a few dozen bytes).

use coverage_link::traffic::StepTraffic;

/// Why a step report could not be decoded.
#[derive(Debug, thiserror::Error)]
#[error("malformed traffic report: {0}")]
pub struct DecodeError(String);

/// A step report's bytes.
pub fn encode(t: &StepTraffic) -> Vec<u8> {
    bincode::serde::encode_to_vec(t, bincode::config::standard())
        .expect("a StepTraffic always encodes")
}

/// Decodes a report; trailing bytes or a truncated report are an error.
pub fn decode(bytes: &[u8]) -> Result<StepTraffic, DecodeError> {
    let (t, used): (StepTraffic, usize) =
        bincode::serde::decode_from_slice(bytes, bincode::config::standard())
            .map_err(|e| DecodeError(e.to_string()))?;
    if used != bytes.len() {
        return Err(DecodeError(format!(
            "{} trailing bytes after the report",
            bytes.len() - used
        )));
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use coverage_link::traffic::{COORDINATOR_PEER, DropReason, Kind, TrafficCounter};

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
        let bytes = encode(&t);
        assert_eq!(decode(&bytes).unwrap(), t);
        assert!(decode(&bytes[..bytes.len() - 1]).is_err());
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(decode(&longer).is_err());
        assert!(decode(&[0xff; 5]).is_err());
    }
}
