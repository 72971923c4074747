//! Support for the end-to-end tests: where the built binaries are, and how to run
//! them with a deadline so a hang fails the test instead of stalling CI; and, in
//! [`netns`], several emulated machines on one Linux box.

pub mod netns;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The workspace root (where `scenarios/` lives).
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The shipped scenario `name` edited by `edit`, written to `to`; returns `to`.
pub fn write_edited(to: PathBuf, name: &str, edit: impl FnOnce(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(scenario(name)).unwrap();
    std::fs::write(&to, edit(text)).unwrap();
    to
}

/// `text` (a scenario) with its `steps = ...` line set to `steps` (it must have one).
pub fn with_steps(text: &str, steps: usize) -> String {
    assert!(
        text.lines().any(|l| l.starts_with("steps = ")),
        "the scenario has no `steps = ` line"
    );
    let mut out: Vec<String> = text
        .lines()
        .map(|l| {
            if l.starts_with("steps = ") {
                format!("steps = {steps}")
            } else {
                l.to_string()
            }
        })
        .collect();
    out.push(String::new());
    out.join("\n")
}

/// A scenario file shipped in `scenarios/`.
pub fn scenario(name: &str) -> PathBuf {
    root().join("scenarios").join(name)
}

/// Path of a workspace binary, next to the test executable's `deps/` folder.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is not built: run the tests with `cargo test --workspace`",
        path.display()
    );
    path
}

