//! `coordinator view RUN`: `RUN/view.html`, one self-contained page (no network, no
//! external script) that plays the run: cells, robots, trails, target, estimate,
//! links under a radio radius, kills and restarts on a timeline, H(t) with a cursor.
//! With `--at STEP[,STEP...]`, the arena at those steps as `RUN/arena-<step>.svg`
//! instead ([`crate::arena_svg`]).
//!
//! Contract of the page's data (the JSON that replaces the template's
//! `/*RUN_DATA*/null`): at most [`MAX_FRAMES`] frames, evenly spaced steps from the
//! first to the last; positions, cells and the target in integer millimetres
//! (`scale` = 1000); the cells rebuilt with the agents' own code
//! ([`RunHistory::cells_at`]), one per live robot (empty when it cannot be built);
//! the cost curve at every step up to [`MAX_COST_POINTS`] (evenly spread beyond); no
//! `<` anywhere in the data, so nothing in it can end or confuse the script.

use crate::history::RunHistory;
use anyhow::{Context, Result};
use coverage_core::discovery::Discovery;
use coverage_core::geom::Vec2;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The player, with its data placeholder.
const TEMPLATE: &str = include_str!("view/player.html");
const PLACEHOLDER: &str = "/*RUN_DATA*/null";

/// Frames embedded in the page (a longer run is decimated evenly).
pub const MAX_FRAMES: usize = 600;
/// Points of the embedded cost curve.
pub const MAX_COST_POINTS: usize = 4000;
/// Millimetres: positions are embedded as integers of 1/SCALE m.
const SCALE: f64 = 1000.0;

#[derive(Serialize)]
struct PageData<'a> {
    scenario: &'a str,
    controller: &'a str,
    arena: [f64; 4],
    dt: f64,
    agents: usize,
    radius: Option<f64>,
    scale: f64,
    frames: Vec<Frame>,
    cost: Vec<[f64; 2]>,
    events: Vec<PageEvent<'a>>,
}

#[derive(Serialize)]
struct Frame {
    step: usize,
    t: f64,
    cost: Option<f64>,
    target: [i64; 2],
    positions: Vec<i64>,
    alive: Vec<usize>,
    cells: Vec<Vec<i64>>,
    estimate: Option<PageEstimate>,
}

#[derive(Serialize)]
struct PageEstimate {
    mean: [f64; 2],
    cov: [f64; 3],
}

#[derive(Serialize)]
struct PageEvent<'a> {
    step: usize,
    t: f64,
    kind: &'a str,
    agent: usize,
}

fn mm(v: f64) -> i64 {
    (v * SCALE).round() as i64
}

/// `count` indices evenly spread over `0..len`, the first and the last included.
pub fn spread(len: usize, count: usize) -> Vec<usize> {
    if len <= count {
        return (0..len).collect();
    }
    let last = (len - 1) as f64;
    let mut out: Vec<usize> = (0..count)
        .map(|k| (k as f64 * last / (count - 1) as f64).round() as usize)
        .collect();
    out.dedup();
    out
}

/// Writes what `coordinator view` was asked for into `dir`; returns the files.
pub fn view(dir: &Path, at: &[usize]) -> Result<Vec<PathBuf>> {
    let h = RunHistory::load(dir)?;
    if h.steps.is_empty() {
        anyhow::bail!("{}: the run has no step yet", dir.display());
    }
    if at.is_empty() {
        let path = dir.join("view.html");
        write_page(&h, &path)?;
        return Ok(vec![path]);
    }
    let mut written = Vec::new();
    for &step in at {
        let k = h.index_of(step)?;
        let path = dir.join(format!("arena-{step}.svg"));
        crate::arena_svg::draw(&h, k, &path)?;
        written.push(path);
    }
    Ok(written)
}

/// The page's data for `h`.
fn page_data(h: &RunHistory) -> PageData<'_> {
    let last_known = |id: usize, upto: usize| -> Vec2 {
        h.steps[..=upto]
            .iter()
            .rev()
            .map(|s| s.positions[id])
            .find(|p| p.x.is_finite() && p.y.is_finite())
            .unwrap_or_else(Vec2::zeros)
    };
    let frames = spread(h.steps.len(), MAX_FRAMES)
        .into_iter()
        .map(|k| {
            let s = &h.steps[k];
            let positions = (0..h.scenario.agents())
                .flat_map(|id| {
                    let p = last_known(id, k);
                    [mm(p.x), mm(p.y)]
                })
                .collect();
            let built = h.cells_at(k);
            // One polygon per live robot, empty for a cell that cannot be built.
            let cells = s
                .live
                .iter()
                .map(|a| {
                    built
                        .iter()
                        .find(|c| c.owner == a.id)
                        .map_or_else(Vec::new, |c| {
                            c.vertices.iter().flat_map(|v| [mm(v.x), mm(v.y)]).collect()
                        })
                })
                .collect();
            Frame {
                step: s.step,
                t: s.t,
                cost: s.cost,
                target: [mm(s.target.x), mm(s.target.y)],
                positions,
                alive: s.live.iter().map(|a| a.id).collect(),
                cells,
                estimate: h.mean_estimate(k).map(|e| PageEstimate {
                    mean: [e.position.x, e.position.y],
                    cov: e.covariance,
                }),
            }
        })
        .collect();
    let cost = spread(h.steps.len(), MAX_COST_POINTS)
        .into_iter()
        .filter_map(|k| h.steps[k].cost.map(|c| [h.steps[k].t, c]))
        .collect();
    let a = &h.scenario.arena;
    PageData {
        scenario: &h.scenario.name,
        controller: &h.controller,
        arena: [a.xmin, a.xmax, a.ymin, a.ymax],
        dt: h.scenario.dt,
        agents: h.scenario.agents(),
        radius: match h.scenario.discovery {
            Discovery::Radius(r) => Some(r),
            _ => None,
        },
        scale: SCALE,
        frames,
        cost,
        events: h
            .events
            .iter()
            .map(|e| PageEvent {
                step: e.step,
                t: e.t,
                kind: &e.event,
                agent: e.agent,
            })
            .collect(),
    }
}

/// The page for `h` at `path`.
fn write_page(h: &RunHistory, path: &Path) -> Result<()> {
    let json = serde_json::to_string(&page_data(h)).context("cannot encode the run")?;
    // Inside a <script>, no `<` at all (`</script`, `<!--`): JSON strings may spell it
    // `\u003c`, and JSON has no `<` outside strings.
    let json = json.replace('<', "\\u003c");
    let page = TEMPLATE.replacen(PLACEHOLDER, &json, 1);
    crate::output::write_atomically(path, page.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_spread_from_first_to_last() {
        assert_eq!(spread(3, 10), vec![0, 1, 2]);
        let s = spread(1501, 600);
        assert_eq!((s[0], *s.last().unwrap(), s.len()), (0, 1500, 600));
        assert!(s.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn the_template_has_one_placeholder() {
        assert_eq!(TEMPLATE.matches(PLACEHOLDER).count(), 1);
    }
}
