//! End to end: damage to a live run's shared memory. Its segment files are truncated or
//! overwritten with garbage while it runs, as another process of the machine could;
//! whatever the run then does (go on without the agent whose segment broke, or end
//! with an error), no process of it is left 10 s after SIGINT, `coordinator clean`
//! finishes within 10 s and leaves nothing, and the files hold whole rows up to the
//! last step written.

use coverage_e2e::*;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How long after SIGINT every process of a damaged run must be gone, and how long
/// `clean` may take.
const BOUND: Duration = Duration::from_secs(10);

/// A copy of `faults-kill-one` without its kill, running (nearly) for ever.
fn long_scenario(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(scenario("faults-kill-one.toml")).unwrap();
    let text = text.replace("steps = 1200", "steps = 1000000");
    let text = &text[..text.find("[[faults.kill]]").unwrap()];
    let path = dir.join("long.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The run's shared-memory files whose names end with `suffix`.
fn segments(name: &str, suffix: &str) -> Vec<PathBuf> {
    let prefix = format!("cov_{name}_");
    let mut found: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with(&prefix) && n.ends_with(suffix)
        })
        .collect();
    found.sort();
    found
}

/// Bytes that are no segment's: a fixed pseudo-random sequence.
fn garbage(len: usize, seed: u64) -> Vec<u8> {
    let mut x = seed | 1;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

enum Damage {
    Truncate,
    Overwrite,
}

fn damage(files: &[PathBuf], how: &Damage) {
    for (k, f) in files.iter().enumerate() {
        let Ok(mut file) = std::fs::OpenOptions::new().write(true).open(f) else {
            continue;
        };
        match how {
            Damage::Truncate => {
                let _ = file.set_len(0);
            }
            Damage::Overwrite => {
                let len = file.metadata().map_or(0, |m| m.len()) as usize;
                let _ = file.seek(SeekFrom::Start(0));
                let _ = file.write_all(&garbage(len, 0x9e37_79b9 + k as u64));
            }
        }
    }
}

/// Reads `from` to its end on a thread; the text, when joined.
fn drain(mut from: impl std::io::Read + Send + 'static) -> std::thread::JoinHandle<String> {
    std::thread::spawn(move || {
        let mut text = String::new();
        let _ = from.read_to_string(&mut text);
        text
    })
}

/// Every line of a CSV has the header's number of fields, and the file ends with its
/// last line's end.
fn whole_rows(path: &Path) -> usize {
    let (n, cut) = rows_and_cut(path);
    assert!(
        cut.is_empty(),
        "{}: a cut last line: {cut:?}",
        path.display()
    );
    n
}

/// [`whole_rows`] of a run whose coordinator was killed outright: a kill in the middle of
/// a write leaves the last line cut where the kernel stopped copying (which every reader
/// of a run's files leaves out), only that line, and with fewer fields than a row.
fn whole_rows_but_a_cut_last(path: &Path) -> usize {
    rows_and_cut(path).0
}

/// The whole rows of `path` after its header (each asserted to have the header's
/// fields), and what follows its last newline (a cut line, asserted to have no more
/// fields than a row; empty when the file ends with a newline).
fn rows_and_cut(path: &Path) -> (usize, String) {
    let bytes = std::fs::read(path).unwrap();
    let (whole, cut) = split_last_line(&bytes);
    let text = |b| std::str::from_utf8(b).unwrap();
    let (whole, cut) = (text(whole), text(cut));
    let mut lines = whole.lines();
    let fields = lines.next().unwrap().split(',').count();
    assert!(
        cut.split(',').count() <= fields,
        "{}: a cut last line longer than a row: {cut:?}",
        path.display()
    );
    let mut n = 0;
    for (k, l) in lines.enumerate() {
        assert_eq!(
            l.split(',').count(),
            fields,
            "{} line {}: not a whole row: {l:?}",
            path.display(),
            k + 2
        );
        n += 1;
    }
    (n, cut.to_string())
}

/// Starts a run with its peer messages on `peers` (`board`, the default in lockstep on
/// one host, or `queues`), damages the `suffix` segments chosen by `pick` as `how`
/// says, and checks the bounds of the module doc; returns what the coordinator said on
/// stderr.
fn damaged_run(
    label: &str,
    peers: &str,
    suffix: &str,
    pick: impl Fn(Vec<PathBuf>) -> Vec<PathBuf>,
    how: Damage,
) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let s = long_scenario(tmp.path());
    let out = tmp.path().join("run");
    let mut child = spawn_coordinator(&[
        "run",
        s.to_str().unwrap(),
        "--peers",
        peers,
        "--out",
        out.to_str().unwrap(),
    ]);
    let coordinator_pid = child.id();
    // Read what it says as it says it: a full pipe must not be what stops it.
    let stderr = drain(child.stderr.take().unwrap());
    let _stdout = drain(child.stdout.take().unwrap());
    wait_for_rows(&out.join("costs.csv"), 50, Duration::from_secs(60));
    let name = run_name(&out);
    let mut pids = agent_pids(&out);
    pids.push(coordinator_pid);
    let files = pick(segments(&name, suffix));
    assert!(!files.is_empty(), "{label}: no {suffix} segment");
    damage(&files, &how);
    // Let the damage act (a segment read, a fault, a hung agent declared dead).
    std::thread::sleep(Duration::from_secs(3));
    if pid_alive(coordinator_pid) {
        signal(coordinator_pid, "INT", false);
    }
    let took = wait_gone(&pids, BOUND);
    let status = child.wait().unwrap();
    let stderr = stderr.join().unwrap();
    let started = Instant::now();
    let clean = coordinator(&["clean", out.to_str().unwrap()], "", BOUND);
    let clean_took = started.elapsed();
    assert!(
        clean.status.success(),
        "{label}: clean failed: {}",
        String::from_utf8_lossy(&clean.stderr)
    );
    assert_eq!(leftovers(&name), Vec::<String>::new(), "{label}");
    let rows = whole_rows(&out.join("costs.csv"));
    whole_rows(&out.join("trajectories.csv"));
    whole_rows(&out.join("agents.csv"));
    eprintln!(
        "{label}: {} files damaged, {rows} steps written, processes gone {took:.1?} after SIGINT, clean took {clean_took:.1?}, exit {}",
        files.len(),
        status
    );
    stderr
}

