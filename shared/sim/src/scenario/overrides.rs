//! Command-line overrides (`--agents`, `--controller`, `--chaos-*`, and the network
//! faults of a study's case), applied to the
//! parsed file before it is validated, never to its text.
//!
//! Contract: an override replaces whole tables or fields of [`ScenarioFile`] whatever
//! the file's layout or comments; an error in a value a flag set names the flag.

use super::{Scenario, ScenarioError, ScenarioFile};
use crate::placement::AgentsSection;
use crate::scenario::raw::{ChaosSection, DynamicsSection, NetworkEntry};
use coverage_core::controller::Controller;
use std::fmt;
use std::path::Path;

/// What the command line changes in a scenario.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    /// `--agents N`: N agents at seeded random starts in place of the file's.
    pub agents: Option<usize>,
    /// `--controller`: the file's `controller.name`.
    pub controller: Option<Controller>,
    /// `--chaos-kill-rate` and the other `--chaos-*` flags: the whole `[faults.chaos]`.
    pub chaos: Option<ChaosSection>,
    /// Every `[[faults.network]]` entry (a study's case).
    pub network: Option<Vec<NetworkEntry>>,
    /// `[timing] period_ms` for every agent (a study's wall-clock case).
    pub period_ms: Option<f64>,
}

/// A scenario after its overrides, and the TOML stating it (comments aside).
#[derive(Debug, Clone)]
pub struct Effective {
    pub scenario: Scenario,
    /// Parses back to `scenario`: what a run writes as its `scenario.toml`.
    pub text: String,
}

impl Overrides {
    /// Whether nothing is overridden.
    pub fn is_empty(&self) -> bool {
        *self == Overrides::default()
    }

    /// Edits `raw` as the flags ask.
    pub fn apply(&self, raw: &mut ScenarioFile) {
        if let Some(n) = self.agents {
            raw.agents = AgentsSection::random(n);
            // The headings belonged to the replaced starts.
            if let Some(DynamicsSection::Unicycle(u)) = &mut raw.dynamics {
                u.headings_deg = None;
            }
        }
        if let Some(c) = self.controller {
            raw.controller.get_or_insert_default().name = Some(c.to_string());
        }
        if let Some(chaos) = &self.chaos {
            raw.faults.get_or_insert_default().chaos = Some(chaos.clone());
        }
        if let Some(network) = &self.network {
            raw.faults.get_or_insert_default().network = Some(network.clone());
        }
        if let Some(ms) = self.period_ms {
            let timing = raw.timing.get_or_insert_default();
            timing.period_ms = Some(ms);
            for a in timing.agents.iter_mut().flatten() {
                a.period_ms = None;
            }
        }
    }

    /// The flag that set `field`, if one did.
    fn flag_of(&self, field: &str) -> Option<&'static str> {
        if self.chaos.is_some()
            && let Some(rest) = field.strip_prefix("faults.chaos")
        {
            return Some(match rest {
                ".restart_after" => "--chaos-restart-after",
                ".min_alive" => "--chaos-min-alive",
                ".seed" => "--chaos-seed",
                _ => "--chaos-kill-rate",
            });
        }
        let agents = field == "agents" || field.starts_with("agents.");
        (agents && self.agents.is_some()).then_some("--agents")
    }

    /// `e`, from validating the overridden file, blamed on the flag that set the
    /// field; a file's field fails with the flags' values too, so it names them.
    pub(super) fn blame(&self, e: ScenarioError) -> ScenarioError {
        let ScenarioError::Field {
            file,
            field,
            message,
        } = e
        else {
            return e;
        };
        match self.flag_of(&field) {
            Some(flag) => ScenarioError::Flag { flag, message },
            None if self.is_empty() => ScenarioError::Field {
                file,
                field,
                message,
            },
            None => ScenarioError::Field {
                file,
                field,
                message: format!("{message} (with {self})"),
            },
        }
    }

    /// The comment heading the effective scenario's TOML: where it came from.
    pub(super) fn header(&self, file: &Path) -> String {
        // A line break in the path would end the comment.
        let file = file.display().to_string().replace(char::is_control, "?");
        if self.is_empty() {
            format!("# The effective scenario: {file}.\n\n")
        } else {
            format!("# The effective scenario: {file} with {self}.\n\n")
        }
    }
}

