//! End to end: runs that span machines. Each host is a Linux network namespace with
//! its own private `/dev/shm` and `/tmp/iceoryx2` (`tests/support/netns.rs`), joined to
//! the coordinator's namespace by a veth link, so nothing can pass between hosts
//! through shared memory: every message between them crosses zenoh over TCP. A run
//! across hosts equals `simulate` bit for bit; a host with the wrong key is refused
//! and the run goes on; every host ends clean (no process, nothing in its shared
//! memory). Needs root (CI runs as root): without it the tests fail saying so.

use coverage_e2e::netns::Lab;
use coverage_e2e::*;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const DEADLINE: Duration = Duration::from_secs(300);

fn lab(tag: &str, hosts: usize) -> Lab {
    Lab::new(tag, hosts).unwrap_or_else(|e| panic!("these tests emulate machines: {e}"))
}

/// A free TCP port on the coordinator's address.
fn free_port(lab: &Lab) -> u16 {
    let l = std::net::TcpListener::bind((lab.coordinator_ip().as_str(), 0)).unwrap();
    l.local_addr().unwrap().port()
}

/// A copy of a shipped scenario with `steps` steps.
fn scenario_copy(dir: &Path, name: &str, steps: usize) -> PathBuf {
    write_edited(dir.join(format!("{steps}-{name}")), name, |text| {
        with_steps(&text, steps)
    })
}

/// `agent host --once` on host `k` of `lab`, named `h<k>`, its log in `dir`.
fn host(lab: &Lab, k: usize, endpoint: &str, key: &Path, dir: &Path) -> Child {
    let log = std::fs::File::create(dir.join(format!("host-{k}.log"))).unwrap();
    let name = format!("h{k}");
    let mut cmd = lab.command(
        k,
        &bin("agent"),
        &[
            "host",
            "--connect",
            endpoint,
            "--key",
            key.to_str().unwrap(),
            "--name",
            &name,
            "--once",
        ],
    );
    cmd.stdin(Stdio::null()).stdout(Stdio::null()).stderr(log);
    cmd.spawn().expect("start a host")
}

