//! End to end: `coordinator run` with one real OS process per agent. The same
//! scenario through `simulate` and `run` gives the same trajectories bit for bit;
//! concurrent runs do not see each other; Ctrl-C and a killed coordinator leave no
//! process and nothing in shared memory; 64 agent processes run on 2 cores.

use coverage_e2e::*;
use std::path::{Path, PathBuf};
use std::time::Duration;

const DEADLINE: Duration = Duration::from_secs(300);

/// A copy of a shipped scenario with fewer steps (and optionally other agents).
fn scenario_copy(dir: &Path, name: &str, steps: usize, agents: Option<&str>) -> PathBuf {
    write_edited(dir.join(format!("{steps}-{name}")), name, |text| {
        // `over_steps = 1500` (a spread's schedule) shortens with the run, as it always did.
        let mut text = text.replace("steps = 1500", &format!("steps = {steps}"));
        if let Some(a) = agents {
            let start = text.find("[agents]").unwrap();
            let end = text[start + 1..]
                .find("\n[")
                .map_or(text.len(), |e| start + 1 + e);
            text.replace_range(start..end, &format!("[agents]\n{a}\n"));
        }
        text
    })
}

fn ok(o: &std::process::Output) {
    assert!(
        o.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn run_reproduces_simulate_bit_for_bit_for_every_controller() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scenario_copy(tmp.path(), "ideal-fast.toml", 120, None);
    for controller in ["lloyd", "tvd-cortes", "tvd-d1", "tvd-d2"] {
        let sim = tmp.path().join(format!("sim-{controller}"));
        let dist = tmp.path().join(format!("run-{controller}"));
        coordinator_ok("simulate", &s, Some(controller), &sim);
        coordinator_ok("run", &s, Some(controller), &dist);
        if let Some(d) = first_difference(&sim, &dist) {
            panic!("{controller}: first difference {d}");
        }
        // On boards by default; by multicast on queues too, everyone hearing everyone.
        let queued = tmp.path().join(format!("queued-{controller}"));
        coordinator_ok_with(
            "run",
            &s,
            &["--controller", controller, "--peers", "queues"],
            &queued,
        );
        if let Some(d) = first_difference(&sim, &queued) {
            panic!("{controller} on queues: first difference {d}");
        }
        assert_eq!(read_json(&dist.join("summary.json"))["peers"], "board");
        assert_eq!(read_json(&queued.join("summary.json"))["peers"], "queues");
        let (a, b) = (
            read_json(&sim.join("summary.json")),
            read_json(&dist.join("summary.json")),
        );
        assert_eq!(a["H_tot"], b["H_tot"], "{controller}");
        assert_eq!(a["H_final"], b["H_final"], "{controller}");
        // A distributed run names its three phases; the reference has only steps.
        for phase in ["startup_seconds", "step_seconds", "shutdown_seconds"] {
            assert!(b[phase].as_f64().is_some_and(|s| s > 0.0), "{phase}: {b}");
        }
        assert!(a.get("startup_seconds").is_none() && a.get("shutdown_seconds").is_none());
        // Both name the first step's part of the step loop.
        for s in [&a, &b] {
            let (first, all) = (s["first_step_seconds"].as_f64(), s["step_seconds"].as_f64());
            assert!(
                first.zip(all).is_some_and(|(f, t)| f > 0.0 && f <= t),
                "first_step_seconds: {s}"
            );
        }
        // The per-agent quantities the agents reported match the engine's too.
        assert_eq!(
            read_csv(&sim.join("agents.csv")),
            read_csv(&dist.join("agents.csv")),
            "{controller}"
        );
        let agents = read_json(&dist.join("agents.json"));
        assert_eq!(agents.as_array().unwrap().len(), 4);
        for a in agents.as_array().unwrap() {
            assert_eq!(a["incarnation"], 0);
            assert!(a["pid"].as_u64().unwrap() > 0);
        }
        assert!(
            leftovers(&run_name(&dist)).is_empty(),
            "{:?}",
            leftovers(&run_name(&dist))
        );
        assert!(agent_pids(&dist).iter().all(|&p| !pid_alive(p)));
    }
}

#[test]
fn noisy_unicycles_with_barriers_run_the_same_distributed() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scenario_copy(tmp.path(), "paper-4.toml", 150, None);
    let (sim, dist) = (tmp.path().join("sim"), tmp.path().join("run"));
    coordinator_ok("simulate", &s, None, &sim);
    coordinator_ok("run", &s, None, &dist);
    assert_eq!(first_difference(&sim, &dist), None);
    let (a, b) = (
        read_json(&sim.join("summary.json")),
        read_json(&dist.join("summary.json")),
    );
    assert_eq!(a["H_tot"], b["H_tot"]);
    assert_eq!(a["min_separation"], b["min_separation"]);
}

