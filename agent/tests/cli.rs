//! The agent's command line.

use std::process::Command;

fn agent(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_agent"))
        .args(args)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .output()
        .unwrap()
}

#[test]
fn reports_its_configuration() {
    let o = agent(&["--scenario", "scenarios/ideal-static.toml", "--id", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("agent 2 of 4") && text.contains("start (1, 0.7)"),
        "{text}"
    );
}

#[test]
fn an_unknown_id_names_the_agent() {
    let o = agent(&["--scenario", "scenarios/ideal-static.toml", "--id", "9"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("agent 9"));
}