/// The flags, as given on the command line.
impl fmt::Display for Overrides {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut flags = Vec::new();
        if let Some(n) = self.agents {
            flags.push(format!("--agents {n}"));
        }
        if let Some(c) = self.controller {
            flags.push(format!("--controller {c}"));
        }
        if let Some(c) = &self.chaos {
            flags.push(format!("--chaos-kill-rate {}", c.kill_rate));
            if let Some(r) = c.restart_after {
                flags.push(format!("--chaos-restart-after {r}"));
            }
            if let Some(m) = c.min_alive {
                flags.push(format!("--chaos-min-alive {m}"));
            }
            if let Some(s) = c.seed {
                flags.push(format!("--chaos-seed {s}"));
            }
        }
        if let Some(n) = &self.network {
            let kinds: Vec<&str> = n.iter().map(|e| e.kind.as_str()).collect();
            flags.push(format!("the network faults [{}]", kinds.join(", ")));
        }
        if let Some(ms) = self.period_ms {
            flags.push(format!("agents at a {ms} ms period"));
        }
        f.write_str(&flags.join(" "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::Dynamics;

    const FILE: &str = "test.toml";

    /// The robots' table header carries a comment, which a line-based edit missed.
    const COMMENTED: &str = r#"
        seed = 3
        [agents]   # the robots
        starts = [[-1.2, -0.6], [1.1, -0.7], [1.0, 0.7], [-1.0, 0.8]]
        [dynamics]
        model = "unicycle"
        headings_deg = [0.0, 90.0, 180.0, 270.0]
        [faults.chaos]  # random kills
        kill_rate = 0.5
        min_alive = 4
        restart_after = 10
    "#;

    fn with(overrides: &Overrides) -> Result<Effective, ScenarioError> {
        Scenario::parse_with(COMMENTED, Path::new(FILE), overrides)
    }

    fn chaos(kill_rate: f64) -> ChaosSection {
        ChaosSection {
            kill_rate,
            restart_after: None,
            min_alive: None,
            seed: None,
        }
    }

    #[test]
    fn agents_replace_the_starts_whatever_the_comments() {
        let plain = Scenario::parse(COMMENTED, Path::new(FILE)).unwrap();
        assert_eq!(plain.agents(), 4);
        let e = with(&Overrides {
            agents: Some(7),
            ..Overrides::default()
        })
        .unwrap();
        assert_eq!(e.scenario.agents(), 7);
        assert_eq!(e.scenario.start_headings, vec![0.0; 7]);
        assert!(matches!(e.scenario.dynamics, Dynamics::Unicycle { .. }));
        // Seeded: the same flags give the same starts.
        let again = with(&Overrides {
            agents: Some(7),
            ..Overrides::default()
        });
        assert_eq!(e.scenario.starts, again.unwrap().scenario.starts);
        assert_eq!(
            Scenario::parse(&e.text, Path::new("run.toml")).unwrap(),
            e.scenario
        );
    }

    #[test]
    fn chaos_replaces_the_files_chaos_table() {
        let e = with(&Overrides {
            chaos: Some(ChaosSection {
                seed: Some(9),
                ..chaos(0.01)
            }),
            ..Overrides::default()
        })
        .unwrap();
        let c = e.scenario.faults.chaos.unwrap();
        // Nothing of the file's table is kept: min_alive and restart_after default.
        assert_eq!(
            (c.kill_rate, c.min_alive, c.restart_after, c.seed),
            (0.01, 1, None, 9)
        );
        assert_eq!(
            Scenario::parse(&e.text, Path::new("run.toml")).unwrap(),
            e.scenario
        );
    }

    #[test]
    fn the_controller_is_recorded() {
        let e = with(&Overrides {
            controller: Some(Controller::Lloyd),
            ..Overrides::default()
        })
        .unwrap();
        assert_eq!(e.scenario.controller, Controller::Lloyd);
        assert!(e.text.contains("name = \"lloyd\""), "{}", e.text);
    }

    fn flag_error(overrides: Overrides) -> String {
        let e = with(&overrides).unwrap_err();
        assert!(matches!(e, ScenarioError::Flag { .. }), "{e}");
        e.to_string()
    }

    #[test]
    fn errors_caused_by_a_flag_name_the_flag() {
        let agents = |n| Overrides {
            agents: Some(n),
            ..Overrides::default()
        };
        assert!(flag_error(agents(0)).starts_with("--agents: must be in 1..=1024"));
        assert!(flag_error(agents(5000)).starts_with("--agents: "));
        let rate = |r| Overrides {
            chaos: Some(chaos(r)),
            ..Overrides::default()
        };
        assert!(flag_error(rate(1.5)).starts_with("--chaos-kill-rate: must be a probability"));
        assert!(flag_error(rate(f64::NAN)).starts_with("--chaos-kill-rate: "));
        let chaos_with = |c: ChaosSection| Overrides {
            chaos: Some(c),
            ..Overrides::default()
        };
        let e = flag_error(chaos_with(ChaosSection {
            min_alive: Some(5),
            ..chaos(0.1)
        }));
        assert!(e.starts_with("--chaos-min-alive: must be in 1..=4"), "{e}");
        let e = flag_error(chaos_with(ChaosSection {
            restart_after: Some(0),
            ..chaos(0.1)
        }));
        assert!(e.starts_with("--chaos-restart-after: "), "{e}");
    }

    #[test]
    fn a_files_field_refused_after_a_flag_names_both() {
        // The file's chaos table wants 4 alive: with 3 agents it cannot.
        let e = with(&Overrides {
            agents: Some(3),
            ..Overrides::default()
        })
        .unwrap_err();
        assert_eq!(e.field_name(), Some("faults.chaos.min_alive"));
        assert!(e.to_string().ends_with("(with --agents 3)"), "{e}");
    }

    #[test]
    fn the_flags_print_as_given() {
        let o = Overrides {
            agents: Some(7),
            controller: Some(Controller::TvdD(2)),
            chaos: Some(ChaosSection {
                restart_after: Some(60),
                min_alive: Some(3),
                seed: Some(4),
                ..chaos(0.002)
            }),
            network: None,
            period_ms: None,
        };
        assert_eq!(
            o.to_string(),
            "--agents 7 --controller tvd-d2 --chaos-kill-rate 0.002 --chaos-restart-after 60 \
             --chaos-min-alive 3 --chaos-seed 4"
        );
        assert!(Overrides::default().is_empty());
    }
}
