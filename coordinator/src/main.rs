//! The coordinator: runs scenarios in process (`simulate`, `compare`) or with one
//! process per agent (`run`), acts on live runs (`kill`, `top`), reads finished ones
//! (`traffic`, `clean`), draws and exports them (`view`, `export`), and inspects single
//! configurations (`inspect`).

mod arena_svg;
mod compare;
mod cpu;
mod csv_file;
mod events;
mod export_mcap;
mod fleet;
mod history;
mod inspect;
mod output;
mod plot;
mod process_link;
mod recorder;
mod run;
mod run_dir;
mod simulate;
mod study;
mod tools;
mod traffic_log;
mod view;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use coverage_core::controller::Controller;
use coverage_sim::scenario::{ChaosSection, Effective, Overrides, Scenario};
use std::io::Read;
use std::path::{Path, PathBuf};

/// `coordinator run --clock`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ClockArg {
    Lockstep,
    Wall,
}

/// `coordinator run --peers`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum PeersArg {
    Auto,
    Queues,
    Board,
}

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
        /// Number of agents (replaces the scenario's starts by seeded random ones).
        #[arg(long)]
        agents: Option<usize>,
        /// Controller: lloyd, tvd-cortes, tvd-d1, tvd-d<k>, tvd-central (default: the file's).
        #[arg(long)]
        controller: Option<Controller>,
        /// Output folder (default: runs/<scenario>-<controller>-<unique>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Replace the run in `--out` if it holds one (its files only).
        #[arg(long)]
        force: bool,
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
    /// The robustness study under network faults: every controller on each base
    /// scenario with no fault, a delay of 1, 2, 5 and 10 steps, a loss of 10, 30 and
    /// 50%, the swarm cut in two halves for 300 steps and one agent paused for 100
    /// steps (in process; writes study.csv, study.md and plots).
    Study {
        /// Base scenarios.
        #[arg(default_values = ["scenarios/ideal-medium.toml", "scenarios/kcf-tracking.toml"])]
        scenarios: Vec<PathBuf>,
        /// Comma-separated controllers.
        #[arg(long, value_delimiter = ',', default_value = "lloyd,tvd-cortes,tvd-d1")]
        controllers: Vec<Controller>,
        /// Output folder (default: runs/study).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also the wall-clock cases: agents at 1, 2 and 5 times dt, with real agent
        /// processes in real time (each run takes steps x dt seconds).
        #[arg(long)]
        wall: bool,
    },
    /// Add a network fault to a live run, from its next step on (the same fields as a
    /// scenario's [[faults.network]] entry).
    Net {
        /// The run: its folder, or its name under runs/.
        run: String,
        /// delay, loss, duplicate, reorder, partition or pause.
        #[arg(long)]
        kind: String,
        /// Senders (comma-separated ids; default all); for a pause, the agents paused.
        #[arg(long, value_delimiter = ',')]
        from: Option<Vec<usize>>,
        /// Receivers (comma-separated ids; default all).
        #[arg(long, value_delimiter = ',')]
        to: Option<Vec<usize>>,
        /// How many steps it lasts (default: to the end of the run).
        #[arg(long)]
        steps: Option<usize>,
        /// Delay in steps (delay), or the window (reorder).
        #[arg(long)]
        ticks: Option<u32>,
        /// Delay only: a seeded extra 0..=J steps.
        #[arg(long)]
        jitter: Option<u32>,
        /// Per message (loss, duplicate, reorder).
        #[arg(long)]
        probability: Option<f64>,
        /// Partition only: both ways.
        #[arg(long)]
        symmetric: bool,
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
        /// How long an agent may show no sign of life within a step before it is taken
        /// as hung and killed, in milliseconds (at least 5000). Agents wait for every
        /// live peer; this bounds every wait.
        #[arg(long, default_value_t = run::HEALTH_TIMEOUT.as_millis() as u64)]
        health_timeout_ms: u64,
        /// Exit non-zero when the run is not exact (see `exact` in summary.json); its
        /// files are written all the same.
        #[arg(long)]
        strict: bool,
        /// Replace the run in `--out` if it holds one (its files only).
        #[arg(long)]
        force: bool,
        /// A base key (made by `coordinator key new FILE`): the run's key is derived
        /// from it. Without one each run makes a fresh key. Either way the run's key is
        /// in RUN/run.key, for agents started by hand and for tools.
        #[arg(long, value_name = "FILE")]
        key: Option<PathBuf>,
        /// lockstep (every step waits for every live agent; exact) or wall (the physics
        /// on the wall clock, each agent at its own period from `[timing]`, no barrier;
        /// not reproducible).
        #[arg(long, value_enum, default_value_t = ClockArg::Lockstep)]
        clock: ClockArg,
        /// With --clock wall: physics steps per second (default 1 / dt).
        #[arg(long, value_name = "HZ")]
        rate: Option<f64>,
        /// How agents hand each other their peer messages: queues (into each
        /// recipient's inbox, or once to everyone) or board (each agent writes its
        /// newest state and round values once, on its own board, and each recipient
        /// reads them there; lockstep on one host only); auto: board where it is
        /// allowed and agents hear only some of the others (a radius, adaptive
        /// discovery), else queues.
        #[arg(long, value_enum, default_value_t = PeersArg::Auto)]
        peers: PeersArg,
        /// Span machines: listen on this zenoh locator (e.g. tcp/10.0.0.1:7447; may be
        /// given more than once) for `agent host` daemons, and run every agent on one
        /// of them. Needs --hosts and --key.
        #[arg(long, value_name = "ENDPOINT", requires = "hosts")]
        listen: Vec<String>,
        /// How many hosts to wait for (with --listen).
        #[arg(long, value_name = "K", requires = "listen")]
        hosts: Option<usize>,
        /// How long to wait for the hosts, in seconds.
        #[arg(long, default_value_t = 60, value_name = "S")]
        host_wait_s: u64,
        /// The host of each agent, by name, in id order (e.g. rover-1,rover-2,rover-1);
        /// only the hosts named are admitted. Default: round-robin over the hosts
        /// sorted by name.
        #[arg(long, value_delimiter = ',', value_name = "NAMES", requires = "listen")]
        place: Option<Vec<String>>,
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
    /// Draw a run (RUN: its folder or name): `RUN/view.html`, a page that plays it, or
    /// with `--at` the arena at those steps as `RUN/arena-<step>.svg`.
    View {
        run: String,
        /// Comma-separated steps to draw as SVG pictures instead of the page.
        #[arg(long, value_delimiter = ',')]
        at: Vec<usize>,
    },
    /// Export a run (RUN: its folder or name) for other tools.
    Export {
        run: String,
        /// Write a Foxglove-ready MCAP recording to FILE.
        #[arg(long, value_name = "FILE")]
        mcap: PathBuf,
    },
    /// Run keys.
    Key {
        #[command(subcommand)]
        action: KeyAction,
    },
}

