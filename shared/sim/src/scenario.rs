//! Scenario files: a TOML format, parsed and validated once into typed values.
//!
//! Contract: [`Scenario::load`] and [`Scenario::parse`] either return a scenario
//! every later module can trust, or an error naming the file and the field
//! (`dynamics.v_max`, `agents.starts[2]`, ...). Unknown fields are refused so a typo
//! never silently falls back to a default. `scenarios/` holds the shipped files; the
//! format is documented field by field on [`ScenarioFile`].

use crate::faults::{Chaos, FaultSchedule, ScheduledKill};
use crate::sensing::{Blackout, SensorModel};
use coverage_core::agent::{AgentConfig, ConsensusConfig, Estimation};
use coverage_core::barrier::BarrierParams;
use coverage_core::controller::Controller;
use coverage_core::geom::{Arena, Vec2};
use coverage_core::kcf::{CvModel, Mat4, Vec4};
use coverage_core::target::{SpreadSchedule, Target, TargetPath, Told};
use rand::{Rng, SeedableRng, rngs::StdRng};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Why a scenario is refused.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("{file}: cannot read: {source}")]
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
}

impl ScenarioError {
    fn field(file: &Path, field: impl Into<String>, message: impl Into<String>) -> Self {
        ScenarioError::Field {
            file: file.to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }

    /// The offending field, if the error is about one.
    pub fn field_name(&self) -> Option<&str> {
        match self {
            ScenarioError::Field { field, .. } => Some(field),
            ScenarioError::Read { .. } => None,
        }
    }
}

/// The file as written. Every table but `agents` is optional and defaults to the
/// paper's ideal study.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// Short name, used in output; defaults to the file stem.
    pub name: Option<String>,
    pub description: Option<String>,
    /// Number of control steps (default 1500).
    pub steps: Option<usize>,
    /// Step length in seconds (default 0.033).
    pub dt: Option<f64>,
    /// Seed of every random choice in the run (default 0).
    pub seed: Option<u64>,
    pub arena: Option<ArenaSection>,
    pub agents: AgentsSection,
    pub dynamics: Option<DynamicsSection>,
    pub controller: Option<ControllerSection>,
    pub density: Option<DensitySection>,
    pub target: Option<TargetSection>,
    pub told: Option<ToldSection>,
    pub communication: Option<CommunicationSection>,
    pub sensing: Option<SensingSection>,
    pub estimation: Option<EstimationSection>,
    pub safety: Option<SafetySection>,
    pub faults: Option<FaultsSection>,
}

/// `[[faults.kill]]` entries (`agent`, `step`, optional `restart` step) and an
/// optional `[faults.chaos]` table (`kill_rate` per live agent and step,
/// `restart_after` steps, `min_alive` default 1, `seed` default the scenario's), and
/// `settle_window` (steps after a kill used to measure settling, default 300).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultsSection {
    pub kill: Option<Vec<KillEntry>>,
    pub chaos: Option<ChaosSection>,
    pub settle_window: Option<usize>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KillEntry {
    pub agent: usize,
    pub step: usize,
    pub restart: Option<usize>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChaosSection {
    pub kill_rate: f64,
    pub restart_after: Option<usize>,
    pub min_alive: Option<usize>,
    pub seed: Option<u64>,
}

/// Each robot's target sensor: noise `sigma0 + kappa * d`, `range` (m, default
/// unlimited), `blackouts = [[start_step, end_step], ...]` (end exclusive).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensingSection {
    pub sigma0: Option<f64>,
    pub kappa: Option<f64>,
    pub range: Option<f64>,
    pub blackouts: Option<Vec<[usize; 2]>>,
}

