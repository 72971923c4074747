//! `coordinator study`: the robustness study under network faults. Every controller
//! on every base scenario under each case of [`cases`] (no fault; a delay of 1, 2, 5
//! and 10 steps; a loss of 10, 30 and 50%; the swarm cut in two halves for 300 steps;
//! one agent paused for 100 steps), each run in process (`simulate`: a run under
//! network faults equals it bit for bit) in its own folder
//! `OUT/<base>/<case>/<controller>`; with `--wall`, also on the wall clock with the
//! agents' loops at 1, 2 and 5 times `dt` ([`wall_cases`]: real agent processes, in real
//! time, one run at a time after the others).
//!
//! Contract: each case is an override of the base's `[[faults.network]]` (the run's
//! `scenario.toml` states it, so a folder can be run again alone); the table
//! (`study.csv`, one row per run, appended as runs finish; `study.md`, `H_tot` and, where
//! the agents estimate the target, the estimate's RMSE, per case and controller) and
//! the plots (`study-<base>.svg`: `H_tot` against the delay and against the loss, per
//! controller) are written from the runs' summaries. Runs go two at a time on two
//! cores (one per core).

use crate::output::Summary;
use crate::plot::{Series, line_plot};
use crate::simulate::simulate;
use anyhow::{Context, Result, bail};
use coverage_core::controller::Controller;
use coverage_sim::scenario::{Effective, NetworkEntry, Overrides, Scenario};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// One case of the study: a name and the network faults it puts on the base.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    pub name: String,
    /// What the case varies, for the plots: `("delay", steps)`, `("loss", percent)` or
    /// `("period", multiple of dt)`.
    pub axis: Option<(&'static str, f64)>,
    pub network: Vec<NetworkEntry>,
    /// A wall-clock case: the agents' loop period, in multiples of `dt` (run with real
    /// processes, one run at a time, in real time).
    pub wall_period: Option<u32>,
}

/// The wall-clock cases (`--wall`): agents at 1, 2 and 5 times `dt`.
pub fn wall_cases() -> Vec<Case> {
    [1u32, 2, 5]
        .into_iter()
        .map(|k| Case {
            name: format!("wall-{k}x"),
            axis: Some(("period", f64::from(k))),
            network: Vec::new(),
            wall_period: Some(k),
        })
        .collect()
}

fn entry(kind: &str, steps: [usize; 2]) -> NetworkEntry {
    NetworkEntry {
        kind: kind.to_string(),
        from: None,
        to: None,
        steps,
        ticks: None,
        jitter: None,
        probability: None,
        symmetric: None,
    }
}

/// The study's cases for a base of `agents` agents and `steps` steps. The partition
/// and the pause start a third of the way in (and last 300 and 100 steps, or to the
/// end of a shorter run).
pub fn cases(agents: usize, steps: usize) -> Vec<Case> {
    let whole = [0, steps];
    let mut cases = vec![Case {
        name: "none".into(),
        axis: None,
        network: Vec::new(),
        wall_period: None,
    }];
    for d in [1u32, 2, 5, 10] {
        cases.push(Case {
            name: format!("delay-{d}"),
            axis: Some(("delay", f64::from(d))),
            network: vec![NetworkEntry {
                ticks: Some(d),
                ..entry("delay", whole)
            }],
            wall_period: None,
        });
    }
    for p in [10u32, 30, 50] {
        cases.push(Case {
            name: format!("loss-{p}"),
            axis: Some(("loss", f64::from(p))),
            network: vec![NetworkEntry {
                probability: Some(f64::from(p) / 100.0),
                ..entry("loss", whole)
            }],
            wall_period: None,
        });
    }
    let start = steps / 3;
    let window = |len: usize| [start, (start + len).min(steps)];
    let half = agents / 2;
    if half > 0 {
        cases.push(Case {
            name: "partition".into(),
            axis: None,
            network: vec![NetworkEntry {
                from: Some((0..half).collect()),
                to: Some((half..agents).collect()),
                symmetric: Some(true),
                ..entry("partition", window(300))
            }],
            wall_period: None,
        });
    }
    cases.push(Case {
        name: "pause".into(),
        axis: None,
        network: vec![NetworkEntry {
            from: Some(vec![0]),
            ..entry("pause", window(100))
        }],
        wall_period: None,
    });
    cases
}

