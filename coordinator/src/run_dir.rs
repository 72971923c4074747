//! The output folder of a run: a new path or an empty folder is taken; a folder that
//! holds another run's files is refused unless `--force`, which clears exactly those
//! files first (never anything else), so a run's folder never mixes two runs.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

/// Every file and folder a run writes into its folder.
const RUN_FILES: &[&str] = &[
    "costs.csv",
    "trajectories.csv",
    "agents.csv",
    "estimation.csv",
    "events.csv",
    "traffic.csv",
    "traffic.json",
    "summary.json",
    "cost.svg",
    "estimation.svg",
    "arena.svg",
    "view.html",
    "agents.json",
    "run.json",
    "scenario.toml",
    "logs",
];

/// A default folder name unique to this run: the time in milliseconds and the pid.
pub fn unique_suffix() -> String {
    let millis = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    format!("{millis:x}{:x}", std::process::id())
}

/// The default folder of a run under `runs/`: `<stem>-<unique>`.
pub fn default_dir(stem: &str) -> PathBuf {
    PathBuf::from("runs").join(format!("{stem}-{}", unique_suffix()))
}

/// Makes `dir` ready for a run: created if new; refused if it holds another run's files
/// (naming them and `--force`), unless `force`, which removes them (and stale `*.tmp`,
/// and the `arena-<step>.svg` pictures `coordinator view` drew of the old run).
pub fn prepare(dir: &Path, force: bool) -> Result<()> {
    let found: Vec<&str> = RUN_FILES
        .iter()
        .copied()
        .filter(|f| dir.join(f).exists())
        .collect();
    if !found.is_empty() && !force {
        bail!(
            "{} already holds a run ({}); pass --force to replace it, or choose another --out",
            dir.display(),
            found.join(", ")
        );
    }
    for f in found {
        let path = dir.join(f);
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        removed.with_context(|| format!("--force: cannot remove {}", path.display()))?;
    }
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let drawn = force && name.starts_with("arena-") && name.ends_with(".svg");
            if name.ends_with(".tmp") || drawn {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_holding_a_run_is_refused_unless_forced_and_only_its_files_go() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        prepare(&dir, false).unwrap();
        prepare(&dir, false).unwrap(); // empty: fine
        std::fs::write(dir.join("summary.json"), "{}").unwrap();
        std::fs::write(dir.join("traffic.csv"), "").unwrap();
        std::fs::write(dir.join("notes.txt"), "mine").unwrap();
        let e = prepare(&dir, false).unwrap_err().to_string();
        assert!(
            e.contains("traffic.csv, summary.json") && e.contains("--force"),
            "{e}"
        );
        prepare(&dir, true).unwrap();
        assert!(!dir.join("summary.json").exists() && !dir.join("traffic.csv").exists());
        assert_eq!(
            std::fs::read_to_string(dir.join("notes.txt")).unwrap(),
            "mine"
        );
    }
}
