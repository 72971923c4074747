//! End to end: `coordinator run --clock wall`. The physics steps on the wall clock and
//! applies each robot's latest command, each agent process runs its own loop at its own
//! period (`[timing]`) on the freshest messages it has, and nothing waits for anyone: a
//! slow agent is slow alone, a killed one is replaced as in lockstep. The summary says
//! what the run was (`exact` null, the achieved rate, loop periods, message and command
//! ages) and its last line says so; what cannot hold on the wall clock is refused.

use coverage_e2e::*;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// `ideal-medium` (4 agents) cut to `steps`, with `extra` appended.
fn medium(dir: &Path, name: &str, steps: usize, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(scenario("ideal-medium.toml"))
        .unwrap()
        .replace("steps = 1500", &format!("steps = {steps}"));
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, format!("{text}\n{extra}\n")).unwrap();
    path
}

fn pids_gone(run: &Path) -> bool {
    let pids = agent_pids(run);
    assert!(!pids.is_empty());
    wait_gone(&pids, Duration::from_secs(1));
    pids.iter().all(|&p| !pid_alive(p))
}

fn text(o: &std::process::Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn a_wall_clock_run_has_no_barrier_a_slow_agent_is_slow_alone_and_the_summary_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    // Agent 3 turns at 5 dt, the others at dt with up to 3 ms of jitter; agent 1 is
    // killed at step 50 and back at 90.
    let s = medium(
        tmp.path(),
        "wall",
        150,
        "[timing]\njitter_ms = 3.0\n\n[[timing.agents]]\nid = 3\nperiod_ms = 165.0\n\n\
         [[faults.kill]]\nagent = 1\nstep = 50\nrestart = 90\n",
    );
    let out = tmp.path().join("run");
    let o = coordinator(
        &[
            "run",
            s.to_str().unwrap(),
            "--controller",
            "tvd-d1",
            "--clock",
            "wall",
            "--out",
            out.to_str().unwrap(),
        ],
        "",
        Duration::from_secs(120),
    );
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "stdout: {stdout}\nstderr: {stderr}");
    let last = stdout.lines().last().unwrap_or_default();
    assert!(
        last.contains("; wall clock: physics at ")
            && last.contains("moved on a command older than one step"),
        "{last}"
    );
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["exact"], serde_json::Value::Null, "{summary}");
    assert_eq!(summary["clock"], "wall");
    assert_eq!(read_json(&out.join("run.json"))["clock"]["kind"], "wall");
    let wall = &summary["wall"];
    // On the clock: every step but the first, which waits for every agent.
    assert_eq!(wall["steps"], 149);
    assert!((wall["rate_hz_target"].as_f64().unwrap() - 1.0 / 0.033).abs() < 1e-9);
    assert!(wall["physics_rate_hz"].as_f64().unwrap() > 0.0);
    // Live robots times steps: 4 x 150 less agent 1's 40 steps out.
    assert_eq!(wall["robot_steps"], 4 * 150 - 40, "{wall}");
    let agents = wall["agents"].as_array().unwrap();
    let outputs = |a: usize| agents[a]["outputs"].as_u64().unwrap();
    let period = |a: usize| agents[a]["loop_period_ms"]["p50"].as_f64().unwrap();
    // The slow agent turned about a fifth as often, and nobody waited for it.
    assert!(outputs(3) * 3 < outputs(0), "{wall}");
    assert!(outputs(0) > 100 && outputs(2) > 100, "{wall}");
    assert!(period(3) > 3.0 * period(0), "{wall}");
    // Its robot moved on commands up to 5 steps old; its neighbours used its states
    // as they were.
    assert!(
        agents[3]["command_age_steps"]["max"].as_f64().unwrap() >= 2.0,
        "{wall}"
    );
    assert!(
        agents[0]["state_age_steps"]["max"].as_f64().unwrap() >= 2.0,
        "{wall}"
    );
    assert!(
        wall["moved_on_stale_command"].as_u64().unwrap() > 0,
        "{wall}"
    );
    // Every step is logged, and the kill and the restart happened as scheduled.
    let (_, costs) = read_csv(&out.join("costs.csv"));
    assert_eq!(costs.len(), 150 + 1, "every step and the final state");
    let (h, events) = read_csv(&out.join("events.csv"));
    let (step, kind) = (
        h.iter().position(|c| c == "step").unwrap(),
        h.iter().position(|c| c == "event").unwrap(),
    );
    let at = |k: &str| {
        events
            .iter()
            .find(|e| e[kind] == k)
            .map(|e| e[step].clone())
    };
    assert_eq!(at("kill").as_deref(), Some("50"), "{events:?}");
    assert_eq!(at("restart").as_deref(), Some("90"), "{events:?}");
    // The swarm covered the target about as lockstep does (measured 0.01-1% apart).
    let lockstep = tmp.path().join("lockstep");
    coordinator_ok("run", &s, Some("tvd-d1"), &lockstep);
    let h = |d: &Path| {
        read_json(&d.join("summary.json"))["H_tot"]
            .as_f64()
            .unwrap()
    };
    let (hw, hl) = (h(&out), h(&lockstep));
    assert!(
        (hw / hl - 1.0).abs() < 0.1,
        "H_tot wall {hw}, lockstep {hl}"
    );
    assert!(leftovers(&run_name(&out)).is_empty());
    // A network fault is lockstep's: refused for a wall-clock run, before anything is
    // sent.
    let o = coordinator(
        &[
            "net",
            out.to_str().unwrap(),
            "--kind",
            "loss",
            "--probability",
            "0.5",
        ],
        "",
        Duration::from_secs(30),
    );
    let (_, stderr) = text(&o);
    assert!(
        !o.status.success() && stderr.contains("is on the wall clock"),
        "{stderr}"
    );
    // Every agent process is gone (wait_gone fails if one is alive after the bound).
    assert!(pids_gone(&out));
}

