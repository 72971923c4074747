//! SVG line plots of H(t) (and other per-step series), with plotters' SVG backend.
//!
//! Readable whatever the run did: event marks are thin vertical lines, labelled only
//! for the first [`LABELLED_MARKS`] that do not crowd each other (the legend counts
//! them all); a series spanning more than [`LOG_SPAN`] (max over min of its positive
//! values) is drawn on a log scale, said in the axis label, so one spike does not
//! flatten the rest (any value at or below zero keeps the linear scale); windows (a
//! sensor blackout) are shaded and named in the legend. Files are written whole or
//! not at all ([`svg_file`]).

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;
use std::path::Path;

/// One named line.
pub struct Series<'a> {
    pub label: &'a str,
    pub points: &'a [(f64, f64)],
}

impl<'a> Series<'a> {
    /// The series of named point lists, borrowed.
    pub fn of(lines: &'a [(String, Vec<(f64, f64)>)]) -> Vec<Series<'a>> {
        lines
            .iter()
            .map(|(l, p)| Series {
                label: l,
                points: p,
            })
            .collect()
    }
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// A vertical line across the plot at `x` (a kill, a restart), labelled.
pub struct Mark<'a> {
    pub x: f64,
    pub label: &'a str,
}

/// A shaded span `[x0, x1]` of the x axis (a blackout), named in the legend.
pub struct Shade<'a> {
    pub x0: f64,
    pub x1: f64,
    pub label: &'a str,
}

/// Marks with a text label, at most (the rest are lines only).
pub const LABELLED_MARKS: usize = 6;
/// A positive series spanning more than this ratio is drawn on a log scale.
pub const LOG_SPAN: f64 = 100.0;
/// Labelled marks stay at least this many pixels apart (in their row).
const LABEL_GAP_PX: f64 = 70.0;

const WIDTH: u32 = 900;
const HEIGHT: u32 = 520;
const Y_LABEL_AREA: u32 = 70;
const MARGIN: u32 = 12;

/// Draws `series` into an SVG file at `path`.
pub fn line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()> {
    marked_plot(path, title, x_label, y_label, series, &[], &[])
}

/// Whether the finite positive values of `ys` span more than [`LOG_SPAN`] and none is
/// zero or negative.
pub fn wants_log_scale(ys: impl Iterator<Item = f64>) -> bool {
    let (mut lo, mut hi, mut any) = (f64::MAX, f64::MIN, false);
    for y in ys.filter(|y| y.is_finite()) {
        if y <= 0.0 {
            return false;
        }
        (lo, hi, any) = (lo.min(y), hi.max(y), true);
    }
    any && hi / lo > LOG_SPAN
}

/// Which marks get a label: the first [`LABELLED_MARKS`] that keep
/// [`LABEL_GAP_PX`] from the last label in the same one of two rows. `px` maps x to
/// pixels. Returns the row (0 or 1) of each labelled mark, `None` for the others.
pub fn label_rows(xs: &[f64], px: impl Fn(f64) -> f64) -> Vec<Option<usize>> {
    let mut last = [f64::NEG_INFINITY; 2];
    let mut labelled = 0;
    xs.iter()
        .map(|&x| {
            if labelled >= LABELLED_MARKS {
                return None;
            }
            let p = px(x);
            let row = (0..2).find(|&r| p - last[r] >= LABEL_GAP_PX)?;
            last[row] = p;
            labelled += 1;
            Some(row)
        })
        .collect()
}

/// [`line_plot`] with vertical marks and shaded spans.
pub fn marked_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    marks: &[Mark],
    shades: &[Shade],
) -> Result<()> {
    let err = |e: &dyn std::fmt::Display| anyhow!("cannot draw {}: {e}", path.display());
    let all = || {
        series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|p| p.0.is_finite() && p.1.is_finite())
    };
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in all() {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 <= 0.0 {
        x1 = x0 + 1.0;
    }
    let plot = Plot {
        title,
        x_label,
        series,
        marks,
        shades,
        x: (x0, x1),
    };
    let log = wants_log_scale(all().map(|p| p.1));
    svg_file(path, (WIDTH, HEIGHT), |root| {
        root.fill(&WHITE).map_err(|e| err(&e))?;
        if log {
            let (lo, hi) = (y0 / 1.5, y1 * 1.5);
            let y_label = format!("{y_label} (log scale)");
            plot.draw(root, (lo..hi).log_scale(), &y_label, (lo, hi))
        } else {
            let pad = ((y1 - y0) * 0.05).max(1e-12);
            let (lo, hi) = ((y0 - pad).min(0.0f64.max(y0 - pad)), y1 + pad);
            plot.draw(root, lo..hi, y_label, (lo, hi))
        }
        .map_err(|e| err(&e))
    })
}

/// An SVG picture of `size` drawn by `draw`, written to `path` whole or not at all.
pub fn svg_file(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> Result<()>,
) -> Result<()> {
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
        draw(&root)?;
        root.present()
            .map_err(|e| anyhow!("cannot draw {}: {e}", path.display()))?;
    }
    crate::output::write_atomically(path, text.as_bytes())
}

struct Plot<'a> {
    title: &'a str,
    x_label: &'a str,
    series: &'a [Series<'a>],
    marks: &'a [Mark<'a>],
    shades: &'a [Shade<'a>],
    x: (f64, f64),
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

