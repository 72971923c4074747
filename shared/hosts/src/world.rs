//! The coordinator's side of a run across machines: a zenoh router on `--listen`
//! that hosts join, the placement of agents on them, and the remote half of the
//! coordinator's fleet (starting, killing and watching agents through their hosts).
//!
//! Contract:
//! - [`Hosts::wait_for`] admits hosts whose hello is sealed under the base key, until
//!   `k` have joined or the deadline passes (then the error names who joined and how
//!   many are missing). A hello under another key, of another version, or under a name
//!   already taken is refused: logged, answered with the reason, and kept for the
//!   summary ([`Hosts::refused`]); the run is not affected.
//! - [`Hosts::welcome`] hands every host the run (its `run.json`, `scenario.toml`, the
//!   key's salt and the placement), starts the coordinator's bridge, and waits until
//!   every host's relay is up.
//! - Requests to a host ([`Hosts::start`], [`Hosts::kill`]) wait for its answer; what
//!   else it says meanwhile (exits) is kept. A host whose liveliness token goes (its
//!   daemon died, or its network is cut for a lease) is lost: every agent on it is
//!   reported exited with `host-lost`.
//! - Agents' log lines are appended to `RUN/logs/agent-<id>.log`
//!   (`agent-<id>.<k>.log` for incarnation `k`) as they come.

use crate::bridge::{Bridge, BridgeSpec};
use crate::net::{self, keys, net};
use crate::wire::{self, Bye, FromHost, Hello, LogLine, Replay, ToHost, Welcome};
use anyhow::{Context, Result, bail};
use coverage_ipc::bus::RunBus;
use coverage_link::auth::RunKey;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// How long a host has to answer a request (start, kill) or to come up.
pub const ANSWER: Duration = Duration::from_secs(30);

/// A host that joined.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Joined {
    pub name: String,
    pub pid: u32,
    nonce: u64,
}

/// A host refused at the door, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub name: String,
    pub why: String,
}

enum Incoming {
    Hello(Vec<u8>),
    Event { host: String, bytes: Vec<u8> },
    Alive { host: String, alive: bool },
}

/// The hosts of a run, from the coordinator.
pub struct Hosts {
    session: zenoh::Session,
    base: RunKey,
    rx: mpsc::Receiver<Incoming>,
    tx: mpsc::Sender<Incoming>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    joined: Vec<Joined>,
    refused: Vec<Refusal>,
    /// The only host names admitted, when the placement names them.
    expected: Option<BTreeSet<String>>,
    run: Option<InRun>,
}

/// What the hosts of a run have said.
struct InRun {
    key: RunKey,
    placement: Vec<String>,
    /// Per host, the last sequence number sent to it.
    seq: HashMap<String, u64>,
    replay: Replay,
    /// The run is ending: hosts leave in order.
    stopping: bool,
    /// Hosts that could not set up the run, and why.
    unready: BTreeMap<String, String>,
    bridge: Option<Bridge>,
    /// What the bridge carried, once stopped.
    final_relay: wire::RelayStats,
    _token: zenoh::liveliness::LivelinessToken,
    _logs: zenoh::pubsub::Subscriber<()>,
    _alive: zenoh::pubsub::Subscriber<()>,
    ready: BTreeSet<String>,
    lost: BTreeSet<String>,
    started: HashMap<(u32, u32), Result<u32, String>>,
    killed: HashMap<u32, bool>,
    /// Per host, the last network epoch it wrote.
    network: HashMap<String, u32>,
    exits: HashMap<(u32, u32), String>,
    byes: BTreeMap<String, Bye>,
}

impl InRun {
    /// The run's hosts not lost, by name.
    fn live_hosts(&self) -> Vec<String> {
        let hosts: BTreeSet<&String> = self.placement.iter().collect();
        hosts
            .into_iter()
            .filter(|h| !self.lost.contains(*h))
            .cloned()
            .collect()
    }
}

