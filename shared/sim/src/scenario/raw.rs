//! The scenario file as written: serde types, one per table, read and written as TOML.
//!
//! Contract: [`ScenarioFile::parse`] accepts exactly the documented fields (unknown
//! ones are refused, naming them) and [`ScenarioFile::to_toml`] writes text that
//! parses back to an equal file. Values are checked later, by
//! [`ScenarioFile::validate`].

use super::ScenarioError;
use super::de::{Tagged, located};
pub use crate::placement::{AgentsSection, GridPlacement, Placement, RandomPlacement, Starts};
use serde::{Deserialize, Deserializer, Serialize};
use std::path::Path;

/// The file as written. Every table but `agents` is optional and defaults to the
/// paper's ideal study.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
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
    pub timing: Option<TimingSection>,
}

impl ScenarioFile {
    /// Parses scenario text; `file` names it in errors.
    pub fn parse(text: &str, file: &Path) -> Result<ScenarioFile, ScenarioError> {
        let de = toml::Deserializer::parse(text)
            .map_err(|e| ScenarioError::field(file, "(syntax)", syntax_error(text, &e)))?;
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let (field, message) = located(&path, e.into_inner().message());
            let field = if field.is_empty() {
                "(top level)".to_string()
            } else {
                field
            };
            ScenarioError::field(file, field, message)
        })
    }

    /// The file as TOML (without comments); `file` names it in errors.
    pub fn to_toml(&self, file: &Path) -> Result<String, ScenarioError> {
        toml::to_string(self).map_err(|source| ScenarioError::Write {
            file: file.to_path_buf(),
            source,
        })
    }
}

/// A syntax error as one line: where it is, what is wrong, and the start of its line
/// (which names the key), never the whole line, which may be kilobytes long.
fn syntax_error(text: &str, e: &toml::de::Error) -> String {
    let message = e.message().trim();
    let Some(before) = e.span().and_then(|s| text.get(..s.start)) else {
        return message.to_string();
    };
    let start = before.rfind('\n').map_or(0, |i| i + 1);
    let line = before.matches('\n').count() + 1;
    let column = before[start..].chars().count() + 1;
    let source = text[start..].lines().next().unwrap_or("").trim();
    let mut shown: String = source.chars().take(40).collect();
    if shown.len() < source.len() {
        shown.push_str("...");
    }
    format!("line {line}, column {column}: {message} (at `{shown}`)")
}

/// `[[faults.kill]]` entries (`agent`, `step`, optional `restart` step) and an
/// optional `[faults.chaos]` table (`kill_rate` per live agent and step,
/// `restart_after` steps, `min_alive` default 1, `seed` default the scenario's), and
/// `settle_window` (steps after a kill used to measure settling, default 300), and
/// `[timing]`: how the agents pace their loops on the wall clock (`coordinator run
/// --clock wall`; lockstep does not read it). `period_ms` (default: `dt`), `jitter_ms`
/// (a seeded extra delay per turn, default 0), `skew` (the agent's clock runs `1 +
/// skew` times as fast, default 0), `silence_ms` (a peer silent for longer is not used
/// and presumed gone; default the larger of 1 s and 10 periods), and `[[timing.agents]]`
/// entries that set these for one agent (`id`).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TimingSection {
    pub period_ms: Option<f64>,
    pub jitter_ms: Option<f64>,
    pub skew: Option<f64>,
    pub silence_ms: Option<f64>,
    pub agents: Option<Vec<AgentTimingEntry>>,
}

/// One agent's own pacing under `[timing]`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AgentTimingEntry {
    pub id: usize,
    pub period_ms: Option<f64>,
    pub jitter_ms: Option<f64>,
    pub skew: Option<f64>,
}

/// `[[faults.network]]` entries (faults on the messages between agents).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FaultsSection {
    pub kill: Option<Vec<KillEntry>>,
    pub chaos: Option<ChaosSection>,
    pub settle_window: Option<usize>,
    pub network: Option<Vec<NetworkEntry>>,
}