#[test]
fn the_consensus_filter_runs_the_same_distributed() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(scenario("kcf-blackout.toml"))
        .unwrap()
        .replace("steps = 1500", "steps = 160")
        .replace("blackouts = [[500, 900]]", "blackouts = [[60, 120]]");
    let s = tmp.path().join("kcf.toml");
    std::fs::write(&s, text).unwrap();
    let (sim, dist) = (tmp.path().join("sim"), tmp.path().join("run"));
    coordinator_ok("simulate", &s, None, &sim);
    coordinator_ok("run", &s, None, &dist);
    assert_eq!(first_difference(&sim, &dist), None);
    for file in ["agents.csv", "estimation.csv", "costs.csv"] {
        assert_eq!(
            read_csv(&sim.join(file)),
            read_csv(&dist.join(file)),
            "{file}"
        );
    }
    let (a, b) = (
        read_json(&sim.join("summary.json")),
        read_json(&dist.join("summary.json")),
    );
    assert_eq!(a["estimate_rmse"], b["estimate_rmse"]);
    assert_eq!(a["central_rmse"], b["central_rmse"]);
    // The picture is drawn from the files: the same run, the same picture.
    let svg = |d: &Path| std::fs::read(d.join("arena.svg")).unwrap();
    assert_eq!(svg(&sim), svg(&dist), "arena.svg differs");
}

#[test]
fn the_central_law_is_refused_by_run() {
    let o = coordinator(
        &[
            "run",
            scenario("default.toml").to_str().unwrap(),
            "--controller",
            "tvd-central",
        ],
        "",
        DEADLINE,
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("centralised reference"));
}

#[test]
fn two_concurrent_runs_do_not_see_each_other() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scenario_copy(tmp.path(), "default.toml", 200, None);
    let t = scenario_copy(tmp.path(), "ideal-slow.toml", 200, None);
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let ca = spawn_coordinator(&["run", s.to_str().unwrap(), "--out", a.to_str().unwrap()]);
    let cb = spawn_coordinator(&[
        "run",
        t.to_str().unwrap(),
        "--controller",
        "lloyd",
        "--out",
        b.to_str().unwrap(),
    ]);
    let (oa, ob) = (
        ca.wait_with_output().unwrap(),
        cb.wait_with_output().unwrap(),
    );
    ok(&oa);
    ok(&ob);
    assert_ne!(run_name(&a), run_name(&b));
    // Each equals its own reference run, so neither heard the other.
    let (sa, sb) = (tmp.path().join("sa"), tmp.path().join("sb"));
    coordinator_ok("simulate", &s, None, &sa);
    coordinator_ok("simulate", &t, Some("lloyd"), &sb);
    assert_eq!(first_difference(&a, &sa), None);
    assert_eq!(first_difference(&b, &sb), None);
    assert!(leftovers(&run_name(&a)).is_empty() && leftovers(&run_name(&b)).is_empty());
}