impl Hosts {
    /// Listens on `listen` (a zenoh router, scouting off), for hosts holding `base`.
    pub fn listen(listen: &[String], base: RunKey, lease: Duration) -> Result<Hosts> {
        for e in listen {
            net::check_endpoint(e).map_err(anyhow::Error::msg)?;
        }
        let session = zenoh::open(net::router(listen, lease)?)
            .wait()
            .map_err(net(format!("listen on {}", listen.join(", "))))?;
        let (tx, rx) = mpsc::channel();
        let hello_tx = tx.clone();
        let hello = session
            .declare_subscriber(keys::HELLO)
            .callback(move |s| {
                let _ = hello_tx.send(Incoming::Hello(s.payload().to_bytes().into_owned()));
            })
            .wait()
            .map_err(net("subscribe to hellos"))?;
        Ok(Hosts {
            session,
            base,
            rx,
            tx,
            subscribers: vec![hello],
            joined: Vec::new(),
            refused: Vec::new(),
            expected: None,
            run: None,
        })
    }

    /// Admits only hosts named in `names` (a placement given by name).
    pub fn expect(&mut self, names: BTreeSet<String>) {
        self.expected = Some(names);
    }

    /// The hosts refused at the door.
    pub fn refused(&self) -> &[Refusal] {
        &self.refused
    }

    /// Admits hosts until `k` have joined; fails at `deadline` naming who is missing.
    pub fn wait_for(&mut self, k: usize, within: Duration, endpoint: &str) -> Result<()> {
        let deadline = Instant::now() + within;
        let mut told = Instant::now();
        while self.joined.len() < k {
            if coverage_ipc::guard::termination_requested() {
                bail!("interrupted while waiting for hosts");
            }
            let now = Instant::now();
            if now >= deadline {
                let names: Vec<&str> = self.joined.iter().map(|j| j.name.as_str()).collect();
                bail!(
                    "waited {}s for {k} hosts at {endpoint}: {} joined ({}), {} missing; start `agent host --connect {endpoint} --key FILE --name NAME` on each machine{}",
                    within.as_secs(),
                    names.len(),
                    if names.is_empty() {
                        "none".to_string()
                    } else {
                        names.join(", ")
                    },
                    k - names.len(),
                    if self.refused.is_empty() {
                        String::new()
                    } else {
                        format!(
                            "; refused: {}",
                            self.refused
                                .iter()
                                .map(|r| format!("{} ({})", r.name, r.why))
                                .collect::<Vec<_>>()
                                .join(", ")
                        )
                    }
                );
            }
            if now.duration_since(told) >= Duration::from_secs(5) {
                tracing::info!(joined = self.joined.len(), of = k, "waiting for hosts");
                told = now;
            }
            if let Ok(Incoming::Hello(bytes)) = self
                .rx
                .recv_timeout((deadline - now).min(Duration::from_millis(100)))
            {
                self.hello(&bytes);
            }
        }
        Ok(())
    }

    fn hello(&mut self, bytes: &[u8]) {
        // The name in a hello is only believed once it opens under the base key on its
        // route; before, it is only used to answer it.
        let claimed = wire::peek::<Hello>(bytes).map(|h| h.name);
        let route = |name: &str| wire::route(name, "coordinator", "hello");
        let opened = claimed
            .as_deref()
            .map(|name| wire::open::<Hello>(bytes, &route(name), &self.base));
        let (nonce, hello) = match opened {
            Some(Ok(h)) => h,
            Some(Err(e)) => {
                let name = claimed.unwrap_or_default();
                self.refuse(&name, &format!("its hello is {e} (the run's base key)"));
                return;
            }
            None => {
                tracing::warn!("a hello that does not decode ignored");
                return;
            }
        };
        if net::check_host_name(&hello.name).is_err() {
            return;
        }
        if hello.version != env!("CARGO_PKG_VERSION") {
            let why = format!(
                "version {} (this coordinator is {})",
                hello.version,
                env!("CARGO_PKG_VERSION")
            );
            self.refuse(&hello.name, &why);
            return;
        }
        if let Some(names) = &self.expected
            && !names.contains(&hello.name)
        {
            let why = format!(
                "`{}` is not one of the hosts the placement names ({})",
                hello.name,
                names.iter().cloned().collect::<Vec<_>>().join(", ")
            );
            self.refuse(&hello.name, &why);
            return;
        }
        let before_the_run = self.run.is_none();
        match self.joined.iter_mut().find(|j| j.name == hello.name) {
            // The same daemon saying hello again.
            Some(j) if j.pid == hello.pid && j.nonce == nonce => {}
            // A daemon of that name started again (or a copy of an older hello): the
            // newest hello stands, and the daemon that sent it keeps saying it until
            // welcomed, so its own stands at the welcome.
            Some(j) if before_the_run => {
                tracing::info!(host = %hello.name, pid = hello.pid, "host said hello again");
                j.pid = hello.pid;
                j.nonce = nonce;
            }
            Some(_) => {}
            None if !before_the_run => {
                self.refuse(&hello.name, "the run has started");
            }
            None => {
                tracing::info!(host = %hello.name, pid = hello.pid, "host joined");
                self.joined.push(Joined {
                    name: hello.name,
                    pid: hello.pid,
                    nonce,
                });
            }
        }
    }

