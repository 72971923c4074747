//! The coordinator: runs scenarios (in-process reference engine for now), compares
//! controllers, and inspects single configurations.

mod compare;
mod inspect;
mod output;
mod plot;
mod simulate;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use coverage::controller::Controller;
use coverage::scenario::Scenario;
use std::io::Read;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    name = "coordinator",
    version,
    about = "Distributed coverage control for target tracking"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario with the in-process reference engine.
    Simulate {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Controller: lloyd, tvd-cortes, tvd-d1, tvd-d<k>, tvd-central (default: the file's).
        #[arg(long)]
        controller: Option<Controller>,
        /// Output folder (default: runs/<scenario>-<controller>).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run every controller on one scenario and tabulate and plot H(t).
    Compare {
        scenario: PathBuf,
        /// Comma-separated controllers.
        #[arg(long, value_delimiter = ',', default_value = "lloyd,tvd-cortes,tvd-d1")]
        controllers: Vec<Controller>,
        /// Output folder (default: runs/<scenario>-compare).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Read one configuration as JSON on stdin; print per-agent quantities as JSON.
    Inspect,
}

fn load(path: &Path) -> Result<Scenario> {
    Ok(Scenario::load(path)?)
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Simulate {
            scenario,
            controller,
            out,
        } => {
            let s = load(&scenario)?;
            let c = controller.unwrap_or(s.controller);
            let out = out.unwrap_or_else(|| PathBuf::from("runs").join(format!("{}-{c}", s.name)));
            let bar = simulate::progress(s.steps, &c.to_string());
            let summary = simulate::simulate(&s, c, &out, &bar)?;
            println!("{}", simulate::one_line(&summary, &out));
        }
        Command::Compare {
            scenario,
            controllers,
            out,
        } => {
            let s = load(&scenario)?;
            let out =
                out.unwrap_or_else(|| PathBuf::from("runs").join(format!("{}-compare", s.name)));
            let summaries = compare::compare(&s, &controllers, &out)?;
            print!("{}", compare::markdown_table(&s, &summaries));
            println!("-> {}", out.display());
        }
        Command::Inspect => {
            let mut text = String::new();
            std::io::stdin()
                .read_to_string(&mut text)
                .context("cannot read stdin")?;
            println!("{}", inspect::inspect_json(&text)?);
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