/// One run of the study.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub scenario: String,
    pub case: String,
    pub controller: String,
    #[serde(rename = "H_tot")]
    pub h_tot: f64,
    #[serde(rename = "H_final")]
    pub h_final: f64,
    pub estimate_rmse: Option<f64>,
    /// `None` on the wall clock (nothing to be exact against).
    pub exact: Option<bool>,
}

/// A base scenario, read once.
struct Base {
    path: PathBuf,
    text: String,
    scenario: Scenario,
}

/// Runs the study over `bases` and `controllers` into `out`; returns its rows in
/// table order (base, case, controller).
pub fn study(
    bases: &[PathBuf],
    controllers: &[Controller],
    out: &Path,
    wall: bool,
) -> Result<Vec<Row>> {
    if controllers.is_empty() {
        bail!("--controllers: name at least one controller");
    }
    let bases: Vec<Base> = bases
        .iter()
        .map(|path| {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("{}: cannot read", path.display()))?;
            let scenario = Scenario::parse(&text, path)?;
            Ok(Base {
                path: path.clone(),
                text,
                scenario,
            })
        })
        .collect::<Result<_>>()?;
    // Two bases of one name would share a folder.
    for (k, b) in bases.iter().enumerate() {
        if let Some(o) = bases[..k]
            .iter()
            .find(|o| o.scenario.name == b.scenario.name)
        {
            bail!(
                "{} and {} are both named `{}`: the study keeps one folder per name",
                o.path.display(),
                b.path.display(),
                b.scenario.name
            );
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    // Every job first, so a bad case is found before anything runs.
    let mut jobs: Vec<(Effective, Controller, PathBuf, String)> = Vec::new();
    let mut wall_jobs: Vec<(Effective, Controller, PathBuf, String)> = Vec::new();
    for b in &bases {
        let s = &b.scenario;
        let mut all = cases(s.agents(), s.steps);
        if wall {
            all.extend(wall_cases());
        }
        for case in all {
            let overrides = Overrides {
                network: Some(case.network.clone()),
                period_ms: case.wall_period.map(|k| f64::from(k) * s.dt * 1e3),
                ..Overrides::default()
            };
            let effective = Scenario::parse_with(&b.text, &b.path, &overrides)
                .with_context(|| format!("case `{}` of {}", case.name, b.path.display()))?;
            for &c in controllers {
                let dir = out.join(&s.name).join(&case.name).join(c.to_string());
                let job = (effective.clone(), c, dir, case.name.clone());
                match case.wall_period {
                    None => jobs.push(job),
                    Some(_) => wall_jobs.push(job),
                }
            }
        }
    }
    let csv = Mutex::new(
        csv::Writer::from_path(out.join("study.csv"))
            .with_context(|| format!("cannot write {}", out.join("study.csv").display()))?,
    );
    let bar = indicatif::ProgressBar::new((jobs.len() + wall_jobs.len()) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("study [{bar:40}] {pos}/{len} runs, {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<Row>>>> =
        Mutex::new((0..jobs.len()).map(|_| None).collect());
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(jobs.len());
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some((effective, c, dir, case)) = jobs.get(k) else {
                        break;
                    };
                    let hidden = indicatif::ProgressBar::hidden();
                    let row = simulate(effective, *c, dir, &hidden)
                        .with_context(|| format!("{}", dir.display()))
                        .map(|s| row_of(&s, case));
                    append(&csv, &row);
                    results.lock().expect("results lock")[k] = Some(row);
                    bar.inc(1);
                }
            });
        }
    });
    // In real time, one at a time: each has the machine to itself.
    let mut wall_rows = Vec::with_capacity(wall_jobs.len());
    for (effective, c, dir, case) in &wall_jobs {
        let opts = crate::run::RunOptions {
            controller: Some(*c),
            out: Some(dir.clone()),
            force: true,
            health_timeout: crate::run::HEALTH_TIMEOUT,
            base_key: None,
            wall_rate: Some(1.0 / effective.scenario.dt),
            hosts: None,
            peers: None,
        };
        let row = crate::run::run(&effective.scenario, &effective.text, &opts)
            .with_context(|| format!("{}", dir.display()))
            .map(|(s, _)| row_of(&s, case));
        append(&csv, &row);
        wall_rows.push(row);
        bar.inc(1);
    }
    bar.finish_and_clear();
    csv.into_inner()
        .expect("csv lock")
        .flush()
        .with_context(|| format!("cannot write {}", out.join("study.csv").display()))?;
    let rows: Vec<Row> = results
        .into_inner()
        .expect("results lock")
        .into_iter()
        .map(|r| r.expect("every job ran"))
        .chain(wall_rows)
        .collect::<Result<_>>()?;
    let names: Vec<String> = controllers.iter().map(|c| c.to_string()).collect();
    let mut md = String::new();
    for b in &bases {
        let s = &b.scenario;
        let mine: Vec<&Row> = rows.iter().filter(|r| r.scenario == s.name).collect();
        md += &markdown(s, &mine, &names);
        plot(out, s, &mine, &names)?;
    }
    std::fs::write(out.join("study.md"), &md)
        .with_context(|| format!("cannot write {}", out.join("study.md").display()))?;
    Ok(rows)
}

