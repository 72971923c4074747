//! End to end: network faults between agents (`[[faults.network]]`), applied at each
//! receiving end by the same code in `simulate` and in `run`. For each kind, the run
//! with real agent processes equals `simulate` bit for bit; and each has the effect it
//! states: a 3-step delay makes the state first used 3 steps after it was sent, a
//! one-way partition drops traffic one way only (in `traffic.csv`), every window is an
//! `events.csv` row at its start and end, and none of it is a death or a degradation.

use coverage_e2e::*;
use std::path::{Path, PathBuf};

/// `ideal-medium` (4 agents, TVD-D1) cut to 120 steps, with `faults` appended.
fn with_faults(dir: &Path, name: &str, base: &str, faults: &str) -> PathBuf {
    let text = std::fs::read_to_string(scenario(base))
        .unwrap()
        .replace("steps = 1500", "steps = 120");
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, format!("{text}\n{faults}\n")).unwrap();
    path
}

/// agents.csv's `column` for `agent`, by step.
fn column_of(dir: &Path, agent: usize, column: &str) -> Vec<String> {
    let (h, rows) = read_csv(&dir.join("agents.csv"));
    let (a, c) = (
        h.iter().position(|x| x == "agent").unwrap(),
        h.iter().position(|x| x == column).unwrap(),
    );
    rows.iter()
        .filter(|r| r[a] == agent.to_string())
        .map(|r| r[c].clone())
        .collect()
}

#[test]
fn run_equals_simulate_under_every_network_fault_kind() {
    let tmp = tempfile::tempdir().unwrap();
    let cases = [
        (
            "delay",
            "ideal-medium.toml",
            "kind = \"delay\"\nsteps = [20, 90]\nticks = 2\njitter = 2",
        ),
        (
            "loss",
            "ideal-medium.toml",
            "kind = \"loss\"\nsteps = [10, 100]\nprobability = 0.3",
        ),
        (
            "duplicate",
            "ideal-medium.toml",
            "kind = \"duplicate\"\nsteps = [10, 100]\nprobability = 0.5",
        ),
        (
            "reorder",
            "ideal-medium.toml",
            "kind = \"reorder\"\nsteps = [10, 100]\nprobability = 0.5\nticks = 3",
        ),
        (
            "partition",
            "ideal-medium.toml",
            "kind = \"partition\"\nfrom = [0, 1]\nto = [2, 3]\nsteps = [30, 80]\nsymmetric = true",
        ),
        (
            "pause",
            "ideal-medium.toml",
            "kind = \"pause\"\nfrom = [2]\nsteps = [30, 60]",
        ),
        // The consensus filter's information, stale or lost, under the same rules.
        (
            "kcf-loss",
            "kcf-tracking.toml",
            "kind = \"loss\"\nsteps = [10, 100]\nprobability = 0.4",
        ),
    ];
    for (name, base, fault) in cases {
        let s = with_faults(
            tmp.path(),
            name,
            base,
            &format!("[[faults.network]]\n{fault}"),
        );
        let (sim, dist, queued) = (
            tmp.path().join(format!("sim-{name}")),
            tmp.path().join(format!("run-{name}")),
            tmp.path().join(format!("queued-{name}")),
        );
        coordinator_ok("simulate", &s, None, &sim);
        // On boards, by default in lockstep on one host; the same on queues: faults are
        // played at the receiving end, whatever the way.
        coordinator_ok("run", &s, None, &dist);
        coordinator_ok_with("run", &s, &["--peers", "queues"], &queued);
        assert_eq!(
            read_json(&dist.join("summary.json"))["peers"],
            "board",
            "{name}"
        );
        assert_eq!(
            read_json(&queued.join("summary.json"))["peers"],
            "queues",
            "{name}"
        );
        for file in ["trajectories.csv", "agents.csv", "costs.csv", "events.csv"] {
            assert_eq!(
                read_csv(&sim.join(file)),
                read_csv(&dist.join(file)),
                "{name}: {file} differs"
            );
            assert_eq!(
                read_csv(&sim.join(file)),
                read_csv(&queued.join(file)),
                "{name}: {file} differs on queues"
            );
        }
        assert_eq!(
            read_json(&queued.join("summary.json"))["exact"],
            true,
            "{name}"
        );
        assert!(leftovers(&run_name(&queued)).is_empty());
        let summary = read_json(&dist.join("summary.json"));
        assert_eq!(summary["exact"], true, "{name}: {summary}");
        assert_eq!(summary["rejected_messages"], 0, "{name}: {summary}");
        // The fault had an effect: someone used a stale state, or dropped an injected
        // copy.
        let (h, rows) = read_csv(&dist.join("traffic.csv"));
        let inj = h.iter().position(|c| c == "injected").unwrap();
        let injected: u64 = rows.iter().map(|r| r[inj].parse::<u64>().unwrap()).sum();
        let stale = (0..4).any(|a| {
            column_of(&dist, a, "state_age_max")
                .iter()
                .any(|v| v != "0")
        });
        match name {
            "delay" => assert!(stale, "{name}: nobody used a late state"),
            "duplicate" => assert!(injected > 0, "{name}: no copy was dropped"),
            _ => assert!(
                injected > 0 && stale,
                "{name}: {injected} injected drops, stale {stale}"
            ),
        }
        assert!(leftovers(&run_name(&dist)).is_empty());
    }
}

