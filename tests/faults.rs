//! End to end: faults and traffic with real agent processes. Scheduled and chaos kills
//! and restarts reproduce the reference engine bit for bit; an external `kill -9`, a
//! `coordinator kill` and an agent started by hand are survived and logged; junk
//! injected into a live run's inboxes is dropped, counted, and changes nothing; what
//! every agent sent to every other equals what that one received.

use coverage_e2e::*;
use coverage_ipc::bus::{Injector, RunBus};
use coverage_ipc::codec::{
    COORDINATOR, CommandKind, CommandMsg, ControlKind, ControlMsg, Header, PeerKind, PeerMsg,
    Sealed, TickMsg,
};
use coverage_link::auth::RunKey;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A copy of a shipped scenario with its text edited by `edit`.
fn edited(dir: &Path, name: &str, edit: impl Fn(String) -> String) -> PathBuf {
    write_edited(dir.join(format!("edited-{name}")), name, edit)
}

/// `events.csv` without the columns only a distributed run knows (incarnation, detail).
fn events(dir: &Path) -> Vec<Vec<String>> {
    let (_, rows) = read_csv(&dir.join("events.csv"));
    rows.into_iter()
        .map(|r| [0, 2, 3, 4, 6].iter().map(|&k| r[k].clone()).collect())
        .collect()
}

/// Runs `s` through `simulate` and `run` in `dir` and checks they wrote the same
/// trajectories, costs, agent rows, estimation and events; returns the run's folder.
/// The files a run and the reference must agree on bit for bit.
const COMPARED: [&str; 4] = [
    "trajectories.csv",
    "costs.csv",
    "agents.csv",
    "estimation.csv",
];

fn run_matches_simulate(dir: &Path, s: &Path) -> PathBuf {
    run_matches_simulate_with(dir, s, &[])
}

/// [`run_matches_simulate`] with `run_args` for `run` alone (`--peers queues`). The
/// reference is simulated once per `dir`: a later call with the same `dir` compares
/// its run against the `dir/sim` an earlier call made (`run` takes the same scenario
/// on any plane), and writes `dir/run` again, so the caller removes the one before.
fn run_matches_simulate_with(dir: &Path, s: &Path, run_args: &[&str]) -> PathBuf {
    let (sim, dist) = (dir.join("sim"), dir.join("run"));
    if !sim.exists() {
        coordinator_ok("simulate", s, None, &sim);
    }
    coordinator_ok_with("run", s, run_args, &dist);
    same_files(&sim, &dist, &COMPARED);
    assert_eq!(events(&sim), events(&dist));
    dist
}

