//! End to end: a disk that fills up mid-run. The run stops with an error naming the
//! first file that could not be written, every CSV ends in whole lines, and no
//! temporary file stays behind. The disk is a 256 KiB tmpfs mounted in a private mount
//! namespace (`unshare -m`), so nothing outside the test sees it; this needs root, as
//! CI has.

use coverage_e2e::*;
use std::path::Path;
use std::process::Command;

/// Runs `coordinator SUBCOMMAND default.toml` with its folder on a small tmpfs, and
/// copies what it wrote to `keep`; returns (exit status, stderr).
fn on_a_small_disk(subcommand: &str, keep: &Path) -> (i32, String) {
    let script = r#"
        set -e
        mnt=$(mktemp -d)
        mount -t tmpfs -o size=256k tmpfs "$mnt"
        set +e
        "$COORD" "$SUB" "$SCEN" --out "$mnt/run" > "$KEEP/stdout" 2> "$KEEP/stderr"
        echo $? > "$KEEP/status"
        cp -r "$mnt/run" "$KEEP/run"
        umount "$mnt"
    "#;
    let o = Command::new("unshare")
        .args(["-m", "sh", "-c", script])
        .env("COORD", bin("coordinator"))
        .env("SUB", subcommand)
        .env("SCEN", scenario("default.toml"))
        .env("KEEP", keep)
        .output()
        .expect("unshare");
    assert!(
        o.status.success(),
        "this test mounts a tmpfs in a private mount namespace and needs root (`unshare -m`, `mount`): {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let status = std::fs::read_to_string(keep.join("status")).unwrap();
    let stderr = std::fs::read_to_string(keep.join("stderr")).unwrap();
    (status.trim().parse().unwrap(), stderr)
}

fn whole_lines(dir: &Path) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        assert!(!name.ends_with(".tmp"), "{name} left behind");
        if !name.ends_with(".csv") {
            continue;
        }
        let text = std::fs::read_to_string(e.path()).unwrap();
        assert!(
            text.is_empty() || text.ends_with('\n'),
            "{name} ends in half a line"
        );
        let (header, rows) = read_csv(&e.path());
        assert!(
            rows.iter().all(|r| r.len() == header.len()),
            "{name} has a short row"
        );
    }
}

#[test]
fn a_full_disk_names_the_first_failed_file_and_leaves_whole_lines() {
    for sub in ["simulate", "run"] {
        let tmp = tempfile::tempdir().unwrap();
        let (status, stderr) = on_a_small_disk(sub, tmp.path());
        assert_ne!(status, 0, "{sub} on a full disk must fail: {stderr}");
        let run = tmp.path().join("run");
        let error = stderr
            .lines()
            .find(|l| l.starts_with("error:"))
            .unwrap_or_else(|| panic!("{sub}: no error line in {stderr}"));
        // The first write to fail is a per-step CSV (they grow fastest), named in full.
        assert!(
            error.contains("cannot write") && error.contains(".csv"),
            "{sub}: {error}"
        );
        assert!(error.contains("No space left"), "{sub}: {error}");
        whole_lines(&run);
        // What was written before the disk filled is all there, step after step, and
        // the per-step files end on the same step.
        let (_, costs) = read_csv(&run.join("costs.csv"));
        assert!(costs.len() > 10, "{sub}: {} cost rows", costs.len());
        for (n, r) in costs.iter().enumerate() {
            assert_eq!(r[0], n.to_string(), "{sub}: costs.csv skips a step");
        }
        let last = |f: &str| read_csv(&run.join(f)).1.last().map(|r| r[0].clone());
        assert_eq!(last("trajectories.csv"), last("costs.csv"), "{sub}");
        assert_eq!(last("agents.csv"), last("costs.csv"), "{sub}");
        if sub == "run" {
            assert!(leftovers(&run_name(&run)).is_empty());
        }
    }
}