/// Starts a long run and waits until it is well under way.
fn long_run(dir: &Path, agents: Option<&str>) -> (std::process::Child, PathBuf) {
    let s = scenario_copy(dir, "default.toml", 1_000_000, agents);
    let out = dir.join("long");
    let child = spawn_coordinator(&["run", s.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    wait_for_rows(&out.join("costs.csv"), 30, Duration::from_secs(60));
    (child, out)
}

#[test]
fn ctrl_c_stops_every_agent_and_leaves_nothing_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let (child, out) = long_run(tmp.path(), None);
    let pids = agent_pids(&out);
    assert!(pids.iter().all(|&p| pid_alive(p)));
    // What a terminal does on Ctrl-C: SIGINT to the whole foreground process group.
    signal(child.id(), "INT", true);
    let o = child.wait_with_output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    // The message names the last completed step, which is the last row of costs.csv.
    let (_, costs) = read_csv(&out.join("costs.csv"));
    let last = costs.last().expect("rows")[0].clone();
    assert!(
        err.contains(&format!("interrupted after step {last} (")),
        "{err} (last row {last})"
    );
    wait_gone(&pids, Duration::from_secs(2));
    assert!(
        leftovers(&run_name(&out)).is_empty(),
        "{:?}",
        leftovers(&run_name(&out))
    );
    // The files hold every completed step, each row whole.
    let (_, rows) = read_csv(&out.join("costs.csv"));
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(
        rows.len() as u64,
        summary["completed_steps"].as_u64().unwrap()
    );
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(r[0], k.to_string());
        assert!(r[2].parse::<f64>().unwrap() > 0.0);
    }
}

#[test]
fn a_killed_coordinator_takes_every_agent_with_it_within_a_second() {
    let tmp = tempfile::tempdir().unwrap();
    let (mut child, out) = long_run(tmp.path(), None);
    let pids = agent_pids(&out);
    signal(child.id(), "KILL", false);
    child.wait().unwrap();
    let took = wait_gone(&pids, Duration::from_secs(3));
    assert!(
        took < Duration::from_millis(1500),
        "agents took {took:?} to notice"
    );
    // The agents clean up what the coordinator left.
    let start = std::time::Instant::now();
    while !leftovers(&run_name(&out)).is_empty() && start.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        leftovers(&run_name(&out)).is_empty(),
        "{:?}",
        leftovers(&run_name(&out))
    );
    // The files hold every step completed before the kill, each row whole but the last
    // line, which the kill may have cut mid-write (and every reader leaves out).
    let (_, rows) = read_csv_whole(&out.join("costs.csv"));
    assert!(rows.len() >= 30);
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(r[0], k.to_string());
        assert!(r[2].parse::<f64>().unwrap() > 0.0);
    }
    let (_, traffic) = read_csv_whole(&out.join("traffic.csv"));
    let last: usize = rows.len() - 1;
    // Every agent's report of every completed step (a step's rows are flushed before
    // its cost row).
    for step in 0..=last.saturating_sub(1) {
        let n = traffic.iter().filter(|r| r[0] == step.to_string()).count();
        assert_eq!(n, 4, "traffic rows of step {step}");
    }
    let (_, agents) = read_csv_whole(&out.join("agents.csv"));
    assert!(agents.len() >= 4 * last);
}

#[test]
fn sixty_four_agent_processes_on_two_cores() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scenario_copy(
        tmp.path(),
        "default.toml",
        15,
        Some("count = 64\nplacement = \"random\""),
    );
    let out = tmp.path().join("swarm");
    coordinator_ok("run", &s, None, &out);
    let (_, rows) = read_csv(&out.join("agents.csv"));
    assert_eq!(rows.len(), 64 * 15, "every agent answered every step");
    assert_eq!(read_json(&out.join("summary.json"))["peers"], "board");
    assert_eq!(agent_pids(&out).len(), 64);
    // Each agent sleeps about once per wait of its step (its tick, its peers' states,
    // their round values), not once per message: 63 states a step reach each.
    let cpu = &read_json(&out.join("summary.json"))["cpu"];
    assert_eq!(cpu["measured_agents"], 64, "{cpu}");
    let sleeps = cpu["sleeps_per_agent_step"].as_f64().unwrap();
    assert!(sleeps > 0.5 && sleeps < 8.0, "{cpu}");
    assert!(cpu["agent_step_micros"].as_f64().unwrap() > 0.0, "{cpu}");
    let busy = cpu["busy_cores"].as_f64().unwrap();
    let cores = std::thread::available_parallelism().unwrap().get() as f64;
    assert!(busy > 0.0 && busy <= cores + 0.5, "{cpu}");
    let sim = tmp.path().join("swarm-sim");
    coordinator_ok("simulate", &s, None, &sim);
    assert_eq!(first_difference(&sim, &out), None);
    assert!(leftovers(&run_name(&out)).is_empty());
}