#[derive(Subcommand)]
enum KeyAction {
    /// Write a fresh base key to FILE (mode 0600; an existing file is not replaced),
    /// for `coordinator run --key FILE`.
    New { file: PathBuf },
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
    /// The `[faults.chaos]` table the flags ask for, if any.
    fn table(&self) -> Option<ChaosSection> {
        self.chaos_kill_rate.map(|kill_rate| ChaosSection {
            kill_rate,
            restart_after: self.chaos_restart_after,
            min_alive: self.chaos_min_alive,
            seed: self.chaos_seed,
        })
    }
}

/// The scenario `coordinator run` uses when given none.
const DEFAULT_SCENARIO: &str = include_str!("../../scenarios/default.toml");

/// Reads `path`, applies the flags' overrides and validates the result.
fn load_with(path: &Path, overrides: &Overrides) -> Result<Effective> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    Ok(Scenario::parse_with(&text, path, overrides)?)
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Simulate {
            scenario,
            agents,
            controller,
            out,
            force,
            chaos,
        } => {
            let overrides = Overrides {
                agents,
                controller,
                chaos: chaos.table(),
                network: None,
                period_ms: None,
            };
            let effective = load_with(&scenario, &overrides)?;
            let s = &effective.scenario;
            let c = controller.unwrap_or(s.controller);
            let out = out.unwrap_or_else(|| run_dir::default_dir(&format!("{}-{c}", s.name)));
            run_dir::prepare(&out, force)?;
            let bar = simulate::progress(s.steps, &c.to_string());
            let summary = simulate::simulate(&effective, c, &out, &bar)?;
            println!("{}", simulate::one_line(&summary, &out));
        }
        Command::Compare {
            scenario,
            controllers,
            out,
        } => {
            let effective = load_with(&scenario, &Overrides::default())?;
            let s = &effective.scenario;
            let out =
                out.unwrap_or_else(|| PathBuf::from("runs").join(format!("{}-compare", s.name)));
            let summaries = compare::compare(&effective, &controllers, &out)?;
            print!("{}", compare::markdown_table(s, &summaries));
            println!("-> {}", out.display());
        }
        Command::Net {
            run,
            kind,
            from,
            to,
            steps,
            ticks,
            jitter,
            probability,
            symmetric,
        } => {
            let entry = coverage_sim::scenario::NetworkEntry {
                kind,
                from,
                to,
                steps: [0, 0],
                ticks,
                jitter,
                probability,
                symmetric: symmetric.then_some(true),
            };
            tools::net(&run, &entry, steps)?;
        }
        Command::Study {
            scenarios,
            controllers,
            out,
            wall,
        } => {
            let out = out.unwrap_or_else(|| PathBuf::from("runs").join("study"));
            let rows = study::study(&scenarios, &controllers, &out, wall)?;
            print!("{}", std::fs::read_to_string(out.join("study.md"))?);
            let degraded = rows.iter().filter(|r| r.exact == Some(false)).count();
            println!(
                "{} runs -> {}{}",
                rows.len(),
                out.display(),
                if degraded > 0 {
                    format!("; {degraded} NOT exact (see their summary.json)")
                } else {
                    String::new()
                }
            );
        }
        Command::Run {
            scenario,
            agents,
            controller,
            out,
            health_timeout_ms,
            strict,
            force,
            key,
            clock,
            rate,
            peers,
            listen,
            hosts,
            host_wait_s,
            place,
            chaos,
        } => {
            if clock == ClockArg::Wall && strict {
                anyhow::bail!(
                    "--strict with --clock wall: a wall-clock run is not reproducible, so it cannot be exact; drop one of them"
                );
            }
            if clock == ClockArg::Lockstep && rate.is_some() {
                anyhow::bail!(
                    "--rate: only with --clock wall (lockstep steps as fast as the agents answer)"
                );
            }
            let overrides = Overrides {
                agents,
                controller,
                chaos: chaos.table(),
                network: None,
                period_ms: None,
            };
            let effective = match &scenario {
                Some(p) => load_with(p, &overrides)?,
                None => {
                    Scenario::parse_with(DEFAULT_SCENARIO, Path::new("default.toml"), &overrides)?
                }
            };
            let opts = run::RunOptions {
                controller,
                out,
                force,
                health_timeout: std::time::Duration::from_millis(health_timeout_ms),
                base_key: key,
                wall_rate: (clock == ClockArg::Wall)
                    .then(|| rate.unwrap_or(1.0 / effective.scenario.dt)),
                hosts: hosts.map(|count| run::HostsOptions {
                    listen: listen.clone(),
                    count,
                    wait: std::time::Duration::from_secs(host_wait_s),
                    place: place.clone(),
                }),
                peers: match peers {
                    PeersArg::Auto => None,
                    PeersArg::Queues => Some(coverage_ipc::runfile::PeerPlane::Queues),
                    PeersArg::Board => Some(coverage_ipc::runfile::PeerPlane::Board),
                },
            };
            let (summary, dir) = run::run(&effective.scenario, &effective.text, &opts)?;
            println!("{}", simulate::one_line(&summary, &dir));
            if strict && summary.exact != Some(true) {
                anyhow::bail!(
                    "--strict: the run is degraded ({}); see {}",
                    summary.degraded.describe(),
                    dir.join("summary.json").display()
                );
            }
        }
        Command::Kill {
            run,
            agent,
            restart_after,
        } => tools::kill(&run, agent, restart_after)?,
        Command::Key {
            action: KeyAction::New { file },
        } => {
            if file.exists() {
                anyhow::bail!(
                    "{}: exists; remove it first to replace the key",
                    file.display()
                );
            }
            coverage_link::auth::RunKey::fresh()?.save(&file)?;
            println!("{}: a fresh key (readable by you only)", file.display());
        }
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
        Command::View { run, at } => {
            let dir = history::RunHistory::resolve(&run)?;
            for path in view::view(&dir, &at)? {
                println!("{}", path.display());
            }
        }
        Command::Export { run, mcap } => {
            let dir = history::RunHistory::resolve(&run)?;
            println!("{}", export_mcap::export(&dir, &mcap)?);
        }
        Command::Clean { run } => println!("{}", tools::clean(&run)?),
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