/// `source = "told"` (default: the controllers are told, see `[told]`) or
/// `source = "consensus"`: each agent runs a Kalman consensus filter with
/// `consensus_gain` (eps), `accel_noise` (q), `base_sigma` (the density's spread
/// without uncertainty, default from `[density.spread]`), and a prior at
/// `prior_position` with `prior_position_sigma` and `prior_velocity_sigma`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimationSection {
    pub source: Option<String>,
    pub consensus_gain: Option<f64>,
    pub accel_noise: Option<f64>,
    pub base_sigma: Option<f64>,
    pub prior_position: Option<[f64; 2]>,
    pub prior_position_sigma: Option<f64>,
    pub prior_velocity_sigma: Option<f64>,
}

/// `radius`: agents hear only agents within it, in metres (default: unlimited).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommunicationSection {
    pub radius: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArenaSection {
    pub xmin: f64,
    pub xmax: f64,
    pub ymin: f64,
    pub ymax: f64,
}

/// Either explicit `starts`, or `count` agents placed by `placement`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentsSection {
    pub starts: Option<Vec<[f64; 2]>>,
    pub count: Option<usize>,
    /// `random` (uniform, seeded, at least `min_spacing` apart) or `grid`.
    pub placement: Option<String>,
    pub min_spacing: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSection {
    /// `single-integrator` or `unicycle`.
    pub model: Option<String>,
    /// Speed limit in m/s (default 0.2).
    pub v_max: Option<f64>,
    /// Unicycle: initial headings in degrees, one per agent (default 0).
    pub headings_deg: Option<Vec<f64>>,
    /// Unicycle: projection distance of the coverage point (default 0.05 m).
    pub projection_distance: Option<f64>,
    /// Unicycle: relative standard deviation of the applied `(v, omega)`.
    pub actuator_noise: Option<f64>,
    /// Unicycle: standard deviation of the position each robot is told (m).
    pub localisation_noise: Option<f64>,
}

/// Decentralised barrier certificates: `gamma` (default 100), `radius` (0.17 m).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetySection {
    pub gamma: Option<f64>,
    pub radius: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSection {
    /// `lloyd`, `tvd-cortes`, `tvd-d1`, `tvd-d<k>`, `tvd-central` (default tvd-d1).
    pub name: Option<String>,
    /// Gain `k` (default 0.9).
    pub k: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DensitySection {
    /// Bump height (default 1).
    pub a: Option<f64>,
    /// Floor (default 1e-5).
    pub b: Option<f64>,
    pub spread: Option<SpreadSection>,
}

/// `schedule = "constant"` with `gamma` or `sigma`; or `schedule = "linear"` with
/// `sigma_start`, `sigma_end` and `over_steps` (default: the run's steps).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpreadSection {
    pub schedule: Option<String>,
    pub gamma: Option<f64>,
    pub sigma: Option<f64>,
    pub sigma_start: Option<f64>,
    pub sigma_end: Option<f64>,
    pub over_steps: Option<usize>,
}

/// `path = "static"` with `position`; or `path = "lemniscate"` with `amplitude`,
/// `peak_speed`, optional `centre` and `phase` (radians).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetSection {
    pub path: Option<String>,
    pub position: Option<[f64; 2]>,
    pub amplitude: Option<f64>,
    pub peak_speed: Option<f64>,
    pub centre: Option<[f64; 2]>,
    pub phase: Option<f64>,
}