#[test]
fn clean_removes_what_a_run_killed_whole_left_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let (mut child, out) = long_run(tmp.path(), None);
    let pids = agent_pids(&out);
    // Everything dies at once: nobody is left to clean up.
    signal(child.id(), "KILL", true);
    child.wait().unwrap();
    wait_gone(&pids, Duration::from_secs(3));
    let name = run_name(&out);
    assert!(
        !leftovers(&name).is_empty(),
        "a SIGKILL of every process leaves shared memory behind"
    );
    let o = coordinator(&["clean", out.to_str().unwrap()], "", DEADLINE);
    ok(&o);
    assert!(leftovers(&name).is_empty(), "{:?}", leftovers(&name));
}

#[test]
fn agents_flag_gives_that_many_processes_whatever_comments_the_file_holds() {
    let tmp = tempfile::tempdir().unwrap();
    let text = "steps = 20\n[agents]   # the robots\nstarts = [[-1.0, 0.0], [1.0, 0.0]]\n";
    let s = tmp.path().join("commented.toml");
    std::fs::write(&s, text).unwrap();
    let (run, sim) = (tmp.path().join("run"), tmp.path().join("sim"));
    for (sub, out) in [("run", &run), ("simulate", &sim)] {
        coordinator_ok_with(sub, &s, &["--agents", "7"], out);
    }
    assert_eq!(agent_pids(&run).len(), 7);
    assert_eq!(read_json(&run.join("summary.json"))["agents"], 7);
    // The run's scenario.toml is the effective one: what the agents loaded.
    let effective = std::fs::read_to_string(run.join("scenario.toml")).unwrap();
    assert!(effective.contains("count = 7"), "{effective}");
    assert_eq!(first_difference(&sim, &run), None);
    assert!(leftovers(&run_name(&run)).is_empty());
}

#[test]
fn one_hundred_and_twenty_eight_agent_processes_are_exact() {
    // The size at which round timeouts used to drop messages in silence on this machine.
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(scenario("swarm-64.toml"))
        .unwrap()
        .replace("steps = 300", "steps = 15")
        .replace("count = 64", "count = 128");
    let s = tmp.path().join("swarm.toml");
    std::fs::write(&s, text).unwrap();
    let (run, sim) = (tmp.path().join("run"), tmp.path().join("sim"));
    coordinator_ok_with("run", &s, &["--strict"], &run);
    coordinator_ok_with("simulate", &s, &[], &sim);
    let summary = read_json(&run.join("summary.json"));
    assert_eq!(summary["exact"], true);
    assert_eq!(
        summary["peers"], "board",
        "lockstep on one host: boards by default"
    );
    assert_eq!(first_difference(&sim, &run), None);
    assert!(leftovers(&run_name(&run)).is_empty());
}

/// Boards keep each agent's newest message of each kind, which is all a lockstep
/// phase needs: not what a wall-clock loop or a relay between hosts takes. Asked for
/// there, the run is refused before anything is made, in words that name the flags.
#[test]
fn boards_are_refused_on_the_wall_clock_and_across_hosts() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let p = out.to_str().unwrap();
    let wall = coordinator(
        &["run", "--peers", "board", "--clock", "wall", "--out", p],
        "",
        DEADLINE,
    );
    assert!(!wall.status.success());
    let said = String::from_utf8_lossy(&wall.stderr);
    assert!(said.contains("--peers board with --clock wall"), "{said}");
    let key = tmp.path().join("base.key");
    ok(&coordinator(
        &["key", "new", key.to_str().unwrap()],
        "",
        DEADLINE,
    ));
    let hosts = coordinator(
        &[
            "run",
            "--peers",
            "board",
            "--listen",
            "tcp/127.0.0.1:0",
            "--hosts",
            "1",
            "--key",
            key.to_str().unwrap(),
            "--out",
            p,
        ],
        "",
        DEADLINE,
    );
    assert!(!hosts.status.success());
    let said = String::from_utf8_lossy(&hosts.stderr);
    assert!(said.contains("--peers board with --hosts"), "{said}");
    assert!(!out.exists(), "a refused run made its folder");
}