#[test]
fn a_three_step_delay_is_first_used_three_steps_later_and_a_one_way_partition_cuts_one_way() {
    let tmp = tempfile::tempdir().unwrap();
    let s = with_faults(
        tmp.path(),
        "effects",
        "ideal-medium.toml",
        "[[faults.network]]\nkind = \"delay\"\nfrom = [1]\nto = [0]\nsteps = [40, 80]\nticks = 3\n\n\
         [[faults.network]]\nkind = \"partition\"\nfrom = [3]\nto = [2]\nsteps = [90, 110]\n",
    );
    let out = tmp.path().join("run");
    coordinator_ok("run", &s, Some("lloyd"), &out);

    // Agent 0 hears agent 1's state of step s at s + 3: from step 40 it uses the last
    // one it had (ages 1, 2, 3), then always the one sent 3 steps before; on time
    // again for what is sent from step 80 on.
    let ages = column_of(&out, 0, "state_age_max");
    let certain = column_of(&out, 0, "cell_certain");
    for (step, age) in ages.iter().enumerate() {
        let want = match step {
            40 => 1,
            41 => 2,
            42..80 => 3,
            _ => 0,
        };
        assert_eq!(age, &want.to_string(), "agent 0 at step {step}");
        assert_eq!(
            certain[step] == "true",
            want == 0,
            "cell_certain at step {step}"
        );
    }
    // Agent 1 hears agent 0 on time: the delay is one way.
    assert!(column_of(&out, 1, "state_age_max").iter().all(|a| a == "0"));

    // The partition 3 -> 2: agent 2 drops what agent 3 sends (and uses its last state),
    // agent 3 hears agent 2 as ever.
    let (h, rows) = read_csv(&out.join("traffic.csv"));
    let col = |name: &str| h.iter().position(|c| c == name).unwrap();
    let (step, agent, inj) = (col("step"), col("agent"), col("injected"));
    let injected = |a: &str, from: u64, to: u64| -> u64 {
        rows.iter()
            .filter(|r| r[agent] == a)
            .filter(|r| (from..to).contains(&r[step].parse::<u64>().unwrap()))
            .map(|r| r[inj].parse::<u64>().unwrap())
            .sum()
    };
    assert_eq!(
        injected("2", 90, 110),
        20,
        "one state per step, lloyd has no rounds"
    );
    assert_eq!(injected("3", 0, 120), 0);
    assert_eq!(injected("2", 0, 90) + injected("2", 110, 120), 0);
    let ages2 = column_of(&out, 2, "state_age_max");
    assert_eq!(ages2[90], "1");
    assert_eq!(ages2[109], "20");

    // Each window starts and ends in events.csv; nobody is presumed dead.
    let (h, rows) = read_csv(&out.join("events.csv"));
    let (kind, detail, estep) = (
        h.iter().position(|c| c == "event").unwrap(),
        h.iter().position(|c| c == "detail").unwrap(),
        h.iter().position(|c| c == "step").unwrap(),
    );
    let windows: Vec<(String, String)> = rows
        .iter()
        .filter(|r| r[kind] == "network_fault")
        .map(|r| (r[estep].clone(), r[detail].clone()))
        .collect();
    let steps: Vec<&str> = windows.iter().map(|(s, _)| s.as_str()).collect();
    assert_eq!(steps, ["40", "80", "90", "110"], "{windows:?}");
    assert!(
        windows[0]
            .1
            .contains("faults.network[0] starts: delay 3 steps, 1 -> 0"),
        "{windows:?}"
    );
    assert!(
        windows[3]
            .1
            .contains("faults.network[1] ends: partition, 3 -> 2"),
        "{windows:?}"
    );
    assert!(
        !rows.iter().any(|r| r[kind] == "lost"),
        "a lost message is not a death"
    );
    // The summary says what the run was under: two windows, and what they dropped
    // (20 partitioned states; of the delayed states sent at 77, 78 and 79, due at 80,
    // 81 and 82, the last two find step 80's on-time state before them).
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["exact"], true, "{summary}");
    assert_eq!(summary["network_faults"], 2, "{summary}");
    assert_eq!(summary["injected_messages"], 22, "{summary}");
}

