//! The agent process: one robot. Today it loads a scenario and reports the
//! configuration agent `--id` would run with; the transport that lets it take part in
//! a distributed run is built on top of the same `coverage::agent::AgentCore` that the
//! in-process reference engine steps.

use anyhow::{Result, bail};
use clap::Parser;
use coverage::engine::agent_config;
use coverage::scenario::Scenario;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "agent",
    version,
    about = "One robot of a coverage-control swarm"
)]
struct Args {
    /// Scenario file (TOML).
    #[arg(long)]
    scenario: PathBuf,
    /// This agent's id (0-based).
    #[arg(long)]
    id: usize,
}

fn run(args: Args) -> Result<()> {
    let s = Scenario::load(&args.scenario)?;
    if args.id >= s.agents() {
        bail!(
            "agent {}: {} has only {} agents (ids 0..{})",
            args.id,
            args.scenario.display(),
            s.agents(),
            s.agents()
        );
    }
    let c = agent_config(&s, s.controller);
    let p = s.starts[args.id];
    println!(
        "agent {} of {} in {}: controller {}, k = {}, v_max = {}, start ({}, {})",
        args.id,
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

fn main() -> std::process::ExitCode {
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
