//! The agent processes of a run, and the promise to stop them: on every way out of a
//! run (normal end, error, Ctrl-C) each child is asked to stop, given a grace period,
//! then killed and reaped, so no orphan is left behind. Agents started by hand that
//! joined the run are not children: they are known by process id, and exit on the
//! stop tick or when the coordinator is gone.
//!
//! In a run that spans machines ([`Fleet::with_hosts`]) every agent runs on a host
//! and is started, killed and watched through its host's daemon
//! (`coverage_hosts::world::Hosts`): its pid is the host's, its exit what the host
//! reports, or `host-lost` when the host is gone.
//!
//! Every incarnation of every agent is kept (`agents.json` lists them all, with the
//! steps they joined and left), so a restarted agent's predecessor is always reaped.

use anyhow::{Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// One incarnation of one agent.
pub struct Member {
    pub id: usize,
    pub incarnation: u32,
    pub pid: u32,
    /// `None` for an agent started by hand, or on another host.
    pub child: Option<Child>,
    /// The host it runs on, in a run that spans machines.
    pub host: Option<String>,
    pub joined: usize,
    /// The step it left the run (killed, died, or superseded), if it has.
    pub left: Option<usize>,
    /// The count of child exits ([`coverage_ipc::guard::child_exits`]) read before the
    /// kernel last said this child runs: while it is unchanged, it still does.
    pub running_at: Option<u64>,
    /// When [`Fleet::exit_status_now`] last asked the kernel about it.
    pub asked_at: Option<Instant>,
}

/// How often [`Fleet::exit_status_now`] asks the kernel about one agent at most.
const ASK_AGAIN_AFTER: Duration = Duration::from_millis(100);

/// `agents.json` rows.
#[derive(Debug, Serialize)]
pub struct MemberInfo {
    pub id: usize,
    pub pid: u32,
    pub incarnation: u32,
    /// Started by the coordinator (`false`: by hand).
    pub spawned: bool,
    pub joined_step: usize,
    pub left_step: Option<usize>,
    /// The host it runs on, in a run that spans machines.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host: Option<String>,
}

pub struct Fleet {
    agent_bin: PathBuf,
    run_dir: PathBuf,
    pub members: Vec<Member>,
    /// The hosts every agent runs on, in a run that spans machines.
    hosts: Option<coverage_hosts::world::Hosts>,
}

/// Where the agent binary is: `COVERAGE_AGENT_BIN`, else beside this executable.
pub fn agent_binary() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("COVERAGE_AGENT_BIN") {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().context("cannot locate the coordinator executable")?;
    let path = exe.with_file_name("agent");
    anyhow::ensure!(
        path.exists(),
        "the agent binary is not at {} (build it with `cargo build -p agent`, or set COVERAGE_AGENT_BIN)",
        path.display()
    );
    Ok(path)
}

/// Whether process `pid` exists. Pids 0 and 1 and negative ones (process groups, or
/// every process) are never ours.
fn process_exists(pid: u32) -> bool {
    let Ok(p) = libc::pid_t::try_from(pid) else {
        return false;
    };
    // Safety: signal 0 only checks that the process exists and may be signalled.
    p > 1 && unsafe { libc::kill(p, 0) == 0 }
}

/// The command line (NUL-separated) of process `pid`, if it exists and is not this
/// process.
fn command_line(pid: u32) -> Option<Vec<u8>> {
    if pid == std::process::id() || !process_exists(pid) {
        return None;
    }
    std::fs::read(format!("/proc/{pid}/cmdline")).ok()
}

/// Whether `pid` is an agent process for agent `id` (its command line has `--run` and
/// `--id <id>`), and not this process: the only pids a hand-started agent may report
/// and the coordinator will ever signal.
pub fn is_agent_process(pid: u32, id: usize) -> bool {
    let Some(cmdline) = command_line(pid) else {
        return false;
    };
    let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
    let id = id.to_string();
    args.contains(&b"--run".as_slice())
        && args
            .windows(2)
            .any(|w| w[0] == b"--id" && w[1] == id.as_bytes())
}

/// Whether `pid` is a coordinator process (not this one).
pub fn is_coordinator_process(pid: u32) -> bool {
    command_line(pid).is_some_and(|c| {
        c.split(|&b| b == 0)
            .next()
            .is_some_and(|exe| exe.ends_with(b"coordinator"))
    })
}

/// SIGKILL to a hand-started agent, if `pid` is still that agent's process.
fn kill_hand_started(pid: u32, id: usize) -> bool {
    if !is_agent_process(pid, id) {
        return false;
    }
    // Safety: SIGKILL to a process checked above to be agent `id` of a run.
    unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) == 0 }
}

