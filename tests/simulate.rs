//! End to end: the real `coordinator` binary runs scenarios, compares controllers,
//! inspects a configuration and refuses bad input with errors that name the field.

use coverage_e2e::{coordinator, coordinator_ok, read_csv, scenario, write_edited};
use std::time::Duration;

const DEADLINE: Duration = Duration::from_secs(120);

fn short_copy(dir: &std::path::Path, name: &str, steps: usize) -> std::path::PathBuf {
    // `over_steps = 1500` (a spread's schedule) shortens with the run, as it always did.
    write_edited(dir.join(name), name, |text| {
        text.replace("steps = 1500", &format!("steps = {steps}"))
    })
}

#[test]
fn simulate_writes_every_step_and_a_consistent_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = coordinator(
        &[
            "simulate",
            scenario("ideal-fast.toml").to_str().unwrap(),
            "--controller",
            "tvd-d1",
            "--out",
            out.to_str().unwrap(),
        ],
        "",
        DEADLINE,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line = String::from_utf8_lossy(&o.stdout);
    assert!(
        line.contains("ideal-fast / tvd-d1") && line.contains("H_tot"),
        "{line}"
    );

    let (h, costs) = read_csv(&out.join("costs.csv"));
    assert_eq!(&h[..3], ["step", "t", "cost"]);
    assert_eq!(costs.len(), 1501, "steps 0..=1500");
    let (h, traj) = read_csv(&out.join("trajectories.csv"));
    assert_eq!(h, ["step", "agent", "x", "y"]);
    assert_eq!(traj.len(), 1501 * 4);
    assert_eq!(traj.last().unwrap()[0], "1500");

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["controller"], "tvd-d1");
    assert_eq!(summary["steps"], 1500);
    assert_eq!(summary["dt"], 0.033);
    let cost = |r: &Vec<String>| r[2].parse::<f64>().unwrap();
    let h_tot: f64 = costs[..1500].iter().map(|r| cost(r) * 0.033).sum();
    assert!((summary["H_tot"].as_f64().unwrap() - h_tot).abs() < 1e-9 * h_tot);
    assert_eq!(summary["H_final"].as_f64().unwrap(), cost(&costs[1500]));
    let svg = std::fs::read_to_string(out.join("cost.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("polyline"));
}

#[test]
fn compare_writes_a_table_and_one_plot() {
    let tmp = tempfile::tempdir().unwrap();
    let s = short_copy(tmp.path(), "ideal-medium.toml", 120);
    let out = tmp.path().join("cmp");
    let o = coordinator(
        &[
            "compare",
            s.to_str().unwrap(),
            "--controllers",
            "lloyd,tvd-cortes,tvd-d1,tvd-d2",
            "--out",
            out.to_str().unwrap(),
        ],
        "",
        DEADLINE,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (h, rows) = read_csv(&out.join("compare.csv"));
    assert_eq!(&h[..3], ["controller", "H_tot", "H_final"]);
    let names: Vec<&str> = rows.iter().map(|r| r[0].as_str()).collect();
    assert_eq!(names, ["lloyd", "tvd-cortes", "tvd-d1", "tvd-d2"]);
    // Each controller's row is the H_tot of its own run.
    for r in &rows {
        let s: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(&r[0]).join("summary.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(s["H_tot"].as_f64().unwrap(), r[1].parse::<f64>().unwrap());
    }
    let md = std::fs::read_to_string(out.join("compare.md")).unwrap();
    assert!(md.contains("| tvd-d1 |"));
    let svg = std::fs::read_to_string(out.join("compare.svg")).unwrap();
    for name in names {
        assert!(svg.contains(name), "legend names {name}");
    }
    // One coloured line per controller, each drawn twice (curve and legend sample).
    let mut colours: Vec<&str> = svg
        .match_indices("stroke=\"#")
        .map(|(i, _)| &svg[i + 9..i + 15])
        .filter(|c| *c != "000000")
        .collect();
    let drawn = colours.len();
    colours.sort();
    colours.dedup();
    assert_eq!((colours.len(), drawn), (4, 8), "{colours:?}");
}

#[test]
fn a_malformed_scenario_is_refused_naming_file_and_field() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(scenario("ideal-static.toml"))
        .unwrap()
        .replace("v_max = 0.2", "v_max = -0.2");
    let path = tmp.path().join("broken.toml");
    std::fs::write(&path, text).unwrap();
    let out = tmp.path().join("never");
    let o = coordinator(
        &[
            "simulate",
            path.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        "",
        DEADLINE,
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("broken.toml") && err.contains("dynamics.v_max"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert!(!out.exists(), "nothing written for a refused scenario");

    let o = coordinator(&["simulate", "no/such/file.toml"], "", DEADLINE);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no/such/file.toml"));

    let o = coordinator(
        &[
            "simulate",
            scenario("ideal-static.toml").to_str().unwrap(),
            "--controller",
            "tvd-d0",
        ],
        "",
        DEADLINE,
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown controller"));
}

#[test]
fn a_malformed_fault_schedule_or_chaos_flag_is_refused_naming_the_field_or_flag() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(scenario("faults-kill-one.toml"))
        .unwrap()
        .replace("agent = 4", "agent = 6");
    let path = tmp.path().join("faults.toml");
    std::fs::write(&path, text).unwrap();
    let out = tmp.path().join("never");
    for cmd in ["simulate", "run"] {
        let o = coordinator(
            &[cmd, path.to_str().unwrap(), "--out", out.to_str().unwrap()],
            "",
            DEADLINE,
        );
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("faults.toml") && err.contains("faults.kill[0].agent"),
            "{err}"
        );
        assert!(!out.exists(), "nothing written for a refused scenario");
    }
    let o = coordinator(
        &[
            "run",
            scenario("chaos.toml").to_str().unwrap(),
            "--chaos-kill-rate",
            "2.5",
            "--out",
            out.to_str().unwrap(),
        ],
        "",
        DEADLINE,
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    // The flag caused it: the file is not to blame.
    assert!(
        err.contains("--chaos-kill-rate: ") && !err.contains("chaos.toml"),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn inspect_reads_stdin_and_prints_the_schema() {
    let input = r#"{"positions": [[-1.2,-0.6],[1.1,-0.7],[1.0,0.7],[-1.0,0.8]],
                    "target": [1.2, 0.0], "target_velocity": [0.0, 0.1], "gamma": 10}"#;
    let o = coordinator(&["inspect"], input, DEADLINE);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let agents = v["agents"].as_array().unwrap();
    assert_eq!(agents.len(), 4);
    for key in [
        "id",
        "position",
        "vertices",
        "neighbours",
        "mass",
        "centroid",
        "cost",
        "mass_dot",
        "centroid_dot",
        "dcdp",
        "u",
    ] {
        assert!(agents[0].get(key).is_some(), "missing {key}");
    }
    let masses: f64 = agents.iter().map(|a| a["mass"].as_f64().unwrap()).sum();
    // The bump's mass is pi / gamma (almost all inside the arena) plus the floor.
    let expected = std::f64::consts::PI / 10.0 * 0.5 + 1e-5 * 6.4;
    assert!(masses > 0.5 * expected && masses < 1.01 * (std::f64::consts::PI / 10.0 + 1e-5 * 6.4));

    let o = coordinator(&["inspect"], "{\"positions\": 3}", DEADLINE);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("positions"));
}

#[test]
fn consensus_estimation_writes_its_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let s = short_copy(tmp.path(), "kcf-tracking.toml", 150);
    let out = tmp.path().join("kcf");
    coordinator_ok("simulate", &s, None, &out);
    let (h, rows) = read_csv(&out.join("estimation.csv"));
    assert_eq!(
        h,
        [
            "step",
            "t",
            "mean_error",
            "max_error",
            "disagreement",
            "central_error"
        ]
    );
    assert_eq!(rows.len(), 150);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let (e, c) = (
        summary["estimate_rmse"].as_f64().unwrap(),
        summary["central_rmse"].as_f64().unwrap(),
    );
    assert!(e > 0.0 && c > 0.0 && e < 3.0 * c, "{e} vs {c}");
    assert!(out.join("estimation.svg").exists());
}

#[test]
fn no_two_robots_come_closer_than_the_safety_radius_in_the_paper_scenarios() {
    let tmp = tempfile::tempdir().unwrap();
    for name in [
        "paper-1a", "paper-1b", "paper-1c", "paper-1d", "paper-2a", "paper-2b", "paper-3",
        "paper-4",
    ] {
        let s = short_copy(tmp.path(), &format!("{name}.toml"), 400);
        let out = tmp.path().join(name);
        coordinator_ok("simulate", &s, None, &out);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        let closest = summary["min_separation"].as_f64().unwrap();
        // Stated tolerance: 5 mm below the 0.17 m safety radius.
        assert!(
            closest >= 0.17 - 0.005,
            "{name}: robots came within {closest} m"
        );
        assert_eq!(summary["barrier_fallbacks"], 0, "{name}");
    }
}