#[test]
fn what_cannot_hold_on_the_wall_clock_is_refused_with_its_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let plain = medium(tmp.path(), "plain", 20, "");
    let plain = plain.to_str().unwrap();
    let refused = |args: &[&str], want: &str| {
        let o = coordinator(args, "", Duration::from_secs(30));
        let (_, stderr) = text(&o);
        assert!(!o.status.success(), "{args:?} ran");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
    };
    refused(
        &["run", plain, "--clock", "wall", "--strict"],
        "--strict with --clock wall",
    );
    refused(
        &["run", plain, "--rate", "50"],
        "--rate: only with --clock wall",
    );
    refused(
        &["run", plain, "--clock", "wall", "--rate", "0"],
        "--rate 0",
    );
    let faulty = medium(
        tmp.path(),
        "faulty",
        20,
        "[[faults.network]]\nkind = \"loss\"\nsteps = [0, 10]\nprobability = 0.5\n",
    );
    refused(
        &["run", faulty.to_str().unwrap(), "--clock", "wall"],
        "[[faults.network]]",
    );
    // A malformed [timing] is named by its field, in lockstep too.
    for (timing, field) in [
        ("[timing]\nperiod_ms = -1.0", "timing.period_ms"),
        ("[timing]\nskew = 0.7", "timing.skew"),
        (
            "[timing]\nperiod_ms = 10.0\njitter_ms = 10.0",
            "timing.jitter_ms",
        ),
        (
            "[[timing.agents]]\nid = 1\njitter_ms = 40.0",
            "timing.agents[0].jitter_ms",
        ),
        (
            "[timing]\nperiod_ms = 100.0\nsilence_ms = 50.0",
            "timing.silence_ms",
        ),
        (
            "[[timing.agents]]\nid = 9\nperiod_ms = 10.0",
            "timing.agents[0].id",
        ),
        ("[timing]\nperiod = 10.0", "timing"),
    ] {
        let bad = medium(tmp.path(), "bad", 20, timing);
        let out = tmp.path().join("bad-out");
        refused(
            &[
                "simulate",
                bad.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            field,
        );
    }
}

#[test]
fn the_study_with_wall_adds_the_wall_clock_cases_as_real_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let base = medium(tmp.path(), "ideal-medium", 45, "");
    let out = tmp.path().join("study");
    let o = coordinator(
        &[
            "study",
            base.to_str().unwrap(),
            "--controllers",
            "tvd-d1",
            "--wall",
            "--out",
            out.to_str().unwrap(),
        ],
        "",
        Duration::from_secs(300),
    );
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("13 runs ->"), "{stdout}");
    let (h, rows) = read_csv(&out.join("study.csv"));
    let col = |c: &str| h.iter().position(|x| x == c).unwrap();
    let wall: Vec<&Vec<String>> = rows
        .iter()
        .filter(|r| r[col("case")].starts_with("wall-"))
        .collect();
    let names: Vec<&str> = wall.iter().map(|r| r[col("case")].as_str()).collect();
    assert_eq!(names, ["wall-1x", "wall-2x", "wall-5x"]);
    // Not exact, not degraded: not judged.
    assert!(wall.iter().all(|r| r[col("exact")].is_empty()), "{wall:?}");
    // Each is a run of real processes at its period.
    for (k, case) in [(1.0, "wall-1x"), (2.0, "wall-2x"), (5.0, "wall-5x")] {
        let dir = out.join("ideal-medium").join(case).join("tvd-d1");
        let s = read_json(&dir.join("summary.json"));
        assert_eq!(s["clock"], "wall", "{case}");
        let p50 = s["wall"]["agents"][0]["loop_period_ms"]["p50"]
            .as_f64()
            .unwrap();
        assert!(p50 > 0.5 * k * 33.0, "{case}: {p50} ms");
        let timing = std::fs::read_to_string(dir.join("scenario.toml")).unwrap();
        assert!(timing.contains("[timing]"), "{case}: {timing}");
    }
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    assert!(md.contains("| wall-5x |"), "{md}");
    let svg = std::fs::read_to_string(out.join("study-ideal-medium-period.svg")).unwrap();
    roxmltree::Document::parse(&svg).unwrap();
}
