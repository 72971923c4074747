//! The bridge between one host's iceoryx2 services and zenoh: the relay's egress on a
//! thread of its own, putting each frame on the key of the host it is for, and its
//! ingress on another, delivering what the host's subscription brings (iceoryx2 ports
//! stay on the thread that made them).
//!
//! Routing: ticks and peer messages go to `down/<host of the recipient>`; multicast
//! peer messages to `down/<h>` for every other host `h`; commands and reports to
//! `up/<this host>`. Frames from one sender to one host keep their order (one
//! publisher per key, reliable, blocking when congested, never dropped); each is sent
//! at once (`express`), not batched, since lockstep waits for it.

use crate::net::{NetError, keys, net};
use crate::wire::RelayStats;
use coverage_ipc::bus::RunBus;
use coverage_ipc::bus::relay::{Delivery, Egress, Frame, Ingress, Side};
use coverage_link::auth::RunKey;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::thread::JoinHandle;
use std::time::Duration;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

/// Which party runs the bridge, and where every agent runs.
#[derive(Debug, Clone)]
pub struct BridgeSpec {
    pub run: RunBus,
    pub key: RunKey,
    /// The host name of each agent.
    pub placement: Vec<String>,
    /// This host's name; `None` on the coordinator's host.
    pub host: Option<String>,
}

#[derive(Default)]
struct Counters {
    frames_out: AtomicU64,
    bytes_out: AtomicU64,
    frames_in: AtomicU64,
    bytes_in: AtomicU64,
    refused: AtomicU64,
}

/// A running bridge. Dropping it stops its threads.
pub struct Bridge {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    counters: Arc<Counters>,
    failure: Arc<Mutex<Option<String>>>,
    /// SIGINT or SIGTERM reached the relay (iceoryx2's handler saw it).
    terminated: Arc<AtomicBool>,
    node_id: u128,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

/// How long the relay's threads take to notice a stop: one wait slice.
const SLICE: Duration = Duration::from_millis(100);

impl Bridge {
    /// Starts the bridge for `spec` on `session`. On an agents' host this creates the
    /// run's services there; on the coordinator's they must exist.
    pub fn start(session: &zenoh::Session, spec: BridgeSpec) -> Result<Bridge, BridgeError> {
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(Counters::default());
        let failure = Arc::new(Mutex::new(None));
        let terminated = Arc::new(AtomicBool::new(false));
        let side = match &spec.host {
            None => Side::World,
            Some(me) => Side::Host {
                local: spec.placement.iter().map(|h| h == me).collect(),
            },
        };
        // The egress first: on a host it creates the services the ingress opens.
        let (ready_tx, ready_rx) = mpsc::channel::<Result<u128, String>>();
        let egress = {
            let (spec, side, session) = (spec.clone(), side.clone(), session.clone());
            let (stop, counters, failure) = (stop.clone(), counters.clone(), failure.clone());
            let terminated = terminated.clone();
            std::thread::Builder::new()
                .name("relay-out".into())
                .spawn(move || {
                    match run_egress(&spec, side, &session, &stop, &counters, &ready_tx) {
                        Ok(Ended::Stopped) => {}
                        Ok(Ended::Terminated) => {
                            terminated.store(true, Ordering::Relaxed);
                            stop.store(true, Ordering::Relaxed);
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e.clone()));
                            failure.lock().unwrap().get_or_insert(e);
                            stop.store(true, Ordering::Relaxed);
                        }
                    }
                })
                .map_err(|e| BridgeError::Thread(e.to_string()))?
        };
        let node_id = match ready_rx.recv() {
            Ok(Ok(id)) => id,
            Ok(Err(e)) => {
                let _ = egress.join();
                return Err(BridgeError::Relay(e));
            }
            Err(_) => {
                let _ = egress.join();
                return Err(BridgeError::Relay("the relay's egress ended".into()));
            }
        };
        let (frames_tx, frames_rx) = mpsc::channel::<Vec<u8>>();
        let listen = match &spec.host {
            None => keys::all_up(&spec.run.name),
            Some(me) => keys::down(&spec.run.name, me),
        };
        let subscriber = session
            .declare_subscriber(listen.as_str())
            .callback(move |sample| {
                let _ = frames_tx.send(sample.payload().to_bytes().into_owned());
            })
            .wait()
            .map_err(net(format!("subscribe to {listen}")));
        let subscriber = match subscriber {
            Ok(s) => s,
            Err(e) => {
                stop.store(true, Ordering::Relaxed);
                let _ = egress.join();
                return Err(e.into());
            }
        };
        let ingress = {
            let (run, key) = (spec.run.clone(), spec.key.clone());
            let (stop, counters, failure) = (stop.clone(), counters.clone(), failure.clone());
            std::thread::Builder::new()
                .name("relay-in".into())
                .spawn(move || {
                    if let Err(e) = run_ingress(&run, side, &key, frames_rx, &stop, &counters) {
                        failure.lock().unwrap().get_or_insert(e);
                        stop.store(true, Ordering::Relaxed);
                    }
                })
                .map_err(|e| BridgeError::Thread(e.to_string()))?
        };
        Ok(Bridge {
            stop,
            threads: vec![egress, ingress],
            counters,
            failure,
            terminated,
            node_id,
            _subscriber: subscriber,
        })
    }

    /// The egress's iceoryx2 node (on a host: what its agents watch as their
    /// coordinator).
    pub fn node_id(&self) -> u128 {
        self.node_id
    }

    /// What the bridge has carried so far.
    pub fn stats(&self) -> RelayStats {
        let c = &self.counters;
        RelayStats {
            frames_out: c.frames_out.load(Ordering::Relaxed),
            bytes_out: c.bytes_out.load(Ordering::Relaxed),
            frames_in: c.frames_in.load(Ordering::Relaxed),
            bytes_in: c.bytes_in.load(Ordering::Relaxed),
            refused: c.refused.load(Ordering::Relaxed),
        }
    }

    /// Why the bridge stopped by itself, if it did.
    pub fn failure(&self) -> Option<String> {
        self.failure.lock().unwrap().clone()
    }

    /// Whether SIGINT or SIGTERM reached the relay.
    pub fn terminated(&self) -> bool {
        self.terminated.load(Ordering::Relaxed)
    }

    /// Stops both threads and waits for them; what it carried.
    pub fn stop(mut self) -> RelayStats {
        self.halt();
        self.stats()
    }

    fn halt(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        self.halt();
    }
}

