//! The host daemon (`agent host`), in the manner of dora's daemon: on each machine of
//! a run that spans machines, it joins the coordinator, receives the run (a remote
//! machine has no run folder), makes the run's services on its host and relays them
//! ([`crate::bridge`]), starts the agents placed on it, kills and restarts them on
//! request, reports their pids and exits and forwards their logs, and leaves its
//! machine clean when the run ends or the coordinator is lost.
//!
//! Contract:
//! - It waits for the coordinator (retrying every [`RETRY`]) and says hello every
//!   [`RETRY`] until welcomed; a refusal ends it with the coordinator's reason.
//! - Its agents are its children (`agent --run DIR --id I --spawned`): they watch it
//!   as their coordinator (its pid, its relay's node), so they end when it does.
//! - At a run's end (the coordinator's `Stop`), when the coordinator is lost (its
//!   liveliness token gone: its process died, or the network to it), or on
//!   SIGINT/SIGTERM: every agent is stopped (a grace, then SIGKILL) and reaped, the
//!   relay stopped, every object of the run removed from this host's shared memory by
//!   name, and the run's folder here deleted. It serves the next run, or ends after
//!   one with `--once`.

use crate::bridge::{Bridge, BridgeSpec};
use crate::net::{self, keys, net};
use crate::wire::{self, Bye, FromHost, Hello, LogLine, Replay, ToHost, Welcome};
use anyhow::{Context, Result, bail};
use coverage_ipc::bus::RunBus;
use coverage_ipc::runfile::{RunFile, Transport};
use coverage_link::auth::RunKey;
use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::PathBuf;
use std::process::{Child, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// How often the daemon tries to reach the coordinator, and says hello.
pub const RETRY: Duration = Duration::from_millis(500);

/// How long agents have to end by themselves at a run's end before they are killed.
const STOP_GRACE: Duration = Duration::from_secs(2);

/// Options of `agent host`.
#[derive(Debug, Clone)]
pub struct HostOptions {
    /// The coordinator's zenoh locator (`tcp/ADDR:PORT`).
    pub connect: String,
    /// This host's name in the run (unique among its hosts).
    pub name: String,
    /// The base key file the coordinator's run key derives from.
    pub key: PathBuf,
    /// Serve exactly one run, then exit.
    pub once: bool,
    /// The agent binary to start.
    pub agent_bin: PathBuf,
    /// Where run folders are made on this machine.
    pub work_dir: PathBuf,
    /// zenoh's link lease: how long a cut network takes to be noticed.
    pub lease: Duration,
}

/// How serving one run ended.
enum Served {
    /// The coordinator ended the run.
    Done,
    /// The coordinator was lost mid-run.
    CoordinatorLost,
    /// SIGINT or SIGTERM.
    Terminated,
}

/// Serves runs until stopped (or one, with `--once`).
pub fn serve(opts: &HostOptions) -> Result<()> {
    net::check_endpoint(&opts.connect).map_err(anyhow::Error::msg)?;
    net::check_host_name(&opts.name).map_err(anyhow::Error::msg)?;
    let base = RunKey::load(&opts.key).context("--key")?;
    coverage_ipc::guard::install(&format!("host {}", opts.name));
    loop {
        let Some(session) = connect(opts)? else {
            return Ok(());
        };
        let served = serve_one(&session, opts, &base);
        let _ = session.close().wait();
        match served {
            Ok(Served::Done) if opts.once => return Ok(()),
            Ok(Served::Done) => tracing::info!("run over; waiting for the next"),
            Ok(Served::Terminated) => return Ok(()),
            Ok(Served::CoordinatorLost) if opts.once => {
                bail!("the coordinator was lost mid-run; its agents here were stopped")
            }
            Ok(Served::CoordinatorLost) => {
                tracing::warn!("the coordinator was lost mid-run; waiting for the next run")
            }
            Err(e) => return Err(e),
        }
    }
}

/// A session with the coordinator's router, retrying until it answers; `None` on
/// SIGINT/SIGTERM.
fn connect(opts: &HostOptions) -> Result<Option<zenoh::Session>> {
    let config = net::client(&opts.connect, opts.lease)?;
    let mut told = false;
    loop {
        if coverage_ipc::guard::termination_requested() {
            return Ok(None);
        }
        match zenoh::open(config.clone()).wait() {
            Ok(s) => {
                tracing::info!(coordinator = %opts.connect, host = %opts.name, "connected");
                return Ok(Some(s));
            }
            Err(e) => {
                if !told {
                    tracing::info!(
                        coordinator = %opts.connect,
                        "waiting for the coordinator ({e}); retrying every {RETRY:?}"
                    );
                    told = true;
                }
                std::thread::sleep(RETRY);
            }
        }
    }
}

/// What the daemon publishes within a run, sealed under the run's key on its routes.
struct Outbox {
    events: zenoh::pubsub::Publisher<'static>,
    logs: zenoh::pubsub::Publisher<'static>,
    key: RunKey,
    /// `<host>>coordinator:ev` and `...:log`.
    routes: (String, String),
    seq: AtomicU64,
}

impl Outbox {
    fn event(&self, e: &FromHost) {
        let seq = self.seq.fetch_add(1, Ordering::Relaxed) + 1;
        let bytes = wire::seal(e, seq, &self.routes.0, &self.key);
        if let Err(err) = self.events.put(bytes).wait() {
            tracing::warn!("cannot tell the coordinator {e:?}: {err}");
        }
    }

    fn log(&self, line: &LogLine) {
        let seq = self.seq.fetch_add(1, Ordering::Relaxed) + 1;
        let _ = self
            .logs
            .put(wire::seal(line, seq, &self.routes.1, &self.key))
            .wait();
    }
}

/// One agent process of this host.
struct Agent {
    incarnation: u32,
    child: Child,
    log: Option<std::thread::JoinHandle<()>>,
}

/// How the coordinator's liveliness token stands, as seen by the daemon.
#[derive(Default)]
struct Watch {
    seen: std::sync::atomic::AtomicBool,
    gone: std::sync::atomic::AtomicBool,
}

fn serve_one(session: &zenoh::Session, opts: &HostOptions, base: &RunKey) -> Result<Served> {
    let (tx, control) = mpsc::channel::<Vec<u8>>();
    let ctl_key = keys::control(&opts.name);
    let _ctl = session
        .declare_subscriber(ctl_key.as_str())
        .callback(move |s| {
            let _ = tx.send(s.payload().to_bytes().into_owned());
        })
        .wait()
        .map_err(net(format!("subscribe to {ctl_key}")))?;
    let Some(welcome) = join(session, opts, base, &control)? else {
        return Ok(Served::Terminated);
    };
    if welcome.placement.len() != welcome.agents {
        bail!(
            "the coordinator's welcome places {} agents of {}",
            welcome.placement.len(),
            welcome.agents
        );
    }
    let run_key = RunKey::derive(base, &welcome.run, welcome.salt);
    let run = RunBus {
        name: welcome.run.clone(),
        agents: welcome.agents,
    };
    // At once: a coordinator that goes while this host sets up is seen going.
    let watch = Arc::new(Watch::default());
    let _watch = {
        let watch = watch.clone();
        session
            .liveliness()
            .declare_subscriber(keys::coordinator(&run.name))
            .history(true)
            .callback(move |s| match s.kind() {
                zenoh::sample::SampleKind::Put => watch.seen.store(true, Ordering::Relaxed),
                zenoh::sample::SampleKind::Delete => watch.gone.store(true, Ordering::Relaxed),
            })
            .wait()
            .map_err(net("watch the coordinator"))?
    };
    let here: Vec<u32> = (0..welcome.agents as u32)
        .filter(|&i| welcome.placement[i as usize] == opts.name)
        .collect();
    tracing::info!(run = %run.name, agents = ?here, "welcomed");
    let dir = opts.work_dir.join(format!(
        "coverage-{}-{}-{}",
        run.name,
        opts.name,
        std::process::id()
    ));
    let outbox = Arc::new(Outbox {
        // Never dropped when congested, sent at once: the coordinator waits for them.
        events: session
            .declare_publisher(keys::events(&run.name, &opts.name))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(net("declare the events publisher"))?,
        logs: session
            .declare_publisher(keys::logs(&run.name, &opts.name))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(net("declare the logs publisher"))?,
        key: run_key.clone(),
        routes: (
            wire::route(&opts.name, "coordinator", "ev"),
            wire::route(&opts.name, "coordinator", "log"),
        ),
        seq: AtomicU64::new(0),
    });
    let outcome = (|| {
        let set_up = || -> Result<Bridge> {
            let bridge = Bridge::start(
                session,
                BridgeSpec {
                    run: run.clone(),
                    key: run_key.clone(),
                    placement: welcome.placement.clone(),
                    host: Some(opts.name.clone()),
                },
            )?;
            write_run_folder(&dir, &welcome, &run_key, bridge.node_id())?;
            Ok(bridge)
        };
        let bridge = match set_up() {
            Ok(b) => b,
            Err(e) => {
                // The coordinator hears why, and the host keeps nothing of the run.
                outbox.event(&FromHost::Unready {
                    why: format!("{e:#}"),
                });
                coverage_ipc::bus::remove_run_objects(&run);
                return Err(e);
            }
        };
        let _token = session
            .liveliness()
            .declare_token(keys::alive(&run.name, &opts.name))
            .wait()
            .map_err(net("declare the liveliness token"))?;
        outbox.event(&FromHost::Ready);
        let mut agents: BTreeMap<u32, Agent> = BTreeMap::new();
        let here = Here {
            opts,
            dir: &dir,
            key: &run_key,
            placement: &welcome.placement,
            outbox: &outbox,
        };
        let served = run_agents(&here, &control, &watch, &bridge, &mut agents);
        let killed = stop_agents(&mut agents, STOP_GRACE);
        let relay = bridge.stop();
        let removed = coverage_ipc::bus::remove_run_objects(&run);
        let left = coverage_ipc::bus::objects_of(&run.name);
        if left > 0 {
            tracing::warn!(left, "objects of the run still in shared memory");
        }
        outbox.event(&FromHost::Bye(Bye {
            relay,
            removed,
            left,
            killed,
        }));
        tracing::info!(?relay, removed, "run left");
        served
    })();
    let _ = std::fs::remove_dir_all(&dir);
    outcome
}

/// How long a long-lived daemon waits after a refusal before saying hello again (a
/// refusal is sent in the clear: anyone can forge one, so it ends only a `--once` host).
const AFTER_REFUSAL: Duration = Duration::from_secs(5);

/// Says hello until welcomed; `None` on SIGINT/SIGTERM.
fn join(
    session: &zenoh::Session,
    opts: &HostOptions,
    base: &RunKey,
    control: &mpsc::Receiver<Vec<u8>>,
) -> Result<Option<Welcome>> {
    let nonce = RunKey::fresh_salt()?;
    let hello = wire::seal(
        &Hello {
            name: opts.name.clone(),
            pid: std::process::id(),
            nonce,
            version: env!("CARGO_PKG_VERSION").to_string(),
        },
        nonce,
        &wire::route(&opts.name, "coordinator", "hello"),
        base,
    );
    let welcome_route = wire::route("coordinator", &opts.name, "welcome");
    loop {
        if coverage_ipc::guard::termination_requested() {
            return Ok(None);
        }
        session
            .put(keys::HELLO, hello.clone())
            .wait()
            .map_err(net("say hello"))?;
        let until = Instant::now() + RETRY;
        while let Some(left) = until.checked_duration_since(Instant::now()) {
            let Ok(bytes) = control.recv_timeout(left) else {
                break;
            };
            if wire::is_plain(&bytes) {
                if let Ok(ToHost::Refused { why }) = wire::open_plain::<ToHost>(&bytes) {
                    let said = format!(
                        "the coordinator at {} refused host `{}`: {why}",
                        opts.connect, opts.name
                    );
                    if opts.once {
                        bail!(said);
                    }
                    tracing::warn!("{said}; saying hello again in {AFTER_REFUSAL:?}");
                    std::thread::sleep(AFTER_REFUSAL);
                }
                continue;
            }
            match wire::open::<ToHost>(&bytes, &welcome_route, base) {
                Ok((_, ToHost::Welcome(w))) if w.nonce == nonce => return Ok(Some(*w)),
                // An old welcome, or a word within a run this host is not in yet.
                Ok(_) | Err(_) => {}
            }
        }
    }
}

/// The run's folder on this host: its `scenario.toml`, its key, and a `run.json` that
/// names this daemon (and its relay's node) as the coordinator its agents watch.
fn write_run_folder(dir: &std::path::Path, w: &Welcome, key: &RunKey, node: u128) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::write(dir.join(RunFile::SCENARIO), &w.scenario)
        .with_context(|| format!("cannot write {}", dir.join(RunFile::SCENARIO).display()))?;
    key.save(&dir.join(RunKey::FILE))?;
    let mut file: RunFile =
        serde_json::from_str(&w.run_json).context("the coordinator's run.json does not parse")?;
    file.coordinator_pid = std::process::id();
    file.transport = Transport::Iceoryx2 {
        coordinator_node: node.to_string(),
    };
    let text = serde_json::to_string_pretty(&file).expect("a run file serialises");
    std::fs::write(dir.join(RunFile::NAME), text)
        .with_context(|| format!("cannot write {}", dir.join(RunFile::NAME).display()))?;
    Ok(())
}