/// What the controllers are told: `velocity_scale`, `velocity_rotation_deg`,
/// `spread_rate` (whether the spread's rate is known).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToldSection {
    pub velocity_scale: Option<f64>,
    pub velocity_rotation_deg: Option<f64>,
    pub spread_rate: Option<bool>,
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
    /// Agents hear only agents within this distance (`None`: everyone).
    pub comm_radius: Option<f64>,
    /// Each robot's target sensor (required by consensus estimation).
    pub sensing: Option<SensorModel>,
    /// Initial headings (radians), one per agent.
    pub start_headings: Vec<f64>,
    /// Barrier certificates, when the scenario asks for them.
    pub safety: Option<BarrierParams>,
    pub estimation: Estimation,
    /// Kills and restarts (empty: none).
    pub faults: FaultSchedule,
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
        let de = toml::Deserializer::parse(text).map_err(|e| {
            ScenarioError::field(file, "(syntax)", e.to_string().trim().replace('\n', " "))
        })?;
        let raw: ScenarioFile = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let message = e.into_inner().message().to_string();
            // serde reports a missing field at its parent: name the field itself.
            let missing = message
                .strip_prefix("missing field `")
                .and_then(|m| m.split('`').next());
            let field = match (path.as_str(), missing) {
                (".", Some(m)) => m.to_string(),
                (p, Some(m)) => format!("{p}.{m}"),
                (".", None) => "(top level)".to_string(),
                (p, None) => p.to_string(),
            };
            ScenarioError::field(file, field, message)
        })?;
        validate(raw, file)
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
            comm_radius: self.comm_radius,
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

fn positive(file: &Path, field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(ScenarioError::field(
            file,
            field,
            format!("must be a positive number, got {v}"),
        ))
    }
}

fn finite(file: &Path, field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ScenarioError::field(
            file,
            field,
            format!("must be finite, got {v}"),
        ))
    }
}

