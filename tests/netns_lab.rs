//! End to end: the netns lab harness itself (`tests/support/netns.rs`). A host's
//! `/dev/shm` is its own and what a program leaves there is listed; the spawned child is
//! the program itself (same pid, its signals, its exit status); each host reaches the
//! coordinator's address over TCP from its own address, loses it while its cable is
//! cut and gets it back when mended, without the other host noticing; and a dropped lab
//! leaves no process, namespace or link behind. Needs root, as CI has.
//!
//! The TCP probe is bash's `/dev/tcp` under coreutils' `timeout`: bash is Essential on
//! Debian, so every bookworm box has it (unlike python3 or a netcat), and it opens a
//! real connection from inside the namespace with nothing to install.

use coverage_e2e::netns::Lab;
use coverage_e2e::*;
use std::io::{BufRead, BufReader, ErrorKind};
use std::net::{IpAddr, TcpListener};
use std::os::unix::process::ExitStatusExt;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn lab(hosts: usize) -> Lab {
    Lab::new("lab", hosts).expect("netns lab (these tests need root)")
}

/// Runs `sh -c SCRIPT` on host `k` to completion.
fn sh(lab: &Lab, k: usize, script: &str) -> Output {
    let mut cmd = lab.command(k, Path::new("sh"), &["-c", script]);
    cmd.stdin(Stdio::null());
    run_with_deadline(cmd, "", Duration::from_secs(30))
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Whether host `k` opens a TCP connection to `listener` within 3 s.
fn connects(lab: &Lab, k: usize, listener: &TcpListener) -> Result<(), String> {
    let addr = listener.local_addr().unwrap();
    let script = format!(
        "timeout 3 bash -c 'exec 3<>\"/dev/tcp/$0/$1\"' {} {}",
        addr.ip(),
        addr.port()
    );
    let o = sh(lab, k, &script);
    if o.status.success() {
        Ok(())
    } else {
        Err(format!("{}: {}", o.status, text(&o.stderr).trim()))
    }
}

/// The source address of the next connection `listener` accepts within 3 s.
fn accepted_from(listener: &TcpListener) -> IpAddr {
    listener.set_nonblocking(true).unwrap();
    let start = Instant::now();
    loop {
        match listener.accept() {
            Ok((_, peer)) => return peer.ip(),
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                assert!(
                    start.elapsed() < Duration::from_secs(3),
                    "nothing to accept"
                );
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(e) => panic!("accept: {e}"),
        }
    }
}

#[test]
fn a_hosts_shared_memory_is_private_and_what_it_leaves_is_listed() {
    let lab = lab(2);
    let probe = format!("probe-{}", lab.prefix());
    let script = format!(
        "touch /dev/shm/{probe} && mkdir -p /tmp/iceoryx2/nodes/n && \
         touch /tmp/iceoryx2/nodes/n/{probe} && cat /proc/self/net/dev && echo pid $$"
    );
    let mut cmd = lab.command(0, Path::new("sh"), &["-c", &script]);
    let child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let id = child.id();
    let o = child.wait_with_output().unwrap();
    let out = text(&o.stdout);
    assert!(o.status.success(), "{}\n{}", o.status, text(&o.stderr));
    // The spawned child is the program itself.
    assert!(
        out.contains(&format!("pid {id}\n")),
        "child {id}, got:\n{out}"
    );
    // Its network is the host's: `lo` and `eth0`, not the lab's bridge or veths.
    let links: Vec<&str> = out
        .lines()
        .filter_map(|l| l.split_once(':').map(|(name, _)| name.trim()))
        .collect();
    assert!(links.contains(&"lo") && links.contains(&"eth0"), "{out}");
    assert!(!links.iter().any(|l| l.starts_with(lab.prefix())), "{out}");

    assert!(!Path::new("/dev/shm").join(&probe).exists());
    assert!(!Path::new("/tmp/iceoryx2/nodes/n").join(&probe).exists());
    assert_eq!(
        lab.leftovers(0),
        Some(vec![
            format!("/dev/shm/{probe}"),
            format!("/tmp/iceoryx2/nodes/n/{probe}")
        ])
    );
    assert_eq!(lab.leftovers(1), None, "nothing ran on host 1");

    // A second program on host 0 starts from an empty /dev/shm and leaves it so.
    let o = sh(&lab, 0, &format!("test ! -e /dev/shm/{probe}"));
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert_eq!(lab.leftovers(0), Some(vec![]));
}

#[test]
fn signals_reach_the_program_and_the_listing_survives_sigkill() {
    let lab = lab(1);
    // Starts `touch /dev/shm/NAME; sleep 30` and returns once it runs.
    let spawn = |name: &str| {
        let script = format!("touch /dev/shm/{name}; echo ready; exec sleep 30");
        let mut child = lab
            .command(0, Path::new("sh"), &["-c", &script])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.as_mut().unwrap())
            .read_line(&mut line)
            .unwrap();
        assert_eq!(line, "ready\n");
        child
    };

    let mut child = spawn("term");
    assert!(lab.pids(0).contains(&child.id()), "{:?}", lab.pids(0));
    // Until the program exits there is nothing to list.
    assert_eq!(lab.leftovers(0), None);
    signal(child.id(), "TERM", false);
    assert_eq!(child.wait().unwrap().signal(), Some(15));
    assert_eq!(lab.leftovers(0), Some(vec!["/dev/shm/term".to_string()]));

    let mut child = spawn("kill");
    child.kill().unwrap();
    assert_eq!(child.wait().unwrap().signal(), Some(9));
    assert_eq!(lab.leftovers(0), Some(vec!["/dev/shm/kill".to_string()]));

    // A program that cannot be run fails as from a shell (127), with its listing.
    let missing = lab
        .command(0, Path::new("/nonexistent/program"), &[])
        .output()
        .unwrap();
    assert_eq!(
        missing.status.code(),
        Some(127),
        "{}",
        text(&missing.stderr)
    );
    assert_eq!(lab.leftovers(0), Some(vec![]));
}