/// Why a bridge did not start.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error("the relay: {0}")]
    Relay(String),
    #[error("cannot start a relay thread: {0}")]
    Thread(String),
}

/// How the egress ended without failing.
enum Ended {
    Stopped,
    Terminated,
}

fn run_egress(
    spec: &BridgeSpec,
    side: Side,
    session: &zenoh::Session,
    stop: &AtomicBool,
    counters: &Counters,
    ready: &mpsc::Sender<Result<u128, String>>,
) -> Result<Ended, String> {
    let egress = match &side {
        Side::World => Egress::world(&spec.run),
        Side::Host { local } => Egress::host(&spec.run, local.clone()),
    }
    .map_err(|e| format!("{e}"))?;
    let mut hosts: Vec<&str> = spec.placement.iter().map(String::as_str).collect();
    hosts.sort_unstable();
    hosts.dedup();
    let publisher = |key: String| {
        session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(|e| format!("zenoh: publish on {key}: {e}"))
    };
    let mut down = std::collections::BTreeMap::new();
    for &h in hosts.iter().filter(|&&h| Some(h) != spec.host.as_deref()) {
        down.insert(h.to_string(), publisher(keys::down(&spec.run.name, h))?);
    }
    let up = match &spec.host {
        Some(me) => Some(publisher(keys::up(&spec.run.name, me))?),
        None => None,
    };
    let _ = ready.send(Ok(egress.node_id()));
    let placement = &spec.placement;
    let put = |p: &zenoh::pubsub::Publisher<'_>,
               bytes: &[u8]|
     -> Result<(), coverage_ipc::bus::BusError> {
        p.put(bytes.to_vec())
            .wait()
            .map_err(|e| coverage_ipc::bus::BusError::Transport {
                what: format!("zenoh: put on {}", p.key_expr()),
                source: e,
            })?;
        counters.frames_out.fetch_add(1, Ordering::Relaxed);
        counters
            .bytes_out
            .fetch_add(bytes.len() as u64, Ordering::Relaxed);
        Ok(())
    };
    egress
        .run(stop, |frame| {
            let bytes = frame.encode();
            match &frame {
                Frame::Tick { to, .. } | Frame::Peer { to, .. } => {
                    // For an agent of this host, or none of the run: nothing to relay.
                    if let Some(p) = placement.get(*to as usize).and_then(|h| down.get(h)) {
                        put(p, &bytes)?;
                    }
                }
                Frame::Multicast(_) => {
                    for p in down.values() {
                        put(p, &bytes)?;
                    }
                }
                Frame::Command(_) | Frame::Report(_) => {
                    if let Some(p) = &up {
                        put(p, &bytes)?;
                    }
                }
            }
            Ok(())
        })
        .map(|()| Ended::Stopped)
        .or_else(|e| match e {
            coverage_ipc::bus::BusError::Terminated => Ok(Ended::Terminated),
            e => Err(format!("{e}")),
        })
}

fn run_ingress(
    run: &RunBus,
    side: Side,
    key: &RunKey,
    frames: mpsc::Receiver<Vec<u8>>,
    stop: &AtomicBool,
    counters: &Counters,
) -> Result<(), String> {
    let mut ingress = Ingress::open(run, side, key).map_err(|e| format!("{e}"))?;
    let mut since_wake = 0;
    while !stop.load(Ordering::Relaxed) {
        // Agents ticked are woken together once the frames at hand are delivered, and
        // at least every few frames under a steady stream.
        since_wake += 1;
        if since_wake > FRAMES_PER_WAKE {
            ingress.wake_ticked();
            since_wake = 0;
        }
        let bytes = match frames.try_recv() {
            Ok(b) => b,
            Err(_) => {
                ingress.wake_ticked();
                since_wake = 0;
                match frames.recv_timeout(SLICE) {
                    Ok(b) => b,
                    Err(mpsc::RecvTimeoutError::Timeout) => continue,
                    Err(mpsc::RecvTimeoutError::Disconnected) => break,
                }
            }
        };
        counters.frames_in.fetch_add(1, Ordering::Relaxed);
        counters
            .bytes_in
            .fetch_add(bytes.len() as u64, Ordering::Relaxed);
        let delivered = match Frame::decode(&bytes) {
            Ok(frame) => ingress.deliver(&frame).map_err(|e| format!("{e}"))?,
            Err(e) => Delivery::Refused(format!("{e}")),
        };
        if let Delivery::Refused(why) = delivered {
            counters.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(why, "a frame refused at the door");
        }
    }
    // The last frames (the stop ticks) wake whoever waits for them.
    ingress.wake_ticked();
    Ok(())
}

/// At most how many frames a host's ingress delivers before it wakes the agents whose
/// ticks it delivered (see `run_ingress`).
const FRAMES_PER_WAKE: usize = 32;