fn validate(raw: ScenarioFile, file: &Path) -> Result<Scenario, ScenarioError> {
    let name = raw.name.unwrap_or_else(|| {
        file.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "scenario".into())
    });
    let steps = raw.steps.unwrap_or(1500);
    if steps == 0 || steps > 10_000_000 {
        return Err(ScenarioError::field(
            file,
            "steps",
            format!("must be in 1..=10000000, got {steps}"),
        ));
    }
    let dt = positive(file, "dt", raw.dt.unwrap_or(0.033))?;
    if dt > 1.0 {
        return Err(ScenarioError::field(
            file,
            "dt",
            format!("must be at most 1 s, got {dt}"),
        ));
    }
    let seed = raw.seed.unwrap_or(0);
    let arena = match raw.arena {
        None => Arena::ROBOTARIUM,
        Some(a) => Arena::new(a.xmin, a.xmax, a.ymin, a.ymax)
            .map_err(|e| ScenarioError::field(file, "arena", e.to_string()))?,
    };
    let starts = agent_starts(&raw.agents, &arena, seed, file)?;

    let dynamics_section = raw.dynamics.unwrap_or(DynamicsSection {
        model: None,
        v_max: None,
        headings_deg: None,
        projection_distance: None,
        actuator_noise: None,
        localisation_noise: None,
    });
    let d = &dynamics_section;
    let nonneg = |field: &str, v: Option<f64>| -> Result<f64, ScenarioError> {
        let v = finite(file, field, v.unwrap_or(0.0))?;
        if v < 0.0 {
            return Err(ScenarioError::field(file, field, "must be >= 0"));
        }
        Ok(v)
    };
    let dynamics = match dynamics_section
        .model
        .as_deref()
        .unwrap_or("single-integrator")
    {
        "single-integrator" => {
            for (name, set) in [
                ("headings_deg", d.headings_deg.is_some()),
                ("projection_distance", d.projection_distance.is_some()),
                ("actuator_noise", d.actuator_noise.is_some()),
                ("localisation_noise", d.localisation_noise.is_some()),
            ] {
                if set {
                    return Err(ScenarioError::field(
                        file,
                        format!("dynamics.{name}"),
                        "only for model = \"unicycle\"",
                    ));
                }
            }
            Dynamics::SingleIntegrator
        }
        "unicycle" => Dynamics::Unicycle {
            projection: positive(
                file,
                "dynamics.projection_distance",
                d.projection_distance
                    .unwrap_or(coverage_core::unicycle::PROJECTION_DISTANCE),
            )?,
            actuator_noise: nonneg("dynamics.actuator_noise", d.actuator_noise)?,
            localisation_noise: nonneg("dynamics.localisation_noise", d.localisation_noise)?,
        },
        other => {
            return Err(ScenarioError::field(
                file,
                "dynamics.model",
                format!("unknown model `{other}`: expected single-integrator or unicycle"),
            ));
        }
    };
    let start_headings = match &d.headings_deg {
        None => vec![0.0; starts.len()],
        Some(h) if h.len() == starts.len() => h
            .iter()
            .map(|v| finite(file, "dynamics.headings_deg", *v).map(f64::to_radians))
            .collect::<Result<_, _>>()?,
        Some(h) => {
            return Err(ScenarioError::field(
                file,
                "dynamics.headings_deg",
                format!("has {} headings for {} agents", h.len(), starts.len()),
            ));
        }
    };
    let safety = match raw.safety {
        None => None,
        Some(sf) => Some(BarrierParams {
            gamma: positive(file, "safety.gamma", sf.gamma.unwrap_or(100.0))?,
            safety_radius: positive(file, "safety.radius", sf.radius.unwrap_or(0.17))?,
        }),
    };
    let v_max = positive(
        file,
        "dynamics.v_max",
        dynamics_section.v_max.unwrap_or(0.2),
    )?;

    let (controller, gain) = match raw.controller {
        None => (Controller::TvdD(1), 0.9),
        Some(c) => {
            let controller = match c.name {
                None => Controller::TvdD(1),
                Some(n) => {
                    n.parse()
                        .map_err(|e: coverage_core::controller::UnknownController| {
                            ScenarioError::field(file, "controller.name", e.to_string())
                        })?
                }
            };
            (
                controller,
                positive(file, "controller.k", c.k.unwrap_or(0.9))?,
            )
        }
    };

    let density = raw.density.unwrap_or(DensitySection {
        a: None,
        b: None,
        spread: None,
    });
    let density_height = finite(file, "density.a", density.a.unwrap_or(1.0))?;
    if density_height < 0.0 {
        return Err(ScenarioError::field(file, "density.a", "must be >= 0"));
    }
    let density_floor = positive(file, "density.b", density.b.unwrap_or(1e-5))?;
    let spread = spread_schedule(density.spread, steps, dt, file)?;

    let path = target_path(raw.target, file)?;
    let told = match raw.told {
        None => Told::default(),
        Some(t) => Told {
            velocity_scale: finite(file, "told.velocity_scale", t.velocity_scale.unwrap_or(1.0))?,
            velocity_rotation: finite(
                file,
                "told.velocity_rotation_deg",
                t.velocity_rotation_deg.unwrap_or(0.0),
            )?
            .to_radians(),
            spread_rate: t.spread_rate.unwrap_or(true),
        },
    };
    let sensing = match raw.sensing {
        None => None,
        Some(sn) => {
            let mut blackouts = Vec::new();
            for (k, [a, b]) in sn.blackouts.unwrap_or_default().into_iter().enumerate() {
                if a >= b {
                    return Err(ScenarioError::field(
                        file,
                        format!("sensing.blackouts[{k}]"),
                        format!("start {a} must be before end {b}"),
                    ));
                }
                blackouts.push(Blackout { start: a, end: b });
            }
            let sigma0 = finite(file, "sensing.sigma0", sn.sigma0.unwrap_or(0.02))?;
            let kappa = finite(file, "sensing.kappa", sn.kappa.unwrap_or(0.05))?;
            if sigma0 <= 0.0 || kappa < 0.0 {
                return Err(ScenarioError::field(
                    file,
                    "sensing",
                    "need sigma0 > 0 and kappa >= 0",
                ));
            }
            Some(SensorModel {
                sigma0,
                kappa,
                range: sn
                    .range
                    .map(|r| positive(file, "sensing.range", r))
                    .transpose()?,
                blackouts,
                seed,
            })
        }
    };
    let base_sigma_default = spread.sigma(0.0).0;
    let estimation = match raw.estimation {
        None => Estimation::Told,
        Some(e) => match e.source.as_deref().unwrap_or("told") {
            "told" => Estimation::Told,
            "consensus" => {
                if sensing.is_none() {
                    return Err(ScenarioError::field(
                        file,
                        "estimation.source",
                        "consensus estimation needs a [sensing] table",
                    ));
                }
                let pos = e.prior_position.unwrap_or([0.0, 0.0]);
                let ps = positive(
                    file,
                    "estimation.prior_position_sigma",
                    e.prior_position_sigma.unwrap_or(1.0),
                )?;
                let vs = positive(
                    file,
                    "estimation.prior_velocity_sigma",
                    e.prior_velocity_sigma.unwrap_or(0.2),
                )?;
                Estimation::Consensus(ConsensusConfig {
                    gain: finite(
                        file,
                        "estimation.consensus_gain",
                        e.consensus_gain.unwrap_or(0.5),
                    )?
                    .max(0.0),
                    model: CvModel {
                        dt,
                        accel_noise: positive(
                            file,
                            "estimation.accel_noise",
                            e.accel_noise.unwrap_or(0.01),
                        )?,
                    },
                    base_sigma: positive(
                        file,
                        "estimation.base_sigma",
                        e.base_sigma.unwrap_or(base_sigma_default),
                    )?,
                    prior_mean: Vec4::new(
                        finite(file, "estimation.prior_position", pos[0])?,
                        finite(file, "estimation.prior_position", pos[1])?,
                        0.0,
                        0.0,
                    ),
                    prior_cov: Mat4::from_diagonal(&Vec4::new(ps * ps, ps * ps, vs * vs, vs * vs)),
                })
            }
            other => {
                return Err(ScenarioError::field(
                    file,
                    "estimation.source",
                    format!("unknown source `{other}`: expected told or consensus"),
                ));
            }
        },
    };
    let comm_radius = match raw.communication.and_then(|c| c.radius) {
        None => None,
        Some(r) => Some(positive(file, "communication.radius", r)?),
    };
    let faults = match raw.faults {
        None => FaultSchedule::default(),
        Some(f) => fault_schedule(f, starts.len(), steps, seed, file)?,
    };
    Ok(Scenario {
        faults,
        start_headings,
        safety,
        sensing,
        estimation,
        comm_radius,
        name,
        description: raw.description.unwrap_or_default(),
        steps,
        dt,
        seed,
        arena,
        starts,
        dynamics,
        v_max,
        controller,
        gain,
        density_height,
        density_floor,
        target: Target { path, spread },
        told,
    })
}