/// One network fault: `kind` ("delay", "loss", "duplicate", "reorder", "partition",
/// "pause"), `from` and `to` (agent ids; default all; for a pause, `from` is the agents
/// paused and `to` is not taken), `steps = [start, end)`, `ticks` (delay in
/// steps, or the reorder window, default 1), `jitter` (extra seeded delay `0..=jitter`),
/// `probability` (loss, duplicate, reorder), `symmetric` (partition both ways).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkEntry {
    pub kind: String,
    pub from: Option<Vec<usize>>,
    pub to: Option<Vec<usize>>,
    pub steps: [usize; 2],
    pub ticks: Option<u32>,
    pub jitter: Option<u32>,
    pub probability: Option<f64>,
    pub symmetric: Option<bool>,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct KillEntry {
    pub agent: usize,
    pub step: usize,
    pub restart: Option<usize>,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ChaosSection {
    pub kill_rate: f64,
    pub restart_after: Option<usize>,
    pub min_alive: Option<usize>,
    pub seed: Option<u64>,
}

/// Each robot's target sensor: noise `sigma0 + kappa * d`, `range` (m, default
/// unlimited), `blackouts = [[start_step, end_step], ...]` (end exclusive).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SensingSection {
    pub sigma0: Option<f64>,
    pub kappa: Option<f64>,
    pub range: Option<f64>,
    #[serde(default, deserialize_with = "step_pairs")]
    pub blackouts: Option<Vec<[usize; 2]>>,
}

/// Where the controllers' target comes from: `source = "told"` (the default: they
/// are told, see `[told]`) or `source = "consensus"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "source", rename_all = "kebab-case")]
pub enum EstimationSection {
    Told(ToldSource),
    Consensus(ConsensusSource),
}

/// `source = "told"` takes no other field.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ToldSource {}

/// Each agent runs a Kalman consensus filter with `consensus_gain` (eps),
/// `accel_noise` (q), `base_sigma` (the density's spread without uncertainty, default
/// from `[density.spread]`), and a prior at `prior_position` with
/// `prior_position_sigma` and `prior_velocity_sigma`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ConsensusSource {
    pub consensus_gain: Option<f64>,
    pub accel_noise: Option<f64>,
    pub base_sigma: Option<f64>,
    pub prior_position: Option<[f64; 2]>,
    pub prior_position_sigma: Option<f64>,
    pub prior_velocity_sigma: Option<f64>,
}

#[derive(Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
enum SourceTag {
    #[default]
    Told,
    Consensus,
}

impl<'de> Deserialize<'de> for EstimationSection {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let t = Tagged::read(d, "source")?;
        match t.kind()? {
            SourceTag::Told => t.variant().map(Self::Told),
            SourceTag::Consensus => t.variant().map(Self::Consensus),
        }
    }
}

/// Whom agents hear. `discovery`: `"everyone"` (the default without a radius),
/// `"radius"` (the default with one: agents hear only agents within `radius` m) or
/// `"adaptive"` (each agent asks for the range that makes its cell certain, widened
/// by the relative `margin`, default 0.1).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CommunicationSection {
    pub discovery: Option<String>,
    pub radius: Option<f64>,
    pub margin: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ArenaSection {
    pub xmin: f64,
    pub xmax: f64,
    pub ymin: f64,
    pub ymax: f64,
}

/// How the robots move: `model = "single-integrator"` (the default) or
/// `model = "unicycle"`; both take `v_max`, the speed limit in m/s (default 0.2).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum DynamicsSection {
    SingleIntegrator(SingleIntegratorModel),
    Unicycle(UnicycleModel),
}