/// The ways peer messages go: each damage is tried on both, since each has segments
/// the other has not (boards' entries; queues' per-pair connections).
const PLANES: [&str; 2] = ["board", "queues"];

#[test]
fn a_truncated_connection_segment_hangs_nothing_and_leaves_nothing() {
    for peers in PLANES {
        damaged_run(
            &format!("one .connection truncated, on {peers}"),
            peers,
            ".connection",
            |f| f[..1].to_vec(),
            Damage::Truncate,
        );
    }
}

#[test]
fn many_truncated_segments_hang_nothing_and_leave_nothing() {
    for peers in PLANES {
        let said = damaged_run(
            &format!("eight .connection truncated, on {peers}"),
            peers,
            ".connection",
            |f| f.into_iter().take(8).collect(),
            Damage::Truncate,
        );
        assert!(said.contains("shared memory damaged") || said.contains("transport failed"));
        damaged_run(
            &format!("every .data truncated, on {peers}"),
            peers,
            ".data",
            |f| f,
            Damage::Truncate,
        );
    }
}

#[test]
fn garbage_over_segments_hangs_nothing_and_leaves_nothing() {
    for peers in PLANES {
        for suffix in [".connection", ".data", ".dynamic"] {
            damaged_run(
                &format!("garbage over every {suffix}, on {peers}"),
                peers,
                suffix,
                |f| f,
                Damage::Overwrite,
            );
        }
    }
}

#[test]
fn a_run_killed_whole_is_cleaned_of_every_object() {
    let tmp = tempfile::tempdir().unwrap();
    let s = long_scenario(tmp.path());
    let out = tmp.path().join("run");
    let mut child =
        spawn_coordinator(&["run", s.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    wait_for_rows(&out.join("costs.csv"), 50, Duration::from_secs(60));
    let name = run_name(&out);
    let mut pids = agent_pids(&out);
    pids.push(child.id());
    // The coordinator and every agent at once: nobody cleans up.
    signal(child.id(), "KILL", true);
    child.wait().unwrap();
    wait_gone(&pids, BOUND);
    assert!(!leftovers(&name).is_empty());
    let o = coordinator(&["clean", out.to_str().unwrap()], "", BOUND);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(
        said.contains("removed") && said.contains("nothing of it is left"),
        "{said}"
    );
    assert_eq!(leftovers(&name), Vec::<String>::new());
    // Nothing of it is left to remove, and a second clean says so.
    let o = coordinator(&["clean", out.to_str().unwrap()], "", BOUND);
    assert!(String::from_utf8_lossy(&o.stdout).contains("nothing of it was left"));
    whole_rows_but_a_cut_last(&out.join("costs.csv"));
}

#[test]
fn clean_refuses_what_is_not_a_run_in_words() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = tmp.path().join("not-a-run");
    std::fs::create_dir(&folder).unwrap();
    let cases = [
        (folder.to_str().unwrap().to_string(), "not a run"),
        ("no-such-run-name".to_string(), "no run `no-such-run-name`"),
        (
            tmp.path().join("missing").to_str().unwrap().to_string(),
            "no such folder",
        ),
    ];
    for (arg, said) in cases {
        let o = coordinator(&["clean", &arg], "", BOUND);
        assert!(!o.status.success(), "clean {arg} succeeded");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(said), "clean {arg}: {err}");
        assert!(!err.contains("InvalidContent"), "{err}");
    }
}
