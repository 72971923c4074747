//! `arena.svg` and `arena-<step>.svg`: the arena at one step of a run, drawn from its
//! folder ([`RunHistory`]) with plotters' SVG backend: the live robots' cells, each
//! robot's trail from a start marker to where it is, the target's path and position,
//! the consensus estimate with its 2-sigma ellipse, and the kills and deaths where
//! they happened. Axes in metres, one colour per robot, a legend.
//!
//! Contract: the cells are the only `<polygon>` elements of the picture, one per live
//! robot whose cell could be built (tests count them); everything else is lines,
//! circles, rectangles and text.

use crate::history::RunHistory;
use anyhow::{Result, anyhow};
use coverage_core::geom::Vec2;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::Path;

/// The colour of robot `id`: a golden-angle walk around the hue circle, so that
/// neighbouring ids differ and 64 and more stay apart.
pub fn robot_colour(id: usize) -> HSLColor {
    let hue = (id as f64 * 0.381_966_011_250_105).fract();
    let lightness = [0.42, 0.55, 0.34][id % 3];
    HSLColor(hue, 0.75, lightness)
}

/// At most this many points per drawn trail (longer ones are thinned evenly).
const TRAIL_POINTS: usize = 600;

/// The robots' ids are written beside them up to this many robots.
const LABELLED_ROBOTS: usize = 32;

/// Events drawn with a text label (the rest are marks only).
const LABELLED_EVENTS: usize = 6;

fn thinned(points: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    if points.len() <= TRAIL_POINTS {
        return points;
    }
    let stride = points.len().div_ceil(TRAIL_POINTS);
    let last = *points.last().expect("non-empty");
    let mut out: Vec<(f64, f64)> = points.into_iter().step_by(stride).collect();
    out.push(last);
    out
}

/// The 2-sigma ellipse of the covariance `(xx, xy, yy)` around `c`, as a closed path.
pub fn ellipse(c: Vec2, cov: [f64; 3], points: usize) -> Vec<(f64, f64)> {
    let [a, b, d] = cov;
    let mean = 0.5 * (a + d);
    let spread = (0.25 * (a - d) * (a - d) + b * b).sqrt();
    let (l1, l2) = ((mean + spread).max(0.0), (mean - spread).max(0.0));
    let angle = 0.5 * (2.0 * b).atan2(a - d);
    let (r1, r2) = (2.0 * l1.sqrt(), 2.0 * l2.sqrt());
    (0..=points)
        .map(|k| {
            let s = k as f64 / points as f64 * std::f64::consts::TAU;
            let (x, y) = (r1 * s.cos(), r2 * s.sin());
            (
                c.x + x * angle.cos() - y * angle.sin(),
                c.y + x * angle.sin() + y * angle.cos(),
            )
        })
        .collect()
}

/// `p` pulled within ten arena diameters of the arena: plotters maps coordinates to
/// `i32` pixels and overflows on points astronomically far out (a diverged filter's
/// ellipse); such points are off the picture either way.
fn near(a: &coverage_core::geom::Arena, (x, y): (f64, f64)) -> (f64, f64) {
    let reach = 10.0 * a.diameter();
    let clamp = |v: f64, lo: f64, hi: f64| {
        if v.is_nan() {
            lo
        } else {
            v.clamp(lo - reach, hi + reach)
        }
    };
    (clamp(x, a.xmin, a.xmax), clamp(y, a.ymin, a.ymax))
}

/// Draws step index `k` of `h` into `path`.
pub fn draw(h: &RunHistory, k: usize, path: &Path) -> Result<()> {
    let err = |e: &dyn std::fmt::Display| anyhow!("cannot draw {}: {e}", path.display());
    let a = &h.scenario.arena;
    let width = 900u32;
    let plot_w = f64::from(width - 110);
    let height = (plot_w * a.height() / a.width()) as u32 + 110;
    crate::plot::svg_file(path, (width, height), |root| draw_on(h, k, root, &err))
}

