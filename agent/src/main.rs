//! The agent process: one robot of a distributed run (`agent --run DIR --id I`), a
//! description of the configuration agent `I` of a scenario would run with
//! (`agent --scenario FILE --id I`), or the host daemon that starts the agents placed
//! on this machine in a run that spans machines (`agent host --connect ENDPOINT`).

mod process;

use anyhow::{Context, Result, bail};
use clap::Parser;
use coverage_sim::scenario::Scenario;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "agent",
    version,
    about = "One robot of a coverage-control swarm",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Args {
    #[command(subcommand)]
    command: Option<Sub>,
    /// Join the run in this folder (written by `coordinator run`).
    #[arg(
        long,
        conflicts_with = "scenario",
        required_unless_present = "scenario"
    )]
    run: Option<PathBuf>,
    /// Describe agent `--id` of this scenario file and exit.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// This agent's id (0-based).
    #[arg(long, required = true)]
    id: Option<usize>,
    /// Incarnation number (raised each time the agent is restarted). Default: one
    /// more than any incarnation of this id in the run's `agents.json`, so an agent
    /// started by hand replaces a dead one.
    #[arg(long)]
    incarnation: Option<u32>,
    /// Set by the coordinator when it starts the agent: exit when it is gone.
    #[arg(long, hide = true)]
    spawned: bool,
}

#[derive(clap::Subcommand)]
enum Sub {
    /// Serve runs that span machines: join the coordinator at ENDPOINT, start the
    /// agents it places on this machine, relay their messages, and leave the machine
    /// clean when the run ends or the coordinator is lost.
    Host {
        /// The coordinator's zenoh locator, e.g. tcp/10.0.0.1:7447 (it may start
        /// later: the host waits and retries).
        #[arg(long, value_name = "ENDPOINT")]
        connect: String,
        /// This machine's name in the run (default: its hostname).
        #[arg(long)]
        name: Option<String>,
        /// The base key the coordinator was given (`coordinator key new FILE`).
        #[arg(long, value_name = "FILE")]
        key: PathBuf,
        /// Serve exactly one run, then exit.
        #[arg(long)]
        once: bool,
        /// Where run folders are made on this machine (default: the temporary folder).
        #[arg(long, value_name = "DIR")]
        work_dir: Option<PathBuf>,
        /// How long a cut network to the coordinator takes to be noticed.
        #[arg(long, default_value_t = 3000, value_name = "MS")]
        lease_ms: u64,
    },
}

/// This machine's hostname.
fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "host".to_string())
}

/// Whether the process `pid` exists (pids 0 and 1 are never a coordinator).
pub fn coordinator_pid_alive(pid: u32) -> bool {
    std::path::Path::new(&format!("/proc/{pid}")).exists() && pid > 1
}

fn describe(path: &std::path::Path, id: usize) -> Result<()> {
    let s = Scenario::load(path)?;
    if id >= s.agents() {
        bail!(
            "agent {id}: {} has only {} agents (ids 0..{})",
            path.display(),
            s.agents(),
            s.agents()
        );
    }
    let c = s.agent_config(s.controller);
    let p = s.starts[id];
    println!(
        "agent {id} of {} in {}: controller {}, k = {}, v_max = {}, start ({}, {})",
        s.agents(),
        s.name,
        c.controller,
        c.gain,
        c.v_max,
        p.x,
        p.y
    );
    Ok(())
}

/// One more than the newest incarnation of agent `id` in the run's `agents.json`.
fn next_incarnation(dir: &std::path::Path, id: usize) -> Result<u32> {
    #[derive(serde::Deserialize)]
    struct Row {
        id: usize,
        incarnation: u32,
    }
    let path = dir.join("agents.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: cannot read (is this a run folder?)", path.display()))?;
    let rows: Vec<Row> = serde_json::from_str(&text)
        .with_context(|| format!("{}: not an agents file", path.display()))?;
    Ok(rows
        .iter()
        .filter(|r| r.id == id)
        .map(|r| r.incarnation + 1)
        .max()
        .unwrap_or(0))
}

fn run(args: Args) -> Result<()> {
    if let Some(Sub::Host {
        connect,
        name,
        key,
        once,
        work_dir,
        lease_ms,
    }) = args.command
    {
        let agent_bin = std::env::current_exe().context("cannot locate the agent executable")?;
        return coverage_hosts::daemon::serve(&coverage_hosts::daemon::HostOptions {
            connect,
            name: name.unwrap_or_else(hostname),
            key,
            once,
            agent_bin,
            work_dir: work_dir.unwrap_or_else(std::env::temp_dir),
            lease: std::time::Duration::from_millis(lease_ms),
        });
    }
    let Some(id) = args.id else {
        bail!("give --id I");
    };
    match (&args.run, &args.scenario) {
        (Some(dir), _) => {
            let incarnation = match args.incarnation {
                Some(k) => k,
                None => next_incarnation(dir, id)?,
            };
            tracing::info!(agent = id, incarnation, "starting");
            match process::run(dir, id, incarnation, args.spawned)? {
                process::Exit::Stopped => tracing::info!("the run is over; exiting"),
                process::Exit::Terminated => {
                    tracing::info!("terminated (SIGINT or SIGTERM); exiting")
                }
                process::Exit::CoordinatorGone => {
                    tracing::warn!("the coordinator is gone; exiting")
                }
            }
            Ok(())
        }
        (None, Some(path)) => describe(path, id),
        (None, None) => bail!("give --run DIR or --scenario FILE"),
    }
}

/// Logs to stderr (the run's `logs/agent-<id>.log`), at `RUST_LOG`'s levels, `info`
/// by default so the log tells the agent's story: start, join, presumed deaths,
/// rejoins, exit.
fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .init();
}

fn main() -> std::process::ExitCode {
    init_logging();
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
