//! Scenario files: a TOML format, parsed and validated once into typed values.
//!
//! Contract: [`Scenario::load`], [`Scenario::parse`] and [`Scenario::parse_with`]
//! either return a scenario every later module can trust, or an error naming the file
//! and the field (`dynamics.v_max`, `agents.starts[2]`, ...), or the command-line flag
//! that caused it. Unknown fields are refused so a typo never silently falls back to
//! a default. `scenarios/` holds the shipped files; the format is documented table by
//! table on [`ScenarioFile`].

pub(crate) mod de;
mod overrides;
mod raw;
pub(crate) mod validate;

pub use overrides::{Effective, Overrides};
pub use raw::*;
pub use validate::{network_fault, with_live_network_faults};

use crate::faults::FaultSchedule;
use crate::sensing::SensorModel;
use coverage_core::agent::{AgentConfig, Estimation};
use coverage_core::barrier::BarrierParams;
use coverage_core::controller::Controller;
use coverage_core::geom::{Arena, Vec2};
use coverage_core::target::{Target, Told};
use coverage_link::wall::AgentTiming;
use std::path::{Path, PathBuf};

/// `[timing]`, checked: each agent's pacing on the wall clock, and the silence after
/// which a peer is presumed gone.
#[derive(Debug, Clone, PartialEq)]
pub struct Timing {
    /// Per agent.
    pub agents: Vec<AgentTiming>,
    /// Seconds.
    pub silence: f64,
}

/// Why a scenario is refused.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    // The source follows in the error's chain (`{:#}`), not in this message: said once.
    #[error("{file}: cannot read")]
    Read {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: field `{field}`: {message}")]
    Field {
        file: PathBuf,
        field: String,
        message: String,
    },
    /// A command-line override's value, refused (`--agents: ...`).
    #[error("{flag}: {message}")]
    Flag { flag: &'static str, message: String },
    #[error("{file}: cannot write the effective scenario")]
    Write {
        file: PathBuf,
        source: toml::ser::Error,
    },
}

/// Characters of a field error's message, at most: a value it quotes (a long string,
/// a huge array) is cut in the middle, so the error stays one short line.
const MESSAGE_LIMIT: usize = 200;

/// `message` on one line and within [`MESSAGE_LIMIT`], its start and end kept.
fn brief(message: String) -> String {
    let message = message.replace(char::is_control, " ");
    let n = message.chars().count();
    if n <= MESSAGE_LIMIT {
        return message;
    }
    let head: String = message.chars().take(MESSAGE_LIMIT / 2).collect();
    let tail: String = message.chars().skip(n - MESSAGE_LIMIT / 3).collect();
    format!("{head} ... {tail}")
}

impl ScenarioError {
    fn field(file: &Path, field: impl Into<String>, message: impl Into<String>) -> Self {
        ScenarioError::Field {
            file: file.to_path_buf(),
            field: field.into(),
            message: brief(message.into()),
        }
    }

    /// The offending field, if the error is about one.
    pub fn field_name(&self) -> Option<&str> {
        match self {
            ScenarioError::Field { field, .. } => Some(field),
            _ => None,
        }
    }
}

pub use crate::physics::Dynamics;

/// A validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub steps: usize,
    pub dt: f64,
    pub seed: u64,
    pub arena: Arena,
    pub starts: Vec<Vec2>,
    pub dynamics: Dynamics,
    pub v_max: f64,
    pub controller: Controller,
    pub gain: f64,
    pub density_height: f64,
    pub density_floor: f64,
    pub target: Target,
    pub told: Told,
    /// Whom agents hear: everyone, a fixed radio range, or adaptive discovery.
    pub discovery: coverage_core::discovery::Discovery,
    /// Each robot's target sensor (required by consensus estimation).
    pub sensing: Option<SensorModel>,
    /// Initial headings (radians), one per agent.
    pub start_headings: Vec<f64>,
    /// Barrier certificates, when the scenario asks for them.
    pub safety: Option<BarrierParams>,
    pub estimation: Estimation,
    /// Kills and restarts (empty: none).
    pub faults: FaultSchedule,
    /// How agents pace themselves on the wall clock (`[timing]`).
    pub timing: Timing,
}