#[test]
fn hosts_reach_the_coordinator_over_tcp_until_their_cable_is_cut() {
    let lab = lab(2);
    let listener = TcpListener::bind((lab.coordinator_ip().as_str(), 0)).unwrap();
    for k in 0..2 {
        connects(&lab, k, &listener).unwrap_or_else(|e| panic!("host {k}: {e}"));
        assert_eq!(accepted_from(&listener).to_string(), lab.host_ip(k));
    }

    lab.set_link(0, false).unwrap();
    assert!(
        connects(&lab, 0, &listener).is_err(),
        "host 0 connected through a cut cable"
    );
    connects(&lab, 1, &listener).expect("host 1 keeps its cable");
    assert_eq!(accepted_from(&listener).to_string(), lab.host_ip(1));

    lab.set_link(0, true).unwrap();
    connects(&lab, 0, &listener).expect("host 0 after its cable is mended");
    assert_eq!(accepted_from(&listener).to_string(), lab.host_ip(0));
}

#[test]
fn a_dropped_lab_leaves_no_process_namespace_or_link() {
    assert!(Lab::new("lab", 0).is_err());
    let lab = lab(2);
    let prefix = lab.prefix().to_string();
    let mut running: Vec<_> = (0..2)
        .map(|k| {
            lab.command(k, Path::new("sleep"), &["60"])
                .stdin(Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect();
    let start = Instant::now();
    while (0..2).any(|k| lab.pids(k).is_empty()) {
        assert!(start.elapsed() < Duration::from_secs(5));
        std::thread::sleep(Duration::from_millis(10));
    }
    let pids: Vec<u32> = (0..2).flat_map(|k| lab.pids(k)).collect();
    drop(lab);

    assert!(
        pids.iter().all(|&p| !pid_alive(p)),
        "{pids:?} outlived the lab"
    );
    for c in &mut running {
        assert_eq!(c.wait().unwrap().signal(), Some(9));
    }
    let netns = Command::new("ip").args(["netns", "list"]).output().unwrap();
    let netns = text(&netns.stdout);
    assert!(!netns.contains(&prefix), "{netns}");
    let links = Command::new("ip").args(["-o", "link"]).output().unwrap();
    let links = text(&links.stdout);
    assert!(!links.contains(&prefix), "{links}");
    let dir = std::env::temp_dir().join(format!("coverage-netns-{prefix}"));
    assert!(!dir.exists(), "{} is left", dir.display());
}