#[test]
fn a_paused_agent_stands_still_sends_nothing_and_is_not_taken_for_hung_or_dead() {
    let tmp = tempfile::tempdir().unwrap();
    let s = with_faults(
        tmp.path(),
        "pause",
        "kcf-tracking.toml",
        "[[faults.network]]\nkind = \"pause\"\nfrom = [2]\nsteps = [30, 60]\n",
    );
    let out = tmp.path().join("run");
    coordinator_ok("run", &s, None, &out);
    let paused = column_of(&out, 2, "paused");
    for (step, p) in paused.iter().enumerate() {
        assert_eq!(
            p == "true",
            (30..60).contains(&step),
            "agent 2 at step {step}"
        );
    }
    assert!(column_of(&out, 0, "paused").iter().all(|p| p == "false"));
    // Its robot stands still from step 30 to 60 (positions before each step's move).
    let (h, rows) = read_csv(&out.join("trajectories.csv"));
    let col = |c: &str| h.iter().position(|x| x == c).unwrap();
    let (st, ag, x, y) = (col("step"), col("agent"), col("x"), col("y"));
    let at = |step: usize| {
        rows.iter()
            .find(|r| r[st] == step.to_string() && r[ag] == "2")
            .map(|r| (r[x].clone(), r[y].clone()))
            .unwrap()
    };
    for step in 31..=60 {
        assert_eq!(at(step), at(30), "agent 2 moved at step {step}");
    }
    assert_ne!(at(61), at(60), "agent 2 moves again after the pause");
    // The others go on with where it was: at step 59 its state is 30 steps old.
    assert_eq!(column_of(&out, 0, "state_age_max")[59], "30");
    assert_eq!(column_of(&out, 0, "state_age_max")[60], "0");
    // What the others sent it meanwhile was dropped by the fault; nobody hung, died or
    // presumed a death.
    let (h, rows) = read_csv(&out.join("events.csv"));
    let kind = h.iter().position(|c| c == "event").unwrap();
    let kinds: Vec<&str> = rows.iter().map(|r| r[kind].as_str()).collect();
    assert_eq!(kinds, ["network_fault", "network_fault"], "{rows:?}");
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["exact"], true, "{summary}");
    // Three peers, a state and a TVD-D1 round each per step, for 30 steps: taken off
    // its queue as they came (none left undelivered), and dropped.
    assert_eq!(summary["injected_messages"], 180, "{summary}");
    assert_eq!(summary["traffic"]["undelivered"], 0, "{summary}");
}

