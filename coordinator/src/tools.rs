//! Tools against a run, live or finished: `kill` (ask a live run's coordinator to kill
//! an agent), `traffic` (per-agent table from `traffic.csv`, per-peer from
//! `traffic.json`) and `top` (live per-agent message rates, from the rows a running
//! run appends to `traffic.csv`).
//!
//! A run is named by its folder or by its name (the folder under `runs/`, or the bus
//! name in its `run.json`).

use anyhow::{Context, Result, bail};
use coverage_ipc::bus::{ControlSender, RunBus, clean_up_run};
use coverage_ipc::runfile::RunFile;
use coverage_link::auth::RunKey;
use coverage_link::traffic::Count;
use coverage_sim::membership::EventKind;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The folder of run `run`: a folder holding `run.json`, or a run under `runs/` whose
/// folder name or bus name is `run`.
pub fn resolve_run(run: &str) -> Result<PathBuf> {
    let direct = Path::new(run);
    if direct.join(RunFile::NAME).exists() {
        return Ok(direct.to_path_buf());
    }
    if direct.is_dir() {
        bail!(
            "{run}: a folder, but not a run (it has no {})",
            RunFile::NAME
        );
    }
    if run.contains('/') {
        bail!("{run}: no such folder");
    }
    let runs = Path::new("runs");
    if let Ok(entries) = std::fs::read_dir(runs) {
        for e in entries.flatten() {
            let dir = e.path();
            let Ok(file) = RunFile::load(&dir) else {
                continue;
            };
            if e.file_name().to_string_lossy() == run || file.name == run {
                return Ok(dir);
            }
        }
    }
    bail!(
        "no run `{run}`: not a folder with {}, and no folder or run name `{run}` under {}",
        RunFile::NAME,
        runs.display()
    )
}

/// `coordinator clean RUN`: removes every object a run that is over left (shared
/// memory, iceoryx2's service and node files). RUN is a run folder, a run under
/// `runs/` by folder or bus name, or the bus name of a run whose folder is gone but
/// whose objects are not. Refuses a live run, a folder that is not a run, and a name
/// nothing is known by. Never hangs (see `clean_up_run`).
pub fn clean(run: &str) -> Result<String> {
    let name = match resolve_run(run) {
        Ok(dir) => {
            let file = RunFile::load(&dir)?;
            live_processes(&dir, &file)?;
            file.name
        }
        // A folder that is not a run, or a path to none (`resolve_run` said which), or
        // a name nothing is known by.
        Err(e)
            if Path::new(run).exists()
                || run.contains('/')
                || coverage_ipc::bus::objects_of(run) == 0 =>
        {
            return Err(e.context("nothing cleaned"));
        }
        // The folder is gone, but the run's objects are not.
        Err(_) => run.to_string(),
    };
    let bus = RunBus {
        name: name.clone(),
        agents: 0,
    };
    let done = clean_up_run(&bus).with_context(|| format!("run `{name}`"))?;
    if done.alive > 0 {
        bail!(
            "run `{name}` still has {} live process(es); stop it first (Ctrl-C or `kill`)",
            done.alive
        );
    }
    let left = coverage_ipc::bus::objects_of(&name);
    let how = done
        .gave_up
        .map(|why| format!(" ({why}; its files were removed by name)"))
        .unwrap_or_default();
    if left > 0 {
        bail!(
            "run `{name}`: removed {} object(s){how}, but {left} could not be removed",
            done.removed
        );
    }
    Ok(match done.removed {
        0 => format!("run `{name}`: nothing of it was left{how}"),
        n => format!("run `{name}`: removed {n} object(s){how}; nothing of it is left"),
    })
}