fn same_files(a: &Path, b: &Path, files: &[&str]) {
    for f in files {
        assert!(
            read_csv(&a.join(f)) == read_csv(&b.join(f)),
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// Checks `traffic.json`: for every pair of agents and every kind, what one sent the
/// other received (the runs here lose nothing in transit), and the coordinator's
/// ticks and commands match the agents' counts. Returns messages checked.
fn traffic_is_consistent(dir: &Path) -> u64 {
    let t = read_json(&dir.join("traffic.json"));
    let agents = t["agents"].as_object().unwrap();
    let count = |v: &serde_json::Value| v["messages"].as_u64().unwrap_or(0);
    let mut checked = 0;
    for (i, a) in agents {
        for (j, kinds) in a["sent_to"].as_object().unwrap() {
            for (kind, c) in kinds.as_object().unwrap() {
                let got = if j == "coordinator" {
                    &t["coordinator"]["received_from"][i.as_str()][kind.as_str()]
                } else {
                    &agents[j.as_str()]["received_from"][i.as_str()][kind.as_str()]
                };
                assert_eq!(count(c), count(got), "{kind} messages {i} -> {j}");
                checked += count(c);
            }
        }
        let ticks = count(&a["received_from"]["coordinator"]["tick"]);
        let sent = count(&t["coordinator"]["sent_to"][i.as_str()]["tick"]);
        // Every tick sent was received; an agent also takes the final stop tick after
        // its last report, so it is not in its counts.
        assert_eq!(ticks, sent, "ticks to agent {i}");
    }
    checked
}

/// On boards, as a run of a few agents hearing everyone goes by default, and on the
/// multicast queues (`--peers queues`), where peers killed and restarted are the
/// same service's publishers gone and back.
#[test]
fn a_scheduled_kill_and_restart_match_the_reference_and_are_logged() {
    let tmp = tempfile::tempdir().unwrap();
    let s = edited(tmp.path(), "faults-kill-restart.toml", |t| {
        t.replace("steps = 1200", "steps = 420")
            .replace("step = 400", "step = 150")
            .replace("restart = 700", "restart = 300")
    });
    for peers in ["board", "queues"] {
        let dist = run_matches_simulate_with(tmp.path(), &s, &["--peers", peers]);
        let summary = read_json(&dist.join("summary.json"));
        assert_eq!(summary["peers"], peers);
        kill_and_restart_are_logged(&dist);
        std::fs::remove_dir_all(&dist).unwrap();
    }
}

fn kill_and_restart_are_logged(dist: &Path) {
    let ev = events(dist);
    let at = |step: &str, event: &str| ev.iter().filter(|r| r[0] == step && r[1] == event).count();
    assert_eq!(at("150", "kill"), 1);
    // Every survivor noticed at the kill's step, and saw it come back at the restart.
    assert_eq!(at("150", "lost"), 5);
    assert_eq!(at("300", "restart"), 1);
    assert_eq!(at("300", "rejoined"), 5);
    assert!(ev.iter().filter(|r| r[1] == "lost").all(|r| r[3] == "4"));
    // While dead, agent 4 has no rows and its robot does not move.
    let (_, rows) = read_csv(&dist.join("agents.csv"));
    let steps_of_4: Vec<usize> = rows
        .iter()
        .filter(|r| r[1] == "4")
        .map(|r| r[0].parse().unwrap())
        .collect();
    assert!(steps_of_4.iter().all(|&s| !(150..300).contains(&s)));
    assert!(steps_of_4.contains(&149) && steps_of_4.contains(&300));
    let (_, traj) = read_csv(&dist.join("trajectories.csv"));
    let pos = |step: &str| {
        traj.iter()
            .find(|r| r[0] == step && r[1] == "4")
            .map(|r| (r[2].clone(), r[3].clone()))
            .unwrap()
    };
    assert_eq!(pos("151"), pos("299"));
    assert_ne!(pos("301"), pos("360"));

    let summary = read_json(&dist.join("summary.json"));
    let f = &summary["faults"][0];
    assert_eq!(f["agent"], 4);
    assert_eq!(f["detected_by"], 5);
    assert_eq!(f["first_detection"], 150);
    let settle = f["settle"]["steps"].as_u64().unwrap();
    assert!(settle < 150, "{settle}");
    // Two incarnations of agent 4, the first gone.
    let four = incarnations(dist, 4);
    assert_eq!(four.len(), 2);
    assert_eq!(four[1]["incarnation"], 1);
    assert_eq!(four[0]["left_step"], 150);
    assert!(traffic_is_consistent(dist) > 0);
    assert_eq!(summary["traffic"]["undelivered"], 0);
    assert!(agent_pids(dist).iter().all(|&p| !pid_alive(p)));
    assert!(leftovers(&run_name(dist)).is_empty());
    // A kill against the finished run is refused, and leaves nothing behind either.
    let o = coordinator(
        &["kill", dist.to_str().unwrap(), "--agent", "1"],
        "",
        Duration::from_secs(60),
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("is not live"));
    assert!(
        leftovers(&run_name(dist)).is_empty(),
        "{:?}",
        leftovers(&run_name(dist))
    );
}

#[test]
fn a_chaos_soak_of_thousands_of_steps_matches_the_reference_and_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    // Harsher than the shipped file: more kills, so dozens of restarts.
    let s = edited(tmp.path(), "chaos.toml", |t| {
        t.replace("kill_rate = 0.002", "kill_rate = 0.004")
            .replace("restart_after = 60", "restart_after = 25")
    });
    let dist = run_matches_simulate(tmp.path(), &s);
    let ev = events(&dist);
    let kills = ev.iter().filter(|r| r[1] == "kill").count();
    let restarts = ev.iter().filter(|r| r[1] == "restart").count();
    assert!(
        kills >= 30 && restarts >= 30,
        "{kills} kills, {restarts} restarts"
    );
    // Complete files: every step and the final state.
    let (_, costs) = read_csv(&dist.join("costs.csv"));
    assert_eq!(costs.len(), 3001);
    let summary = read_json(&dist.join("summary.json"));
    assert_eq!(summary["completed_steps"], 3000);
    assert_eq!(summary["faults"].as_array().unwrap().len(), kills);
    traffic_is_consistent(&dist);
    let pids = agent_pids(&dist);
    assert_eq!(pids.len(), 6 + restarts);
    assert!(
        pids.iter().all(|&p| !pid_alive(p)),
        "an agent outlived its run"
    );
    assert!(leftovers(&run_name(&dist)).is_empty());
}

/// `faults-kill-one` with `steps` and `schedule` in place of its kill.
fn with_schedule(dir: &Path, steps: usize, schedule: &str) -> PathBuf {
    edited(dir, "faults-kill-one.toml", |t| {
        let t = t.replace("steps = 1200", &format!("steps = {steps}"));
        format!("{}{schedule}", &t[..t.find("[[faults.kill]]").unwrap()])
    })
}

/// Starts a long run of six agents with `schedule` for faults.
fn long_run(dir: &Path, schedule: &str) -> (std::process::Child, PathBuf) {
    long_run_with(dir, schedule, &[])
}

/// [`long_run`] with more arguments for `run`.
fn long_run_with(dir: &Path, schedule: &str, extra: &[&str]) -> (std::process::Child, PathBuf) {
    let s = with_schedule(dir, 1_000_000, schedule);
    // Under `runs/` so that tools can name the run by its name from `dir`.
    let out = dir.join("runs").join("long");
    let mut args = vec!["run", s.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend(extra);
    let child = spawn_coordinator(&args);
    wait_for_rows(&out.join("costs.csv"), 30, Duration::from_secs(60));
    (child, out)
}

fn rows_now(dir: &Path) -> usize {
    read_csv(&dir.join("costs.csv")).1.len()
}

/// Waits until `events.csv` has a row matching `want`.
fn wait_event(dir: &Path, want: impl Fn(&[String]) -> bool) -> Vec<String> {
    let start = Instant::now();
    loop {
        if let Some(r) = read_csv(&dir.join("events.csv"))
            .1
            .into_iter()
            .find(|r| want(r))
        {
            return r;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no such event in {:?}",
            read_csv(&dir.join("events.csv")).1
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn current_pid(dir: &Path, id: u64) -> u32 {
    let agents = read_json(&dir.join("agents.json"));
    agents
        .as_array()
        .unwrap()
        .iter()
        .rev()
        .find(|a| a["id"] == id)
        .unwrap()["pid"]
        .as_u64()
        .unwrap() as u32
}

#[test]
fn external_kill_9_coordinator_kill_and_a_hand_started_agent_are_survived() {
    let tmp = tempfile::tempdir().unwrap();
    let (child, out) = long_run(tmp.path(), "");

    // kill -9 from outside, by the pid in agents.json.
    signal(current_pid(&out, 3), "KILL", false);
    let dead = wait_event(&out, |r| r[2] == "dead" && r[3] == "3");
    assert_eq!(dead[6], "external");
    let step: usize = dead[0].parse().unwrap();
    // Every survivor notices within a step.
    let start = Instant::now();
    loop {
        let lost: Vec<usize> = read_csv(&out.join("events.csv"))
            .1
            .iter()
            .filter(|r| r[2] == "lost" && r[4] == "3")
            .map(|r| r[0].parse().unwrap())
            .collect();
        if lost.len() == 5 {
            assert!(lost.iter().all(|&s| s <= step + 1), "{lost:?} after {step}");
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "{lost:?}");
        std::thread::sleep(Duration::from_millis(20));
    }

    // `coordinator kill`, by the run's name (looked up under runs/), with a restart.
    let mut cmd = std::process::Command::new(bin("coordinator"));
    cmd.current_dir(tmp.path()).args([
        "kill",
        &run_name(&out),
        "--agent",
        "1",
        "--restart-after",
        "20",
    ]);
    let o = run_with_deadline(cmd, "", Duration::from_secs(60));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let kill = wait_event(&out, |r| r[2] == "kill" && r[3] == "1");
    assert_eq!(kill[6], "command");
    let restart = wait_event(&out, |r| r[2] == "restart" && r[3] == "1");
    assert_eq!(
        restart[0].parse::<usize>().unwrap(),
        kill[0].parse::<usize>().unwrap() + 20
    );
    assert_eq!(restart[5], "1", "a new incarnation");

    // Agent 3 started again by hand: it takes the next incarnation from agents.json.
    let mut hand = std::process::Command::new(bin("agent"))
        .args(["--run", out.to_str().unwrap(), "--id", "3"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let join = wait_event(&out, |r| r[2] == "join" && r[3] == "3");
    assert_eq!(join[5], "1");
    assert_eq!(join[6], "hand");
    wait_event(&out, |r| r[2] == "rejoined" && r[4] == "3");
    // A second hand-started agent 3 is refused while the first is alive, and exits.
    let dup = std::process::Command::new(bin("agent"))
        .args(["--run", out.to_str().unwrap(), "--id", "3"])
        .output()
        .unwrap();
    assert!(!dup.status.success());
    assert!(
        String::from_utf8_lossy(&dup.stderr).contains("incarnation"),
        "{}",
        String::from_utf8_lossy(&dup.stderr)
    );
    wait_event(&out, |r| r[2] == "refused" && r[3] == "3");

    // `coordinator top` on the live run: a rate for every live agent.
    let o = coordinator(
        &[
            "top",
            out.to_str().unwrap(),
            "--once",
            "--interval-ms",
            "300",
        ],
        "",
        Duration::from_secs(60),
    );
    assert!(o.status.success());
    let table = String::from_utf8_lossy(&o.stdout);
    let rates: Vec<f64> = table
        .lines()
        .skip(2)
        .map(|l| l.split_whitespace().nth(2).unwrap().parse().unwrap())
        .collect();
    assert_eq!(rates.len(), 6, "{table}");
    assert!(rates.iter().all(|&r| r > 0.0), "{table}");
    assert!(!table.contains("finished"), "{table}");

    let before = rows_now(&out);
    wait_for_rows(&out.join("costs.csv"), before + 50, Duration::from_secs(60));
    let pids = agent_pids(&out);
    signal(child.id(), "INT", true);
    child.wait_with_output().unwrap();
    assert!(
        hand.wait().unwrap().success(),
        "the hand-started agent stops with the run"
    );
    wait_gone(&pids, Duration::from_secs(3));
    assert!(leftovers(&run_name(&out)).is_empty());
    // While agent 3 was dead, the others went on without it.
    let (_, agents) = read_csv(&out.join("agents.csv"));
    let after_death = agents
        .iter()
        .filter(|r| r[0].parse::<usize>().unwrap() == step + 2)
        .count();
    assert_eq!(after_death, 5);
}

fn peer(run: u64, sender: u32, tick: u64, kind: u32, value: [f64; 2]) -> PeerMsg {
    PeerMsg {
        header: Header {
            run,
            tick,
            seq: 1,
            sender,
            incarnation: 0,
            mac: [0; 32],
        },
        kind,
        round: 0,
        value,
        ..Default::default()
    }
}

/// `m` with a MAC of junk bytes.
fn junk_mac(mut m: PeerMsg) -> PeerMsg {
    for (k, b) in m.header.mac.iter_mut().enumerate() {
        *b = (m.header.tick as u8).wrapping_mul(31).wrapping_add(k as u8);
    }
    m
}

/// The key of the run in `dir`.
fn run_key(dir: &Path) -> RunKey {
    RunKey::load(&dir.join(RunKey::FILE)).unwrap()
}

#[test]
fn junk_a_member_sends_into_a_live_run_is_dropped_counted_and_changes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    // Agent 1 is restarted early, so its incarnation 0 is stale by the time of the junk;
    // agent 5 is dead, so junk in its name (sealed with numbers far ahead of its own)
    // cannot shadow a live sender's messages.
    let schedule = "[[faults.kill]]\nagent = 1\nstep = 5\nrestart = 10\n\
                    [[faults.kill]]\nagent = 5\nstep = 5\n";
    let (child, out) = long_run(tmp.path(), schedule);
    let file = coverage_ipc::runfile::RunFile::load(&out).unwrap();
    let bus = RunBus {
        name: file.name.clone(),
        agents: file.agents,
    };
    let id = bus.id();
    // Junk sealed under the run's key: what a member gone wrong could send.
    let key = run_key(&out);
    let mut inject = Injector::open(&bus).unwrap();
    let now = rows_now(&out) as u64;
    let junk = [
        peer(id ^ 1, 5, now + 5, PeerKind::State as u32, [0.0, 0.0]),
        peer(id, 5, now + 5, PeerKind::State as u32, [f64::NAN, 0.0]),
        peer(id, 5, now + 5, PeerKind::State as u32, [9.0, 0.0]),
        peer(id, 5, 0, PeerKind::State as u32, [0.1, 0.1]),
        peer(id, 77, now + 5, PeerKind::State as u32, [0.1, 0.1]),
        peer(id, 5, now + 5, 9, [0.1, 0.1]),
        PeerMsg {
            round: 5,
            ..peer(id, 5, now + 5, PeerKind::Round as u32, [0.1, 0.1])
        },
        // From agent 1's first incarnation, killed at step 5.
        peer(id, 1, now + 5, PeerKind::State as u32, [0.1, 0.1]),
    ];
    for (k, mut m) in junk.into_iter().enumerate() {
        m.header.seq = 1 << 40 | k as u64;
        inject.send_peer(0, m.seal(&key)).unwrap();
    }
    let garbage = [0xff, 0x01, 0x02];
    inject
        .send_report(&[&garbage[..], &key.tag(&garbage)].concat())
        .unwrap();
    // A well-formed report for a step long past, claiming agent 0 lost agent 3.
    let forged = coverage_link::traffic::StepTraffic {
        step: 0,
        agent: 0,
        lost: vec![3],
        ..Default::default()
    };
    inject
        .send_report(&coverage_ipc::codec::encode(&forged, &key))
        .unwrap();
    let o = coordinator(
        &["kill", out.to_str().unwrap(), "--agent", "17"],
        "",
        Duration::from_secs(60),
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("agent 17"));
    wait_for_rows(
        &out.join("costs.csv"),
        now as usize + 150,
        Duration::from_secs(60),
    );
    drop(inject);
    signal(child.id(), "INT", true);
    child.wait_with_output().unwrap();

    let t = read_json(&out.join("traffic.json"));
    let dropped = &t["agents"]["0"]["dropped"];
    for reason in [
        "other_run",
        "non_finite",
        "outside_arena",
        "stale_tick",
        "unknown_sender",
        "malformed",
        "stale_incarnation",
    ] {
        assert!(
            dropped[reason].as_u64().unwrap_or(0) >= 1,
            "{reason} not counted: {dropped}"
        );
    }
    let total: u64 = dropped
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(total, 8);
    assert_eq!(t["malformed_reports"], 1);
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["malformed_reports"], 1);
    assert_eq!(summary["stale_reports"], 1);
    // Rejected input is counted apart and does not make the run inexact.
    assert_eq!(summary["rejected_messages"], 8);
    assert_eq!(summary["exact"], true, "{}", summary["degraded"]);
    let (_, ev) = read_csv(&out.join("events.csv"));
    assert!(
        !ev.iter().any(|r| r[2] == "lost" && r[4] == "3"),
        "a forged report made an event"
    );
    // Nothing of it reached the control: the run equals the reference step for step.
    same_trajectories_as_the_reference(tmp.path(), &out, &summary, schedule);
}

/// Checks that the (interrupted) long run in `out` moved its robots as `simulate`
/// does over the steps it completed.
fn same_trajectories_as_the_reference(
    dir: &Path,
    out: &Path,
    summary: &serde_json::Value,
    schedule: &str,
) {
    let steps = summary["completed_steps"].as_u64().unwrap() as usize;
    let s = with_schedule(dir, steps, schedule);
    let sim = dir.join("sim");
    coordinator_ok("simulate", &s, None, &sim);
    let (_, a) = read_csv(&out.join("trajectories.csv"));
    let (_, b) = read_csv(&sim.join("trajectories.csv"));
    assert_eq!(a[..], b[..a.len()]);
}

/// The messages of the found attacks on a live run, as an outsider who can open its
/// services but has no key sends them: unsealed, or under a real message's header
/// (and MAC) with other content, or copies of real messages sent again. On queues,
/// where an outsider can read what members send (ticks on `tick.i`, states by
/// multicast on `peer`) and put copies into them: on boards the ticks and states it
/// would copy are not on those services, and what it puts on `tick.i` is not read.
#[test]
fn forged_stolen_and_replayed_messages_of_an_outsider_change_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let schedule = "[[faults.kill]]\nagent = 1\nstep = 5\nrestart = 10\n";
    let (child, out) = long_run_with(tmp.path(), schedule, &["--peers", "queues"]);
    let file = coverage_ipc::runfile::RunFile::load(&out).unwrap();
    let bus = RunBus {
        name: file.name.clone(),
        agents: file.agents,
    };
    let id = bus.id();
    let mut inject = Injector::open(&bus).unwrap();
    let wait = Duration::from_secs(20);
    // Copies of what members send, taken off the bus.
    let ticks = inject.eavesdrop::<TickMsg>("tick.2").unwrap();
    let peers = inject.eavesdrop::<PeerMsg>("peer").unwrap();
    let commands = inject.eavesdrop::<CommandMsg>("cmd").unwrap();
    let real_tick = ticks.next(wait).unwrap().expect("a tick to agent 2");
    let real_peer = std::iter::repeat_with(|| peers.next(wait).unwrap().expect("a peer message"))
        .find(|m| m.header.sender != 0)
        .unwrap();
    let real_command = std::iter::repeat_with(|| commands.next(wait).unwrap().expect("a command"))
        .find(|m| m.kind == CommandKind::Command as u32)
        .unwrap();
    let now = rows_now(&out) as u64;
    let header = |tick, sender, incarnation| Header {
        run: id,
        tick,
        seq: u64::MAX - 1,
        sender,
        incarnation,
        mac: [0; 32],
    };
    let mut unsealed = 0;
    // 1. A peer message in agent 1's name, for the next steps, from an incarnation
    //    0xFFFFFFFF (it made every real message of agent 1 stale).
    for tick in now..now + 5 {
        inject
            .send_peer(
                0,
                junk_mac(peer(id, 1, tick, PeerKind::State as u32, [0.1, 0.1])),
            )
            .unwrap();
        unsealed += 1;
    }
    let mut forged_peer = peer(id, 1, now + 1, PeerKind::State as u32, [0.1, 0.1]);
    forged_peer.header.incarnation = u32::MAX;
    inject.send_peer(0, forged_peer).unwrap();
    unsealed += 1;
    // 2. Commands at 1e6 m/s for agent 2's incarnation and the next steps.
    for tick in now..now + 5 {
        let mut c = real_command;
        c.header = header(tick, 2, 0);
        c.command = [1e6, 1e6];
        inject.send_command(c).unwrap();
    }
    // 3. Ticks for agent 0: another incarnation; the right one, pid 0 and a tick a
    //    million steps ahead.
    let mut wrong_incarnation = real_tick;
    wrong_incarnation.header = header(now + 1, COORDINATOR, 0);
    wrong_incarnation.incarnation = 7;
    inject.send_tick(0, wrong_incarnation).unwrap();
    let mut far = real_tick;
    far.header = header(now + 1_000_000, COORDINATOR, 0);
    far.incarnation = 0;
    far.pid = 0;
    inject.send_tick(0, far).unwrap();
    unsealed += 2;
    // 4. A kill request for agent 3.
    inject
        .send_control(ControlMsg {
            header: header(0, COORDINATOR - 1, 0),
            kind: ControlKind::Kill as u32,
            agent: 3,
            restart_after: u32::MAX,
            ..ControlMsg::default()
        })
        .unwrap();
    // 5. Real headers and MACs on other content.
    let mut stolen_peer = real_peer;
    stolen_peer.value = [1.5, 0.9];
    inject.send_peer(0, stolen_peer).unwrap();
    let mut stolen_tick = real_tick;
    stolen_tick.pose = [1.5, 0.9, 0.0];
    inject.send_tick(2, stolen_tick).unwrap();
    unsealed += 2;
    let mut stolen_command = real_command;
    stolen_command.command = [1e6, 0.0];
    inject.send_command(stolen_command).unwrap();
    // 6. The real messages again, as they were.
    inject.send_peer(0, real_peer).unwrap();
    inject.send_tick(2, real_tick).unwrap();
    inject.send_command(real_command).unwrap();
    let replayed = 3;
    // 7. A report no member sealed.
    let forged = coverage_link::traffic::StepTraffic {
        step: now + 2,
        agent: 0,
        lost: vec![3],
        ..Default::default()
    };
    let bytes = coverage_ipc::codec::encode(&forged, &RunKey::fresh().unwrap());
    inject.send_report(&bytes).unwrap();

    wait_for_rows(
        &out.join("costs.csv"),
        now as usize + 100,
        Duration::from_secs(60),
    );
    drop((inject, ticks, peers, commands));
    signal(child.id(), "INT", true);
    child.wait_with_output().unwrap();

    let summary = read_json(&out.join("summary.json"));
    let by = &summary["rejected_by_reason"];
    // At the agents: every unsealed or altered message; at the coordinator: the 5 + 1
    // commands, the request and the report.
    assert_eq!(
        by["unauthenticated"].as_u64(),
        Some(unsealed + 6 + 1 + 1),
        "{by}"
    );
    assert_eq!(by["replayed"].as_u64(), Some(replayed), "{by}");
    assert_eq!(summary["exact"], true, "{}", summary["degraded"]);
    let (_, ev) = read_csv(&out.join("events.csv"));
    assert!(
        ev.iter().all(|r| r[2] != "kill" || r[3] != "3"),
        "a forged request killed agent 3: {ev:?}"
    );
    assert!(
        !ev.iter().any(|r| r[2] == "lost" && r[4] == "3"),
        "a forged report made an event"
    );
    // Nothing of it reached the control or the physics.
    same_trajectories_as_the_reference(tmp.path(), &out, &summary, schedule);
}

/// Under a radius the rounds go to the pairs each end decides from what it heard; an
/// agent killed in the middle of its step leaves its neighbours with different
/// pictures (some got its state, some did not). The coordinator then names everyone
/// done with the step to those still waiting, so no wait outlives the step: nobody is
/// stalled (which only the health timeout, 10 s, would end), the deaths are logged,
/// and the run completes.
#[test]
fn under_a_radius_agents_killed_mid_step_leave_no_wait_hanging() {
    let tmp = tempfile::tempdir().unwrap();
    let s = edited(tmp.path(), "swarm-64.toml", |t| {
        t.replace("steps = 300", "steps = 160")
    });
    let out = tmp.path().join("radius-kills");
    let child = spawn_coordinator(&["run", s.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    // Six agents of the grid's interior, neighbours, each while the others step (a
    // kill splits the pictures only when it lands inside a state's sending: about
    // every other one, measured with the word taken out).
    let killed = [27u64, 28, 36, 19, 35, 44];
    for (k, &id) in killed.iter().enumerate() {
        wait_for_rows(
            &out.join("costs.csv"),
            20 + 15 * k,
            Duration::from_secs(120),
        );
        signal(current_pid(&out, id), "KILL", false);
    }
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, rows) = read_csv(&out.join("events.csv"));
    for id in killed {
        let id = id.to_string();
        assert!(
            rows.iter()
                .any(|r| r[2] == "dead" && r[3] == id && r[6] == "external"),
            "agent {id} not logged dead: {rows:?}"
        );
        assert!(
            rows.iter().any(|r| r[2] == "lost" && r[4] == id),
            "no neighbour presumed agent {id} lost: {rows:?}"
        );
    }
    assert!(!rows.iter().any(|r| r[2] == "stalled"), "{rows:?}");
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["completed_steps"], 160);
    assert_eq!(summary["exact"], false, "six unplanned deaths");
}

#[test]
fn per_agent_traffic_follows_neighbour_count_with_a_radius() {
    let tmp = tempfile::tempdir().unwrap();
    let s = edited(tmp.path(), "swarm-64.toml", |t| {
        t.replace("steps = 300", "steps = 12")
    });
    let out = tmp.path().join("swarm");
    coordinator_ok("run", &s, None, &out);
    traffic_is_consistent(&out);
    let (header, rows) = read_csv(&out.join("traffic.csv"));
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let (sent, peers, state_recv) = (col("sent_messages"), col("peers"), col("state_received"));
    let (round_sent, round_recv) = (col("round_sent"), col("round_received"));
    let mut by_peers: BTreeMap<u64, u64> = BTreeMap::new();
    let (mut rounds, mut linked) = (0, 0);
    for r in &rows {
        let num = |c: usize| r[c].parse::<u64>().unwrap();
        let p = num(peers);
        // TVD-D1: one state per linked peer, one round to each linked peer the pair's
        // edge concerns (as many come back: both ends decide alike), and the command.
        assert!(num(round_sent) <= p, "{r:?}");
        assert_eq!(num(round_recv), num(round_sent), "{r:?}");
        assert_eq!(num(sent), p + num(round_sent) + 1, "{r:?}");
        assert_eq!(num(state_recv), p, "{r:?}");
        (rounds, linked) = (rounds + num(round_sent), linked + p);
        *by_peers.entry(p).or_default() += 1;
    }
    // The round goes to fewer than every linked peer: to the pairs a Voronoi edge may
    // join, not to those the radio links across the cells between them.
    assert!(
        4 * rounds < 3 * linked,
        "{rounds} rounds for {linked} linked peers"
    );
    // A grid: corners, edges and the interior have different numbers of neighbours,
    // all far fewer than 63.
    assert!(by_peers.len() >= 3, "{by_peers:?}");
    assert!(*by_peers.keys().max().unwrap() <= 12, "{by_peers:?}");
    // The table.
    let o = coordinator(
        &["traffic", out.to_str().unwrap(), "--peers"],
        "",
        Duration::from_secs(60),
    );
    assert!(o.status.success());
    let table = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        table.lines().take_while(|l| !l.is_empty()).skip(1).count(),
        64
    );
    assert!(table.contains("per peer"));
    let o = coordinator(
        &[
            "top",
            out.to_str().unwrap(),
            "--once",
            "--interval-ms",
            "100",
        ],
        "",
        Duration::from_secs(60),
    );
    // A finished run has nothing to watch: said in words, and an error.
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("has finished: nothing to watch"), "{err}");
    assert!(o.stdout.is_empty());
}

/// A six-agent run of `steps` steps (no scheduled fault), started in the background
/// with `extra` flags; returns once it has logged 100 steps.
fn background_run(
    dir: &Path,
    steps: usize,
    extra: &[&str],
) -> (std::process::Child, PathBuf, PathBuf) {
    let s = with_schedule(dir, steps, "");
    let out = dir.join("paused");
    let mut args = vec!["run", s.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let child = spawn_coordinator(&args);
    wait_for_rows(&out.join("costs.csv"), 100, Duration::from_secs(60));
    (child, out, s)
}

#[test]
fn an_agent_paused_for_less_than_the_health_timeout_changes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let (child, out, s) = background_run(tmp.path(), 3000, &["--strict"]);
    let pid = current_pid(&out, 2);
    signal(pid, "STOP", false);
    std::thread::sleep(Duration::from_secs(3));
    signal(pid, "CONT", false);
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout)
            .trim_end()
            .ends_with("exact")
    );
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["exact"], true, "{}", summary["degraded"]);
    assert!(events(&out).is_empty(), "{:?}", events(&out));
    // Everyone waited for the paused agent: the run is the reference, bit for bit.
    let sim = tmp.path().join("sim");
    coordinator_ok("simulate", &s, None, &sim);
    same_files(&sim, &out, &COMPARED);
    assert!(leftovers(&run_name(&out)).is_empty());
}

