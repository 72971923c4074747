//! `coordinator export RUN --mcap FILE`: the run as an MCAP recording that Foxglove
//! opens and plots. JSON messages (`json` encoding, `jsonschema` schemas), stamped
//! with the run's clock (`t = step dt`, in ns from 0) as both log and publish time,
//! written in time order:
//!
//! | topic | schema | one message per |
//! |---|---|---|
//! | `/scene` | `foxglove.SceneUpdate` | frame (at most [`MAX_FRAMES`], evenly spread): the arena, the cells, the robots, the target, the estimate and its 2-sigma ellipse |
//! | `/cost` | `coverage.Cost` | step (`costs.csv`) |
//! | `/agents` | `coverage.AgentState` | agent and step (`agents.csv`) |
//! | `/traffic` | `coverage.Traffic` | agent and step (`traffic.csv`, distributed runs) |
//! | `/events` | `coverage.Event` | event (`events.csv`) |
//!
//! The per-step topics carry every column of their CSV file, numbers as numbers and
//! empty cells as `null`; their schemas name the columns. The file has MCAP's summary
//! section with its statistics. The `foxglove.SceneUpdate` schema here states the
//! fields this recording uses, under the name Foxglove recognises.

use crate::history::RunHistory;
use crate::view::spread;
use anyhow::{Context, Result};
use coverage_core::geom::Vec2;
use serde_json::{Map, Value, json};
use std::collections::BTreeMap;
use std::path::Path;

/// Scene frames written (a longer run is decimated evenly, as in `view.html`).
pub const MAX_FRAMES: usize = crate::view::MAX_FRAMES;

/// The JSON schema of the `foxglove.SceneUpdate` messages written here.
fn scene_schema() -> Value {
    let num = json!({"type": "number"});
    let vec3 = json!({"type": "object", "properties": {"x": num, "y": num, "z": num}});
    let quat = json!({"type": "object", "properties": {"x": num, "y": num, "z": num, "w": num}});
    let pose = json!({"type": "object", "properties": {"position": vec3, "orientation": quat}});
    let color = json!({"type": "object", "properties": {"r": num, "g": num, "b": num, "a": num}});
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let sphere =
        json!({"type": "object", "properties": {"pose": pose, "size": vec3, "color": color}});
    let line = json!({"type": "object", "properties": {
        "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
        "pose": pose, "thickness": num, "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": vec3}, "color": color,
        "colors": {"type": "array", "items": color},
        "indices": {"type": "array", "items": {"type": "integer"}}}});
    let text = json!({"type": "object", "properties": {
        "pose": pose, "billboard": {"type": "boolean"}, "font_size": num,
        "scale_invariant": {"type": "boolean"}, "color": color, "text": {"type": "string"}}});
    let entity = json!({"type": "object", "properties": {
        "timestamp": time, "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": time, "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": {"type": "object", "properties": {"key": {"type": "string"}, "value": {"type": "string"}}}},
        "spheres": {"type": "array", "items": sphere},
        "lines": {"type": "array", "items": line},
        "texts": {"type": "array", "items": text}}});
    json!({
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities of a 3D scene",
        "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": time, "type": {"type": "integer"}, "id": {"type": "string"}}}},
            "entities": {"type": "array", "items": entity}
        }
    })
}

/// A schema for rows of a CSV file with columns `header`.
fn row_schema(title: &str, header: &[String]) -> Value {
    let properties: Map<String, Value> = header
        .iter()
        .map(|h| {
            (
                h.clone(),
                json!({"type": ["number", "boolean", "string", "null"]}),
            )
        })
        .collect();
    json!({"title": title, "type": "object", "properties": properties})
}

/// A CSV cell as JSON: a number, a boolean, `null` when empty, else the text.
fn cell_value(s: &str) -> Value {
    if s.is_empty() {
        return Value::Null;
    }
    if let Ok(i) = s.parse::<i64>() {
        return Value::from(i);
    }
    if let Ok(x) = s.parse::<f64>() {
        return serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number);
    }
    match s {
        "true" => Value::Bool(true),
        "false" => Value::Bool(false),
        _ => Value::String(s.to_string()),
    }
}

/// The rows of `dir/name` as JSON objects grouped by their `step` column (rows of a
/// step that the run did not complete are dropped), and the header. `None` if the
/// run has no such file.
fn rows_by_step(dir: &Path, name: &str, steps: usize) -> Result<Option<StepRows>> {
    let path = dir.join(name);
    if !path.exists() {
        return Ok(None);
    }
    let mut reader = crate::history::csv_reader(&path)?;
    let header: Vec<String> = reader
        .headers()
        .with_context(|| format!("{}: no header", path.display()))?
        .iter()
        .map(str::to_string)
        .collect();
    let step_col = header
        .iter()
        .position(|h| h == "step")
        .with_context(|| format!("{}: no `step` column", path.display()))?;
    let mut by_step: Vec<Vec<Value>> = vec![Vec::new(); steps];
    for (k, record) in reader.records().enumerate() {
        let record = record.with_context(|| format!("{}: row {}", path.display(), k + 2))?;
        let step: usize = record
            .get(step_col)
            .and_then(|s| s.parse().ok())
            .with_context(|| format!("{}: row {}: no step number", path.display(), k + 2))?;
        if let Some(slot) = by_step.get_mut(step) {
            let object: Map<String, Value> = header
                .iter()
                .cloned()
                .zip(record.iter().map(cell_value))
                .collect();
            slot.push(Value::Object(object));
        }
    }
    Ok(Some(StepRows { header, by_step }))
}