/// A run as this host serves it.
struct Here<'a> {
    opts: &'a HostOptions,
    dir: &'a std::path::Path,
    key: &'a RunKey,
    /// The host of each agent.
    placement: &'a [String],
    outbox: &'a Arc<Outbox>,
}

/// Kills and reaps `a`, telling the coordinator how it ended if it had not.
fn end_agent(id: u32, a: Agent, outbox: &Outbox) -> bool {
    let incarnation = a.incarnation;
    let (running, status) = reap(a);
    if let Some(status) = status {
        outbox.event(&FromHost::Exited {
            id,
            incarnation,
            status: status.to_string(),
        });
    }
    running
}

/// Kills and reaps `a` if it still runs, and waits for the last line of its log:
/// whether it was still running, and how it ended.
fn reap(mut a: Agent) -> (bool, Option<std::process::ExitStatus>) {
    let running = matches!(a.child.try_wait(), Ok(None));
    let _ = a.child.kill();
    let status = a.child.wait().ok();
    coverage_ipc::guard::unregister_child(a.child.id());
    if let Some(t) = a.log.take() {
        let _ = t.join();
    }
    (running, status)
}

/// The run: requests from the coordinator, agents' exits, until the run ends.
fn run_agents(
    here: &Here<'_>,
    control: &mpsc::Receiver<Vec<u8>>,
    watch: &Watch,
    bridge: &Bridge,
    agents: &mut BTreeMap<u32, Agent>,
) -> Result<Served> {
    let Here {
        opts,
        dir,
        key,
        placement,
        outbox,
    } = *here;
    let route = wire::route("coordinator", &opts.name, "ctl");
    let mut replay = Replay::default();
    let since = Instant::now();
    loop {
        if coverage_ipc::guard::termination_requested() || bridge.terminated() {
            return Ok(Served::Terminated);
        }
        if let Some(why) = bridge.failure() {
            bail!("the relay failed: {why}");
        }
        let seen = watch.seen.load(Ordering::Relaxed);
        if watch.gone.load(Ordering::Relaxed) || (!seen && since.elapsed() > 2 * opts.lease) {
            tracing::warn!("the coordinator is lost");
            return Ok(Served::CoordinatorLost);
        }
        // Each exit once: taken out of the map as it is seen.
        let exited: Vec<u32> = agents
            .iter_mut()
            .filter_map(|(&id, a)| matches!(a.child.try_wait(), Ok(Some(_))).then_some(id))
            .collect();
        for id in exited {
            let a = agents.remove(&id).expect("listed above");
            end_agent(id, a, outbox);
        }
        let bytes = match control.recv_timeout(Duration::from_millis(20)) {
            Ok(b) => b,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(Served::CoordinatorLost),
        };
        let msg = match wire::open::<ToHost>(&bytes, &route, key) {
            Ok((seq, msg)) => match replay.check("coordinator", seq) {
                Ok(()) => msg,
                Err(e) => {
                    tracing::warn!("a request refused: {e}");
                    continue;
                }
            },
            // A hello's answer for another run, or not from the run's coordinator.
            Err(e) => {
                tracing::debug!("a message on the control key not taken: {e}");
                continue;
            }
        };
        match msg {
            ToHost::Start { id, incarnation } => {
                if placement.get(id as usize) != Some(&opts.name) {
                    tracing::warn!(agent = id, "a start for an agent not placed here refused");
                    outbox.event(&FromHost::Failed {
                        id,
                        incarnation,
                        why: format!("agent {id} is not placed on host `{}`", opts.name),
                    });
                    continue;
                }
                if let Some(old) = agents.remove(&id) {
                    end_agent(id, old, outbox);
                }
                match spawn(opts, dir, id, incarnation, outbox) {
                    Ok(a) => {
                        outbox.event(&FromHost::Started {
                            id,
                            incarnation,
                            pid: a.child.id(),
                        });
                        agents.insert(id, a);
                    }
                    Err(e) => outbox.event(&FromHost::Failed {
                        id,
                        incarnation,
                        why: format!("{e:#}"),
                    }),
                }
            }
            ToHost::Kill { id } => {
                let was_running = agents.remove(&id).is_some_and(|a| end_agent(id, a, outbox));
                outbox.event(&FromHost::Killed { id, was_running });
            }
            ToHost::Network { epoch, json } => {
                let path = dir.join(RunFile::NETWORK);
                let tmp = dir.join(format!("{}.tmp", RunFile::NETWORK));
                std::fs::write(&tmp, json)
                    .and_then(|()| std::fs::rename(&tmp, &path))
                    .with_context(|| format!("cannot write {}", path.display()))?;
                outbox.event(&FromHost::NetworkSet { epoch });
            }
            ToHost::Stop => return Ok(Served::Done),
            ToHost::Welcome(_) | ToHost::Refused { .. } => {}
        }
    }
}