#[test]
fn an_agent_paused_past_the_health_timeout_is_hung_killed_and_the_run_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let (child, out, _) = background_run(
        tmp.path(),
        2000,
        &["--health-timeout-ms", "5000", "--strict"],
    );
    let pid = current_pid(&out, 2);
    signal(pid, "STOP", false);
    let o = child.wait_with_output().unwrap();
    // The run completes, says it is degraded, and --strict makes that an error.
    assert!(!o.status.success());
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("DEGRADED: 1 hung agent"), "{stdout}");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("--strict: the run is degraded"), "{stderr}");
    let (_, costs) = read_csv(&out.join("costs.csv"));
    assert_eq!(costs.len(), 2001, "every step and the final state");
    let hung: Vec<_> = events(&out)
        .into_iter()
        .filter(|r| r[1] == "hung")
        .collect();
    assert_eq!(hung.len(), 1, "{:?}", events(&out));
    assert_eq!(hung[0][2], "2");
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["exact"], false);
    assert_eq!(summary["degraded"]["hung_agents"], 1);
    assert!(!pid_alive(pid), "the hung agent was killed");
    assert!(leftovers(&run_name(&out)).is_empty());
}

/// Sends `sig` to `pid`, whether or not it still exists (a chaos kill may have won).
fn try_signal(pid: u32, sig: &str) {
    let _ = std::process::Command::new("kill")
        .args([&format!("-{sig}"), &pid.to_string()])
        .stderr(std::process::Stdio::null())
        .status();
}

