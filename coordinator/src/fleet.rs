//! The agent processes a run starts, and the promise to stop them: on every way out
//! of a run (normal end, error, Ctrl-C) each child is asked to stop, given a grace
//! period, then killed and reaped, so no orphan is left behind.

use anyhow::{Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// One started agent.
pub struct Member {
    pub id: usize,
    pub incarnation: u32,
    pub child: Child,
}

/// `agents.json` rows.
#[derive(Debug, Serialize)]
pub struct MemberInfo {
    pub id: usize,
    pub pid: u32,
    pub incarnation: u32,
}

pub struct Fleet {
    agent_bin: PathBuf,
    run_dir: PathBuf,
    pub members: Vec<Member>,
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

impl Fleet {
    pub fn new(agent_bin: PathBuf, run_dir: &Path) -> Fleet {
        Fleet {
            agent_bin,
            run_dir: run_dir.to_path_buf(),
            members: Vec::new(),
        }
    }

    /// Starts agent `id`; its stderr goes to `logs/agent-<id>.log` in the run folder.
    pub fn spawn(&mut self, id: usize, incarnation: u32) -> Result<()> {
        let logs = self.run_dir.join("logs");
        std::fs::create_dir_all(&logs)
            .with_context(|| format!("cannot create {}", logs.display()))?;
        let log = std::fs::File::create(logs.join(format!("agent-{id}.log")))
            .context("cannot create agent log")?;
        let child = Command::new(&self.agent_bin)
            .arg("--run")
            .arg(&self.run_dir)
            .args([
                "--id",
                &id.to_string(),
                "--incarnation",
                &incarnation.to_string(),
                "--spawned",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .with_context(|| format!("cannot start {} for agent {id}", self.agent_bin.display()))?;
        self.members.push(Member {
            id,
            incarnation,
            child,
        });
        Ok(())
    }

    pub fn info(&self) -> Vec<MemberInfo> {
        self.members
            .iter()
            .map(|m| MemberInfo {
                id: m.id,
                pid: m.child.id(),
                incarnation: m.incarnation,
            })
            .collect()
    }

    /// Ids whose process has exited.
    pub fn exited(&mut self) -> Vec<usize> {
        self.members
            .iter_mut()
            .filter_map(|m| matches!(m.child.try_wait(), Ok(Some(_))).then_some(m.id))
            .collect()
    }

    /// Waits up to `grace` for every agent to exit, then kills and reaps the rest.
    /// Returns how many had to be killed.
    pub fn shut_down(&mut self, grace: Duration) -> usize {
        let end = Instant::now() + grace;
        let mut killed = 0;
        for m in &mut self.members {
            loop {
                match m.child.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if Instant::now() < end => {
                        std::thread::sleep(Duration::from_millis(5))
                    }
                    Ok(None) => {
                        let _ = m.child.kill();
                        let _ = m.child.wait();
                        killed += 1;
                        break;
                    }
                }
            }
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
