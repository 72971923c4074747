//! The coordinator's command line: help, version and argument errors. (Running
//! scenarios end to end is tested under the workspace's `tests/`.)

use std::process::Command;

fn coordinator(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_coordinator"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn help_lists_the_commands() {
    let o = coordinator(&["--help"]);
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    for cmd in [
        "simulate", "compare", "inspect", "run", "kill", "traffic", "top", "clean",
    ] {
        assert!(text.contains(cmd), "{text}");
    }
}

#[test]
fn tools_name_a_run_that_does_not_exist() {
    for args in [
        &["kill", "no-such-run", "--agent", "0"][..],
        &["traffic", "no-such-run"],
        &["top", "no-such-run", "--once"],
    ] {
        let o = coordinator(args);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("no run `no-such-run`"), "{err}");
    }
}

#[test]
fn a_bad_controller_list_is_refused() {
    let o = coordinator(&["compare", "x.toml", "--controllers", "lloyd,bogus"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown controller `bogus`"));
}

#[test]
fn a_health_timeout_too_short_to_mean_anything_is_refused_naming_the_flag() {
    let scenario = concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/default.toml");
    for ms in ["0", "4999"] {
        let out = tempfile::tempdir().unwrap();
        let dir = out.path().join("never");
        let o = coordinator(&[
            "run",
            scenario,
            "--health-timeout-ms",
            ms,
            "--out",
            dir.to_str().unwrap(),
        ]);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains(&format!("--health-timeout-ms {ms}")) && err.contains("at least 5000"),
            "{err}"
        );
        assert!(!dir.exists(), "nothing is written for a refused flag");
    }
}

/// A scenario of three steps whose `[agents]` header carries a comment, in a fresh
/// folder; and the output folder a run of it would use.
fn commented_scenario() -> (tempfile::TempDir, String, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("tiny.toml");
    std::fs::write(
        &path,
        "steps = 3\n\n[agents]   # the robots\n\
         starts = [[-1.2, -0.6], [1.1, -0.7], [1.0, 0.7], [-1.0, 0.8]]\n",
    )
    .unwrap();
    let out = tmp.path().join("out");
    (tmp, path.to_str().unwrap().to_string(), out)
}

#[test]
fn agents_replaces_the_starts_whatever_the_comments() {
    let (_tmp, path, out) = commented_scenario();
    let o = coordinator(&[
        "simulate",
        &path,
        "--agents",
        "7",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["agents"], 7);
    let trajectories = std::fs::read_to_string(out.join("trajectories.csv")).unwrap();
    let first_step = trajectories
        .lines()
        .skip(1)
        .filter(|l| l.starts_with("0,"))
        .count();
    assert_eq!(first_step, 7, "{trajectories}");
}

#[test]
fn zero_agents_are_refused_naming_the_flag() {
    let (_tmp, path, out) = commented_scenario();
    for cmd in ["simulate", "run"] {
        let o = coordinator(&[cmd, &path, "--agents", "0", "--out", out.to_str().unwrap()]);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("--agents: ") && !err.contains("tiny.toml"),
            "{err}"
        );
        assert!(!out.exists(), "nothing written for a refused flag");
    }
}

#[test]
fn out_holding_another_run_is_refused_unless_forced() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("short.toml");
    std::fs::write(
        &s,
        "steps = 3\n[agents]\nstarts = [[-0.5, 0.0], [0.5, 0.0]]\n",
    )
    .unwrap();
    let out = tmp.path().join("out");
    let args = |force: bool| {
        let mut a = vec![
            "simulate".to_string(),
            s.display().to_string(),
            "--out".into(),
            out.display().to_string(),
        ];
        if force {
            a.push("--force".into());
        }
        a
    };
    let run = |a: Vec<String>| {
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        coordinator(&a)
    };
    assert!(run(args(false)).status.success());
    // A stale file of another kind of run, beside the new one.
    std::fs::write(out.join("traffic.csv"), "old").unwrap();
    let o = run(args(false));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("already holds a run") && err.contains("--force"),
        "{err}"
    );
    assert!(run(args(true)).status.success());
    assert!(
        !out.join("traffic.csv").exists(),
        "--force cleared the old run's files"
    );
    assert!(out.join("summary.json").exists());
}