/// Checks that the run in `out` is exact and had at least `kills` kills and `restarts`
/// restarts; returns how many restarts.
fn exact_with_kills_and_restarts(out: &Path, kills: usize, restarts: usize) -> usize {
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["exact"], true, "{}", summary["degraded"]);
    let ev = events(out);
    let count = |kind: &str| ev.iter().filter(|r| r[1] == kind).count();
    let (k, r) = (count("kill"), count("restart"));
    assert!(k >= kills && r >= restarts, "{k} kills, {r} restarts");
    r
}

#[test]
fn a_soak_of_chaos_kills_restarts_and_pauses_on_twelve_agents_stays_exact() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scenario("chaos.toml");
    let chaos = [
        "--agents",
        "12",
        "--chaos-kill-rate",
        "0.01",
        "--chaos-restart-after",
        "10",
        "--chaos-min-alive",
        "4",
    ];
    let out = tmp.path().join("soak");
    let mut args = vec!["run", s.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend(chaos);
    args.push("--strict");
    let mut child = spawn_coordinator(&args);
    wait_for_rows(&out.join("costs.csv"), 50, Duration::from_secs(120));
    // Pause agents now and then, each for well under the health timeout.
    let mut pauses = 0;
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(240),
            "the soak did not end"
        );
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let pid = current_pid(&out, x % 12);
        try_signal(pid, "STOP");
        std::thread::sleep(Duration::from_millis(100 + x % 400));
        try_signal(pid, "CONT");
        pauses += 1;
        std::thread::sleep(Duration::from_millis(300));
    }
    let o = child.wait_with_output().unwrap();
    assert!(
        o.status.success(),
        "{pauses} pauses; {}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(pauses >= 5, "only {pauses} pauses");
    let restarts = exact_with_kills_and_restarts(&out, 100, 90);
    // The faults are the scenario's: the reference plays the same ones.
    let sim = tmp.path().join("sim");
    let mut args = vec![
        "simulate",
        s.to_str().unwrap(),
        "--out",
        sim.to_str().unwrap(),
    ];
    args.extend(chaos);
    let o = coordinator(&args, "", Duration::from_secs(300));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    same_files(&sim, &out, &COMPARED);
    assert_eq!(events(&sim), events(&out));
    traffic_is_consistent(&out);
    let pids = agent_pids(&out);
    assert_eq!(pids.len(), 12 + restarts);
    assert!(
        pids.iter().all(|&p| !pid_alive(p)),
        "an agent outlived its run"
    );
    assert!(leftovers(&run_name(&out)).is_empty());
}