/// Runs `cmd` to completion with `stdin` fed in, killing it after `deadline`.
pub fn run_with_deadline(mut cmd: Command, stdin: &str, deadline: Duration) -> Output {
    cmd.stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = cmd.spawn().expect("spawn");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(stdin.as_bytes())
        .expect("write stdin");
    let started = Instant::now();
    loop {
        if child.try_wait().expect("wait").is_some() {
            return child.wait_with_output().expect("output");
        }
        if started.elapsed() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().expect("output");
            panic!(
                "{cmd:?} did not finish within {deadline:?}; stderr: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `coordinator ARGS...` with a deadline.
pub fn coordinator(args: &[&str], stdin: &str, deadline: Duration) -> Output {
    let mut cmd = Command::new(bin("coordinator"));
    cmd.args(args).current_dir(root());
    run_with_deadline(cmd, stdin, deadline)
}

/// Reads a CSV file into its header and rows of strings.
pub fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    parse_csv(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

/// [`read_csv`] of a file up to its last whole line, as the coordinator's own readers
/// take a run's files: a coordinator killed outright (SIGKILL) in the middle of a write
/// leaves the file's last line cut where the kernel stopped copying. Only the last line
/// can be cut: every line before it must be whole.
pub fn read_csv_whole(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    parse_csv(split_last_line(&bytes).0)
}

/// `bytes` split after its last newline: its whole lines, and what follows them (a
/// last line cut mid-write, or nothing when it ends with a newline).
pub fn split_last_line(bytes: &[u8]) -> (&[u8], &[u8]) {
    bytes.split_at(bytes.iter().rposition(|&b| b == b'\n').map_or(0, |k| k + 1))
}

fn parse_csv(bytes: &[u8]) -> (Vec<String>, Vec<Vec<String>>) {
    let mut r = csv::Reader::from_reader(bytes);
    let header = r
        .headers()
        .expect("header")
        .iter()
        .map(String::from)
        .collect();
    let rows = r
        .records()
        .map(|rec| rec.expect("row").iter().map(String::from).collect())
        .collect();
    (header, rows)
}

/// Starts `coordinator ARGS...` in its own process group (as a shell would for a
/// foreground job), without waiting.
pub fn spawn_coordinator(args: &[&str]) -> std::process::Child {
    use std::os::unix::process::CommandExt;
    Command::new(bin("coordinator"))
        .args(args)
        .current_dir(root())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0)
        .spawn()
        .expect("spawn coordinator")
}

/// Waits until `path` (a CSV with a header) has at least `rows` rows.
pub fn wait_for_rows(path: &Path, rows: usize, deadline: Duration) {
    let start = Instant::now();
    loop {
        let n = std::fs::read_to_string(path).map_or(0, |t| t.lines().count().saturating_sub(1));
        if n >= rows {
            return;
        }
        assert!(
            start.elapsed() < deadline,
            "{} reached only {n} rows in {deadline:?}",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Sends `signal` (e.g. "INT", "KILL") to a process, or to a process group when
/// `group` is set.
pub fn signal(pid: u32, signal: &str, group: bool) {
    let target = if group {
        format!("-{pid}")
    } else {
        pid.to_string()
    };
    let ok = Command::new("kill")
        .args([&format!("-{signal}"), "--", &target])
        .status()
        .expect("kill")
        .success();
    assert!(ok, "kill -{signal} {target} failed");
}

/// Whether a process exists and is not a zombie.
pub fn pid_alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => false,
        Ok(stat) => {
            // The state follows the parenthesised command name.
            let state = stat
                .rsplit(')')
                .next()
                .and_then(|r| r.split_whitespace().next());
            state != Some("Z")
        }
    }
}

/// Waits until none of `pids` is alive; returns how long it took.
pub fn wait_gone(pids: &[u32], deadline: Duration) -> Duration {
    let start = Instant::now();
    while pids.iter().any(|&p| pid_alive(p)) {
        assert!(
            start.elapsed() < deadline,
            "processes still alive after {deadline:?}: {:?}",
            pids.iter().filter(|&&p| pid_alive(p)).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    start.elapsed()
}

/// What the run named `name` left in shared memory: its segments, its iceoryx2 root
/// folder and what that holds (records of nodes and services, listeners' sockets).
pub fn leftovers(name: &str) -> Vec<String> {
    let prefix = format!("cov_{name}_");
    let mut found = Vec::new();
    let mut dirs = vec![PathBuf::from("/dev/shm")];
    while let Some(dir) = dirs.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let path = e.path();
            // In the run's root folder everything is the run's.
            let ours = dir != Path::new("/dev/shm")
                || e.file_name().to_string_lossy().starts_with(&prefix);
            if ours {
                if path.is_dir() {
                    dirs.push(path.clone());
                }
                found.push(path.display().to_string());
            }
        }
    }
    found
}

/// Reads a JSON file.
pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The agent pids a run recorded in `agents.json`.
pub fn agent_pids(run_dir: &Path) -> Vec<u32> {
    read_json(&run_dir.join("agents.json"))
        .as_array()
        .expect("agents.json is an array")
        .iter()
        .map(|a| a["pid"].as_u64().expect("pid") as u32)
        .collect()
}

/// `coordinator SUBCOMMAND SCENARIO [--controller C] --out OUT`, which must succeed.
pub fn coordinator_ok(subcommand: &str, scenario: &Path, controller: Option<&str>, out: &Path) {
    let controller = controller.map(|c| ["--controller", c]);
    coordinator_ok_with(
        subcommand,
        scenario,
        controller.as_ref().map_or(&[], |c| c),
        out,
    )
}

/// `coordinator SUBCOMMAND SCENARIO EXTRA... --out OUT`, which must succeed.
pub fn coordinator_ok_with(subcommand: &str, scenario: &Path, extra: &[&str], out: &Path) {
    let mut args = vec![subcommand, scenario.to_str().expect("utf-8 path")];
    args.extend(extra);
    args.extend(["--out", out.to_str().expect("utf-8 path")]);
    let o = coordinator(&args, "", Duration::from_secs(300));
    assert!(
        o.status.success(),
        "coordinator {args:?}\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Every incarnation of agent `id` in a run's `agents.json`, oldest first.
pub fn incarnations(run_dir: &Path, id: u64) -> Vec<serde_json::Value> {
    read_json(&run_dir.join("agents.json"))
        .as_array()
        .expect("agents.json is an array")
        .iter()
        .filter(|a| a["id"] == id)
        .cloned()
        .collect()
}

/// The first row at which two run folders' `trajectories.csv` differ, if any.
pub fn first_difference(a: &Path, b: &Path) -> Option<String> {
    let (_, ra) = read_csv(&a.join("trajectories.csv"));
    let (_, rb) = read_csv(&b.join("trajectories.csv"));
    if ra.len() != rb.len() {
        return Some(format!("{} rows against {}", ra.len(), rb.len()));
    }
    ra.iter()
        .zip(&rb)
        .find(|(x, y)| x != y)
        .map(|(x, y)| format!("{x:?} vs {y:?}"))
}

/// The bus name of the run in `dir` (from its `run.json`).
pub fn run_name(dir: &Path) -> String {
    read_json(&dir.join("run.json"))["name"]
        .as_str()
        .expect("run.json names the run")
        .to_string()
}
