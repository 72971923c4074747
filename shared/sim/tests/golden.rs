//! Golden numbers: the README's headline `H_tot` of the paper's ideal study, pinned.
//! The end-to-end tests prove that distribution changes nothing; these prove the
//! numbers themselves stay what the README says (to 1e-6 relative), and that the
//! README's table still shows them. The centralised law is left out: it is too
//! ill-conditioned to pin (its `H_tot` moves with the last digits of the integrals).

use coverage_core::controller::Controller;
use coverage_sim::engine::{Engine, RunTotals};
use coverage_sim::scenario::Scenario;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn h_tot(scenario: &str, controller: Controller) -> f64 {
    let path = root().join("scenarios").join(format!("{scenario}.toml"));
    let s = Scenario::load(&path).unwrap();
    let mut e = Engine::new(&s, controller);
    let mut totals = RunTotals::default();
    while !e.is_done() {
        let r = e.step().unwrap();
        totals.add_step(r.cost.resolve(&s, r.step).unwrap(), s.dt);
    }
    totals.h_tot
}

/// `(scenario, controller, H_tot)` as measured when the table was written.
const GOLDEN: [(&str, &str, f64); 6] = [
    ("ideal-medium", "lloyd", 2.415616439319625),
    ("ideal-medium", "tvd-cortes", 2.1333669456060274),
    ("ideal-medium", "tvd-d1", 1.9900331826631419),
    ("ideal-fast", "lloyd", 3.2147368155817895),
    ("ideal-fast", "tvd-cortes", 2.6125406358083554),
    ("ideal-fast", "tvd-d1", 2.6675026792236682),
];

#[test]
fn the_ideal_study_gives_the_readme_h_tot() {
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    for (scenario, controller, want) in GOLDEN {
        let got = h_tot(scenario, controller.parse().unwrap());
        let rel = (got - want).abs() / want;
        assert!(
            rel < 1e-6,
            "{scenario} / {controller}: H_tot {got} against the pinned {want} (relative {rel:.1e})"
        );
        // The README's row for the scenario shows it to five decimals.
        let row = readme
            .lines()
            .find(|l| l.starts_with(&format!("| `{scenario}`")))
            .unwrap_or_else(|| panic!("README has no row for {scenario}"));
        let shown = format!("{want:.5}");
        assert!(
            row.contains(&shown),
            "README's {scenario} row does not show {controller}'s {shown}: {row}"
        );
    }
}
