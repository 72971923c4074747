//! The agent process: one robot of a distributed run (`agent --run DIR --id I`), or a
//! description of the configuration agent `I` of a scenario would run with
//! (`agent --scenario FILE --id I`).

mod process;

use anyhow::{Context, Result, bail};
use clap::Parser;
use coverage_sim::scenario::Scenario;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "agent",
    version,
    about = "One robot of a coverage-control swarm"
)]
struct Args {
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
    #[arg(long)]
    id: usize,
    /// Incarnation number (raised each time the agent is restarted). Default: one
    /// more than any incarnation of this id in the run's `agents.json`, so an agent
    /// started by hand replaces a dead one.
    #[arg(long)]
    incarnation: Option<u32>,
    /// Set by the coordinator when it starts the agent: exit when it is gone.
    #[arg(long, hide = true)]
    spawned: bool,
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
    match (&args.run, &args.scenario) {
        (Some(dir), _) => {
            let incarnation = match args.incarnation {
                Some(k) => k,
                None => next_incarnation(dir, args.id)?,
            };
            tracing::info!(agent = args.id, incarnation, "starting");
            match process::run(dir, args.id, incarnation, args.spawned)? {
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
        (None, Some(path)) => describe(path, args.id),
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