    fn refuse(&mut self, name: &str, why: &str) {
        if self.refused.iter().any(|r| r.name == name && r.why == why) {
            return;
        }
        // Never to a host that has joined: a forged hello must not turn it away.
        let answer = !self.joined.iter().any(|j| j.name == name);
        tracing::warn!(host = %name, "host refused: {why}");
        self.refused.push(Refusal {
            name: name.to_string(),
            why: why.to_string(),
        });
        if answer && net::check_host_name(name).is_ok() {
            let refusal = ToHost::Refused {
                why: why.to_string(),
            };
            let _ = self
                .session
                .put(keys::control(name), wire::plain(&refusal))
                .wait();
        }
    }

    /// Round-robin placement over the hosts sorted by name: agent `i` on host
    /// `i mod k`.
    pub fn round_robin(&self, agents: usize) -> Vec<String> {
        let mut names: Vec<&str> = self.joined.iter().map(|j| j.name.as_str()).collect();
        names.sort_unstable();
        (0..agents)
            .map(|i| names[i % names.len()].to_string())
            .collect()
    }

    /// Hands every host the run and starts the coordinator's bridge (the run's
    /// services must exist); returns once every host's relay is up. `logs` is the
    /// run's `logs/` folder.
    #[allow(clippy::too_many_arguments)]
    pub fn welcome(
        &mut self,
        run: &RunBus,
        key: &RunKey,
        salt: u64,
        placement: Vec<String>,
        run_json: String,
        scenario: String,
        logs: PathBuf,
    ) -> Result<()> {
        let token = self
            .session
            .liveliness()
            .declare_token(keys::coordinator(&run.name))
            .wait()
            .map_err(net("declare the coordinator's token"))?;
        let events_tx = self.tx.clone();
        let events = self
            .session
            .declare_subscriber(keys::all_events(&run.name))
            .callback(move |s| {
                let Some(host) = keys::host_of(s.key_expr().as_str()) else {
                    return;
                };
                let _ = events_tx.send(Incoming::Event {
                    host: host.to_string(),
                    bytes: s.payload().to_bytes().into_owned(),
                });
            })
            .wait()
            .map_err(net("subscribe to the hosts' events"))?;
        self.subscribers.push(events);
        std::fs::create_dir_all(&logs)
            .with_context(|| format!("cannot create {}", logs.display()))?;
        let log_key = key.clone();
        let log_files = std::sync::Mutex::new(BTreeMap::<(u32, u32), std::fs::File>::new());
        let logs_sub = self
            .session
            .declare_subscriber(keys::all_logs(&run.name))
            .callback(move |s| {
                let Some(host) = keys::host_of(s.key_expr().as_str()) else {
                    return;
                };
                let route = wire::route(host, "coordinator", "log");
                let bytes = s.payload().to_bytes();
                let Ok((_, line)) = wire::open::<LogLine>(&bytes, &route, &log_key) else {
                    return;
                };
                let mut files = log_files.lock().unwrap();
                let file =
                    files
                        .entry((line.id, line.incarnation))
                        .or_insert_with_key(|&(id, k)| {
                            let name = match k {
                                0 => format!("agent-{id}.log"),
                                k => format!("agent-{id}.{k}.log"),
                            };
                            std::fs::OpenOptions::new()
                                .create(true)
                                .append(true)
                                .open(logs.join(name))
                                .unwrap_or_else(|_| tempfile_sink())
                        });
                use std::io::Write;
                let _ = writeln!(file, "{}", line.line);
            })
            .wait()
            .map_err(net("subscribe to the agents' logs"))?;
        let alive_tx = self.tx.clone();
        let alive = self
            .session
            .liveliness()
            .declare_subscriber(keys::all_alive(&run.name))
            .callback(move |s| {
                let Some(host) = keys::host_of(s.key_expr().as_str()) else {
                    return;
                };
                let _ = alive_tx.send(Incoming::Alive {
                    host: host.to_string(),
                    alive: s.kind() == zenoh::sample::SampleKind::Put,
                });
            })
            .wait()
            .map_err(net("watch the hosts"))?;
        let bridge = Bridge::start(
            &self.session,
            BridgeSpec {
                run: run.clone(),
                key: key.clone(),
                placement: placement.clone(),
                host: None,
            },
        )?;
        self.run = Some(InRun {
            key: key.clone(),
            placement: placement.clone(),
            seq: HashMap::new(),
            replay: Replay::default(),
            stopping: false,
            unready: BTreeMap::new(),
            bridge: Some(bridge),
            final_relay: wire::RelayStats::default(),
            _token: token,
            _logs: logs_sub,
            _alive: alive,
            ready: BTreeSet::new(),
            lost: BTreeSet::new(),
            started: HashMap::new(),
            killed: HashMap::new(),
            network: HashMap::new(),
            exits: HashMap::new(),
            byes: BTreeMap::new(),
        });
        for j in self.joined.clone() {
            let w = ToHost::Welcome(Box::new(Welcome {
                nonce: j.nonce,
                run: run.name.clone(),
                agents: run.agents,
                salt,
                placement: placement.clone(),
                run_json: run_json.clone(),
                scenario: scenario.clone(),
            }));
            self.session
                .put(
                    keys::control(&j.name),
                    wire::seal(
                        &w,
                        j.nonce,
                        &wire::route("coordinator", &j.name, "welcome"),
                        &self.base,
                    ),
                )
                .wait()
                .map_err(net(format!("welcome host {}", j.name)))?;
        }
        let names: BTreeSet<String> = self.joined.iter().map(|j| j.name.clone()).collect();
        let settled = self.await_answer(Instant::now() + ANSWER, |r| {
            if let Some((h, why)) = r.unready.iter().next() {
                return Some(Err(format!("host `{h}` could not set up the run: {why}")));
            }
            if let Some(h) = r.lost.iter().next() {
                return Some(Err(format!("host `{h}` was lost before its relay was up")));
            }
            (r.ready == names).then_some(Ok(()))
        });
        match settled {
            Some(result) => result.map_err(anyhow::Error::msg),
            None => {
                let r = self.run.as_ref().expect("welcomed");
                let missing: Vec<&String> = names.difference(&r.ready).collect();
                bail!(
                    "hosts {missing:?} did not set up the run within {}s",
                    ANSWER.as_secs()
                )
            }
        }
    }