fn fault_schedule(
    raw: FaultsSection,
    agents: usize,
    steps: usize,
    seed: u64,
    file: &Path,
) -> Result<FaultSchedule, ScenarioError> {
    let mut kills = Vec::new();
    for (i, k) in raw.kill.unwrap_or_default().into_iter().enumerate() {
        let field = |f: &str| format!("faults.kill[{i}].{f}");
        if k.agent >= agents {
            return Err(ScenarioError::field(
                file,
                field("agent"),
                format!(
                    "agent {} does not exist: the scenario has {agents} (ids 0..{agents})",
                    k.agent
                ),
            ));
        }
        if k.step >= steps {
            return Err(ScenarioError::field(
                file,
                field("step"),
                format!("step {} is past the run's {steps} steps", k.step),
            ));
        }
        if let Some(r) = k.restart
            && r <= k.step
        {
            return Err(ScenarioError::field(
                file,
                field("restart"),
                format!("must come after the kill at step {}, got {r}", k.step),
            ));
        }
        // Kills of one agent must not overlap: the agent is alive at each kill.
        if let Some((j, _)) = kills
            .iter()
            .enumerate()
            .find(|(_, o): &(usize, &ScheduledKill)| {
                o.agent == k.agent && k.step >= o.step && o.restart.is_none_or(|r| k.step < r)
            })
        {
            return Err(ScenarioError::field(
                file,
                field("step"),
                format!(
                    "agent {} is already dead at step {} (killed by faults.kill[{j}])",
                    k.agent, k.step
                ),
            ));
        }
        kills.push(ScheduledKill {
            agent: k.agent,
            step: k.step,
            restart: k.restart,
        });
    }
    // Somebody must be alive at every step for the cost to be defined.
    for k in &kills {
        let dead = kills
            .iter()
            .filter(|o| o.step <= k.step && o.restart.is_none_or(|r| r > k.step))
            .count();
        if dead >= agents {
            return Err(ScenarioError::field(
                file,
                "faults.kill",
                format!("every agent is dead at step {}", k.step),
            ));
        }
    }
    let chaos = match raw.chaos {
        None => None,
        Some(c) => {
            if !(0.0..=1.0).contains(&c.kill_rate) {
                return Err(ScenarioError::field(
                    file,
                    "faults.chaos.kill_rate",
                    format!("must be a probability in [0, 1], got {}", c.kill_rate),
                ));
            }
            let min_alive = c.min_alive.unwrap_or(1);
            if min_alive == 0 || min_alive > agents {
                return Err(ScenarioError::field(
                    file,
                    "faults.chaos.min_alive",
                    format!("must be in 1..={agents}, got {min_alive}"),
                ));
            }
            if c.restart_after == Some(0) {
                return Err(ScenarioError::field(
                    file,
                    "faults.chaos.restart_after",
                    "must be at least 1 step",
                ));
            }
            Some(Chaos {
                kill_rate: c.kill_rate,
                restart_after: c.restart_after,
                min_alive,
                seed: c.seed.unwrap_or(seed),
            })
        }
    };
    let settle_window = raw.settle_window.unwrap_or(crate::faults::SETTLE_WINDOW);
    if settle_window < 10 {
        return Err(ScenarioError::field(
            file,
            "faults.settle_window",
            format!("must be at least 10 steps, got {settle_window}"),
        ));
    }
    Ok(FaultSchedule {
        kills,
        chaos,
        settle_window,
    })
}