impl Fleet {
    pub fn new(agent_bin: PathBuf, run_dir: &Path) -> Fleet {
        Fleet {
            agent_bin,
            run_dir: run_dir.to_path_buf(),
            members: Vec::new(),
            hosts: None,
        }
    }

    /// A fleet whose agents run on `hosts` (each on the one its placement names).
    pub fn with_hosts(mut self, hosts: coverage_hosts::world::Hosts) -> Fleet {
        self.hosts = Some(hosts);
        self
    }

    /// The hosts of a run that spans machines.
    pub fn hosts(&self) -> Option<&coverage_hosts::world::Hosts> {
        self.hosts.as_ref()
    }

    pub fn hosts_mut(&mut self) -> Option<&mut coverage_hosts::world::Hosts> {
        self.hosts.as_mut()
    }

    /// The current (newest) incarnation of agent `id`.
    pub fn current(&self, id: usize) -> Option<&Member> {
        self.members.iter().rev().find(|m| m.id == id)
    }

    /// Starts agent `id` as incarnation `incarnation` at step `step`; its stderr goes
    /// to `logs/agent-<id>.log` (`agent-<id>.<incarnation>.log` after a restart).
    pub fn spawn(&mut self, id: usize, incarnation: u32, step: usize) -> Result<u32> {
        if let Some(hosts) = &mut self.hosts {
            let host = hosts.host_of(id).map(str::to_string);
            let pid = hosts.start(id, incarnation)?;
            self.members.push(Member {
                id,
                incarnation,
                pid,
                child: None,
                host,
                joined: step,
                left: None,
                running_at: None,
                asked_at: None,
            });
            return Ok(pid);
        }
        let logs = self.run_dir.join("logs");
        std::fs::create_dir_all(&logs)
            .with_context(|| format!("cannot create {}", logs.display()))?;
        let name = match incarnation {
            0 => format!("agent-{id}.log"),
            k => format!("agent-{id}.{k}.log"),
        };
        let log = std::fs::File::create(logs.join(name)).context("cannot create agent log")?;
        let child =
            coverage_ipc::runfile::spawned_agent(&self.agent_bin, &self.run_dir, id, incarnation)
                .stderr(log)
                .spawn()
                .with_context(|| {
                    format!("cannot start {} for agent {id}", self.agent_bin.display())
                })?;
        let pid = child.id();
        // Killed with the coordinator if it must end abruptly.
        coverage_ipc::guard::register_child(pid);
        self.members.push(Member {
            id,
            incarnation,
            pid,
            child: Some(child),
            host: None,
            joined: step,
            left: None,
            running_at: None,
            asked_at: None,
        });
        Ok(pid)
    }

    /// Records an agent started by hand that joined at `step`.
    pub fn adopt(&mut self, id: usize, incarnation: u32, pid: u32, step: usize) {
        self.members.push(Member {
            id,
            incarnation,
            pid,
            child: None,
            host: None,
            joined: step,
            left: None,
            running_at: None,
            asked_at: None,
        });
    }