    /// Takes what the hosts say until `answer` finds what it waits for in it (and
    /// takes it), or `deadline` passes (`None`).
    fn await_answer<T>(
        &mut self,
        deadline: Instant,
        mut answer: impl FnMut(&mut InRun) -> Option<T>,
    ) -> Option<T> {
        loop {
            self.poll(Duration::from_millis(20));
            if let Some(t) = answer(self.run.as_mut().expect("in a run")) {
                return Some(t);
            }
            if Instant::now() >= deadline {
                return None;
            }
        }
    }

    /// Takes what the hosts said, waiting up to `wait` for the first word.
    fn poll(&mut self, wait: Duration) {
        let mut first = true;
        loop {
            let got = if first {
                first = false;
                self.rx.recv_timeout(wait).ok()
            } else {
                self.rx.try_recv().ok()
            };
            let Some(m) = got else { return };
            match m {
                Incoming::Hello(b) => self.hello(&b),
                Incoming::Event { host, bytes } => self.event(&host, &bytes),
                Incoming::Alive { host, alive } => {
                    let Some(r) = self.run.as_mut() else { continue };
                    // At the end a host's token goes as it leaves, maybe before its word.
                    if !alive
                        && !r.stopping
                        && r.placement.contains(&host)
                        && !r.byes.contains_key(&host)
                    {
                        tracing::warn!(host = %host, "host lost");
                        r.lost.insert(host);
                    }
                }
            }
        }
    }