/// Fails if the coordinator or an agent of the run in `dir` (whose `run.json` is
/// `file`) still runs.
fn live_processes(dir: &Path, file: &RunFile) -> Result<()> {
    let name = &file.name;
    if crate::fleet::is_coordinator_process(file.coordinator_pid) {
        bail!(
            "run `{name}` is live (its coordinator, pid {}, runs); stop it first (Ctrl-C)",
            file.coordinator_pid
        );
    }
    #[derive(Deserialize)]
    struct Member {
        id: usize,
        pid: u32,
    }
    let agents: Vec<Member> = std::fs::read_to_string(dir.join("agents.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let live: Vec<String> = agents
        .iter()
        .filter(|m| crate::fleet::is_agent_process(m.pid, m.id))
        .map(|m| format!("agent {} (pid {})", m.id, m.pid))
        .collect();
    if !live.is_empty() {
        bail!(
            "run `{name}` still has live agents: {}; stop them first",
            live.join(", ")
        );
    }
    Ok(())
}

/// `coordinator kill RUN --agent I [--restart-after S]`.
pub fn kill(run: &str, agent: usize, restart_after: Option<u32>) -> Result<()> {
    let dir = resolve_run(run)?;
    let file = RunFile::load(&dir)?;
    if agent >= file.agents {
        bail!(
            "agent {agent}: run `{}` has {} agents (ids 0..{})",
            file.name,
            file.agents,
            file.agents
        );
    }
    let before = count_kills(&dir, agent);
    request(
        &dir,
        &file,
        &format!("the kill of agent {agent}"),
        |sender| sender.kill(agent as u32, restart_after),
        || Ok((count_kills(&dir, agent) > before).then(|| format!("agent {agent} killed"))),
    )
}

/// Sends a request with `send` on the `ctl` service of the live run in `dir`, then
/// waits (the request still published) up to 60 s until `logged` finds it acted on
/// in its files, and prints what it says; `what` names the request in errors.
fn request(
    dir: &Path,
    file: &RunFile,
    what: &str,
    send: impl FnOnce(&ControlSender) -> Result<(), coverage_ipc::bus::BusError>,
    mut logged: impl FnMut() -> Result<Option<String>>,
) -> Result<()> {
    let bus = RunBus {
        name: file.name.clone(),
        agents: file.agents,
    };
    let not_live = || format!("run `{}` is not live (its coordinator is gone)", file.name);
    let key = RunKey::load(&dir.join(RunKey::FILE))
        .with_context(|| format!("run `{}`: a request needs the run's key", file.name))?;
    let sender = match ControlSender::open(&bus, &key) {
        Ok(s) => s,
        Err(e) => {
            // Opening made a node under the run's prefix: leave nothing behind.
            let _ = clean_up_run(&bus);
            return Err(e).with_context(not_live);
        }
    };
    send(&sender).with_context(not_live)?;
    // The coordinator acts at the start of its next step.
    let end = Instant::now() + Duration::from_secs(60);
    while Instant::now() < end {
        if let Some(said) = logged()? {
            println!("run `{}`: {said}", file.name);
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(sender);
    bail!(
        "run `{}`: {what} was sent but is not in events.csv after 60 s (is the run stuck, or over?)",
        file.name
    )
}

/// `coordinator net RUN ...`: asks a live run's coordinator to add the network fault
/// `entry` for `length` steps (default: the run's length; it ends with the run at the
/// latest) from its next step on, and waits until the run logs it (or refuses it).
pub fn net(
    run: &str,
    entry: &coverage_sim::scenario::NetworkEntry,
    length: Option<usize>,
) -> Result<()> {
    let dir = resolve_run(run)?;
    let file = RunFile::load(&dir)?;
    let scenario = coverage_sim::scenario::Scenario::load(&dir.join(RunFile::SCENARIO))?;
    let steps = scenario.steps;
    let length = length.unwrap_or(steps);
    if length == 0 || length > steps {
        bail!("--steps: must be in 1..={steps} (the run's length), got {length}");
    }
    let entry = coverage_sim::scenario::NetworkEntry {
        steps: [0, length],
        ..entry.clone()
    };
    let fault = coverage_sim::scenario::network_fault(&entry, file.agents, steps)
        .map_err(|(field, why)| anyhow::anyhow!("--{field}: {why}"))?;
    if file.clock != coverage_ipc::runfile::RunClock::Lockstep {
        bail!(
            "run `{}` is on the wall clock: network faults are decided by step and phase, in lockstep only",
            file.name
        );
    }
    // It will be the run's fault number `known` (the scenario's and those added live
    // so far), unless another request comes first: then a later one.
    let known = scenario.faults.network.faults.len();
    let seen = |kind: EventKind| events_of(&dir, kind).len();
    let (starts, refusals) = (seen(EventKind::NetworkFault), seen(EventKind::Refused));
    request(
        &dir,
        &file,
        "the network fault",
        |sender| sender.net(&fault),
        || {
            let refused = new_events(&dir, EventKind::Refused, refusals);
            if let Some((_, why)) = refused.iter().find(|(_, d)| d.starts_with(NET_REFUSED)) {
                bail!("run `{}`: {why}", file.name);
            }
            let started = new_events(&dir, EventKind::NetworkFault, starts)
                .into_iter()
                .find(|(_, d)| {
                    d.strip_prefix("faults.network[")
                        .and_then(|rest| rest.split_once("] starts: "))
                        .and_then(|(k, _)| k.parse::<usize>().ok())
                        .is_some_and(|k| k >= known)
                });
            Ok(started.map(|(step, detail)| format!("from step {step}, {detail}")))
        },
    )
}

/// How the stepper's refusal of a live network fault begins (`refused` rows).
const NET_REFUSED: &str = coverage_sim::stepper::NET_REFUSED;

/// The rows of `kind` in the run's events.csv, in order (none if there is no file
/// yet): what [`kill`] and [`net`] look for once they asked.
fn events_of(dir: &Path, kind: EventKind) -> Vec<csv::StringRecord> {
    let Ok(mut r) = crate::history::csv_reader(&dir.join("events.csv")) else {
        return Vec::new();
    };
    r.records()
        .flatten()
        .filter(|row| row.get(2) == Some(kind.name()))
        .collect()
}

/// The rows of `kind` after the first `after`, as (step, detail).
fn new_events(dir: &Path, kind: EventKind, after: usize) -> Vec<(String, String)> {
    events_of(dir, kind)
        .iter()
        .filter(|row| row.len() > 7)
        .skip(after)
        .map(|row| (row[0].to_string(), row[7].to_string()))
        .collect()
}

fn count_kills(dir: &Path, agent: usize) -> usize {
    events_of(dir, EventKind::Kill)
        .iter()
        .filter(|row| row.get(3).and_then(|a| a.parse().ok()) == Some(agent))
        .count()
}

use crate::traffic_log::TrafficCsv as Row;

#[derive(Default)]
struct AgentTally {
    steps: u64,
    incarnations: Vec<u32>,
    sent: u64,
    sent_bytes: u64,
    received: u64,
    received_bytes: u64,
    peers: u64,
    dropped: u64,
}

impl AgentTally {
    fn add(&mut self, r: &Row) {
        self.steps += 1;
        if !self.incarnations.contains(&r.incarnation) {
            self.incarnations.push(r.incarnation);
        }
        self.sent += r.sent_messages;
        self.sent_bytes += r.sent_bytes;
        self.received += r.received_messages;
        self.received_bytes += r.received_bytes;
        self.peers += r.peers as u64;
        self.dropped += r.dropped;
    }
}

/// `coordinator traffic RUN [--peers]`.
pub fn traffic(run: &str, peers: bool) -> Result<String> {
    let dir = resolve_run(run)?;
    let path = dir.join("traffic.csv");
    let mut reader = crate::history::csv_reader(&path)?;
    let mut tally: BTreeMap<u32, AgentTally> = BTreeMap::new();
    for (k, row) in reader.deserialize::<Row>().enumerate() {
        let row = row.with_context(|| format!("{}: row {}", path.display(), k + 2))?;
        tally.entry(row.agent).or_default().add(&row);
    }
    let mut out = format!(
        "{:>5} {:>6} {:>5} {:>10} {:>10} {:>10} {:>10} {:>8} {:>9} {:>7}\n",
        "agent",
        "steps",
        "incs",
        "sent",
        "sent KiB",
        "received",
        "recv KiB",
        "msgs/st",
        "peers/st",
        "dropped"
    );
    for (a, t) in &tally {
        let per = |x: u64| x as f64 / t.steps.max(1) as f64;
        out += &format!(
            "{:>5} {:>6} {:>5} {:>10} {:>10.1} {:>10} {:>10.1} {:>8.1} {:>9.1} {:>7}\n",
            a,
            t.steps,
            t.incarnations.len(),
            t.sent,
            t.sent_bytes as f64 / 1024.0,
            t.received,
            t.received_bytes as f64 / 1024.0,
            per(t.sent),
            per(t.peers),
            t.dropped
        );
    }
    if peers {
        let json_path = dir.join("traffic.json");
        let text = std::fs::read_to_string(&json_path)
            .with_context(|| format!("cannot read {}", json_path.display()))?;
        let file: TrafficFile = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a traffic file", json_path.display()))?;
        out += "\nper peer (messages sent / received, all kinds):\n";
        for (a, t) in &file.agents {
            let (sent, recv) = (messages(&t.sent_to), messages(&t.received_from));
            let mut names: Vec<&str> = sent.keys().chain(recv.keys()).copied().collect();
            names.sort_by_key(|n| n.parse::<u64>().unwrap_or(u64::MAX));
            names.dedup();
            let cells: Vec<String> = names
                .iter()
                .map(|p| {
                    let count = |m: &BTreeMap<&str, u64>| m.get(p).copied().unwrap_or(0);
                    format!("{p}: {}/{}", count(&sent), count(&recv))
                })
                .collect();
            out += &format!("  {a:>3} | {}\n", cells.join("  "));
        }
    }
    Ok(out)
}

/// What `traffic --peers` reads of `traffic.json`: per agent, `peer -> kind -> count`.
#[derive(Deserialize)]
struct TrafficFile {
    #[serde(default)]
    agents: BTreeMap<String, PeerTotals>,
}

#[derive(Deserialize)]
struct PeerTotals {
    #[serde(default)]
    sent_to: BTreeMap<String, BTreeMap<String, Count>>,
    #[serde(default)]
    received_from: BTreeMap<String, BTreeMap<String, Count>>,
}

/// Messages per peer, all kinds.
fn messages(by_peer: &BTreeMap<String, BTreeMap<String, Count>>) -> BTreeMap<&str, u64> {
    by_peer
        .iter()
        .map(|(peer, kinds)| (peer.as_str(), kinds.values().map(|c| c.messages).sum()))
        .collect()
}

/// New complete lines appended to a file since `offset` (kept between calls).
fn read_new_lines(path: &Path, offset: &mut u64, partial: &mut String) -> Vec<String> {
    let Ok(mut f) = std::fs::File::open(path) else {
        return Vec::new();
    };
    if f.seek(SeekFrom::Start(*offset)).is_err() {
        return Vec::new();
    }
    let mut text = String::new();
    let Ok(n) = f.read_to_string(&mut text) else {
        return Vec::new();
    };
    *offset += n as u64;
    partial.push_str(&text);
    let mut lines: Vec<String> = partial.split('\n').map(str::to_string).collect();
    *partial = lines.pop().unwrap_or_default();
    lines
}

/// `coordinator top RUN`: every `interval`, per-agent messages and bytes per second
/// over the last interval, from the rows the run appended to `traffic.csv`. Ends when
/// the run writes its summary, on Ctrl-C, or after one table with `once`.
pub fn top(run: &str, interval: Duration, once: bool) -> Result<()> {
    let dir = resolve_run(run)?;
    let name = RunFile::load(&dir)?.name;
    if dir.join("summary.json").exists() {
        bail!(
            "run `{name}` has finished: nothing to watch (its totals: `coordinator traffic {}`)",
            dir.display()
        );
    }
    let path = dir.join("traffic.csv");
    // Clear the screen between tables only on a terminal, never into a file or pipe.
    let clear = !once && std::io::IsTerminal::is_terminal(&std::io::stdout());
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the timer runtime")?;
    runtime.block_on(async {
        let mut ticker = tokio::time::interval(interval);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut offset = 0u64;
        let mut partial = String::new();
        // Skip what is already there: rates are over the intervals from now on.
        let backlog = read_new_lines(&path, &mut offset, &mut partial);
        let mut header_seen = !backlog.is_empty();
        let mut last_step: Option<u64> = backlog
            .iter()
            .skip(1)
            .filter_map(|l| l.split(',').next()?.parse().ok())
            .max();
        ticker.tick().await;
        let mut last = Instant::now();
        let ctrl_c = tokio::signal::ctrl_c();
        tokio::pin!(ctrl_c);
        loop {
            tokio::select! {
                _ = &mut ctrl_c => return Ok(()),
                _ = ticker.tick() => {}
            }
            let elapsed = last.elapsed().as_secs_f64().max(1e-3);
            last = Instant::now();
            let mut tally: BTreeMap<u32, AgentTally> = BTreeMap::new();
            let mut newest = last_step;
            for line in read_new_lines(&path, &mut offset, &mut partial) {
                if !header_seen {
                    header_seen = true;
                    continue;
                }
                let mut r = csv::ReaderBuilder::new()
                    .has_headers(false)
                    .from_reader(line.as_bytes());
                let Some(Ok(rec)) = r.records().next() else {
                    continue;
                };
                let Ok(row) = rec.deserialize::<Row>(Some(&csv::StringRecord::from(
                    crate::traffic_log::COLUMNS.to_vec(),
                ))) else {
                    continue;
                };
                newest = Some(newest.map_or(row.step, |s: u64| s.max(row.step)));
                tally.entry(row.agent).or_default().add(&row);
            }
            let steps = match (newest, last_step) {
                (Some(a), Some(b)) => a.saturating_sub(b),
                (Some(a), None) => a + 1,
                _ => 0,
            };
            last_step = newest;
            let done = dir.join("summary.json").exists();
            if clear {
                print!("\x1b[2J\x1b[H");
            }
            println!(
                "run `{name}`: step {}, {:.1} steps/s{}",
                newest.map_or("-".to_string(), |s| s.to_string()),
                steps as f64 / elapsed,
                if done { " (finished)" } else { "" }
            );
            println!(
                "{:>5} {:>5} {:>10} {:>10} {:>10} {:>10} {:>7}",
                "agent", "inc", "sent/s", "KiB/s out", "recv/s", "KiB/s in", "dropped"
            );
            for (a, t) in &tally {
                println!(
                    "{:>5} {:>5} {:>10.0} {:>10.1} {:>10.0} {:>10.1} {:>7}",
                    a,
                    t.incarnations.iter().max().copied().unwrap_or(0),
                    t.sent as f64 / elapsed,
                    t.sent_bytes as f64 / 1024.0 / elapsed,
                    t.received as f64 / elapsed,
                    t.received_bytes as f64 / 1024.0 / elapsed,
                    t.dropped
                );
            }
            if once || done {
                return Ok(());
            }
        }
    })
}