    /// Kills (SIGKILL) and reaps the current incarnation of `id`, marking it left at
    /// `step`. Returns false if it had already exited.
    pub fn kill(&mut self, id: usize, step: usize) -> bool {
        let Some(m) = self.members.iter_mut().rev().find(|m| m.id == id) else {
            return false;
        };
        m.left.get_or_insert(step);
        if m.host.is_some() {
            return self.hosts.as_mut().is_some_and(|h| h.kill(id));
        }
        match &mut m.child {
            Some(c) => {
                let was_running = matches!(c.try_wait(), Ok(None));
                let _ = c.kill();
                let _ = c.wait();
                coverage_ipc::guard::unregister_child(m.pid);
                was_running
            }
            None => kill_hand_started(m.pid, id),
        }
    }

    /// Whether the current incarnation of `id` has exited; if so, how (for the log).
    /// A child is asked about only after a SIGCHLD since it was last found running
    /// (see [`Member::running_at`]).
    pub fn exit_status(&mut self, id: usize) -> Option<String> {
        self.exit_status_asking(id, false)
    }

    /// [`Fleet::exit_status`], asking the kernel whatever the count of child exits
    /// says: for an agent awaited and silent for a while, whose exit must not wait for
    /// a SIGCHLD that its handler has not counted yet (in one run of the suite a
    /// killed agent was found out only after its peers had waited the whole health
    /// window). At most once per [`ASK_AGAIN_AFTER`] for each agent (once a step is
    /// irregular its collection wakes for every command); the counted check between.
    pub fn exit_status_now(&mut self, id: usize) -> Option<String> {
        self.exit_status_asking(id, true)
    }

    /// `now`: ask the kernel whatever the count says, if not asked in the last
    /// [`ASK_AGAIN_AFTER`].
    fn exit_status_asking(&mut self, id: usize, now: bool) -> Option<String> {
        let m = self.members.iter_mut().rev().find(|m| m.id == id)?;
        if m.host.is_some() {
            let incarnation = m.incarnation;
            return self.hosts.as_mut()?.exit_status(id, incarnation);
        }
        match &mut m.child {
            Some(c) => {
                let at = Instant::now();
                let ask_now = now
                    && m.asked_at
                        .is_none_or(|t| at.saturating_duration_since(t) >= ASK_AGAIN_AFTER);
                if ask_now {
                    m.asked_at = Some(at);
                }
                let exits = coverage_ipc::guard::child_exits();
                if !ask_now && exits.is_some() && m.running_at == exits {
                    return None;
                }
                match c.try_wait() {
                    Ok(Some(status)) => {
                        coverage_ipc::guard::unregister_child(m.pid);
                        Some(status.to_string())
                    }
                    Ok(None) => {
                        m.running_at = exits;
                        None
                    }
                    Err(e) => Some(format!("unknown ({e})")),
                }
            }
            None => (!is_agent_process(m.pid, id)).then(|| "exited".to_string()),
        }
    }

    /// The processes of the agents this coordinator started on this machine and that
    /// are still in the run.
    pub fn local_pids(&self) -> Vec<u32> {
        self.members
            .iter()
            .filter(|m| m.child.is_some() && m.host.is_none() && m.left.is_none())
            .map(|m| m.pid)
            .collect()
    }

    /// The host of the current incarnation of `id`, if that host is lost.
    pub fn lost_host(&mut self, id: usize) -> Option<String> {
        let m = self.members.iter().rev().find(|m| m.id == id)?;
        m.host.as_ref()?;
        self.hosts.as_mut()?.lost_host(id)
    }

    pub fn info(&self) -> Vec<MemberInfo> {
        self.members
            .iter()
            .map(|m| MemberInfo {
                id: m.id,
                pid: m.pid,
                incarnation: m.incarnation,
                spawned: m.child.is_some() || m.host.is_some(),
                joined_step: m.joined,
                left_step: m.left,
                host: m.host.clone(),
            })
            .collect()
    }

