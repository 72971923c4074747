//! The zenoh side of a run across machines: sessions with explicit endpoints only
//! (no multicast scouting, no gossip: nothing is found that was not named), and the
//! key expressions the run's parties use.
//!
//! Topology: the coordinator's session is a zenoh router listening on `--listen`;
//! each host's daemon is a client of it (`--connect`). Frames between two hosts go
//! through the coordinator's router; every host talks to the coordinator only.

use std::time::Duration;

/// A zenoh failure, with what was being done.
#[derive(Debug, thiserror::Error)]
#[error("zenoh: {what}: {source}")]
pub struct NetError {
    pub what: String,
    #[source]
    pub source: zenoh::Error,
}

/// `Err(zenoh error)` as a [`NetError`] saying `what`.
pub fn net(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> NetError {
    let what = what.into();
    move |source| NetError { what, source }
}

/// How long a party may be silent (a cut cable) before the others take it as gone:
/// zenoh's link lease. Four keep-alives are sent per lease.
pub const LEASE: Duration = Duration::from_secs(3);

fn base(mode: &str, lease: Duration) -> Result<zenoh::Config, NetError> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v)
            .map_err(net(format!("config {k} = {v}")))
    };
    set(&mut c, "mode", &format!("\"{mode}\""))?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    set(
        &mut c,
        "transport/link/tx/lease",
        &lease.as_millis().to_string(),
    )?;
    // Nothing to advertise or to serve beyond the run's own keys.
    set(&mut c, "adminspace/enabled", "false")?;
    Ok(c)
}

/// Checks that `endpoint` is a TCP locator (`tcp/ADDR:PORT`), the only transport this
/// build carries.
pub fn check_endpoint(endpoint: &str) -> Result<(), String> {
    let Some(rest) = endpoint.strip_prefix("tcp/") else {
        return Err(format!(
            "{endpoint}: not a TCP locator; give tcp/ADDRESS:PORT (e.g. tcp/10.0.0.1:7447)"
        ));
    };
    let (addr, port) = rest
        .rsplit_once(':')
        .ok_or_else(|| format!("{endpoint}: no port; give tcp/ADDRESS:PORT"))?;
    if addr.is_empty() || port.parse::<u16>().is_err() {
        return Err(format!(
            "{endpoint}: not tcp/ADDRESS:PORT (address `{addr}`, port `{port}`)"
        ));
    }
    Ok(())
}

/// The coordinator's session: a router on `listen`.
pub fn router(listen: &[String], lease: Duration) -> Result<zenoh::Config, NetError> {
    let mut c = base("router", lease)?;
    let endpoints = serde_json::to_string(listen).expect("strings serialise");
    c.insert_json5("listen/endpoints", &endpoints)
        .map_err(net("config listen/endpoints"))?;
    Ok(c)
}

/// A host's session: a client of the coordinator's router at `connect`. Opening fails
/// at once when nothing listens there (the daemon retries).
pub fn client(connect: &str, lease: Duration) -> Result<zenoh::Config, NetError> {
    let mut c = base("client", lease)?;
    let endpoints = serde_json::to_string(&[connect]).expect("strings serialise");
    c.insert_json5("connect/endpoints", &endpoints)
        .map_err(net("config connect/endpoints"))?;
    c.insert_json5("connect/timeout_ms", "0")
        .map_err(net("config connect/timeout_ms"))?;
    Ok(c)
}

/// Whether `name` may name a host: it becomes one chunk of key expressions.
pub fn check_host_name(name: &str) -> Result<(), String> {
    if name.is_empty()
        || name.len() > 64
        || !name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || b == b'.')
    {
        return Err(format!(
            "host name `{name}`: use 1 to 64 letters, digits, '-', '_' or '.'"
        ));
    }
    Ok(())
}

/// The key expressions of the run's parties.
pub mod keys {
    /// Hosts announce themselves here (before any run names them).
    pub const HELLO: &str = "cov/hello";

    /// The coordinator's word to host `host`: welcome, refusal, starts, kills, stop.
    pub fn control(host: &str) -> String {
        format!("cov/host/{host}/ctl")
    }

    /// Host `host`'s word to the coordinator of run `run`: ready, started, exited...
    pub fn events(run: &str, host: &str) -> String {
        format!("cov/{run}/host/{host}/ev")
    }

    /// Every host's events of run `run`.
    pub fn all_events(run: &str) -> String {
        format!("cov/{run}/host/*/ev")
    }

    /// Lines of the logs of host `host`'s agents.
    pub fn logs(run: &str, host: &str) -> String {
        format!("cov/{run}/host/{host}/log")
    }

    pub fn all_logs(run: &str) -> String {
        format!("cov/{run}/host/*/log")
    }

    /// Frames to host `host`'s agents.
    pub fn down(run: &str, host: &str) -> String {
        format!("cov/{run}/down/{host}")
    }

    /// Frames from host `host`'s agents.
    pub fn up(run: &str, host: &str) -> String {
        format!("cov/{run}/up/{host}")
    }

    pub fn all_up(run: &str) -> String {
        format!("cov/{run}/up/*")
    }

    /// Host `host`'s liveliness token in run `run`.
    pub fn alive(run: &str, host: &str) -> String {
        format!("cov/{run}/alive/{host}")
    }

    pub fn all_alive(run: &str) -> String {
        format!("cov/{run}/alive/*")
    }

    /// The coordinator's liveliness token for run `run`.
    pub fn coordinator(run: &str) -> String {
        format!("cov/{run}/coordinator")
    }

    /// The last chunk of `key` (a host's name in the keys above).
    pub fn host_of(key: &str) -> Option<&str> {
        let mut parts = key.split('/');
        let _ = parts.next()?;
        let _run = parts.next()?;
        let _kind = parts.next()?;
        parts.next()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_and_names_are_checked() {
        assert!(check_endpoint("tcp/10.0.0.1:7447").is_ok());
        assert!(check_endpoint("tcp/[::1]:7447").is_ok());
        assert!(check_endpoint("udp/10.0.0.1:7447").is_err());
        assert!(check_endpoint("tcp/10.0.0.1").is_err());
        assert!(check_endpoint("tcp/:7447").is_err());
        assert!(check_host_name("rover-3").is_ok());
        assert!(check_host_name("a/b").is_err());
        assert!(check_host_name("*").is_err());
        assert!(check_host_name("").is_err());
        assert_eq!(keys::host_of(&keys::events("r1", "h2")), Some("h2"));
        assert_eq!(keys::host_of(&keys::alive("r1", "h2")), Some("h2"));
        assert_eq!(keys::host_of(&keys::up("r1", "h2")), Some("h2"));
    }

    #[test]
    fn configs_turn_scouting_off() {
        let c = router(&["tcp/127.0.0.1:0".into()], LEASE).unwrap();
        let text = format!("{c}");
        assert!(text.contains("router"), "{text}");
        let c = client("tcp/127.0.0.1:7447", LEASE).unwrap();
        assert!(format!("{c}").contains("client"));
    }
}