/// The largest coordinate difference between two runs' trajectories.
fn largest_gap(a: &Path, b: &Path) -> f64 {
    let (_, ra) = read_csv(&a.join("trajectories.csv"));
    let (_, rb) = read_csv(&b.join("trajectories.csv"));
    assert_eq!(ra.len(), rb.len());
    ra.iter()
        .zip(&rb)
        .flat_map(|(x, y)| x.iter().zip(y).skip(2))
        .map(|(p, q)| (p.parse::<f64>().unwrap() - q.parse::<f64>().unwrap()).abs())
        .fold(0.0, f64::max)
}

#[test]
fn adaptive_discovery_runs_exact_cells_over_a_few_links_through_a_kill() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(scenario("swarm-64-adaptive.toml"))
        .unwrap()
        .replace("steps = 300", "steps = 24")
        + "\n[[faults.kill]]\nagent = 27\nstep = 8\nrestart = 16\n";
    let adaptive = tmp.path().join("adaptive.toml");
    std::fs::write(&adaptive, &text).unwrap();
    let start = text.find("[communication]").unwrap();
    let end = start + text[start..].find("\n[[").unwrap();
    let everyone = tmp.path().join("everyone.toml");
    std::fs::write(&everyone, [&text[..start], &text[end..]].concat()).unwrap();
    let (run, sim, all) = (
        tmp.path().join("run"),
        tmp.path().join("sim"),
        tmp.path().join("all"),
    );
    // By default on boards; the queues too, into each recipient's inbox.
    let queued = tmp.path().join("queued");
    coordinator_ok_with("run", &adaptive, &["--strict"], &run);
    coordinator_ok_with(
        "run",
        &adaptive,
        &["--strict", "--peers", "queues"],
        &queued,
    );
    coordinator_ok_with("simulate", &adaptive, &[], &sim);
    assert_eq!(read_json(&run.join("summary.json"))["peers"], "board");
    assert_eq!(read_json(&queued.join("summary.json"))["peers"], "queues");
    assert_eq!(
        first_difference(&sim, &queued),
        None,
        "queues against simulate"
    );
    // Each way counts the same messages: every one sent is received and judged.
    assert_eq!(
        read_csv(&run.join("traffic.csv")),
        read_csv(&queued.join("traffic.csv")),
        "boards and queues count the traffic alike"
    );
    assert!(leftovers(&run_name(&queued)).is_empty());
    coordinator_ok_with("simulate", &everyone, &[], &all);
    assert_eq!(first_difference(&sim, &run), None, "run against simulate");
    let gap = largest_gap(&all, &run);
    assert!(gap <= 1e-12, "adaptive against everyone: {gap:e}");
    let summary = read_json(&run.join("summary.json"));
    assert_eq!(summary["exact"], true, "{summary}");
    assert_eq!(summary["degraded"]["uncertain_cells"], 0);
    // Every cell certain, and after step 0 each agent hears a fraction of the swarm.
    let (header, rows) = read_csv(&run.join("agents.csv"));
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let (step, heard, certain) = (col("step"), col("heard"), col("cell_certain"));
    assert!(rows.iter().all(|r| r[certain] == "true"));
    let later: Vec<f64> = rows
        .iter()
        .filter(|r| r[step] != "0")
        .map(|r| r[heard].parse().unwrap())
        .collect();
    let mean = later.iter().sum::<f64>() / later.len() as f64;
    assert!(mean < 16.0, "an agent heard {mean} of 63 on average");
    assert!(leftovers(&run_name(&run)).is_empty());
}

#[test]
fn clean_removes_every_object_named_under_the_run_and_says_how_many() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scenario_copy(tmp.path(), "default.toml", 5, None);
    let out = tmp.path().join("run");
    coordinator_ok("run", &s, None, &out);
    // What an agent killed mid-operation can leave, that iceoryx2's clean-up misses.
    let junk = Path::new("/dev/shm").join(format!("cov_{}_stray.event_mgmt", run_name(&out)));
    std::fs::write(&junk, b"x").unwrap();
    let o = coordinator(&["clean", out.to_str().unwrap()], "", DEADLINE);
    ok(&o);
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(said.contains("removed 1 object(s)"), "{said}");
    assert!(!junk.exists());
    assert!(leftovers(&run_name(&out)).is_empty());
}