    /// Waits up to `grace` for every child to exit, then kills and reaps the rest;
    /// hand-started agents still running are killed. Returns the ids of those that had
    /// to be killed. The fleet is empty afterwards (write `agents.json` before).
    pub fn shut_down(&mut self, grace: Duration) -> Vec<usize> {
        let end = Instant::now() + grace;
        let mut killed = Vec::new();
        if let Some(hosts) = &mut self.hosts
            && self.members.iter().any(|m| m.host.is_some())
        {
            killed.extend(hosts.stop(grace));
        }
        for m in self.members.iter_mut().filter(|m| m.host.is_none()) {
            match &mut m.child {
                Some(c) => loop {
                    match c.try_wait() {
                        Ok(Some(_)) | Err(_) => break,
                        Ok(None) if Instant::now() < end => {
                            std::thread::sleep(Duration::from_millis(5))
                        }
                        Ok(None) => {
                            let _ = c.kill();
                            let _ = c.wait();
                            killed.push(m.id);
                            break;
                        }
                    }
                },
                None => {
                    while is_agent_process(m.pid, m.id) && Instant::now() < end {
                        std::thread::sleep(Duration::from_millis(5));
                    }
                    if m.left.is_none() && kill_hand_started(m.pid, m.id) {
                        killed.push(m.id);
                    }
                }
            }
        }
        for m in &self.members {
            coverage_ipc::guard::unregister_child(m.pid);
        }
        self.members.clear();
        killed
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        self.shut_down(Duration::from_millis(500));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::process::Command;

    #[test]
    fn only_agent_processes_of_the_right_id_are_recognised() {
        assert!(!is_agent_process(0, 0));
        assert!(!is_agent_process(1, 0));
        assert!(!is_agent_process(u32::MAX, 0));
        assert!(!is_agent_process(std::process::id(), 0));
        // A process whose command line has `--run` and `--id 3`, but is not agent 4.
        let mut child = Command::new("sh")
            .args(["-c", "sleep 5", "--run", "--id", "3"])
            .spawn()
            .unwrap();
        let pid = child.id();
        let start = Instant::now();
        while !is_agent_process(pid, 3) && start.elapsed() < Duration::from_secs(2) {
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(is_agent_process(pid, 3));
        assert!(!is_agent_process(pid, 4));
        child.kill().unwrap();
        child.wait().unwrap();
        assert!(!is_agent_process(pid, 3));
    }

    /// An exit whose SIGCHLD is not counted (the count read after it, as if the
    /// handler had not run yet) is unseen by the gated check, and seen when asked now.
    #[test]
    fn an_exit_the_count_missed_is_found_when_asked_now() {
        coverage_ipc::guard::watch_children();
        let dir = tempfile::tempdir().unwrap();
        let mut fleet = Fleet::new(PathBuf::from("/bin/true"), dir.path());
        let before = coverage_ipc::guard::child_exits();
        let child = Command::new("true").spawn().unwrap();
        fleet.members.push(Member {
            id: 0,
            incarnation: 0,
            pid: child.id(),
            child: Some(child),
            host: None,
            joined: 0,
            left: None,
            running_at: None,
            asked_at: None,
        });
        // Exited and counted (other tests' children count too)...
        let pid = fleet.members[0].pid;
        let zombie = || {
            std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
                s.rsplit(')')
                    .next()
                    .is_some_and(|r| r.trim_start().starts_with('Z'))
            })
        };
        let start = Instant::now();
        while !(zombie() && coverage_ipc::guard::child_exits() != before)
            && start.elapsed() < Duration::from_secs(10)
        {
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_millis(50));
        // ...then the count taken as if read before its exit: the gated check asks
        // nothing (tried again should another child's exit move the count meanwhile).
        let hidden = (0..20).any(|_| {
            fleet.members[0].running_at = coverage_ipc::guard::child_exits();
            fleet.exit_status(0).is_none()
        });
        assert!(
            hidden,
            "the gated check never took the count for a running child's"
        );
        let status = fleet
            .exit_status_now(0)
            .expect("asked now, the exit is seen");
        assert!(status.contains("exit status: 0"), "{status}");
    }
}