/// Under a radius the agents hand their messages over on boards, which only an
/// agent's first incarnation writes: restarted agents send by the queues, beside peers
/// still on their boards. Dozens of chaos kills and restarts later, the run is exact
/// and equal to the reference bit for bit, its traffic consistent, nothing left.
#[test]
fn chaos_kills_and_restarts_on_boards_under_a_radius_stay_exact() {
    let tmp = tempfile::tempdir().unwrap();
    let s = write_edited(tmp.path().join("swarm.toml"), "swarm-64.toml", |t| {
        with_steps(&t, 120)
    });
    let chaos = [
        "--chaos-kill-rate",
        "0.006",
        "--chaos-restart-after",
        "5",
        "--chaos-min-alive",
        "32",
    ];
    let (out, sim) = (tmp.path().join("run"), tmp.path().join("sim"));
    coordinator_ok_with("run", &s, &[&chaos[..], &["--strict"]].concat(), &out);
    coordinator_ok_with("simulate", &s, &chaos, &sim);
    assert_eq!(read_json(&out.join("summary.json"))["peers"], "board");
    exact_with_kills_and_restarts(&out, 20, 15);
    same_files(&sim, &out, &COMPARED[..3]);
    assert_eq!(events(&sim), events(&out));
    traffic_is_consistent(&out);
    assert!(leftovers(&run_name(&out)).is_empty());
}