fn agent_starts(
    agents: &AgentsSection,
    arena: &Arena,
    seed: u64,
    file: &Path,
) -> Result<Vec<Vec2>, ScenarioError> {
    match (&agents.starts, agents.count) {
        (Some(_), Some(_)) => Err(ScenarioError::field(
            file,
            "agents",
            "give either `starts` or `count`, not both",
        )),
        (None, None) => Err(ScenarioError::field(
            file,
            "agents",
            "give `starts` or `count`",
        )),
        (Some(starts), None) => {
            if starts.is_empty() || starts.len() > MAX_AGENTS {
                return Err(ScenarioError::field(
                    file,
                    "agents.starts",
                    format!("needs 1..={MAX_AGENTS} agents, got {}", starts.len()),
                ));
            }
            starts
                .iter()
                .enumerate()
                .map(|(i, &[x, y])| {
                    let p = Vec2::new(x, y);
                    let inside = x.is_finite() && y.is_finite() && arena.contains(p, 0.0);
                    if !inside {
                        Err(ScenarioError::field(
                            file,
                            format!("agents.starts[{i}]"),
                            format!("({x}, {y}) is not a finite point inside the arena"),
                        ))
                    } else {
                        Ok(p)
                    }
                })
                .collect()
        }
        (None, Some(count)) => {
            if count == 0 || count > MAX_AGENTS {
                return Err(ScenarioError::field(
                    file,
                    "agents.count",
                    format!("must be in 1..={MAX_AGENTS}, got {count}"),
                ));
            }
            let placement = agents.placement.as_deref().unwrap_or("random");
            match placement {
                "grid" => Ok(grid(count, arena)),
                "random" => {
                    let area = arena.width() * arena.height();
                    let default_spacing = 0.5 * (area / count as f64).sqrt();
                    let spacing = agents.min_spacing.unwrap_or(default_spacing);
                    if !spacing.is_finite() || spacing < 0.0 {
                        return Err(ScenarioError::field(
                            file,
                            "agents.min_spacing",
                            "must be >= 0",
                        ));
                    }
                    random_starts(count, arena, spacing, seed).ok_or_else(|| {
                        ScenarioError::field(
                            file,
                            "agents.min_spacing",
                            format!("cannot place {count} agents {spacing} m apart in the arena"),
                        )
                    })
                }
                other => Err(ScenarioError::field(
                    file,
                    "agents.placement",
                    format!("unknown placement `{other}`: expected random or grid"),
                )),
            }
        }
    }
}