impl Default for DynamicsSection {
    fn default() -> Self {
        DynamicsSection::SingleIntegrator(SingleIntegratorModel { v_max: None })
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SingleIntegratorModel {
    pub v_max: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct UnicycleModel {
    pub v_max: Option<f64>,
    /// Initial headings in degrees, one per agent (default 0).
    pub headings_deg: Option<Vec<f64>>,
    /// Projection distance of the coverage point (default 0.05 m).
    pub projection_distance: Option<f64>,
    /// Relative standard deviation of the applied `(v, omega)`.
    pub actuator_noise: Option<f64>,
    /// Standard deviation of the position each robot is told (m).
    pub localisation_noise: Option<f64>,
}

#[derive(Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
enum ModelTag {
    #[default]
    SingleIntegrator,
    Unicycle,
}

impl<'de> Deserialize<'de> for DynamicsSection {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let t = Tagged::read(d, "model")?;
        match t.kind()? {
            ModelTag::SingleIntegrator => t.variant().map(Self::SingleIntegrator),
            ModelTag::Unicycle => t.variant().map(Self::Unicycle),
        }
    }
}

/// Decentralised barrier certificates: `gamma` (default 100), `radius` (0.17 m).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SafetySection {
    pub gamma: Option<f64>,
    pub radius: Option<f64>,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSection {
    /// `lloyd`, `tvd-cortes`, `tvd-d1`, `tvd-d<k>`, `tvd-central` (default tvd-d1).
    pub name: Option<String>,
    /// Gain `k` (default 0.9).
    pub k: Option<f64>,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DensitySection {
    /// Bump height (default 1).
    pub a: Option<f64>,
    /// Floor (default 1e-5).
    pub b: Option<f64>,
    pub spread: Option<SpreadSection>,
}

/// The density's spread over time: `schedule = "constant"` (the default) or
/// `schedule = "linear"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "schedule", rename_all = "kebab-case")]
pub enum SpreadSection {
    Constant(ConstantSpread),
    Linear(LinearSpread),
}

/// `gamma` or `sigma` (sigma = sqrt(0.5 / gamma); default gamma 10).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ConstantSpread {
    pub gamma: Option<f64>,
    pub sigma: Option<f64>,
}

/// From `sigma_start` to `sigma_end` over `over_steps` (default: the run's steps).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LinearSpread {
    pub sigma_start: f64,
    pub sigma_end: f64,
    pub over_steps: Option<usize>,
}

#[derive(Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
enum ScheduleTag {
    #[default]
    Constant,
    Linear,
}

impl<'de> Deserialize<'de> for SpreadSection {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let t = Tagged::read(d, "schedule")?;
        match t.kind()? {
            ScheduleTag::Constant => t.variant().map(Self::Constant),
            ScheduleTag::Linear => t.variant().map(Self::Linear),
        }
    }
}

/// The target's path: `path = "static"` (the default) or `path = "lemniscate"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "path", rename_all = "kebab-case")]
pub enum TargetSection {
    Static(StaticPath),
    Lemniscate(LemniscatePath),
}

/// `position` (default (1.2, 0)).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StaticPath {
    pub position: Option<[f64; 2]>,
}

/// `amplitude` (default 1.2), `peak_speed` (default 0), optional `centre` and
/// `phase` (radians).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LemniscatePath {
    pub amplitude: Option<f64>,
    pub peak_speed: Option<f64>,
    pub centre: Option<[f64; 2]>,
    pub phase: Option<f64>,
}

#[derive(Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
enum PathTag {
    #[default]
    Static,
    Lemniscate,
}

impl<'de> Deserialize<'de> for TargetSection {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let t = Tagged::read(d, "path")?;
        match t.kind()? {
            PathTag::Static => t.variant().map(Self::Static),
            PathTag::Lemniscate => t.variant().map(Self::Lemniscate),
        }
    }
}

/// What the controllers are told: `velocity_scale`, `velocity_rotation_deg`,
/// `spread_rate` (whether the spread's rate is known).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ToldSection {
    pub velocity_scale: Option<f64>,
    pub velocity_rotation_deg: Option<f64>,
    pub spread_rate: Option<bool>,
}

/// `[[start, end], ...]`, each exactly two steps: read as lists and checked, because a
/// fixed-size array read from TOML ignores numbers past its size.
fn step_pairs<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Vec<[usize; 2]>>, D::Error> {
    let lists: Option<Vec<Vec<usize>>> = serde::Deserialize::deserialize(d)?;
    lists
        .map(|lists| {
            lists
                .into_iter()
                .map(|l| match l.as_slice() {
                    &[start, end] => Ok([start, end]),
                    other => Err(serde::de::Error::custom(format!(
                        "expected [start_step, end_step], got {} numbers",
                        other.len()
                    ))),
                })
                .collect()
        })
        .transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_syntax_error_is_one_short_line_that_shows_the_key() {
        // Nested past the parser's depth limit, on one line of 6 kB.
        let deep = format!(
            "steps = 3\nstarts = {}0{}\n",
            "[".repeat(3000),
            "]".repeat(3000)
        );
        let e = ScenarioFile::parse(&deep, Path::new("deep.toml")).unwrap_err();
        let e = e.to_string();
        assert!(e.len() < 300 && !e.contains('\n'), "{e}");
        assert!(
            e.starts_with("deep.toml: field `(syntax)`: line 2, column ")
                && e.ends_with(&format!("(at `starts = {}...`)", "[".repeat(31))),
            "{e}"
        );
        let e = ScenarioFile::parse("[agents", Path::new("t.toml")).unwrap_err();
        assert!(e.to_string().contains("line 1, column "), "{e}");
    }
}
