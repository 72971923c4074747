//! `coordinator compare`: every controller on one scenario, each in its own folder,
//! then one table (Markdown and CSV) and one plot of every H(t), like the paper's
//! figures 1 to 3. Controllers run in parallel, one per core.

use crate::output::Summary;
use crate::plot::{Series, line_plot};
use crate::simulate::{progress, simulate};
use anyhow::{Context, Result};
use coverage_core::controller::Controller;
use coverage_sim::scenario::{Effective, Scenario};
use std::path::Path;

/// Runs every controller and writes `compare.csv`, `compare.md`, `compare.svg`.
pub fn compare(
    effective: &Effective,
    controllers: &[Controller],
    out: &Path,
) -> Result<Vec<Summary>> {
    let scenario = &effective.scenario;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get());
    let multi = indicatif::MultiProgress::new();
    let mut results: Vec<Option<Result<Summary>>> = (0..controllers.len()).map(|_| None).collect();
    for chunk in (0..controllers.len()).collect::<Vec<_>>().chunks(workers) {
        let done: Vec<(usize, Result<Summary>)> = std::thread::scope(|s| {
            let handles: Vec<_> = chunk
                .iter()
                .map(|&k| {
                    let c = controllers[k];
                    let bar = multi.add(progress(scenario.steps, &c.to_string()));
                    s.spawn(move || (k, simulate(effective, c, &out.join(c.to_string()), &bar)))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("simulation thread"))
                .collect()
        });
        for (k, r) in done {
            results[k] = Some(r);
        }
    }
    let summaries: Vec<Summary> = results
        .into_iter()
        .map(|r| r.expect("every controller ran"))
        .collect::<Result<_>>()?;

    let mut csv =
        csv::Writer::from_path(out.join("compare.csv")).context("cannot write compare.csv")?;
    csv.write_record([
        "controller",
        "H_tot",
        "H_final",
        "H_min",
        "steps",
        "wall_seconds",
    ])?;
    for s in &summaries {
        csv.serialize((
            &s.controller,
            s.h_tot,
            s.h_final,
            s.h_min,
            s.steps,
            s.wall_seconds,
        ))?;
    }
    csv.flush().context("cannot write compare.csv")?;
    std::fs::write(out.join("compare.md"), markdown_table(scenario, &summaries))
        .context("cannot write compare.md")?;

    let series: Vec<(String, Vec<(f64, f64)>)> = summaries
        .iter()
        .map(|s| {
            read_cost_series(&out.join(&s.controller).join("costs.csv"))
                .map(|p| (s.controller.clone(), p))
        })
        .collect::<Result<_>>()?;
    let lines = Series::of(&series);
    line_plot(
        &out.join("compare.svg"),
        &format!("{}: H(t)", scenario.name),
        "t [s]",
        "H",
        &lines,
    )?;
    Ok(summaries)
}

/// The Markdown table of a comparison, best `H_tot` in bold.
pub fn markdown_table(scenario: &Scenario, summaries: &[Summary]) -> String {
    let best = summaries
        .iter()
        .map(|s| s.h_tot)
        .fold(f64::INFINITY, f64::min);
    let mut t = format!(
        "### {}\n\n{} agents, {} steps of {} s.\n\n| controller | H_tot | H_final | H_min |\n|---|---:|---:|---:|\n",
        scenario.name,
        scenario.agents(),
        scenario.steps,
        scenario.dt
    );
    for s in summaries {
        let h = if s.h_tot == best {
            format!("**{:.5}**", s.h_tot)
        } else {
            format!("{:.5}", s.h_tot)
        };
        t += &format!(
            "| {} | {} | {:.6} | {:.6} |\n",
            s.controller, h, s.h_final, s.h_min
        );
    }
    t
}

/// `(t, cost)` from a run's `costs.csv`.
pub fn read_cost_series(path: &Path) -> Result<Vec<(f64, f64)>> {
    let mut r = crate::history::csv_reader(path)?;
    let mut out = Vec::new();
    for row in r.deserialize::<(usize, f64, f64, f64, f64, Option<f64>)>() {
        let (_, t, c, _, _, _) = row.with_context(|| format!("bad row in {}", path.display()))?;
        out.push((t, c));
    }
    Ok(out)
}