#[test]
fn a_malformed_network_fault_is_named_by_its_field() {
    let tmp = tempfile::tempdir().unwrap();
    for (body, field, says) in [
        (
            "kind = \"jam\"\nsteps = [1, 2]",
            "faults.network[0].kind",
            "unknown kind `jam`",
        ),
        (
            "kind = \"loss\"\nsteps = [1, 2]",
            "faults.network[0].probability",
            "needs one",
        ),
        (
            "kind = \"loss\"\nsteps = [5, 2]\nprobability = 0.1",
            "faults.network[0].steps",
            "start < end",
        ),
        (
            "kind = \"delay\"\nsteps = [1, 2]\nto = [9]",
            "faults.network[0].to",
            "agent 9 does not exist",
        ),
        (
            "kind = \"delay\"\nsteps = [1, 2]\nticks = 0",
            "faults.network[0].ticks",
            "must be in 1..",
        ),
        (
            "kind = \"partition\"\nsteps = [1, 2]\nprobability = 0.5",
            "faults.network[0].probability",
            "does not apply",
        ),
        (
            "kind = \"pause\"\nsteps = [1, 2]",
            "faults.network[0].from",
            "names the agents",
        ),
        (
            "kind = \"pause\"\nsteps = [1, 2]\nfrom = [1]\nto = [2]",
            "faults.network[0].to",
            "does not apply",
        ),
    ] {
        let s = with_faults(
            tmp.path(),
            "bad",
            "ideal-medium.toml",
            &format!("[[faults.network]]\n{body}"),
        );
        let o = coordinator(
            &[
                "simulate",
                s.to_str().unwrap(),
                "--out",
                tmp.path().join("out").to_str().unwrap(),
            ],
            "",
            std::time::Duration::from_secs(60),
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{body}: accepted");
        assert!(err.contains(field) && err.contains(says), "{body}: {err}");
        assert!(err.contains("bad.toml"), "names the file: {err}");
    }
}

#[test]
fn the_study_runs_every_case_and_controller_and_each_folder_runs_again_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let bases: Vec<PathBuf> = ["ideal-medium.toml", "kcf-tracking.toml"]
        .iter()
        .map(|b| with_faults(tmp.path(), b.trim_end_matches(".toml"), b, ""))
        .collect();
    let out = tmp.path().join("study");
    let mut args = vec!["study"];
    args.extend(bases.iter().map(|b| b.to_str().unwrap()));
    args.extend([
        "--controllers",
        "lloyd,tvd-d1",
        "--out",
        out.to_str().unwrap(),
    ]);
    let o = coordinator(&args, "", std::time::Duration::from_secs(600));
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{said}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(said.contains("40 runs ->"), "{said}");

    // One row per base, case and controller; every run exact.
    let (h, rows) = read_csv(&out.join("study.csv"));
    assert_eq!(rows.len(), 2 * 10 * 2);
    let col = |c: &str| h.iter().position(|x| x == c).unwrap();
    assert!(rows.iter().all(|r| r[col("exact")] == "true"));
    let cases: std::collections::BTreeSet<&str> =
        rows.iter().map(|r| r[col("case")].as_str()).collect();
    assert_eq!(cases.len(), 10, "{cases:?}");
    // The faults change the runs: no two cases of one base and controller agree.
    let h_tot = |case: &str| {
        rows.iter()
            .find(|r| {
                r[col("scenario")] == "ideal-medium"
                    && r[col("controller")] == "tvd-d1"
                    && r[col("case")] == case
            })
            .map(|r| r[col("H_tot")].clone())
            .unwrap()
    };
    let distinct: std::collections::BTreeSet<String> = cases.iter().map(|c| h_tot(c)).collect();
    assert_eq!(distinct.len(), 10, "{distinct:?}");
    // The estimate's RMSE only where the agents estimate.
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    assert_eq!(md.matches("Estimate RMSE").count(), 1, "{md}");
    for svg in [
        "ideal-medium-delay",
        "ideal-medium-loss",
        "kcf-tracking-delay",
        "kcf-tracking-loss",
        "kcf-tracking-rmse-delay",
        "kcf-tracking-rmse-loss",
    ] {
        let text = std::fs::read_to_string(out.join(format!("study-{svg}.svg"))).unwrap();
        roxmltree::Document::parse(&text).unwrap_or_else(|e| panic!("{svg}: {e}"));
    }
    assert!(!out.join("study-ideal-medium-rmse-delay.svg").exists());

    // A case's folder states its faults: run again alone, with agent processes, it
    // gives the same trajectories.
    let case = out.join("ideal-medium").join("loss-30").join("tvd-d1");
    let again = tmp.path().join("again");
    coordinator_ok("run", &case.join("scenario.toml"), Some("tvd-d1"), &again);
    assert_eq!(
        read_csv(&case.join("trajectories.csv")),
        read_csv(&again.join("trajectories.csv"))
    );
}