/// `count` points on the most square grid that fits, cell-centred.
fn grid(count: usize, arena: &Arena) -> Vec<Vec2> {
    let aspect = arena.width() / arena.height();
    let cols = ((count as f64 * aspect).sqrt().ceil() as usize).max(1);
    let rows = count.div_ceil(cols);
    (0..count)
        .map(|k| {
            let (r, c) = (k / cols, k % cols);
            Vec2::new(
                arena.xmin + arena.width() * (c as f64 + 0.5) / cols as f64,
                arena.ymin + arena.height() * (r as f64 + 0.5) / rows as f64,
            )
        })
        .collect()
}

/// Uniform points at least `spacing` apart and from the walls, by seeded rejection.
fn random_starts(count: usize, arena: &Arena, spacing: f64, seed: u64) -> Option<Vec<Vec2>> {
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed_57a7);
    let margin = (0.5 * spacing).min(0.25 * arena.width().min(arena.height()));
    let mut out: Vec<Vec2> = Vec::with_capacity(count);
    let mut tries = 0;
    while out.len() < count {
        tries += 1;
        if tries > 200_000 {
            return None;
        }
        let p = Vec2::new(
            rng.random_range(arena.xmin + margin..=arena.xmax - margin),
            rng.random_range(arena.ymin + margin..=arena.ymax - margin),
        );
        if out.iter().all(|q| (q - p).norm() >= spacing) {
            out.push(p);
        }
    }
    Some(out)
}

fn spread_schedule(
    spread: Option<SpreadSection>,
    steps: usize,
    dt: f64,
    file: &Path,
) -> Result<SpreadSchedule, ScenarioError> {
    let Some(s) = spread else {
        return Ok(SpreadSchedule::Constant {
            sigma: (0.5f64 / 10.0).sqrt(),
        });
    };
    match s.schedule.as_deref().unwrap_or("constant") {
        "constant" => {
            let sigma = match (s.gamma, s.sigma) {
                (Some(_), Some(_)) => {
                    return Err(ScenarioError::field(
                        file,
                        "density.spread",
                        "give either `gamma` or `sigma`, not both",
                    ));
                }
                (Some(g), None) => (0.5 / positive(file, "density.spread.gamma", g)?).sqrt(),
                (None, Some(sg)) => positive(file, "density.spread.sigma", sg)?,
                (None, None) => (0.5f64 / 10.0).sqrt(),
            };
            for (name, v) in [("sigma_start", s.sigma_start), ("sigma_end", s.sigma_end)] {
                if v.is_some() {
                    return Err(ScenarioError::field(
                        file,
                        format!("density.spread.{name}"),
                        "only for schedule = \"linear\"",
                    ));
                }
            }
            Ok(SpreadSchedule::Constant { sigma })
        }
        "linear" => {
            let need = |name: &str, v: Option<f64>| {
                let field = format!("density.spread.{name}");
                v.ok_or_else(|| {
                    ScenarioError::field(file, &field, "required for schedule = \"linear\"")
                })
                .and_then(|v| positive(file, &field, v))
            };
            let start = need("sigma_start", s.sigma_start)?;
            let end = need("sigma_end", s.sigma_end)?;
            let over = s.over_steps.unwrap_or(steps);
            if over == 0 {
                return Err(ScenarioError::field(
                    file,
                    "density.spread.over_steps",
                    "must be positive",
                ));
            }
            Ok(SpreadSchedule::Linear {
                start,
                end,
                duration: over as f64 * dt,
            })
        }
        other => Err(ScenarioError::field(
            file,
            "density.spread.schedule",
            format!("unknown schedule `{other}`: expected constant or linear"),
        )),
    }
}

