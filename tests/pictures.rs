//! End to end: the pictures of a run. `arena.svg` (every run) and `view --at` hold
//! one cell polygon per live robot; `view.html` plays in a real headless Chromium
//! without an error; `export --mcap` writes a recording the `mcap` crate reads back
//! with the channels, schemas, counts and time order it promises.

use coverage_e2e::{coordinator, coordinator_ok, read_csv, write_edited};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

const DEADLINE: Duration = Duration::from_secs(120);

fn short_copy(dir: &Path, name: &str, from: &str, to: &str) -> PathBuf {
    write_edited(dir.join(name), name, |text| {
        assert!(text.contains(from), "{name} has no `{from}`");
        text.replace(from, to)
    })
}

fn ok(args: &[&str]) -> String {
    let o = coordinator(args, "", DEADLINE);
    assert!(
        o.status.success(),
        "coordinator {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The `<polygon>` elements of the SVG file at `path` (which must parse as XML).
fn polygons(path: &Path) -> usize {
    let text = std::fs::read_to_string(path).unwrap();
    let doc = roxmltree::Document::parse(&text)
        .unwrap_or_else(|e| panic!("{}: not XML: {e}", path.display()));
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    doc.descendants()
        .filter(|n| n.tag_name().name() == "polygon")
        .count()
}

/// Robots that reported at `step` (agents.csv rows of that step).
fn live_at(dir: &Path, step: usize) -> usize {
    let (h, rows) = read_csv(&dir.join("agents.csv"));
    let col = h.iter().position(|c| c == "step").unwrap();
    rows.iter().filter(|r| r[col] == step.to_string()).count()
}

/// `faults-kill-restart` (agent 4 of 6 killed at step 400, restarted at 700) cut to
/// `steps`, simulated in `dir/run`.
fn kill_restart_run(dir: &Path, steps: usize) -> PathBuf {
    let s = short_copy(
        dir,
        "faults-kill-restart.toml",
        "steps = 1200",
        &format!("steps = {steps}"),
    );
    let out = dir.join("run");
    coordinator_ok("simulate", &s, None, &out);
    out
}

#[test]
fn arena_pictures_hold_one_cell_per_live_robot_before_and_after_a_kill() {
    let tmp = tempfile::tempdir().unwrap();
    let out = kill_restart_run(tmp.path(), 720);
    let last = live_at(&out, 719);
    assert_eq!(last, 6);
    assert_eq!(polygons(&out.join("arena.svg")), last);

    let listed = ok(&["view", out.to_str().unwrap(), "--at", "399,400,500,720"]);
    assert_eq!(listed.lines().count(), 4, "{listed}");
    for (step, live) in [(399, 6), (400, 5), (500, 5)] {
        assert_eq!(live_at(&out, step), live, "step {step}");
        let svg = out.join(format!("arena-{step}.svg"));
        assert_eq!(polygons(&svg), live, "{}", svg.display());
    }
    // The final state (step 720) keeps the last step's robots.
    assert_eq!(polygons(&out.join("arena-720.svg")), 6);
    // A kill is marked where it happened, with its label.
    let after = std::fs::read_to_string(out.join("arena-500.svg")).unwrap();
    assert!(after.contains("kill 4 @400"), "no kill label");

    // A step the run does not hold is an error that says which steps it holds.
    let o = coordinator(
        &["view", out.to_str().unwrap(), "--at", "9999"],
        "",
        DEADLINE,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("steps 0 to 720"),
        "{err}"
    );
    // A folder that is not a run is named.
    let o = coordinator(&["view", tmp.path().to_str().unwrap()], "", DEADLINE);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("not a run"), "{err}");

    // A run cut off while writing a step: the step without all its positions, and
    // all after it, is not read.
    let traj = out.join("trajectories.csv");
    let text = std::fs::read_to_string(&traj).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    std::fs::write(&traj, lines[..lines.len() - 2].join("\n") + "\n").unwrap();
    let o = coordinator(
        &["view", out.to_str().unwrap(), "--at", "720"],
        "",
        DEADLINE,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("steps 0 to 719"),
        "{err}"
    );
    ok(&["view", out.to_str().unwrap(), "--at", "719"]);

    // A row naming a robot the run does not have is an error naming the file and row.
    let agents = out.join("agents.csv");
    let (header, rows) = read_csv(&agents);
    let col = header.iter().position(|c| c == "agent").unwrap();
    let mut bad = rows[0].clone();
    bad[col] = "99".into();
    let mut text = std::fs::read_to_string(&agents).unwrap();
    text.push_str(&(bad.join(",") + "\n"));
    std::fs::write(&agents, text).unwrap();
    let o = coordinator(&["view", out.to_str().unwrap()], "", DEADLINE);
    let err = String::from_utf8_lossy(&o.stderr);
    let row = rows.len() + 2;
    assert!(
        !o.status.success()
            && err.contains(&format!("agents.csv: row {row}: agent 99 of a run of 6")),
        "{err}"
    );
}

/// Debian's Chromium, or a failure that says how to get it.
fn chromium() -> PathBuf {
    for p in ["/usr/bin/chromium", "/usr/bin/chromium-browser"] {
        if Path::new(p).exists() {
            return PathBuf::from(p);
        }
    }
    panic!(
        "this test needs a real Chromium: install Debian's `chromium` package (apt-get install chromium); .ci/run does"
    );
}

/// Headless Chromium on `url` for `virtual_ms` of page time, with `what` (a
/// `--screenshot=` or `--dump-dom`); returns stdout and stderr.
fn headless(url: &str, virtual_ms: u32, what: &str) -> (String, String) {
    let profile = tempfile::tempdir().unwrap();
    let mut cmd = Command::new(chromium());
    cmd.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--enable-logging=stderr",
        "--v=0",
        "--window-size=1280,900",
    ])
    .arg(format!("--user-data-dir={}", profile.path().display()))
    .arg(format!("--virtual-time-budget={virtual_ms}"))
    .arg(what)
    .arg(url);
    // The dumped DOM holds the page's data (megabytes): into files, not pipes.
    let (out, err) = (profile.path().join("stdout"), profile.path().join("stderr"));
    // Its own process group, so that a hung one goes with all its helpers.
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    cmd.stdin(std::process::Stdio::null())
        .stdout(std::fs::File::create(&out).unwrap())
        .stderr(std::fs::File::create(&err).unwrap());
    let mut child = cmd.spawn().expect("start chromium");
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(90) {
            coverage_e2e::signal(child.id(), "KILL", true);
            let _ = child.wait();
            panic!("chromium did not finish within 90 s on {url}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let read = |p: &Path| String::from_utf8_lossy(&std::fs::read(p).unwrap()).into_owned();
    assert!(status.success(), "chromium failed: {}", read(&err));
    (read(&out), read(&err))
}

/// What the page logged to its console (Chromium prints it as `CONSOLE` lines).
fn console_lines(stderr: &str) -> Vec<&str> {
    stderr.lines().filter(|l| l.contains("CONSOLE")).collect()
}

/// `data-NAME` of the page's `#status` element in a dumped DOM.
fn status_attr(dom: &str, name: &str) -> String {
    let at = dom
        .find("id=\"status\"")
        .expect("the page has a #status element");
    let tail = &dom[at..];
    let key = format!("data-{name}=\"");
    let start = tail.find(&key).unwrap_or_else(|| panic!("no {key}")) + key.len();
    tail[start..].split('"').next().unwrap().to_string()
}

#[test]
fn the_view_page_plays_in_headless_chromium_without_errors() {
    chromium();
    let tmp = tempfile::tempdir().unwrap();
    let out = kill_restart_run(tmp.path(), 900);
    let listed = ok(&["view", out.to_str().unwrap()]);
    let page = out.join("view.html");
    assert_eq!(listed.trim(), page.to_str().unwrap());
    let html = std::fs::read_to_string(&page).unwrap();
    // Self-contained: no script, style or image fetched from anywhere.
    for needle in [
        "src=\"http",
        "href=\"http",
        "<script src",
        "@import",
        "url(http",
    ] {
        assert!(!html.contains(needle), "view.html fetches: {needle}");
    }
    let url = format!("file://{}", page.display());

    // It plays by itself: the frame moves on with the page's clock, and nothing fails.
    let (dom, log) = headless(&url, 2500, "--dump-dom");
    let frame: usize = status_attr(&dom, "frame").parse().unwrap();
    assert!(frame > 10, "frame {frame} after 2.5 s of page time");
    assert_eq!(status_attr(&dom, "playing"), "true");
    assert_eq!(status_attr(&dom, "errors"), "0");
    assert!(console_lines(&log).is_empty(), "{:?}", console_lines(&log));

    // Two moments of the same page look different.
    let (a, b) = (tmp.path().join("a.png"), tmp.path().join("b.png"));
    let (_, log_a) = headless(&url, 1000, &format!("--screenshot={}", a.display()));
    let (_, log_b) = headless(&url, 4000, &format!("--screenshot={}", b.display()));
    let (a, b) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert!(a.starts_with(b"\x89PNG") && b.starts_with(b"\x89PNG"));
    assert_ne!(a, b, "the page looks the same at 1 s and at 4 s");
    for log in [log_a, log_b] {
        assert!(console_lines(&log).is_empty(), "{:?}", console_lines(&log));
    }

    // Paused at a chosen frame, it stays there.
    let (dom, _) = headless(&format!("{url}#frame=40&paused"), 1500, "--dump-dom");
    assert_eq!(status_attr(&dom, "frame"), "40");
    assert_eq!(status_attr(&dom, "playing"), "false");
    // Frame 40 (step 60): six robots, six cells drawn; frame 350 (step 526, between
    // the kill at 400 and the restart at 700): five of each.
    assert_eq!(status_attr(&dom, "cells"), "6");
    assert_eq!(status_attr(&dom, "robots"), "6");
    let (dom, log) = headless(&format!("{url}#frame=350&paused"), 1500, "--dump-dom");
    assert_eq!(status_attr(&dom, "frame"), "350");
    assert_eq!(status_attr(&dom, "cells"), "5");
    assert_eq!(status_attr(&dom, "robots"), "5");
    assert!(console_lines(&log).is_empty(), "{:?}", console_lines(&log));
    // Without a radius there are no radio links to draw.
    assert_eq!(status_attr(&dom, "links"), "0");
}

#[test]
fn the_view_page_draws_radio_links_and_every_cell_of_a_64_robot_swarm() {
    chromium();
    let tmp = tempfile::tempdir().unwrap();
    let s = short_copy(tmp.path(), "swarm-64.toml", "steps = 300", "steps = 20");
    let out = tmp.path().join("run");
    coordinator_ok("simulate", &s, None, &out);
    ok(&["view", out.to_str().unwrap()]);
    let url = format!("file://{}", out.join("view.html").display());
    let (dom, log) = headless(&format!("{url}#frame=10&paused"), 1500, "--dump-dom");
    assert_eq!(status_attr(&dom, "frame"), "10");
    assert_eq!(status_attr(&dom, "errors"), "0");
    assert_eq!(status_attr(&dom, "cells"), "64");
    assert_eq!(status_attr(&dom, "robots"), "64");
    let links: usize = status_attr(&dom, "links").parse().unwrap();
    // A grid of 64 within 0.6 m of its neighbours: links, but far fewer than all pairs.
    assert!(links > 64 && links < 64 * 63 / 2, "{links} links drawn");
    assert!(console_lines(&log).is_empty(), "{:?}", console_lines(&log));
}

#[test]
fn the_mcap_recording_reads_back_with_its_channels_counts_and_time_order() {
    let tmp = tempfile::tempdir().unwrap();
    let out = kill_restart_run(tmp.path(), 720);
    let file = tmp.path().join("run.mcap");
    let said = ok(&[
        "export",
        out.to_str().unwrap(),
        "--mcap",
        file.to_str().unwrap(),
    ]);
    assert!(said.contains("messages on 4 channels"), "{said}");

    let bytes = std::fs::read(&file).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("the recording has a summary section");
    let stats = summary.stats.as_ref().expect("with statistics");
    let mut topics: Vec<(String, String, String)> = summary
        .channels
        .values()
        .map(|c| {
            let schema = c.schema.as_ref().expect("every channel has a schema");
            (
                c.topic.clone(),
                schema.name.clone(),
                schema.encoding.clone(),
            )
        })
        .collect();
    topics.sort();
    let expect = |t: &str, s: &str| (t.to_string(), s.to_string(), "jsonschema".to_string());
    assert_eq!(
        topics,
        vec![
            expect("/agents", "coverage.AgentState"),
            expect("/cost", "coverage.Cost"),
            expect("/events", "coverage.Event"),
            expect("/scene", "foxglove.SceneUpdate"),
        ]
    );

    let mut counts = std::collections::BTreeMap::<String, u64>::new();
    let mut last = 0u64;
    // Robots per scene frame: 6 before the kill of agent 4 at step 400, 5 until its
    // restart at step 700.
    let (mut before, mut during) = (0, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert!(m.log_time >= last, "log time goes back at {}", m.log_time);
        last = m.log_time;
        assert_eq!(m.channel.message_encoding, "json");
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        *counts.entry(m.channel.topic.clone()).or_default() += 1;
        if m.channel.topic == "/scene" {
            let robots = v["entities"]
                .as_array()
                .unwrap()
                .iter()
                .find(|e| e["id"] == "robots")
                .expect("a robots entity");
            let n = robots["spheres"].as_array().unwrap().len();
            let step = (m.log_time as f64 / 33e6).round() as u64;
            if step < 400 {
                assert_eq!(n, 6, "step {step}");
                before += 1;
            } else if step < 700 {
                assert_eq!(n, 5, "step {step}");
                during += 1;
            }
        }
    }
    let rows = |f: &str| read_csv(&out.join(f)).1.len() as u64;
    assert_eq!(counts["/cost"], rows("costs.csv"));
    assert_eq!(counts["/agents"], rows("agents.csv"));
    assert_eq!(counts["/events"], rows("events.csv"));
    // 721 states, decimated to 600 frames.
    assert_eq!(counts["/scene"], 600);
    assert_eq!(stats.message_count, counts.values().sum::<u64>());
    assert_eq!(stats.channel_count, 4);
    assert!(before > 100 && during > 100, "{before} and {during} frames");
}