/// Appends a finished run's row to `study.csv` as it comes (a failed run has none; a
/// write that fails is found at the final flush).
fn append(csv: &Mutex<csv::Writer<std::fs::File>>, row: &Result<Row>) {
    if let Ok(r) = row {
        let mut w = csv.lock().expect("csv lock");
        let _ = w.serialize(r).and_then(|_| Ok(w.flush()?));
    }
}

fn row_of(s: &Summary, case: &str) -> Row {
    Row {
        scenario: s.scenario.clone(),
        case: case.to_string(),
        controller: s.controller.clone(),
        h_tot: s.h_tot,
        h_final: s.h_final,
        estimate_rmse: s.estimate_rmse,
        exact: s.exact,
    }
}

/// `H_tot` (and the estimate's RMSE, when there is one) per case and controller, the
/// best of each case in bold, and each controller's `H_tot` relative to its own
/// fault-free run.
pub fn markdown(s: &Scenario, rows: &[&Row], controllers: &[String]) -> String {
    let cases: Vec<&str> = {
        let mut c: Vec<&str> = Vec::new();
        for r in rows {
            if !c.contains(&r.case.as_str()) {
                c.push(&r.case);
            }
        }
        c
    };
    let find = |case: &str, c: &str| rows.iter().find(|r| r.case == case && r.controller == c);
    let mut t = format!(
        "### {} ({} agents, {} steps)\n\n`H_tot` (and, in brackets, relative to the same controller without faults)\n\n| case |",
        s.name,
        s.agents(),
        s.steps
    );
    t += &columns(controllers);
    for case in &cases {
        let best = controllers
            .iter()
            .filter_map(|c| find(case, c).map(|r| r.h_tot))
            .fold(f64::INFINITY, f64::min);
        t += &format!("| {case} |");
        for c in controllers {
            match find(case, c) {
                Some(r) => {
                    let rel = find("none", c).map_or(String::new(), |n| {
                        format!(" ({:+.1}%)", 100.0 * (r.h_tot / n.h_tot - 1.0))
                    });
                    let h = if r.h_tot == best {
                        format!("**{:.5}**", r.h_tot)
                    } else {
                        format!("{:.5}", r.h_tot)
                    };
                    t += &format!(" {h}{rel} |");
                }
                None => t += " |",
            }
        }
        t += "\n";
    }
    if rows.iter().any(|r| r.estimate_rmse.is_some()) {
        t += "\nEstimate RMSE (m)\n\n| case |";
        t += &columns(controllers);
        for case in &cases {
            t += &format!("| {case} |");
            for c in controllers {
                match find(case, c).and_then(|r| r.estimate_rmse) {
                    Some(e) => t += &format!(" {e:.4} |"),
                    None => t += " |",
                }
            }
            t += "\n";
        }
    }
    t + "\n"
}