    fn event(&mut self, host: &str, bytes: &[u8]) {
        let Some(r) = self.run.as_mut() else { return };
        let route = wire::route(host, "coordinator", "ev");
        let (seq, e) = match wire::open::<FromHost>(bytes, &route, &r.key) {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!(host, "a host's message refused: {e}");
                return;
            }
        };
        if !r.placement.iter().any(|h| h == host) || r.replay.check(host, seq).is_err() {
            return;
        }
        match e {
            FromHost::Ready => {
                r.ready.insert(host.to_string());
            }
            FromHost::Unready { why } => {
                r.unready.insert(host.to_string(), why);
            }
            FromHost::Started {
                id,
                incarnation,
                pid,
            } => {
                r.started.insert((id, incarnation), Ok(pid));
            }
            FromHost::Failed {
                id,
                incarnation,
                why,
            } => {
                r.started.insert((id, incarnation), Err(why));
            }
            FromHost::Killed { id, was_running } => {
                r.killed.insert(id, was_running);
            }
            FromHost::NetworkSet { epoch } => {
                r.network.insert(host.to_string(), epoch);
            }
            FromHost::Exited {
                id,
                incarnation,
                status,
            } => {
                r.exits.insert((id, incarnation), status);
            }
            FromHost::Bye(b) => {
                if r.stopping {
                    // It left in order: its token may have gone just before its word.
                    r.lost.remove(host);
                } else {
                    // It left mid-run (stopped, or its relay failed): its agents are gone.
                    tracing::warn!(host, "host left mid-run");
                    r.lost.insert(host.to_string());
                }
                r.byes.insert(host.to_string(), b);
            }
        }
    }

    fn send(&mut self, host: &str, msg: &ToHost) -> Result<()> {
        let r = self.run.as_mut().context("no run")?;
        let seq = r.seq.entry(host.to_string()).or_insert(0);
        *seq += 1;
        let bytes = wire::seal(msg, *seq, &wire::route("coordinator", host, "ctl"), &r.key);
        self.session
            .put(keys::control(host), bytes)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(net(format!("send host {host} {msg:?}")))?;
        Ok(())
    }

    /// The host agent `id` runs on.
    pub fn host_of(&self, id: usize) -> Option<&str> {
        self.run.as_ref()?.placement.get(id).map(String::as_str)
    }

    /// Starts agent `id` as `incarnation` on its host; its pid there.
    pub fn start(&mut self, id: usize, incarnation: u32) -> Result<u32> {
        let host = self
            .host_of(id)
            .context("agent without a host")?
            .to_string();
        let key = (id as u32, incarnation);
        self.send(
            &host,
            &ToHost::Start {
                id: id as u32,
                incarnation,
            },
        )?;
        // Its answer, or `None` once its host is lost.
        let answer = self.await_answer(Instant::now() + ANSWER, |r| {
            r.started
                .remove(&key)
                .map(Some)
                .or_else(|| r.lost.contains(&host).then_some(None))
        });
        match answer {
            Some(Some(started)) => started.map_err(|why| anyhow::anyhow!("host `{host}`: {why}")),
            Some(None) => bail!("host `{host}` is lost"),
            None => bail!(
                "host `{host}` did not start agent {id} within {}s",
                ANSWER.as_secs()
            ),
        }
    }

    /// SIGKILLs agent `id` on its host; whether it was running (false if its host is
    /// lost, or does not answer).
    pub fn kill(&mut self, id: usize) -> bool {
        let Some(host) = self.host_of(id).map(str::to_string) else {
            return false;
        };
        if self.is_lost(&host) || self.send(&host, &ToHost::Kill { id: id as u32 }).is_err() {
            return false;
        }
        self.await_answer(Instant::now() + ANSWER, |r| {
            r.killed
                .remove(&(id as u32))
                .or_else(|| r.lost.contains(&host).then_some(false))
        })
        .unwrap_or(false)
    }

    /// Hands every host not lost the run's network faults of `epoch` (`json`, the
    /// run's `network.json`), and waits until each has written them: its agents read
    /// them when a tick names the new epoch.
    pub fn set_network(&mut self, epoch: u32, json: &str) -> Result<()> {
        let live = self.run.as_ref().context("no run")?.live_hosts();
        let msg = ToHost::Network {
            epoch,
            json: json.to_string(),
        };
        for h in &live {
            self.send(h, &msg)?;
        }
        let waiting = |r: &InRun| -> Vec<String> {
            live.iter()
                .filter(|h| !r.lost.contains(*h) && r.network.get(*h) != Some(&epoch))
                .cloned()
                .collect()
        };
        let took = self.await_answer(Instant::now() + ANSWER, |r| {
            waiting(r).is_empty().then_some(())
        });
        if took.is_none() {
            bail!(
                "hosts {:?} did not take the network faults within {}s",
                waiting(self.run.as_ref().expect("in a run")),
                ANSWER.as_secs()
            );
        }
        Ok(())
    }

    fn is_lost(&self, host: &str) -> bool {
        self.run.as_ref().is_some_and(|r| r.lost.contains(host))
    }

    /// How agent `id`'s `incarnation` ended, if its host said it has.
    pub fn exit_status(&mut self, id: usize, incarnation: u32) -> Option<String> {
        self.poll(Duration::ZERO);
        let r = self.run.as_ref()?;
        r.exits.get(&(id as u32, incarnation)).cloned()
    }

    /// The host of agent `id`, if that host is lost.
    pub fn lost_host(&mut self, id: usize) -> Option<String> {
        self.poll(Duration::ZERO);
        let r = self.run.as_ref()?;
        let host = r.placement.get(id)?;
        r.lost.contains(host).then(|| host.clone())
    }

    /// Ends the run on every host that is not lost and waits up to `grace` (plus a
    /// second per host) for their last word; the agents they had to kill.
    pub fn stop(&mut self, grace: Duration) -> Vec<usize> {
        let Some(r) = self.run.as_mut() else {
            return Vec::new();
        };
        r.stopping = true;
        let live = r.live_hosts();
        for h in &live {
            let _ = self.send(h, &ToHost::Stop);
        }
        let deadline = Instant::now() + grace + Duration::from_secs(1 + live.len() as u64);
        self.await_answer(deadline, |r| {
            live.iter().all(|h| r.byes.contains_key(h)).then_some(())
        });
        let r = self.run.as_mut().expect("in a run");
        for h in live.iter().filter(|h| !r.byes.contains_key(*h)) {
            tracing::warn!(host = %h, "host left without a last word");
            r.lost.insert(h.clone());
        }
        if let Some(b) = r.bridge.take() {
            r.final_relay = b.stop();
        }
        r.byes
            .values()
            .flat_map(|b| b.killed.iter().map(|&i| i as usize))
            .collect()
    }

    /// The hosts' last words (what each relayed and left), and the hosts lost.
    pub fn report(&self) -> Option<(BTreeMap<String, Bye>, Vec<String>)> {
        let r = self.run.as_ref()?;
        Some((r.byes.clone(), r.lost.iter().cloned().collect()))
    }

    /// What the coordinator's own relay carried (until it stopped).
    pub fn relay_stats(&self) -> Option<wire::RelayStats> {
        let r = self.run.as_ref()?;
        Some(r.bridge.as_ref().map_or(r.final_relay, Bridge::stats))
    }

    /// Which host runs each agent, once welcomed.
    pub fn placement(&self) -> Option<&[String]> {
        self.run.as_ref().map(|r| r.placement.as_slice())
    }

    /// Why the coordinator's own relay stopped, if it did.
    pub fn relay_failure(&self) -> Option<String> {
        self.run.as_ref()?.bridge.as_ref()?.failure()
    }
}

/// Where a log line goes when its file cannot be opened: nowhere.
fn tempfile_sink() -> std::fs::File {
    std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/null")
        .expect("/dev/null opens")
}
