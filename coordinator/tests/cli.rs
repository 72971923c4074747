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
fn a_deadline_shorter_than_the_rounds_is_refused() {
    let scenario = concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/default.toml");
    let o = coordinator(&[
        "run",
        scenario,
        "--deadline-ms",
        "3000",
        "--round-timeout-ms",
        "2000",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--deadline-ms 3000") && err.contains("4000 ms"),
        "{err}"
    );
}