struct StepRows {
    header: Vec<String>,
    by_step: Vec<Vec<Value>>,
}

fn point(p: Vec2) -> Value {
    json!({"x": p.x, "y": p.y, "z": 0.0})
}

fn pose_at(p: Vec2) -> Value {
    json!({"position": point(p), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
}

fn colour(id: usize, alpha: f64) -> Value {
    let HslRgb(r, g, b) = hsl_rgb(crate::arena_svg::robot_colour(id));
    json!({"r": r, "g": g, "b": b, "a": alpha})
}

struct HslRgb(f64, f64, f64);

/// RGB in [0, 1] of a plotters HSL colour (through its 8-bit RGB).
fn hsl_rgb(c: plotters::style::HSLColor) -> HslRgb {
    use plotters::style::Color;
    let (r, g, b) = c.to_backend_color().rgb;
    HslRgb(
        f64::from(r) / 255.0,
        f64::from(g) / 255.0,
        f64::from(b) / 255.0,
    )
}

fn time_of(t: f64) -> (u64, Value) {
    let ns = (t.max(0.0) * 1e9).round() as u64;
    (
        ns,
        json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000}),
    )
}

/// The scene at step index `k` of `h`.
fn scene(h: &RunHistory, k: usize) -> Value {
    let s = &h.steps[k];
    let (_, stamp) = time_of(s.t);
    let a = &h.scenario.arena;
    let entity = |id: &str, extra: Value| {
        let mut e = json!({"timestamp": stamp, "frame_id": "arena", "id": id,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false, "metadata": []});
        if let (Value::Object(m), Value::Object(x)) = (&mut e, extra) {
            m.extend(x);
        }
        e
    };
    let line = |kind: u8, points: Vec<Value>, thickness: f64, color: Value| {
        json!({"type": kind, "pose": pose_at(Vec2::zeros()), "thickness": thickness,
            "scale_invariant": true, "points": points, "color": color,
            "colors": [], "indices": []})
    };
    let black = json!({"r": 0.0, "g": 0.0, "b": 0.0, "a": 1.0});
    let corners = [
        Vec2::new(a.xmin, a.ymin),
        Vec2::new(a.xmax, a.ymin),
        Vec2::new(a.xmax, a.ymax),
        Vec2::new(a.xmin, a.ymax),
    ];
    let mut entities = vec![entity(
        "arena",
        json!({"lines": [line(1, corners.iter().map(|&c| point(c)).collect(), 2.0, black.clone())]}),
    )];
    let cells: Vec<Value> = h
        .cells_at(k)
        .iter()
        .map(|c| {
            line(
                1,
                c.vertices.iter().map(|&v| point(v)).collect(),
                1.5,
                colour(c.owner, 1.0),
            )
        })
        .collect();
    entities.push(entity("cells", json!({"lines": cells})));
    // Sizes follow the arena, so a large one shows its robots.
    let d = 0.02 * a.diameter();
    let placed: Vec<usize> = s
        .live
        .iter()
        .map(|r| r.id)
        .filter(|&id| s.positions[id].x.is_finite() && s.positions[id].y.is_finite())
        .collect();
    let robots: Vec<Value> = placed
        .iter()
        .map(|id| json!({"pose": pose_at(s.positions[*id]), "size": {"x": d, "y": d, "z": d}, "color": colour(*id, 1.0)}))
        .collect();
    let labels: Vec<Value> = placed
        .iter()
        .map(|id| {
            json!({"pose": pose_at(s.positions[*id] + Vec2::new(0.0, d)), "billboard": true,
            "font_size": 12.0, "scale_invariant": true, "color": black, "text": id.to_string()})
        })
        .collect();
    entities.push(entity(
        "robots",
        json!({"spheres": robots, "texts": labels}),
    ));
    entities.push(entity(
        "target",
        json!({"spheres": [{"pose": pose_at(s.target), "size": {"x": 1.3 * d, "y": 1.3 * d, "z": 1.3 * d}, "color": black}]}),
    ));
    let mut deletions = Vec::new();
    if let Some(e) = h.mean_estimate(k) {
        let magenta = json!({"r": 0.78, "g": 0.0, "b": 0.63, "a": 1.0});
        let ring: Vec<Value> = crate::arena_svg::ellipse(e.position, e.covariance, 48)
            .into_iter()
            .map(|(x, y)| point(Vec2::new(x, y)))
            .collect();
        entities.push(entity(
            "estimate",
            json!({"spheres": [{"pose": pose_at(e.position), "size": {"x": 0.6 * d, "y": 0.6 * d, "z": 0.6 * d}, "color": magenta}],
                "lines": [line(0, ring, 2.0, magenta.clone())]}),
        ));
    } else {
        // No estimate now (no live agent estimates): the last one goes.
        deletions.push(json!({"timestamp": stamp, "type": 0, "id": "estimate"}));
    }
    json!({"deletions": deletions, "entities": entities})
}