#[test]
fn with_every_agent_dead_the_cost_is_undefined_never_zero() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scenario("default.toml");
    let out = tmp.path().join("empty");
    let child = spawn_coordinator(&[
        "run",
        s.to_str().unwrap(),
        "--agents",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    wait_for_rows(&out.join("costs.csv"), 50, Duration::from_secs(60));
    for id in [0, 1] {
        signal(current_pid(&out, id), "KILL", false);
    }
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary = read_json(&out.join("summary.json"));
    let empty = summary["steps_without_agents"].as_u64().unwrap();
    // Every step after the one the second death was logged at is without agents, and
    // that step too when the death was found as it began (the exit seen before its
    // ticks) rather than in its collection; how far the run got before the kills
    // landed depends on the machine's load.
    let died = events(&out)
        .iter()
        .filter(|r| r[1] == "dead")
        .map(|r| r[0].parse::<u64>().unwrap())
        .max()
        .expect("both deaths logged");
    let steps = summary["completed_steps"].as_u64().unwrap();
    assert!(
        empty == steps - died || empty + 1 == steps - died,
        "{empty} steps without agents of {steps}, the last death at {died}"
    );
    assert_eq!(summary["exact"], false, "two unplanned deaths");
    let (header, costs) = read_csv(&out.join("costs.csv"));
    let cost = header.iter().position(|h| h == "cost").unwrap();
    let undefined = costs.iter().filter(|r| r[cost].is_empty()).count();
    assert_eq!(
        undefined as u64,
        empty + 1,
        "every empty step and the final state"
    );
    assert!(costs.iter().all(|r| r[cost] != "0" && r[cost] != "0.0"));
    let said: Vec<_> = events(&out)
        .into_iter()
        .filter(|r| r[1] == "no_live_agent")
        .collect();
    assert_eq!(said.len(), 1, "{:?}", events(&out));
}