/// Waits for `child` to exit, killing it after `deadline`.
fn wait(child: &mut Child, deadline: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if start.elapsed() > deadline {
            let _ = child.kill();
            panic!("a process did not exit within {deadline:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn key(dir: &Path, name: &str) -> PathBuf {
    let path = dir.join(name);
    let o = coordinator(&["key", "new", path.to_str().unwrap()], "", DEADLINE);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    path
}

/// `coordinator run` across `lab`'s hosts (all started with `--once`), which must
/// succeed; every host must exit cleanly, leaving nothing.
fn run_across(lab: &Lab, s: &Path, controller: &str, out: &Path, key: &Path, dir: &Path) {
    let endpoint = format!("tcp/{}:{}", lab.coordinator_ip(), free_port(lab));
    let mut hosts: Vec<Child> = (0..lab.hosts())
        .map(|k| host(lab, k, &endpoint, key, dir))
        .collect();
    let mut args = run_args(lab, s, &endpoint, key, out);
    args.extend(["--controller".to_string(), controller.to_string()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = coordinator(&args, "", DEADLINE);
    let logs: Vec<String> = (0..lab.hosts())
        .map(|k| std::fs::read_to_string(dir.join(format!("host-{k}.log"))).unwrap_or_default())
        .collect();
    assert!(
        o.status.success(),
        "stdout: {}\nstderr: {}\nhosts: {logs:#?}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    for (k, h) in hosts.iter_mut().enumerate() {
        let status = wait(h, Duration::from_secs(30));
        assert!(status.success(), "host {k}: {status}\n{}", logs[k]);
        assert_eq!(
            lab.leftovers(k),
            Some(vec![]),
            "host {k} left objects behind"
        );
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while (0..lab.hosts()).any(|k| !lab.pids(k).is_empty()) {
        assert!(
            Instant::now() < deadline,
            "processes left: {:?}",
            (0..lab.hosts()).map(|k| lab.pids(k)).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        leftovers(&run_name(out)).is_empty(),
        "{:?}",
        leftovers(&run_name(out))
    );
}

#[test]
fn a_run_across_two_hosts_equals_simulate_for_every_controller() {
    let tmp = tempfile::tempdir().unwrap();
    let lab = lab("xh", 2);
    let key = key(tmp.path(), "base.key");
    let s = scenario_copy(tmp.path(), "ideal-fast.toml", 120);
    for controller in ["lloyd", "tvd-cortes", "tvd-d1"] {
        let sim = tmp.path().join(format!("sim-{controller}"));
        let dist = tmp.path().join(format!("hosts-{controller}"));
        coordinator_ok("simulate", &s, Some(controller), &sim);
        run_across(&lab, &s, controller, &dist, &key, tmp.path());
        if let Some(d) = first_difference(&sim, &dist) {
            panic!("{controller}: first difference {d}");
        }
        let (a, b) = (
            read_json(&sim.join("summary.json")),
            read_json(&dist.join("summary.json")),
        );
        assert_eq!(a["H_tot"], b["H_tot"], "{controller}");
        assert_eq!(b["exact"], true, "{controller}: {b}");
        // What crossed between machines, host by host, and nothing left on them.
        let hosts = b["hosts"]["hosts"].as_array().expect("a hosts section");
        assert_eq!(hosts.len(), 2, "{b}");
        for h in hosts {
            assert_eq!(h["lost"], false, "{h}");
            assert_eq!(h["left_objects"], 0, "{h}");
            assert!(h["removed_objects"].as_u64().unwrap() > 0, "{h}");
            for way in ["frames_out", "bytes_out", "frames_in", "bytes_in"] {
                assert!(h["relay"][way].as_u64().unwrap() > 0, "{way}: {h}");
            }
            assert_eq!(h["relay"]["refused"], 0, "{h}");
        }
        let c = &b["hosts"]["coordinator_relay"];
        // Every tick went out and every command came in through the coordinator's relay.
        assert!(c["frames_out"].as_u64().unwrap() >= 4 * 120, "{c}");
        assert!(c["frames_in"].as_u64().unwrap() >= 4 * 120, "{c}");
        assert_eq!(b["hosts"]["refused"], serde_json::json!([]));
        assert_eq!(
            read_csv(&sim.join("agents.csv")),
            read_csv(&dist.join("agents.csv")),
            "{controller}"
        );
        // Round-robin by host name, each agent's pid its host's, its log here.
        let agents = read_json(&dist.join("agents.json"));
        let hosts: Vec<&str> = agents
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["host"].as_str().unwrap())
            .collect();
        assert_eq!(hosts, ["h0", "h1", "h0", "h1"], "{agents}");
        for i in 0..4 {
            let log = std::fs::read_to_string(dist.join(format!("logs/agent-{i}.log"))).unwrap();
            assert!(log.contains("joined"), "agent {i}'s log: {log}");
        }
    }
}

#[test]
fn a_kill_and_restart_across_hosts_equals_simulate() {
    let tmp = tempfile::tempdir().unwrap();
    let lab = lab("kr", 2);
    let key = key(tmp.path(), "base.key");
    let s = scenario("faults-kill-restart.toml");
    let sim = tmp.path().join("sim");
    let dist = tmp.path().join("hosts");
    coordinator_ok("simulate", &s, None, &sim);
    run_across(&lab, &s, "tvd-d1", &dist, &key, tmp.path());
    if let Some(d) = first_difference(&sim, &dist) {
        panic!("first difference {d}");
    }
    // The same events, at the same steps, but for the detail (a run names pids).
    let without_detail = |dir: &Path| -> Vec<Vec<String>> {
        let (header, rows) = read_csv(&dir.join("events.csv"));
        assert_eq!(header.last().map(String::as_str), Some("detail"));
        rows.into_iter()
            .map(|mut r| {
                r.pop();
                r
            })
            .collect()
    };
    assert_eq!(without_detail(&sim), without_detail(&dist));
    let four = incarnations(&dist, 4);
    assert_eq!(four.len(), 2, "agent 4 twice (killed, restarted): {four:?}");
    assert_eq!(four[1]["incarnation"], 1);
    assert_eq!(four[0]["host"], four[1]["host"]);
    assert!(dist.join("logs/agent-4.1.log").exists());
}

#[test]
fn a_host_with_the_wrong_key_is_refused_and_the_run_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let lab = lab("wk", 3);
    let right = key(tmp.path(), "right.key");
    let wrong = key(tmp.path(), "wrong.key");
    let endpoint = format!("tcp/{}:{}", lab.coordinator_ip(), free_port(&lab));
    // The intruder is there first.
    let mut intruder = host(&lab, 2, &endpoint, &wrong, tmp.path());
    let mut good: Vec<Child> = (0..2)
        .map(|k| host(&lab, k, &endpoint, &right, tmp.path()))
        .collect();
    let s = scenario_copy(tmp.path(), "ideal-fast.toml", 60);
    let out = tmp.path().join("run");
    let mut coordinator = Command::new(bin("coordinator"));
    coordinator.current_dir(root()).args([
        "run",
        s.to_str().unwrap(),
        "--listen",
        &endpoint,
        "--hosts",
        "2",
        "--key",
        right.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let o = run_with_deadline(coordinator, "", DEADLINE);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains("host refused") && stderr.contains("h2"),
        "the refusal is logged: {stderr}"
    );
    let status = wait(&mut intruder, Duration::from_secs(30));
    assert!(!status.success());
    let log = std::fs::read_to_string(tmp.path().join("host-2.log")).unwrap();
    assert!(log.contains("refused host `h2`"), "{log}");
    for h in &mut good {
        assert!(wait(h, Duration::from_secs(30)).success());
    }
    let sim = tmp.path().join("sim");
    coordinator_ok("simulate", &s, None, &sim);
    assert_eq!(first_difference(&sim, &out), None);
    let summary = read_json(&out.join("summary.json"));
    let refused = summary["hosts"]["refused"].as_array().unwrap();
    assert_eq!(refused.len(), 1, "{summary}");
    assert_eq!(refused[0]["name"], "h2");
    assert!(
        refused[0]["why"]
            .as_str()
            .unwrap()
            .contains("not sealed under the key")
    );
    let agents = read_json(&out.join("agents.json"));
    assert!(
        agents.as_array().unwrap().iter().all(|a| a["host"] != "h2"),
        "{agents}"
    );
}

/// A run across two hosts in which host 1 is lost once 100 steps are logged, by
/// `lose(lab, host 1's daemon)`; the run must complete without it. Returns the run's
/// folder, and host 1's exit status and log.
fn run_losing_host_1(
    tag: &str,
    lose: impl FnOnce(&Lab, &mut Child),
) -> (tempfile::TempDir, PathBuf, std::process::ExitStatus, String) {
    let tmp = tempfile::tempdir().unwrap();
    let lab = lab(tag, 2);
    let key = key(tmp.path(), "base.key");
    let s = scenario_copy(tmp.path(), "ideal-fast.toml", 400);
    let out = tmp.path().join("run");
    let (mut hosts, mut coordinator) = start_across(&lab, &s, &key, &out, tmp.path());
    wait_for_rows(&out.join("costs.csv"), 100, DEADLINE);
    lose(&lab, &mut hosts[1]);
    let status = wait(&mut coordinator, DEADLINE);
    assert!(
        status.success(),
        "the run completes without host 1: {status}"
    );
    assert!(wait(&mut hosts[0], Duration::from_secs(30)).success());
    let lost = wait(&mut hosts[1], Duration::from_secs(30));
    let log = std::fs::read_to_string(tmp.path().join("host-1.log")).unwrap_or_default();
    for k in 0..2 {
        assert_eq!(
            lab.leftovers(k),
            Some(vec![]),
            "host {k} left objects behind"
        );
        let deadline = Instant::now() + Duration::from_secs(10);
        while !lab.pids(k).is_empty() {
            assert!(
                Instant::now() < deadline,
                "host {k}: {:?} left",
                lab.pids(k)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    assert!(leftovers(&run_name(&out)).is_empty());
    (tmp, out, lost, log)
}

/// Host 1's agents (1 and 3) are declared dead with cause `host-lost`, once each, and
/// the survivors run to the end; the summary says the run is not exact and names the
/// lost host.
fn check_host_1_lost(out: &Path) {
    let (header, rows) = read_csv(&out.join("events.csv"));
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let dead: Vec<&Vec<String>> = rows.iter().filter(|r| r[col("event")] == "dead").collect();
    let mut agents: Vec<&str> = dead.iter().map(|r| r[col("agent")].as_str()).collect();
    agents.sort_unstable();
    assert_eq!(agents, ["1", "3"], "{rows:?}");
    assert!(
        dead.iter().all(|r| r[col("cause")] == "host-lost"),
        "{dead:?}"
    );
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["completed_steps"], 400, "{summary}");
    assert_eq!(summary["exact"], false, "{summary}");
    let hosts = summary["hosts"]["hosts"].as_array().unwrap();
    assert_eq!(hosts[0]["lost"], false);
    assert_eq!(hosts[1]["lost"], true, "{summary}");
    // The survivors' trajectories go on to the last step.
    let (th, traj) = read_csv(&out.join("trajectories.csv"));
    let agent = th.iter().position(|h| h == "agent").unwrap();
    let step = th.iter().position(|h| h == "step").unwrap();
    for survivor in ["0", "2"] {
        assert!(
            traj.iter()
                .any(|r| r[agent] == survivor && r[step] == "399"),
            "agent {survivor} to the end"
        );
    }
}

#[test]
fn a_host_whose_daemon_is_killed_is_lost_and_the_survivors_go_on() {
    let (_tmp, out, status, _) = run_losing_host_1("hk", |_, daemon| {
        daemon.kill().unwrap();
    });
    assert!(!status.success());
    check_host_1_lost(&out);
}

#[test]
fn a_host_whose_cable_is_cut_is_lost_and_cleans_up_after_itself() {
    let (_tmp, out, status, log) = run_losing_host_1("hc", |lab, _| {
        lab.set_link(1, false).unwrap();
    });
    // Cut off, the host took the coordinator for lost, stopped its agents and left.
    assert!(!status.success(), "{log}");
    assert!(log.contains("the coordinator was lost"), "{log}");
    check_host_1_lost(&out);
}

#[test]
fn remote_agents_die_by_kill_9_and_by_coordinator_kill_like_local_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let lab = lab("rk", 2);
    let key = key(tmp.path(), "base.key");
    let s = scenario_copy(tmp.path(), "ideal-fast.toml", 400);
    let out = tmp.path().join("run");
    let (mut hosts, mut coordinator) = start_across(&lab, &s, &key, &out, tmp.path());
    wait_for_rows(&out.join("costs.csv"), 100, DEADLINE);
    // Agent 1 runs on host h1; its pid is that host's (one pid space here).
    let one = read_json(&out.join("agents.json"))[1].clone();
    assert_eq!(one["host"], "h1");
    signal(one["pid"].as_u64().unwrap() as u32, "KILL", false);
    wait_for_rows(&out.join("costs.csv"), 200, DEADLINE);
    let o = coordinator_tool(&[
        "kill",
        out.to_str().unwrap(),
        "--agent",
        "2",
        "--restart-after",
        "50",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let status = wait(&mut coordinator, DEADLINE);
    assert!(status.success(), "{status}");
    for (k, h) in hosts.iter_mut().enumerate() {
        assert!(wait(h, Duration::from_secs(30)).success(), "host {k}");
        assert_eq!(lab.leftovers(k), Some(vec![]), "host {k}");
    }
    let (header, rows) = read_csv(&out.join("events.csv"));
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let of = |kind: &str, agent: &str| {
        rows.iter()
            .find(|r| r[col("event")] == kind && r[col("agent")] == agent)
            .unwrap_or_else(|| panic!("no {kind} of agent {agent}: {rows:?}"))
            .clone()
    };
    let dead = of("dead", "1");
    assert_eq!(dead[col("cause")], "external");
    assert!(dead[col("detail")].contains("signal: 9"), "{dead:?}");
    let kill = of("kill", "2");
    assert_eq!(kill[col("cause")], "command");
    let restart = of("restart", "2");
    let (k, r): (usize, usize) = (kill[0].parse().unwrap(), restart[0].parse().unwrap());
    assert_eq!(r, k + 50, "{kill:?} {restart:?}");
    let two = incarnations(&out, 2);
    assert_eq!(two.len(), 2);
    assert_eq!(two[1]["host"], "h0");
    assert_eq!(read_json(&out.join("summary.json"))["completed_steps"], 400);
}

/// `coordinator run S --listen ... --hosts 2 --key KEY --out OUT` in the background,
/// with `agent host --once` on both hosts of `lab`.
fn start_across(lab: &Lab, s: &Path, key: &Path, out: &Path, dir: &Path) -> (Vec<Child>, Child) {
    let endpoint = format!("tcp/{}:{}", lab.coordinator_ip(), free_port(lab));
    let hosts: Vec<Child> = (0..lab.hosts())
        .map(|k| host(lab, k, &endpoint, key, dir))
        .collect();
    let args = run_args(lab, s, &endpoint, key, out);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    (hosts, spawn_coordinator(&args))
}

/// `run S --listen ENDPOINT --hosts K --key KEY --out OUT`, K the hosts of `lab`.
fn run_args(lab: &Lab, s: &Path, endpoint: &str, key: &Path, out: &Path) -> Vec<String> {
    let path = |p: &Path| p.to_str().unwrap().to_string();
    vec![
        "run".into(),
        path(s),
        "--listen".into(),
        endpoint.into(),
        "--hosts".into(),
        lab.hosts().to_string(),
        "--key".into(),
        path(key),
        "--out".into(),
        path(out),
    ]
}

/// `coordinator ARGS` as a tool against a live run.
fn coordinator_tool(args: &[&str]) -> std::process::Output {
    coordinator(args, "", Duration::from_secs(60))
}

#[test]
fn a_network_fault_added_live_reaches_every_host_and_simulate_replays_it() {
    let tmp = tempfile::tempdir().unwrap();
    let lab = lab("nf", 2);
    let key = key(tmp.path(), "base.key");
    let s = scenario_copy(tmp.path(), "ideal-fast.toml", 600);
    let out = tmp.path().join("run");
    let o = out.to_str().unwrap();
    let (mut hosts, coordinator) = start_across(&lab, &s, &key, &out, tmp.path());
    wait_for_rows(&out.join("costs.csv"), 50, DEADLINE);
    // Agents 0 and 2 run on h0, 1 and 3 on h1: a partition across the machines.
    let said = coordinator_tool(&[
        "net",
        o,
        "--kind",
        "partition",
        "--from",
        "0,2",
        "--to",
        "1,3",
        "--symmetric",
        "--steps",
        "100",
    ]);
    assert!(
        said.status.success(),
        "{}",
        String::from_utf8_lossy(&said.stderr)
    );
    let done = coordinator.wait_with_output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let last = String::from_utf8_lossy(&done.stdout);
    assert!(
        last.contains("exact; under 1 network fault window"),
        "{last}"
    );
    for (k, h) in hosts.iter_mut().enumerate() {
        assert!(wait(h, Duration::from_secs(30)).success(), "host {k}");
    }
    let sim = tmp.path().join("sim");
    coordinator_ok("simulate", &out.join("scenario.toml"), None, &sim);
    for file in ["trajectories.csv", "agents.csv"] {
        assert_eq!(
            read_csv(&sim.join(file)),
            read_csv(&out.join(file)),
            "{file}"
        );
    }
}

#[test]
fn a_placement_by_name_puts_each_agent_where_it_says_and_admits_only_those_hosts() {
    let tmp = tempfile::tempdir().unwrap();
    let lab = lab("pl", 3);
    let key = key(tmp.path(), "base.key");
    let s = scenario_copy(tmp.path(), "ideal-fast.toml", 60);
    let out = tmp.path().join("run");
    let endpoint = format!("tcp/{}:{}", lab.coordinator_ip(), free_port(&lab));
    // A placement that does not fit the run is refused before anything listens.
    let mut bad = run_args(&lab, &s, &endpoint, &key, &out);
    bad.extend(["--place".into(), "h0,h1,h0".into()]);
    let bad: Vec<&str> = bad.iter().map(String::as_str).collect();
    let o = coordinator(&bad, "", DEADLINE);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--place: 3 host names for the run's 4 agents"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // h2 is there too, with the right key, but the placement does not name it.
    let mut hosts: Vec<Child> = (0..3)
        .map(|k| host(&lab, k, &endpoint, &key, tmp.path()))
        .collect();
    let mut args = run_args(&lab, &s, &endpoint, &key, &out);
    args[5] = "2".into();
    args.extend(["--place".into(), "h1,h1,h0,h1".into()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = coordinator(&args, "", DEADLINE);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let placed: Vec<String> = read_json(&out.join("agents.json"))
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["host"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(placed, ["h1", "h1", "h0", "h1"]);
    assert!(!wait(&mut hosts[2], Duration::from_secs(30)).success());
    let log = std::fs::read_to_string(tmp.path().join("host-2.log")).unwrap();
    assert!(
        log.contains("not one of the hosts the placement names"),
        "{log}"
    );
    for h in &mut hosts[..2] {
        assert!(wait(h, Duration::from_secs(30)).success());
    }
    let sim = tmp.path().join("sim");
    coordinator_ok("simulate", &s, None, &sim);
    assert_eq!(first_difference(&sim, &out), None);
}

#[test]
fn twelve_agents_on_two_hosts_more_than_a_queue_holds_are_exact() {
    let tmp = tempfile::tempdir().unwrap();
    let lab = lab("tw", 2);
    let key = key(tmp.path(), "base.key");
    let s = scenario_copy(tmp.path(), "ideal-fast.toml", 100);
    let sim = tmp.path().join("sim");
    let o = coordinator(
        &[
            "simulate",
            s.to_str().unwrap(),
            "--agents",
            "12",
            "--out",
            sim.to_str().unwrap(),
        ],
        "",
        DEADLINE,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Each agent hears 6 remote peers a phase, 12 reports and READYs cross at once.
    let out = tmp.path().join("run");
    let endpoint = format!("tcp/{}:{}", lab.coordinator_ip(), free_port(&lab));
    let mut hosts: Vec<Child> = (0..2)
        .map(|k| host(&lab, k, &endpoint, &key, tmp.path()))
        .collect();
    let mut args = run_args(&lab, &s, &endpoint, &key, &out);
    args.extend(["--agents".into(), "12".into()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = coordinator(&args, "", DEADLINE);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for h in &mut hosts {
        assert!(wait(h, Duration::from_secs(30)).success());
    }
    assert_eq!(first_difference(&sim, &out), None);
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["exact"], true, "{summary}");
    assert_eq!(
        read_csv(&sim.join("agents.csv")),
        read_csv(&out.join("agents.csv"))
    );
    // Every step's report came: one traffic row per agent and step.
    let (_, traffic) = read_csv(&out.join("traffic.csv"));
    assert_eq!(traffic.len(), 12 * 100, "traffic rows");
}