/// Writes the recording of the run in `dir` to `file`; returns a one-line account.
pub fn export(dir: &Path, file: &Path) -> Result<String> {
    let h = RunHistory::load(dir)?;
    let steps = h.steps.len();
    // (topic, schema, file) of the per-row channels.
    const TABLES: [(&str, &str, &str); 4] = [
        ("/cost", "coverage.Cost", "costs.csv"),
        ("/agents", "coverage.AgentState", "agents.csv"),
        ("/traffic", "coverage.Traffic", "traffic.csv"),
        ("/events", "coverage.Event", "events.csv"),
    ];
    let mut tables = Vec::new();
    for (topic, schema, name) in TABLES {
        tables.push((topic, schema, name, rows_by_step(dir, name, steps)?));
    }
    let tmp = file.with_extension("mcap.tmp");
    let out =
        std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let mut buf = std::io::BufWriter::new(out);
    // Whole or not at all: a failed write or flush (a full disk) removes the temporary.
    let written = record(&h, &tables, &mut buf, file).and_then(|m| {
        use std::io::Write;
        buf.flush()
            .and_then(|()| buf.get_ref().sync_all())
            .and_then(|()| std::fs::rename(&tmp, file))
            .with_context(|| format!("cannot write {}", file.display()))?;
        Ok(m)
    });
    let (messages, channels) = match written {
        Ok(m) => m,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    let bytes = std::fs::metadata(file).map_or(0, |m| m.len());
    Ok(format!(
        "{}: {messages} messages on {} channels, {steps} steps, {:.1} MB",
        file.display(),
        channels,
        bytes as f64 / 1e6
    ))
}

/// The recording of `h` with the per-row `tables` into `out`; returns the messages
/// and channels written. `file` names the recording in errors.
fn record(
    h: &RunHistory,
    tables: &[(&str, &str, &str, Option<StepRows>)],
    out: &mut std::io::BufWriter<std::fs::File>,
    file: &Path,
) -> Result<(usize, usize)> {
    let steps = h.steps.len();
    let fail = |e: mcap::McapError| anyhow::anyhow!("{}: {e}", file.display());
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .library(concat!("coverage-coordinator ", env!("CARGO_PKG_VERSION")))
        .create(out)
        .map_err(fail)?;
    let no_metadata = BTreeMap::new();
    let scene_schema_id = w
        .add_schema(
            "foxglove.SceneUpdate",
            "jsonschema",
            scene_schema().to_string().as_bytes(),
        )
        .map_err(fail)?;
    let scene_channel = w
        .add_channel(scene_schema_id, "/scene", "json", &no_metadata)
        .map_err(fail)?;
    let mut channels = Vec::new();
    for (topic, schema, name, rows) in tables {
        if let Some(rows) = rows {
            let source = BTreeMap::from([("source".to_string(), name.to_string())]);
            let id = w
                .add_schema(
                    schema,
                    "jsonschema",
                    row_schema(schema, &rows.header).to_string().as_bytes(),
                )
                .map_err(fail)?;
            channels.push((
                w.add_channel(id, topic, "json", &source).map_err(fail)?,
                rows,
            ));
        }
    }
    let frames = spread(steps, MAX_FRAMES);
    let mut frames = frames.iter().peekable();
    let mut sequence = BTreeMap::<u16, u32>::new();
    let mut write = |w: &mut mcap::Writer<_>, channel_id: u16, ns: u64, body: &Value| {
        let seq = sequence.entry(channel_id).or_insert(0);
        *seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: *seq,
            log_time: ns,
            publish_time: ns,
        };
        w.write_to_known_channel(&header, body.to_string().as_bytes())
    };
    let mut messages = 0usize;
    for k in 0..steps {
        let (ns, _) = time_of(h.steps[k].t);
        if frames.peek() == Some(&&k) {
            frames.next();
            write(&mut w, scene_channel, ns, &scene(h, k)).map_err(fail)?;
            messages += 1;
        }
        for (id, rows) in &channels {
            for row in &rows.by_step[k] {
                write(&mut w, *id, ns, row).map_err(fail)?;
                messages += 1;
            }
        }
    }
    w.finish().map_err(fail)?;
    Ok((messages, channels.len() + 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_cells_become_typed_json() {
        assert_eq!(cell_value(""), Value::Null);
        assert_eq!(cell_value("12"), json!(12));
        assert_eq!(cell_value("0.5"), json!(0.5));
        assert_eq!(cell_value("1e-3"), json!(0.001));
        assert_eq!(cell_value("true"), json!(true));
        assert_eq!(cell_value("kill"), json!("kill"));
    }

    #[test]
    fn stamps_split_into_seconds_and_nanoseconds() {
        let (ns, v) = time_of(3.3);
        assert_eq!(ns, 3_300_000_000);
        assert_eq!(v, json!({"sec": 3, "nsec": 300_000_000}));
    }
}