/// Largest number of agents a scenario may ask for.
pub const MAX_AGENTS: usize = 1024;

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        Scenario::parse(&text, path)
    }

    /// Parses and validates scenario text; `file` names it in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Scenario, ScenarioError> {
        ScenarioFile::parse(text, file)?.validate(file)
    }

    /// Parses scenario text, applies `overrides` to it and validates the result: the
    /// effective scenario, and its TOML (which parses back to the same scenario).
    pub fn parse_with(
        text: &str,
        file: &Path,
        overrides: &Overrides,
    ) -> Result<Effective, ScenarioError> {
        let mut raw = ScenarioFile::parse(text, file)?;
        overrides.apply(&mut raw);
        let scenario = raw.validate(file).map_err(|e| overrides.blame(e))?;
        // Without a `name`, the scenario is named after its file: the text, written
        // under another name, must keep it.
        raw.name = Some(scenario.name.clone());
        let text = format!("{}{}", overrides.header(file), raw.to_toml(file)?);
        Ok(Effective { scenario, text })
    }

    /// The physics side at the start of the run: every robot at its start.
    pub fn world(&self) -> crate::physics::World {
        crate::physics::World::new(
            self.dynamics,
            self.arena,
            self.dt,
            self.seed,
            &self.starts,
            &self.start_headings,
        )
    }

    /// The configuration every agent of this scenario runs with, under `controller`
    /// (which may differ from the file's).
    pub fn agent_config(&self, controller: Controller) -> AgentConfig {
        AgentConfig {
            arena: self.arena,
            controller,
            gain: self.gain,
            v_max: self.v_max,
            density_height: self.density_height,
            density_floor: self.density_floor,
            tolerance: coverage_core::quadrature::Tolerance::default(),
            discovery: self.discovery,
            estimation: self.estimation.clone(),
            safety: self.safety,
            projection: match self.dynamics {
                Dynamics::Unicycle { projection, .. } => Some(projection),
                Dynamics::SingleIntegrator => None,
            },
            dt: self.dt,
        }
    }

    /// Number of agents.
    pub fn agents(&self) -> usize {
        self.starts.len()
    }

    /// Time of step `n`.
    pub fn time(&self, step: usize) -> f64 {
        step as f64 * self.dt
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use coverage_core::target::{SpreadSchedule, TargetPath};

    const IDEAL: &str = r#"
        steps = 1500
        dt = 0.033
        [agents]
        starts = [[-1.2, -0.6], [1.1, -0.7], [1.0, 0.7], [-1.0, 0.8]]
        [controller]
        name = "lloyd"
        [target]
        path = "lemniscate"
        amplitude = 1.2
        peak_speed = 0.1
    "#;

    /// `text` as the scenario file `test.toml` (placement's tests use these too).
    pub(crate) fn parse(text: &str) -> Result<Scenario, ScenarioError> {
        Scenario::parse(text, Path::new("test.toml"))
    }

    /// The field the error of `text` names (and that it names the file).
    pub(crate) fn field_of(text: &str) -> String {
        let e = parse(text).unwrap_err();
        assert!(e.to_string().starts_with("test.toml"), "{e}");
        e.field_name().unwrap().to_string()
    }

    #[test]
    fn the_ideal_study_parses_with_the_papers_defaults() {
        let s = parse(IDEAL).unwrap();
        assert_eq!(s.name, "test");
        assert_eq!(s.agents(), 4);
        assert_eq!(s.controller, Controller::Lloyd);
        assert_eq!(s.gain, 0.9);
        assert_eq!(s.v_max, 0.2);
        assert_eq!(s.density_floor, 1e-5);
        let (sigma, _) = s.target.spread.sigma(0.0);
        assert!((0.5 / (sigma * sigma) - 10.0).abs() < 1e-12);
    }

    #[test]
    fn errors_name_the_field() {
        assert_eq!(field_of(&IDEAL.replace("dt = 0.033", "dt = -1.0")), "dt");
        assert_eq!(
            field_of(&IDEAL.replace("\"lloyd\"", "\"cortes\"")),
            "controller.name"
        );
        assert_eq!(
            field_of(&IDEAL.replace("[1.0, 0.7]", "[9.0, 0.7]")),
            "agents.starts[2]"
        );
        assert_eq!(
            field_of(&IDEAL.replace("peak_speed = 0.1", "peak_speed = -0.1")),
            "target.peak_speed"
        );
        assert_eq!(
            field_of(&IDEAL.replace("steps = 1500", "steps = \"many\"")),
            "steps"
        );
        assert_eq!(
            field_of(&format!("{IDEAL}\n[dynamics]\nv_maxx = 0.3\n")),
            "dynamics.v_maxx"
        );
        assert_eq!(
            field_of(&format!("{IDEAL}\n[dynamics]\nv_max = 0.0\n")),
            "dynamics.v_max"
        );
        assert_eq!(field_of("steps = 3"), "agents");
        assert_eq!(field_of("[agents"), "(syntax)");
        assert_eq!(
            field_of(&format!(
                "{IDEAL}\n[density.spread]\nschedule = \"linear\"\nsigma_start = 0.2\n"
            )),
            "density.spread.sigma_end"
        );
    }

    #[test]
    fn fault_schedules_are_checked() {
        let ok = parse(&format!(
            "{IDEAL}\n[[faults.kill]]\nagent = 1\nstep = 10\nrestart = 20\n[faults.chaos]\nkill_rate = 0.01\n"
        ))
        .unwrap();
        assert_eq!(ok.faults.kills.len(), 1);
        assert_eq!(ok.faults.chaos.unwrap().min_alive, 1);
        let kill = |body: &str| field_of(&format!("{IDEAL}\n[[faults.kill]]\n{body}\n"));
        assert_eq!(kill("agent = 4\nstep = 1"), "faults.kill[0].agent");
        assert_eq!(kill("agent = 0\nstep = 1500"), "faults.kill[0].step");
        assert_eq!(
            kill("agent = 0\nstep = 9\nrestart = 9"),
            "faults.kill[0].restart"
        );
        assert_eq!(kill("agent = 0\nstep = 9\nwhen = 3"), "faults.kill[0].when");
        assert_eq!(
            kill("agent = 0\nstep = 9\n[[faults.kill]]\nagent = 0\nstep = 12"),
            "faults.kill[1].step"
        );
        let all: String = (0..4)
            .map(|i| format!("[[faults.kill]]\nagent = {i}\nstep = 5\n"))
            .collect();
        assert_eq!(field_of(&format!("{IDEAL}\n{all}")), "faults.kill");
        let chaos = |body: &str| field_of(&format!("{IDEAL}\n[faults.chaos]\n{body}\n"));
        assert_eq!(chaos("kill_rate = 1.5"), "faults.chaos.kill_rate");
        assert_eq!(
            chaos("kill_rate = 0.1\nmin_alive = 5"),
            "faults.chaos.min_alive"
        );
        assert_eq!(chaos("min_alive = 2"), "faults.chaos.kill_rate");
    }

    #[test]
    fn a_long_value_is_not_echoed_whole() {
        let long = "y".repeat(5000);
        for text in [
            IDEAL.replace("dt = 0.033", &format!("dt = {long:?}")),
            IDEAL.replace("\"lloyd\"", &format!("{long:?}")),
            IDEAL.replace("\"lemniscate\"", &format!("{long:?}")),
        ] {
            let e = parse(&text).unwrap_err().to_string();
            assert!(e.len() < 300 && !e.contains('\n'), "{e}");
            assert!(e.contains("yyy ... "), "{e}");
        }
        // Its end is kept: what was expected.
        let e = parse(&IDEAL.replace("dt = 0.033", &format!("dt = {long:?}"))).unwrap_err();
        assert!(e.to_string().ends_with("expected f64"), "{e}");
    }

    #[test]
    fn unknown_fields_are_refused() {
        let e = parse(&format!("{IDEAL}\n[told]\nvelocty_scale = 0.5\n")).unwrap_err();
        assert!(e.to_string().contains("velocty_scale"), "{e}");
    }

    #[test]
    fn linear_spread_and_told_velocity() {
        let text = format!(
            "{IDEAL}\n[density.spread]\nschedule = \"linear\"\nsigma_start = 0.2\nsigma_end = 0.7\n[told]\nvelocity_scale = 0.5\nvelocity_rotation_deg = 30\n"
        );
        let s = parse(&text).unwrap();
        assert!(
            matches!(s.target.spread, SpreadSchedule::Linear { duration, .. } if (duration - 49.5).abs() < 1e-9)
        );
        assert!((s.told.velocity_rotation - 30f64.to_radians()).abs() < 1e-15);
    }

    #[test]
    fn tags_pick_the_variant_and_default_without_one() {
        let spread = |body: &str| parse(&format!("{IDEAL}\n[density.spread]\n{body}\n"));
        let constant = spread("sigma = 0.3").unwrap();
        assert_eq!(
            constant.target.spread,
            SpreadSchedule::Constant { sigma: 0.3 }
        );
        let linear = spread("schedule = \"linear\"\nsigma_start = 0.2\nsigma_end = 0.3").unwrap();
        assert!(matches!(
            linear.target.spread,
            SpreadSchedule::Linear { .. }
        ));
        let fixed = parse(
            &IDEAL
                .replace("path = \"lemniscate\"", "position = [0.5, 0.5]")
                .replace("amplitude = 1.2", "")
                .replace("peak_speed = 0.1", ""),
        )
        .unwrap();
        assert_eq!(
            fixed.target.path,
            TargetPath::Static {
                position: Vec2::new(0.5, 0.5)
            }
        );
        let model = |body: &str| parse(&format!("{IDEAL}\n[dynamics]\n{body}\n"));
        assert_eq!(
            model("v_max = 0.3").unwrap().dynamics,
            Dynamics::SingleIntegrator
        );
        let unicycle = model("model = \"unicycle\"\nactuator_noise = 0.1").unwrap();
        assert!(
            matches!(unicycle.dynamics, Dynamics::Unicycle { actuator_noise, .. } if actuator_noise == 0.1)
        );
        let sensed = format!("{IDEAL}\n[sensing]\nsigma0 = 0.02\n[estimation]\n");
        assert_eq!(parse(&sensed).unwrap().estimation, Estimation::Told);
        let consensus = parse(&format!("{sensed}source = \"consensus\"\n")).unwrap();
        assert!(matches!(consensus.estimation, Estimation::Consensus(_)));
    }

    #[test]
    fn fields_of_another_variant_are_refused_naming_the_tag() {
        let e = parse(&format!("{IDEAL}\n[dynamics]\nheadings_deg = [0.0]\n")).unwrap_err();
        assert_eq!(e.field_name(), Some("dynamics.headings_deg"));
        assert!(e.to_string().contains("as no `model` is given"), "{e}");
        let e = parse(&IDEAL.replace("path = \"lemniscate\"", "path = \"static\"")).unwrap_err();
        assert_eq!(e.field_name(), Some("target.amplitude"));
        assert!(e.to_string().contains("path = \"static\""), "{e}");
        let table = |name: &str, body: &str| field_of(&format!("{IDEAL}\n[{name}]\n{body}\n"));
        assert_eq!(table("dynamics", "model = \"bicycle\""), "dynamics.model");
        assert_eq!(
            table("dynamics", "model = \"unicycle\"\nv_max = \"fast\""),
            "dynamics.v_max"
        );
        assert_eq!(
            table("estimation", "source = \"oracle\""),
            "estimation.source"
        );
        assert_eq!(
            table("estimation", "consensus_gain = 0.5"),
            "estimation.consensus_gain"
        );
        assert_eq!(
            table("density.spread", "schedule = \"cubic\""),
            "density.spread.schedule"
        );
        assert_eq!(
            table("density.spread", "sigma_start = 0.2"),
            "density.spread.sigma_start"
        );
        assert_eq!(
            field_of(&IDEAL.replace("\"lemniscate\"", "\"circle\"")),
            "target.path"
        );
        assert_eq!(
            field_of(&IDEAL.replace("amplitude = 1.2", "amplitude = [1]")),
            "target.amplitude"
        );
    }

    #[test]
    fn every_tables_values_are_checked_naming_the_field() {
        let table = |name: &str, body: &str| field_of(&format!("{IDEAL}\n[{name}]\n{body}\n"));
        let cases = [
            (
                "arena",
                "xmin = 1.0\nxmax = 0.0\nymin = 0.0\nymax = 1.0",
                "arena",
            ),
            (
                "dynamics",
                "model = \"unicycle\"\nprojection_distance = 0.0",
                "dynamics.projection_distance",
            ),
            (
                "dynamics",
                "model = \"unicycle\"\nactuator_noise = -1.0",
                "dynamics.actuator_noise",
            ),
            (
                "dynamics",
                "model = \"unicycle\"\nlocalisation_noise = nan",
                "dynamics.localisation_noise",
            ),
            (
                "dynamics",
                "model = \"unicycle\"\nheadings_deg = [0.0]",
                "dynamics.headings_deg",
            ),
            ("safety", "gamma = 0.0", "safety.gamma"),
            ("safety", "radius = -0.1", "safety.radius"),
            ("density", "a = -1.0", "density.a"),
            ("density", "b = 0.0", "density.b"),
            ("density.spread", "gamma = 0.0", "density.spread.gamma"),
            ("density.spread", "sigma = -1.0", "density.spread.sigma"),
            // Values that pass as numbers but poison the integrals.
            ("density.spread", "gamma = 1e-300", "density.spread.gamma"),
            ("density.spread", "gamma = 1e300", "density.spread.gamma"),
            ("density.spread", "sigma = 1e-9", "density.spread.sigma"),
            (
                "arena",
                "xmin = -1e300\nxmax = 1e300\nymin = -1.0\nymax = 1.0",
                "arena.xmin",
            ),
            (
                "density.spread",
                "gamma = 1.0\nsigma = 1.0",
                "density.spread",
            ),
            (
                "density.spread",
                "schedule = \"linear\"\nsigma_start = 0.2\nsigma_end = 0.0",
                "density.spread.sigma_end",
            ),
            (
                "density.spread",
                "schedule = \"linear\"\nsigma_start = 0.2\nsigma_end = 0.3\nover_steps = 0",
                "density.spread.over_steps",
            ),
            ("told", "velocity_scale = inf", "told.velocity_scale"),
            (
                "told",
                "velocity_rotation_deg = nan",
                "told.velocity_rotation_deg",
            ),
            ("sensing", "sigma0 = 0.0", "sensing"),
            ("sensing", "range = 0.0", "sensing.range"),
            ("sensing", "blackouts = [[5, 5]]", "sensing.blackouts[0]"),
            ("sensing", "blackouts = [[1, 2, 3]]", "sensing.blackouts"),
            ("estimation", "source = \"consensus\"", "estimation.source"),
            ("communication", "radius = 0.0", "communication.radius"),
            (
                "communication",
                "discovery = \"adaptive\"\nradius = 0.5",
                "communication.radius",
            ),
            (
                "communication",
                "discovery = \"radius\"",
                "communication.radius",
            ),
            (
                "communication",
                "discovery = \"gossip\"",
                "communication.discovery",
            ),
            ("communication", "margin = 0.2", "communication.margin"),
            (
                "communication",
                "discovery = \"adaptive\"\nmargin = -1.0",
                "communication.margin",
            ),
            ("faults", "settle_window = 3", "faults.settle_window"),
            // Finite values that overflow a step, the cost or the filter.
            (
                "dynamics",
                "v_max = 1.7976931348623157e308",
                "dynamics.v_max",
            ),
            (
                "dynamics",
                "model = \"unicycle\"\nprojection_distance = 1e19",
                "dynamics.projection_distance",
            ),
            (
                "dynamics",
                "model = \"unicycle\"\nactuator_noise = 1.7976931348623157e308",
                "dynamics.actuator_noise",
            ),
            ("density", "b = 1.7976931348623157e308", "density.b"),
            ("density", "a = 1e300", "density.a"),
            ("sensing", "sigma0 = 1e300", "sensing.sigma0"),
            ("sensing", "sigma0 = 1e-300", "sensing.sigma0"),
            ("sensing", "kappa = 1e300", "sensing.kappa"),
            (
                "told",
                "velocity_scale = 1.7976931348623157e308",
                "told.velocity_scale",
            ),
        ];
        for (name, body, field) in cases {
            assert_eq!(table(name, body), field, "[{name}] {body}");
        }
        // A name is a plain name, never a path out of `runs/`.
        for bad in ["../../x", "/abs", "a/b", ".hidden", ""] {
            assert_eq!(
                field_of(&format!("name = {bad:?}\n{IDEAL}")),
                "name",
                "{bad}"
            );
        }
        let sensed = |body: &str| {
            field_of(&format!(
                "{IDEAL}\n[sensing]\n[estimation]\nsource = \"consensus\"\n{body}\n"
            ))
        };
        assert_eq!(sensed("accel_noise = 0.0"), "estimation.accel_noise");
        assert_eq!(
            sensed("prior_position = [nan, 0.0]"),
            "estimation.prior_position"
        );
        assert_eq!(
            sensed("prior_velocity_sigma = 0.0"),
            "estimation.prior_velocity_sigma"
        );
        // Values a 4x4 covariance cannot carry, or that make the estimates diverge.
        for (body, field) in [
            ("prior_velocity_sigma = 4294967296", "prior_velocity_sigma"),
            ("prior_position_sigma = 1e-300", "prior_position_sigma"),
            ("prior_position_sigma = 1e300", "prior_position_sigma"),
            ("prior_position = [1e300, 0.0]", "prior_position"),
            ("accel_noise = 1e6", "accel_noise"),
            ("consensus_gain = 1e3", "consensus_gain"),
        ] {
            assert_eq!(sensed(body), format!("estimation.{field}"), "{body}");
        }
        assert_eq!(
            field_of(&IDEAL.replace("[target]", "[target]\ncentre = [inf, 0.0]")),
            "target.centre"
        );
        // A target so far away or so fast that its density is not a number.
        for (from, to, field) in [
            (
                "[target]",
                "[target]\ncentre = [0.0, -1e300]",
                "target.centre",
            ),
            ("amplitude = 1.2", "amplitude = 1e300", "target.amplitude"),
            (
                "peak_speed = 0.1",
                "peak_speed = 1.7976931348623157e308",
                "target.peak_speed",
            ),
            ("dt = 0.033", "dt = 1e-308", "dt"),
        ] {
            assert_eq!(field_of(&IDEAL.replace(from, to)), field, "{to}");
        }
        let fixed = IDEAL
            .replace("path = \"lemniscate\"", "position = [1e300, 0.0]")
            .replace("amplitude = 1.2", "")
            .replace("peak_speed = 0.1", "");
        assert_eq!(field_of(&fixed), "target.position");
        assert_eq!(sensed("base_sigma = 1e300"), "estimation.base_sigma");
        assert_eq!(
            field_of(&IDEAL.replace("\"lloyd\"", "\"lloyd\"\nk = 0.0")),
            "controller.k"
        );
    }

    /// Every shipped scenario.
    fn shipped() -> Vec<(PathBuf, String)> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios");
        let mut files: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .map(|p| (p.clone(), std::fs::read_to_string(p).unwrap()))
            .collect();
        files.sort();
        assert!(files.len() >= 20);
        files
    }

    #[test]
    fn shipped_scenarios_survive_writing_and_reading_back() {
        for (path, text) in shipped() {
            let raw = ScenarioFile::parse(&text, &path).unwrap();
            let written = raw.to_toml(&path).unwrap();
            assert_eq!(
                ScenarioFile::parse(&written, &path).unwrap(),
                raw,
                "{}",
                path.display()
            );
            let s = Scenario::parse(&text, &path).unwrap();
            assert_eq!(
                Scenario::parse(&written, &path).unwrap(),
                s,
                "{}",
                path.display()
            );
        }
    }

    #[test]
    fn effective_scenarios_read_back_the_same_under_another_name() {
        let flags = [
            Overrides::default(),
            Overrides {
                agents: Some(7),
                controller: Some(Controller::TvdD(2)),
                chaos: Some(ChaosSection {
                    kill_rate: 0.01,
                    restart_after: Some(30),
                    min_alive: Some(2),
                    seed: Some(u64::MAX),
                }),
                network: Some(vec![NetworkEntry {
                    kind: "partition".into(),
                    from: Some(vec![0, 1]),
                    to: Some(vec![2]),
                    steps: [10, 40],
                    ticks: None,
                    jitter: None,
                    probability: None,
                    symmetric: Some(true),
                }]),
                period_ms: Some(66.0),
            },
        ];
        for (path, text) in shipped() {
            for overrides in &flags {
                let e = Scenario::parse_with(&text, &path, overrides).unwrap();
                let back = Scenario::parse(&e.text, Path::new("scenario.toml")).unwrap();
                assert_eq!(back, e.scenario, "{} with {overrides}", path.display());
            }
        }
    }
}