#[test]
fn a_fault_added_to_a_live_run_is_played_logged_and_replayed_by_simulate() {
    let tmp = tempfile::tempdir().unwrap();
    let s = with_faults(tmp.path(), "live", "ideal-medium.toml", "")
        .to_str()
        .unwrap()
        .to_string();
    let text = std::fs::read_to_string(&s)
        .unwrap()
        .replace("steps = 120", "steps = 20000");
    std::fs::write(&s, text).unwrap();
    let out = tmp.path().join("run");
    let o = out.to_str().unwrap();
    let child = spawn_coordinator(&["run", &s, "--out", o]);
    wait_for_rows(
        &out.join("costs.csv"),
        30,
        std::time::Duration::from_secs(60),
    );
    let net = |args: &[&str]| {
        let mut all = vec!["net", o];
        all.extend(args);
        coordinator(&all, "", std::time::Duration::from_secs(60))
    };
    // Refused before anything is sent, naming the flag.
    let bad = net(&["--kind", "delay", "--ticks", "0"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--ticks: must be in 1.."));
    let bad = net(&["--kind", "loss", "--probability", "0.5", "--to", "7"]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--to: agent 7 does not exist"));
    // A partition of the two halves, both ways, for 200 steps from the next step.
    let said = net(&[
        "--kind",
        "partition",
        "--from",
        "0,1",
        "--to",
        "2,3",
        "--symmetric",
        "--steps",
        "200",
    ]);
    let stdout = String::from_utf8_lossy(&said.stdout);
    assert!(
        said.status.success(),
        "{}",
        String::from_utf8_lossy(&said.stderr)
    );
    let from: usize = stdout
        .split("from step ")
        .nth(1)
        .and_then(|t| t.split(',').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{stdout}"));
    let done = child.wait_with_output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let last = String::from_utf8_lossy(&done.stdout);
    assert!(
        last.contains("exact; under 1 network fault window (3200 messages dropped by them)"),
        "{last}"
    );

    let (h, rows) = read_csv(&out.join("events.csv"));
    let (step, kind) = (
        h.iter().position(|c| c == "step").unwrap(),
        h.iter().position(|c| c == "event").unwrap(),
    );
    let windows: Vec<usize> = rows
        .iter()
        .filter(|r| r[kind] == "network_fault")
        .map(|r| r[step].parse().unwrap())
        .collect();
    assert_eq!(windows, [from, from + 200]);
    // Nothing but the partition's drops: 8 one-way pairs, a state and a round each,
    // for 200 steps; nobody presumed dead.
    assert!(!rows.iter().any(|r| r[kind] == "lost"), "{rows:?}");

    // The run's scenario.toml states the fault where it was played: simulate replays
    // the run bit for bit.
    let sim = tmp.path().join("sim");
    coordinator_ok("simulate", &out.join("scenario.toml"), None, &sim);
    for file in ["trajectories.csv", "agents.csv"] {
        assert_eq!(
            read_csv(&sim.join(file)),
            read_csv(&out.join(file)),
            "{file}"
        );
    }
    assert!(leftovers(&run_name(&out)).is_empty());
    // Against a finished run, refused.
    let late = net(&["--kind", "loss", "--probability", "0.1"]);
    assert!(String::from_utf8_lossy(&late.stderr).contains("is not live"));
}