/// The picture of step index `k` of `h` on `root`.
fn draw_on(
    h: &RunHistory,
    k: usize,
    root: &DrawingArea<SVGBackend, Shift>,
    err: &dyn Fn(&dyn std::fmt::Display) -> anyhow::Error,
) -> Result<()> {
    let s = &h.steps[k];
    let a = &h.scenario.arena;
    let n = h.scenario.agents();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let live_ids: Vec<usize> = s.live.iter().map(|a| a.id).collect();
    let title = format!(
        "{}: {} at step {} (t = {:.2} s), {} of {n} robots live",
        h.scenario.name,
        h.controller,
        s.step,
        s.t,
        live_ids.len()
    );
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(50)
        .build_cartesian_2d(a.xmin..a.xmax, a.ymin..a.ymax)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("x [m]")
        .y_desc("y [m]")
        .light_line_style(WHITE)
        .bold_line_style(BLACK.mix(0.08))
        .draw()
        .map_err(|e| err(&e))?;

    // Cells, the only polygons.
    let cells = h.cells_at(k);
    for (c, cell) in cells.iter().enumerate() {
        let colour = robot_colour(cell.owner);
        let points: Vec<(f64, f64)> = cell.vertices.iter().map(|v| near(a, (v.x, v.y))).collect();
        let mut outline = points.clone();
        outline.extend(points.first().copied());
        chart
            .draw_series([Polygon::new(points, colour.mix(0.22).filled())])
            .map_err(|e| err(&e))?;
        let drawn = chart
            .draw_series([PathElement::new(outline, colour.stroke_width(1))])
            .map_err(|e| err(&e))?;
        if c == 0 {
            let live = live_ids.len();
            let label = if cells.len() == live {
                format!("cells of the {live} live robots")
            } else {
                // A site outside the arena (an edited file): said, not hidden.
                format!(
                    "cells of {} of the {live} live robots (the rest cannot be built)",
                    cells.len()
                )
            };
            drawn.label(label).legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 16, y + 5)], colour.mix(0.4).filled())
            });
        }
    }

    // Trails, from a start marker to the robot.
    for id in 0..n {
        let trail: Vec<(f64, f64)> = h.steps[..=k]
            .iter()
            .map(|st| st.positions[id])
            .filter(|p| p.x.is_finite() && p.y.is_finite())
            .map(|p| near(a, (p.x, p.y)))
            .collect();
        let Some(&start) = trail.first() else {
            continue;
        };
        let colour = robot_colour(id);
        let drawn = chart
            .draw_series([PathElement::new(thinned(trail), colour.stroke_width(1))])
            .map_err(|e| err(&e))?;
        if id == 0 {
            drawn
                .label("trails (hollow: start)")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour));
        }
        chart
            .draw_series([Circle::new(start, 3, colour.stroke_width(1))])
            .map_err(|e| err(&e))?;
    }

    // Robots where they are: filled if live, a grey cross if not.
    for id in 0..n {
        let p = s.positions[id];
        if !(p.x.is_finite() && p.y.is_finite()) {
            continue;
        }
        let p = near(a, (p.x, p.y));
        if live_ids.contains(&id) {
            let colour = robot_colour(id);
            chart
                .draw_series([Circle::new(p, 4, colour.filled())])
                .map_err(|e| err(&e))?;
            if n <= LABELLED_ROBOTS {
                chart
                    .draw_series([Text::new(
                        id.to_string(),
                        p,
                        ("sans-serif", 11).into_font().color(&BLACK),
                    )])
                    .map_err(|e| err(&e))?;
            }
        } else {
            chart
                .draw_series([Cross::new(p, 5, RGBColor(120, 120, 120).stroke_width(2))])
                .map_err(|e| err(&e))?;
        }
    }

    // The target's path and where it is.
    let target_path: Vec<(f64, f64)> = h.steps[..=k]
        .iter()
        .map(|st| near(a, (st.target.x, st.target.y)))
        .collect();
    chart
        .draw_series([DashedPathElement::new(
            thinned(target_path),
            4,
            3,
            BLACK.stroke_width(1),
        )])
        .map_err(|e| err(&e))?
        .label("target path")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK));
    chart
        .draw_series([Cross::new(
            near(a, (s.target.x, s.target.y)),
            7,
            BLACK.stroke_width(3),
        )])
        .map_err(|e| err(&e))?
        .label("target")
        .legend(|(x, y)| Cross::new((x + 8, y), 5, BLACK.stroke_width(3)));

    // The consensus filter's belief: the agents' mean estimate and covariance.
    if let Some(e) = h.mean_estimate(k) {
        let magenta = RGBColor(200, 0, 160);
        chart
            .draw_series([PathElement::new(
                ellipse(e.position, e.covariance, 64)
                    .into_iter()
                    .map(|p| near(a, p))
                    .collect::<Vec<_>>(),
                magenta.stroke_width(2),
            )])
            .map_err(|e| err(&e))?
            .label("estimate (agents' mean), 2-sigma ellipse")
            .legend(move |(x, y)| Circle::new((x + 8, y), 5, magenta.stroke_width(2)));
        chart
            .draw_series([Circle::new(
                near(a, (e.position.x, e.position.y)),
                3,
                magenta.filled(),
            )])
            .map_err(|e| err(&e))?;
    }

    // Kills and deaths where they happened.
    let red = RGBColor(210, 0, 0);
    let losses: Vec<_> = h
        .events
        .iter()
        .filter(|e| e.step <= s.step && matches!(e.event.as_str(), "kill" | "dead"))
        .collect();
    for (m, e) in losses.iter().enumerate() {
        let Some(p) = h
            .steps
            .get(e.step)
            .map(|st| st.positions[e.agent])
            .filter(|p| p.x.is_finite() && p.y.is_finite())
        else {
            continue;
        };
        let p = near(a, (p.x, p.y));
        let drawn = chart
            .draw_series([Cross::new(p, 6, red.stroke_width(2))])
            .map_err(|e| err(&e))?;
        if m == 0 {
            drawn
                .label(format!("{} kills and deaths", losses.len()))
                .legend(move |(x, y)| Cross::new((x + 8, y), 5, red.stroke_width(2)));
        }
        if m < LABELLED_EVENTS {
            chart
                .draw_series([Text::new(
                    format!("{} {} @{}", e.event, e.agent, e.step),
                    p,
                    ("sans-serif", 12).into_font().color(&red),
                )])
                .map_err(|e| err(&e))?;
        }
    }

    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.5))
        .label_font(("sans-serif", 12))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ellipse_has_the_covariance_axes() {
        // Axis-aligned: variances 4 and 1 give 2-sigma radii 4 and 2.
        let e = ellipse(Vec2::new(1.0, -1.0), [4.0, 0.0, 1.0], 4);
        let near = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).abs() + (a.1 - b.1).abs() < 1e-12;
        assert!(near(e[0], (5.0, -1.0)), "{:?}", e[0]);
        assert!(near(e[1], (1.0, 1.0)), "{:?}", e[1]);
        // Rotated 45 degrees: the long axis along (1, 1).
        let r = ellipse(Vec2::zeros(), [2.5, 1.5, 2.5], 8);
        let long = (r[0].0.powi(2) + r[0].1.powi(2)).sqrt();
        assert!((long - 4.0).abs() < 1e-12 && (r[0].0 - r[0].1).abs() < 1e-12);
    }

    #[test]
    fn robot_colours_stay_apart() {
        let hues: Vec<f64> = (0..64).map(|i| robot_colour(i).0).collect();
        for i in 0..64 {
            for j in i + 1..64 {
                let d = (hues[i] - hues[j]).abs();
                let gap = d.min(1.0 - d);
                // Same hue only with a different lightness.
                assert!(gap > 0.004 || i % 3 != j % 3, "{i} and {j}");
            }
        }
    }
}
