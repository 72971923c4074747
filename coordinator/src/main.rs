//! The coordinator: runs scenarios in process (`simulate`, `compare`) or with one
//! process per agent (`run`), acts on live runs (`kill`, `top`), reads finished ones
//! (`traffic`, `clean`), and inspects single configurations (`inspect`).

mod compare;
mod events;
mod fleet;
mod inspect;
mod output;
mod plot;
mod process_link;
mod recorder;
mod run;
mod simulate;
mod tools;
mod traffic_log;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use coverage_core::controller::Controller;
use coverage_sim::scenario::Scenario;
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
        #[command(flatten)]
        chaos: ChaosArgs,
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
    /// Remove what a dead run left in shared memory (RUN: its folder or bus name).
    Clean { run: String },
    /// Run a scenario with one OS process per agent over iceoryx2 shared memory.
    Run {
        /// Scenario file (TOML); without one, the embedded default tracking scenario.
        scenario: Option<PathBuf>,
        /// Number of agents (replaces the scenario's starts by seeded random ones).
        #[arg(long)]
        agents: Option<usize>,
        #[arg(long)]
        controller: Option<Controller>,
        /// Output folder (default: runs/<scenario>-<controller>-<run>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Deadline for all commands of one step, in milliseconds (default: the round
        /// timeout for each of the controller's phases, plus 1000).
        #[arg(long)]
        deadline_ms: Option<u64>,
        /// How long an agent waits for its peers in one round, in milliseconds.
        #[arg(long, default_value_t = 2000)]
        round_timeout_ms: u64,
        #[command(flatten)]
        chaos: ChaosArgs,
    },
    /// Ask a live run's coordinator to kill an agent (RUN: its folder or name).
    Kill {
        run: String,
        #[arg(long)]
        agent: usize,
        /// Restart it this many steps later, with a new incarnation.
        #[arg(long)]
        restart_after: Option<u32>,
    },
    /// Per-agent message traffic of a run, from traffic.csv (RUN: its folder or name).
    Traffic {
        run: String,
        /// Also print per-peer totals from traffic.json.
        #[arg(long)]
        peers: bool,
    },
    /// Live per-agent message rates of a running run (RUN: its folder or name).
    Top {
        run: String,
        /// Refresh interval in milliseconds.
        #[arg(long, default_value_t = 1000)]
        interval_ms: u64,
        /// Print one table after one interval and exit.
        #[arg(long)]
        once: bool,
    },
}

/// Random kills on top of the scenario's faults (replacing its `[faults.chaos]`).
#[derive(clap::Args)]
struct ChaosArgs {
    /// Probability that a live agent is killed at a given step.
    #[arg(long)]
    chaos_kill_rate: Option<f64>,
    /// Restart a chaos-killed agent this many steps later.
    #[arg(long, requires = "chaos_kill_rate")]
    chaos_restart_after: Option<usize>,
    /// Chaos never kills below this many live agents (default 1).
    #[arg(long, requires = "chaos_kill_rate")]
    chaos_min_alive: Option<usize>,
    /// Seed of the chaos draws (default: the scenario's seed).
    #[arg(long, requires = "chaos_kill_rate")]
    chaos_seed: Option<u64>,
}

impl ChaosArgs {
    /// The scenario text with its `[faults.chaos]` replaced as asked, re-validated so
    /// a bad value is reported like a bad file.
    fn apply(&self, text: &str) -> String {
        let Some(rate) = self.chaos_kill_rate else {
            return text.to_string();
        };
        let mut out = String::new();
        let mut skipping = false;
        for line in text.lines() {
            let t = line.trim();
            if t.starts_with('[') {
                skipping = t == "[faults.chaos]";
            }
            if !skipping {
                out += line;
                out.push('\n');
            }
        }
        out += &format!("\n[faults.chaos]\nkill_rate = {rate:?}\n");
        if let Some(r) = self.chaos_restart_after {
            out += &format!("restart_after = {r}\n");
        }
        if let Some(m) = self.chaos_min_alive {
            out += &format!("min_alive = {m}\n");
        }
        if let Some(s) = self.chaos_seed {
            out += &format!("seed = {s}\n");
        }
        out
    }
}

/// The scenario `coordinator run` uses when given none.
const DEFAULT_SCENARIO: &str = include_str!("../../scenarios/default.toml");

/// The scenario text with its `[agents]` table replaced by `count = n` (seeded
/// random placement), keeping everything else.
fn with_agent_count(text: &str, n: usize) -> String {
    let mut out = String::new();
    let mut skipping = false;
    for line in text.lines() {
        let t = line.trim();
        if t.starts_with('[') {
            skipping = t == "[agents]";
            if skipping {
                out += &format!("[agents]\ncount = {n}\nplacement = \"random\"\n");
                continue;
            }
        }
        if !skipping {
            out += line;
            out.push('\n');
        }
    }
    out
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
            chaos,
        } => {
            let text = std::fs::read_to_string(&scenario)
                .with_context(|| format!("{}: cannot read", scenario.display()))?;
            let s = Scenario::parse(&chaos.apply(&text), &scenario)?;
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
        Command::Run {
            scenario,
            agents,
            controller,
            out,
            deadline_ms,
            round_timeout_ms,
            chaos,
        } => {
            let (text, name) = match &scenario {
                Some(p) => (
                    std::fs::read_to_string(p)
                        .with_context(|| format!("{}: cannot read", p.display()))?,
                    p.clone(),
                ),
                None => (DEFAULT_SCENARIO.to_string(), PathBuf::from("default.toml")),
            };
            let text = match agents {
                Some(n) => with_agent_count(&text, n),
                None => text,
            };
            let text = chaos.apply(&text);
            let s = Scenario::parse(&text, &name)?;
            let opts = run::RunOptions {
                controller,
                out,
                deadline: deadline_ms.map(std::time::Duration::from_millis),
                round_timeout: std::time::Duration::from_millis(round_timeout_ms),
            };
            let (summary, dir) = run::run(&s, &text, &opts)?;
            println!("{}", simulate::one_line(&summary, &dir));
        }
        Command::Kill {
            run,
            agent,
            restart_after,
        } => tools::kill(&run, agent, restart_after)?,
        Command::Traffic { run, peers } => print!("{}", tools::traffic(&run, peers)?),
        Command::Top {
            run,
            interval_ms,
            once,
        } => tools::top(
            &run,
            std::time::Duration::from_millis(interval_ms.max(50)),
            once,
        )?,
        Command::Clean { run } => {
            let dir = Path::new(&run);
            let name = if dir.join(coverage_ipc::runfile::RunFile::NAME).exists() {
                coverage_ipc::runfile::RunFile::load(dir)?.name
            } else {
                run.clone()
            };
            let bus = coverage_ipc::bus::RunBus {
                name: name.clone(),
                agents: 0,
            };
            let alive =
                coverage_ipc::bus::clean_up_run(&bus).with_context(|| format!("run `{name}`"))?;
            if alive > 0 {
                anyhow::bail!(
                    "run `{name}` still has {alive} live process(es); stop it first (Ctrl-C or `kill`)"
                );
            }
            println!("run `{name}`: nothing left in shared memory");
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

/// Diagnostics to stderr at `RUST_LOG`'s levels (`warn` by default: results and
/// events are printed as lines of their own).
fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn main() -> std::process::ExitCode {
    init_logging();
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
