//! `coordinator simulate`: the in-process reference engine on one scenario, writing
//! the run's files as it goes.

use crate::output::{RunWriter, Summary, write_json_atomically};
use crate::plot::{Mark, Series, Shade, marked_plot};
use crate::recorder::Recorder;
use anyhow::{Context, Result};
use coverage_core::controller::Controller;
use coverage_sim::engine::Engine;
use coverage_sim::scenario::{Effective, Scenario};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::Path;
use std::time::Instant;

/// A progress bar on stderr for long runs; hidden when stderr is not a terminal (see
/// [`ProgressLines`] for that case). No ETA: early estimates mislead.
pub fn progress(steps: usize, label: &str) -> ProgressBar {
    if steps < 200 {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>12} [{bar:40}] {pos}/{len} steps, {per_sec}, {elapsed}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(label.to_string());
    bar
}

/// Without a terminal (piped, in CI), a line on stderr every few seconds instead of a
/// bar: steps done, steps/s, events so far.
pub struct ProgressLines {
    label: String,
    steps: usize,
    start: std::time::Instant,
    last: std::time::Instant,
    on: bool,
}

impl ProgressLines {
    const EVERY: std::time::Duration = std::time::Duration::from_secs(5);

    pub fn new(steps: usize, label: &str) -> ProgressLines {
        let now = std::time::Instant::now();
        ProgressLines {
            label: label.to_string(),
            steps,
            start: now,
            last: now,
            on: steps >= 200 && !std::io::IsTerminal::is_terminal(&std::io::stderr()),
        }
    }

    /// After `done` steps, with `events` rows in events.csv.
    pub fn step(&mut self, done: usize, events: usize) {
        if self.on && self.last.elapsed() >= Self::EVERY {
            self.last = std::time::Instant::now();
            let rate = done as f64 / self.start.elapsed().as_secs_f64().max(1e-9);
            eprintln!(
                "{}: {done} of {} steps, {rate:.1} steps/s, {events} events",
                self.label, self.steps
            );
        }
    }
}

/// Runs the scenario with `controller`, writes into `out` (with its `scenario.toml`,
/// for the tools that read the run back), returns the summary.
pub fn simulate(
    effective: &Effective,
    controller: Controller,
    out: &Path,
    bar: &ProgressBar,
) -> Result<Summary> {
    let started = Instant::now();
    let scenario = &effective.scenario;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join("scenario.toml"), &effective.text)
        .with_context(|| format!("cannot write {}", out.join("scenario.toml").display()))?;
    let mut rec = Recorder::create(out, scenario, false, false)?;
    let mut engine = Engine::new(scenario, controller);
    let mut lines =
        ProgressLines::new(scenario.steps, &format!("{} / {controller}", scenario.name));
    let mut first_step = None;
    let cpu_before = crate::cpu::Usage::of_this_thread();
    let process_before = crate::cpu::Usage::of_this_process();
    while !engine.is_done() {
        let r = engine
            .step()
            .with_context(|| format!("{} with {controller}", scenario.name))?;
        first_step.get_or_insert_with(|| started.elapsed().as_secs_f64());
        rec.record(&r)?;
        bar.inc(1);
        lines.step(r.step + 1, rec.events.rows.len());
    }
    let step_seconds = started.elapsed().as_secs_f64();
    let cpu = crate::cpu::in_process(cpu_before, process_before, rec.agent_steps, step_seconds);
    let f = engine.final_state()?;
    rec.write_final(&f)?;
    rec.totals.finish(f.cost);
    bar.finish_and_clear();
    let mut summary = Summary::new(
        &scenario.name,
        &controller.to_string(),
        scenario.agents(),
        scenario.dt,
        &rec.totals,
        started.elapsed().as_secs_f64(),
    );
    summary.step_seconds = step_seconds;
    summary.first_step_seconds = first_step;
    summary.cpu = Some(cpu);
    rec.judge(&mut summary);
    finish_run(out, scenario, &controller.to_string(), &rec, &mut summary)?;
    Ok(summary)
}

/// The end of every run, in process or distributed: the safety and estimation
/// figures the writer tallied, the estimation plot (when there were estimates),
/// `summary.json` (atomically), `cost.svg` and `arena.svg`.
pub fn finish_run(
    out: &Path,
    scenario: &Scenario,
    controller: &str,
    rec: &Recorder,
    summary: &mut Summary,
) -> Result<()> {
    let (writer, events) = (&rec.writer, &rec.events);
    let scenario_in_full = scenario;
    let window = scenario.faults.settle_window;
    let scenario = scenario.name.as_str();
    summary.min_separation = writer.min_separation;
    summary.barrier_interventions = writer.barrier_interventions;
    summary.barrier_fallbacks = writer.barrier_fallbacks;
    let mut marks: Vec<(f64, String)> = Vec::new();
    let costs: Vec<f64> = writer.series.iter().map(|&(_, h)| h).collect();
    // The series holds the final state's cost too: settle over the steps only.
    let steps = summary.completed_steps.min(costs.len());
    summary.faults = events.fault_summary(&costs[..steps], window);
    summary.events = events.rows.len();
    // A run may have had more added live (set by `run`).
    let own = scenario_in_full.faults.network.faults.len();
    summary.network_faults = summary.network_faults.max(own);
    for r in events.rows.iter().filter(|r| r.event.is_membership()) {
        marks.push((r.t, format!("{} {}", r.event.name(), r.agent)));
    }
    finish_estimation(out, scenario_in_full, controller, writer, summary)?;
    write_json_atomically(&out.join("summary.json"), summary)?;
    let marks: Vec<Mark> = marks
        .iter()
        .map(|(x, l)| Mark { x: *x, label: l })
        .collect();
    plot_cost(out, scenario, controller, &writer.series, &marks)?;
    draw_final_arena(out, scenario_in_full, controller)
}