/// Starts agent `id`; its stderr lines go to the coordinator.
fn spawn(
    opts: &HostOptions,
    dir: &std::path::Path,
    id: u32,
    incarnation: u32,
    outbox: &Arc<Outbox>,
) -> Result<Agent> {
    let mut child =
        coverage_ipc::runfile::spawned_agent(&opts.agent_bin, dir, id as usize, incarnation)
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start {} for agent {id}", opts.agent_bin.display()))?;
    coverage_ipc::guard::register_child(child.id());
    let stderr = child.stderr.take().expect("stderr is piped");
    let outbox = outbox.clone();
    let log = std::thread::Builder::new()
        .name(format!("log-{id}"))
        .spawn(move || {
            for line in std::io::BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                outbox.log(&LogLine {
                    id,
                    incarnation,
                    line,
                });
            }
        })
        .ok();
    Ok(Agent {
        incarnation,
        child,
        log,
    })
}

/// Waits up to `grace` for every agent to end, then kills and reaps the rest; the ids
/// killed.
fn stop_agents(agents: &mut BTreeMap<u32, Agent>, grace: Duration) -> Vec<u32> {
    let end = Instant::now() + grace;
    while Instant::now() < end
        && agents
            .values_mut()
            .any(|a| matches!(a.child.try_wait(), Ok(None)))
    {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::mem::take(agents)
        .into_iter()
        .filter_map(|(id, a)| reap(a).0.then_some(id))
        .collect()
}