/// The rest of a table's header after `| case |`: one column per controller.
fn columns(controllers: &[String]) -> String {
    let mut t: String = controllers.iter().map(|c| format!(" {c} |")).collect();
    t += "\n|---|";
    t += &"---:|".repeat(controllers.len());
    t + "\n"
}

/// `study-<base>-delay.svg` and `study-<base>-loss.svg`: `H_tot` against the delay
/// (steps) and the loss (%) per controller, the fault-free run at 0; and, where the
/// agents estimate the target, `study-<base>-rmse-delay.svg` and `-rmse-loss.svg`.
fn plot(out: &Path, s: &Scenario, rows: &[&Row], controllers: &[String]) -> Result<()> {
    type Metric = fn(&Row) -> Option<f64>;
    let h_tot: Metric = |r| Some(r.h_tot);
    let rmse: Metric = |r| r.estimate_rmse;
    let mut metrics = vec![("", "H_tot", h_tot)];
    if rows.iter().any(|r| r.estimate_rmse.is_some()) {
        metrics.push(("rmse-", "estimate RMSE [m]", rmse));
    }
    let mut axes = vec![("delay", "delay [steps]"), ("loss", "loss [%]")];
    if rows.iter().any(|r| r.exact.is_none()) {
        axes.push(("period", "agent period on the wall clock [dt]"));
    }
    for ((axis, label), (prefix, y_label, metric)) in axes
        .iter()
        .flat_map(|a| metrics.iter().map(move |m| (*a, *m)))
    {
        let mut cases = cases(s.agents(), s.steps);
        cases.extend(wall_cases());
        let lines: Vec<(String, Vec<(f64, f64)>)> = controllers
            .iter()
            .map(|c| {
                let mut points: Vec<(f64, f64)> = Vec::new();
                for case in &cases {
                    let x = match case.axis {
                        // Lockstep without faults is the others' origin; the wall
                        // clock's cases stand alone.
                        None if case.name == "none" && axis != "period" => 0.0,
                        Some((a, x)) if a == axis => x,
                        _ => continue,
                    };
                    let r = rows
                        .iter()
                        .find(|r| r.case == case.name && &r.controller == c);
                    if let Some(y) = r.and_then(|r| metric(r)) {
                        points.push((x, y));
                    }
                }
                (c.clone(), points)
            })
            .collect();
        let series = Series::of(&lines);
        line_plot(
            &out.join(format!("study-{}-{prefix}{axis}.svg", s.name)),
            &format!("{}: {y_label} under {axis}", s.name),
            label,
            y_label,
            &series,
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cases_are_the_studys_and_fit_a_short_run() {
        let c = cases(4, 1500);
        let names: Vec<&str> = c.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "none",
                "delay-1",
                "delay-2",
                "delay-5",
                "delay-10",
                "loss-10",
                "loss-30",
                "loss-50",
                "partition",
                "pause"
            ]
        );
        let p = &c[8].network[0];
        assert_eq!(
            (p.steps, p.from.clone(), p.to.clone()),
            ([500, 800], Some(vec![0, 1]), Some(vec![2, 3]))
        );
        assert_eq!(c[9].network[0].steps, [500, 600]);
        // A run shorter than the windows keeps them inside it.
        let short = cases(4, 120);
        assert_eq!(short[8].network[0].steps, [40, 120]);
    }
}