impl Plot<'_> {
    /// The chart on `root` with y axis `y` (linear or log) spanning `(lo, hi)`.
    fn draw<Y>(
        &self,
        root: &DrawingArea<SVGBackend, Shift>,
        y: Y,
        y_label: &str,
        (lo, hi): (f64, f64),
    ) -> DrawResult
    where
        Y: AsRangedCoord<Value = f64>,
        Y::CoordDescType: ValueFormatter<f64>,
    {
        let (x0, x1) = self.x;
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, ("sans-serif", 22))
            .margin(MARGIN)
            .x_label_area_size(40)
            .y_label_area_size(Y_LABEL_AREA)
            .build_cartesian_2d(x0..x1, y)?;
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .y_desc(y_label)
            .draw()?;
        // Only what lies on the x axis (a window may reach past the run's end).
        let shades = self.shades.iter().filter_map(|s| {
            let (a, b) = (s.x0.max(x0), s.x1.min(x1));
            (a < b).then_some((a, b, s.label))
        });
        for (k, (a, b, label)) in shades.enumerate() {
            let grey = RGBColor(120, 120, 120);
            let drawn =
                chart.draw_series([Rectangle::new([(a, lo), (b, hi)], grey.mix(0.18).filled())])?;
            if k == 0 {
                drawn.label(label).legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 20, y + 5)], grey.mix(0.3).filled())
                });
            }
        }
        for (k, s) in self.series.iter().enumerate() {
            let color = PALETTE[k % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(
                    s.points.iter().copied(),
                    color.stroke_width(2),
                ))?
                .label(s.label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        let red = RGBColor(200, 0, 0);
        let plot_px = f64::from(WIDTH - 2 * MARGIN - Y_LABEL_AREA);
        let marks: Vec<&Mark> = self
            .marks
            .iter()
            .filter(|m| m.x >= x0 && m.x <= x1)
            .collect();
        let xs: Vec<f64> = marks.iter().map(|m| m.x).collect();
        let rows = label_rows(&xs, |x| (x - x0) / (x1 - x0) * plot_px);
        // Label rows sit near the top, as fractions of the y span in pixels.
        let (_, top) = chart.backend_coord(&(x0, hi));
        let (_, bottom) = chart.backend_coord(&(x0, lo));
        let row_at = |row: usize| top + ((bottom - top) as f64 * (0.03 + 0.05 * row as f64)) as i32;
        for (k, (m, row)) in marks.iter().zip(&rows).enumerate() {
            let drawn = chart.draw_series([PathElement::new(
                vec![(m.x, lo), (m.x, hi)],
                red.mix(0.45).stroke_width(1),
            )])?;
            if k == 0 {
                let count = marks.len();
                let labelled = rows.iter().flatten().count();
                let name = if labelled < count {
                    format!("{count} events ({labelled} labelled)")
                } else {
                    format!("{count} events")
                };
                drawn.label(name).legend(move |(x, y)| {
                    PathElement::new(vec![(x + 10, y - 6), (x + 10, y + 6)], red)
                });
            }
            if let Some(row) = row {
                let (px, _) = chart.backend_coord(&(m.x, lo));
                root.draw(&Text::new(
                    m.label.to_string(),
                    (px + 3, row_at(*row)),
                    ("sans-serif", 12).into_font().color(&red),
                ))?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_skip_crowded_marks_and_stop_after_a_few() {
        // Pixels = x: marks 10 px apart crowd; two rows take the first two.
        let rows = label_rows(&[0.0, 10.0, 20.0, 100.0, 105.0], |x| x);
        assert_eq!(rows, vec![Some(0), Some(1), None, Some(0), Some(1)]);
        let many: Vec<f64> = (0..40).map(|k| k as f64 * 100.0).collect();
        let rows = label_rows(&many, |x| x);
        assert_eq!(rows.iter().flatten().count(), LABELLED_MARKS);
        assert!(rows[LABELLED_MARKS..].iter().all(Option::is_none));
    }

    #[test]
    fn a_log_scale_only_for_positive_series_spanning_decades() {
        assert!(wants_log_scale([0.01, 0.5, 1.4].into_iter()));
        assert!(!wants_log_scale([0.05, 0.5, 1.4].into_iter()));
        assert!(!wants_log_scale([0.0, 0.5, 1.4e3].into_iter()));
        assert!(!wants_log_scale(std::iter::empty()));
    }

    #[test]
    fn a_plot_with_many_marks_a_spike_and_a_shade_is_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.svg");
        let points: Vec<(f64, f64)> = (0..200)
            .map(|k| (k as f64, if k == 50 { 1.4 } else { 0.01 + k as f64 * 1e-5 }))
            .collect();
        let labels: Vec<String> = (0..30).map(|k| format!("kill {k}")).collect();
        let marks: Vec<Mark> = labels
            .iter()
            .enumerate()
            .map(|(k, l)| Mark {
                x: k as f64 * 6.0,
                label: l,
            })
            .collect();
        // The second window reaches far past the end, the third lies beyond it.
        let shade = [
            Shade {
                x0: 20.0,
                x1: 60.0,
                label: "blackout",
            },
            Shade {
                x0: 150.0,
                x1: 9.2e18,
                label: "blackout",
            },
            Shade {
                x0: 1e6,
                x1: 2e6,
                label: "blackout",
            },
        ];
        let series = [Series {
            label: "H",
            points: &points,
        }];
        marked_plot(&path, "t", "x", "H", &series, &marks, &shade).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.contains("H (log scale)"));
        assert!(svg.contains("30 events (6 labelled)") && svg.contains("blackout"));
        // plotters writes a text's content on a line of its own.
        let labels_drawn = svg
            .lines()
            .filter(|l| l.trim().starts_with("kill "))
            .count();
        assert_eq!(labels_drawn, LABELLED_MARKS);
    }
}