fn target_path(target: Option<TargetSection>, file: &Path) -> Result<TargetPath, ScenarioError> {
    let Some(t) = target else {
        return Ok(TargetPath::Static {
            position: Vec2::new(1.2, 0.0),
        });
    };
    let point = |field: &str, v: [f64; 2]| {
        if v.iter().all(|c| c.is_finite()) {
            Ok(Vec2::new(v[0], v[1]))
        } else {
            Err(ScenarioError::field(file, field, "must be finite"))
        }
    };
    match t.path.as_deref().unwrap_or("static") {
        "static" => {
            for (name, present) in [
                ("amplitude", t.amplitude.is_some()),
                ("peak_speed", t.peak_speed.is_some()),
                ("phase", t.phase.is_some()),
            ] {
                if present {
                    return Err(ScenarioError::field(
                        file,
                        format!("target.{name}"),
                        "only for path = \"lemniscate\"",
                    ));
                }
            }
            Ok(TargetPath::Static {
                position: point("target.position", t.position.unwrap_or([1.2, 0.0]))?,
            })
        }
        "lemniscate" => {
            if t.position.is_some() {
                return Err(ScenarioError::field(
                    file,
                    "target.position",
                    "only for path = \"static\" (use `centre` to move the lemniscate)",
                ));
            }
            let amplitude = positive(file, "target.amplitude", t.amplitude.unwrap_or(1.2))?;
            let peak_speed = finite(file, "target.peak_speed", t.peak_speed.unwrap_or(0.0))?;
            if peak_speed < 0.0 {
                return Err(ScenarioError::field(
                    file,
                    "target.peak_speed",
                    "must be >= 0",
                ));
            }
            Ok(TargetPath::Lemniscate {
                centre: point("target.centre", t.centre.unwrap_or([0.0, 0.0]))?,
                amplitude,
                peak_speed,
                phase: finite(file, "target.phase", t.phase.unwrap_or(0.0))?,
            })
        }
        other => Err(ScenarioError::field(
            file,
            "target.path",
            format!("unknown path `{other}`: expected static or lemniscate"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    fn parse(text: &str) -> Result<Scenario, ScenarioError> {
        Scenario::parse(text, Path::new("test.toml"))
    }

    fn field_of(text: &str) -> String {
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
    fn unknown_fields_are_refused() {
        let e = parse(&format!("{IDEAL}\n[told]\nvelocty_scale = 0.5\n")).unwrap_err();
        assert!(e.to_string().contains("velocty_scale"), "{e}");
    }

    #[test]
    fn placements_are_seeded_and_spaced() {
        let text = "seed = 7\n[agents]\ncount = 16\nplacement = \"random\"\n";
        let a = parse(text).unwrap();
        let b = parse(text).unwrap();
        assert_eq!(a.starts, b.starts);
        for (i, p) in a.starts.iter().enumerate() {
            assert!(a.arena.contains(*p, 0.0));
            for q in &a.starts[i + 1..] {
                assert!((p - q).norm() > 0.1);
            }
        }
        let g = parse("[agents]\ncount = 64\nplacement = \"grid\"\n").unwrap();
        assert_eq!(g.agents(), 64);
        assert!(g.starts.iter().all(|p| g.arena.contains(*p, 0.0)));
        assert_eq!(
            field_of("[agents]\ncount = 64\nplacement = \"hex\"\n"),
            "agents.placement"
        );
        assert_eq!(
            field_of("[agents]\ncount = 500\nmin_spacing = 1.0\n"),
            "agents.min_spacing"
        );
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
}