/// `arena.svg`: the arena at the run's last step, drawn from the files just written.
fn draw_final_arena(out: &Path, scenario: &Scenario, controller: &str) -> Result<()> {
    let h = crate::history::RunHistory::load_with(out, scenario.clone(), Some(controller))?;
    match h.steps.len() {
        0 => Ok(()),
        k => crate::arena_svg::draw(&h, k - 1, &out.join("arena.svg")),
    }
}

/// `estimation.svg`: the consensus filter's mean error and the centralised filter's
/// over time, when the run had estimates, with the sensor blackouts shaded; and the
/// summary's RMSEs.
fn finish_estimation(
    out: &Path,
    scenario: &Scenario,
    controller: &str,
    writer: &RunWriter,
    summary: &mut Summary,
) -> Result<()> {
    if let Some((e, c)) = writer.rmse() {
        summary.estimate_rmse = Some(e);
        summary.central_rmse = Some(c);
    }
    if writer.estimate_errors.is_empty() {
        return Ok(());
    }
    let blackouts: Vec<Shade> = scenario
        .sensing
        .iter()
        .flat_map(|s| &s.blackouts)
        .map(|b| Shade {
            x0: b.start as f64 * scenario.dt,
            x1: b.end as f64 * scenario.dt,
            label: "sensor blackout",
        })
        .collect();
    marked_plot(
        &out.join("estimation.svg"),
        &format!("{}: target position error, {controller}", scenario.name),
        "t [s]",
        "error [m]",
        &[
            Series {
                label: "consensus (mean over agents)",
                points: &writer.estimate_errors,
            },
            Series {
                label: "centralised Kalman filter",
                points: &writer.central_errors,
            },
        ],
        &[],
        &blackouts,
    )
}

/// `cost.svg`: H(t) of one run.
pub fn plot_cost(
    out: &Path,
    scenario: &str,
    controller: &str,
    series: &[(f64, f64)],
    marks: &[Mark],
) -> Result<()> {
    marked_plot(
        &out.join("cost.svg"),
        &format!("{scenario}: H(t), {controller}"),
        "t [s]",
        "H",
        &[Series {
            label: controller,
            points: series,
        }],
        marks,
        &[],
    )
}

/// What a wall-clock run was: its physics rate against the one asked for, and how
/// often a robot moved on a command older than one step (or on none); what lockstep
/// would call degradation is said as what happened.
fn wall_verdict(w: &coverage_sim::wall_stats::WallReport, d: &crate::output::Degraded) -> String {
    let mut v = format!(
        "wall clock: physics at {:.1} Hz of {:.1}",
        w.physics_rate_hz, w.rate_hz_target
    );
    if w.physics_rate_hz < 0.95 * w.rate_hz_target {
        v += " (BEHIND)";
    }
    v += &format!(
        ", {} late steps; {} of {} robot-steps ({:.1}%) moved on a command older than one step",
        w.late_steps,
        w.moved_on_stale_command,
        w.robot_steps,
        100.0 * w.stale_command_fraction
    );
    if w.without_command > 0 {
        v += &format!(", {} on none yet", w.without_command);
    }
    if !d.is_exact() {
        v += &format!("; {}", d.describe());
    }
    v
}

/// The one-line summary printed after a run; it ends by saying whether the run is
/// exact or how it is degraded.
pub fn one_line(s: &Summary, out: &Path) -> String {
    let mut verdict = match (s.exact, &s.wall) {
        (Some(true), _) => "exact".to_string(),
        (Some(false), _) => format!("DEGRADED: {}", s.degraded.describe()),
        (None, Some(w)) => wall_verdict(w, &s.degraded),
        (None, None) => "not judged".to_string(),
    };
    if s.rejected_messages > 0 {
        let reasons: Vec<String> = s
            .rejected_by_reason
            .iter()
            .map(|(r, n)| format!("{n} {r}"))
            .collect();
        verdict += &format!(
            "; {} messages rejected ({})",
            s.rejected_messages,
            reasons.join(", ")
        );
    }
    if s.network_faults > 0 {
        let windows = match s.network_faults {
            1 => "1 network fault window".to_string(),
            n => format!("{n} network fault windows"),
        };
        verdict += &match s.injected_messages {
            Some(n) => format!("; under {windows} ({n} messages dropped by them)"),
            None => format!("; under {windows}"),
        };
    }
    format!(
        "{} / {}: {} agents, {} steps, H_tot = {:.6}, H_final = {:.6} ({:.2} s) -> {}; {verdict}",
        s.scenario,
        s.controller,
        s.agents,
        s.steps,
        s.h_tot,
        s.h_final,
        s.wall_seconds,
        out.display()
    )
}
