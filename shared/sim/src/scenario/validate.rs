//! From the file as written to a [`Scenario`]: one check per table, applying the
//! defaults.
//!
//! Contract: a value out of range is refused with the file and the dotted field
//! (`dynamics.v_max`); a valid file gives the same scenario every time.

use super::raw::*;
use super::{Dynamics, Scenario, ScenarioError, Timing};
use crate::faults::{Chaos, FaultSchedule, ScheduledKill};
use crate::sensing::{Blackout, SensorModel};
use coverage_core::agent::{ConsensusConfig, Estimation};
use coverage_core::barrier::BarrierParams;
use coverage_core::controller::{Controller, UnknownController};
use coverage_core::discovery::Discovery;
use coverage_core::geom::{Arena, Vec2};
use coverage_core::kcf::{CvModel, Mat4, Vec4};
use coverage_core::target::{SpreadSchedule, Target, TargetPath, Told};
use coverage_link::wall::AgentTiming;
use std::path::Path;

/// The spread without `gamma` or `sigma`: gamma = 10.
fn default_sigma() -> f64 {
    (0.5f64 / 10.0).sqrt()
}

/// Builds the errors of one file and checks single values.
pub(crate) struct Check<'a> {
    file: &'a Path,
}

impl Check<'_> {
    pub(crate) fn error(
        &self,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> ScenarioError {
        ScenarioError::field(self.file, field, message)
    }

    fn positive(&self, field: &str, v: f64) -> Result<f64, ScenarioError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(self.error(field, format!("must be a positive number, got {v}")))
        }
    }

    fn finite(&self, field: &str, v: f64) -> Result<f64, ScenarioError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.error(field, format!("must be finite, got {v}")))
        }
    }

    /// `v` within `[lo, hi]` (the range in which every integral stays finite).
    fn within(
        &self,
        field: &str,
        v: f64,
        lo: f64,
        hi: f64,
        unit: &str,
    ) -> Result<f64, ScenarioError> {
        if v.is_finite() && (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(self.error(
                field,
                format!("must be within [{lo:e}, {hi:e}]{unit}, got {}", shown(v)),
            ))
        }
    }

    /// `v` (already checked otherwise) at most `hi`.
    fn at_most(&self, field: &str, v: f64, hi: f64) -> Result<f64, ScenarioError> {
        if v <= hi {
            Ok(v)
        } else {
            Err(self.error(field, format!("must be at most {hi:e}, got {}", shown(v))))
        }
    }

    fn non_negative(&self, field: &str, v: f64) -> Result<f64, ScenarioError> {
        let v = self.finite(field, v)?;
        if v < 0.0 {
            return Err(self.error(field, "must be >= 0"));
        }
        Ok(v)
    }

    /// A point of the target's path: finite, within [`LARGE`] of the origin on each axis.
    fn point(&self, field: &str, [x, y]: [f64; 2]) -> Result<Vec2, ScenarioError> {
        if [x, y].iter().all(|v| v.is_finite() && v.abs() <= LARGE) {
            Ok(Vec2::new(x, y))
        } else {
            Err(self.error(
                field,
                format!("must be finite and within [-{LARGE:e}, {LARGE:e}] m, got ({x}, {y})"),
            ))
        }
    }
}

impl ScenarioFile {
    /// Checks every table and applies the defaults; `file` names the file in errors
    /// and, without a `name`, names the scenario by its stem.
    pub fn validate(&self, file: &Path) -> Result<Scenario, ScenarioError> {
        let check = Check { file };
        let steps = self.steps.unwrap_or(1500);
        if steps == 0 || steps > 10_000_000 {
            return Err(check.error("steps", format!("must be in 1..=10000000, got {steps}")));
        }
        let dt = check.positive("dt", self.dt.unwrap_or(0.033))?;
        if dt > 1.0 {
            return Err(check.error("dt", format!("must be at most 1 s, got {dt}")));
        }
        if dt < DT_MIN {
            return Err(check.error(
                "dt",
                format!("must be at least {DT_MIN:e} s, got {}", shown(dt)),
            ));
        }
        let seed = self.seed.unwrap_or(0);
        let arena = match &self.arena {
            None => Arena::ROBOTARIUM,
            Some(a) => a.validate(&check)?,
        };
        let starts = self.agents.starts(&check, &arena, seed)?;
        let motion = self
            .dynamics
            .clone()
            .unwrap_or_default()
            .validate(&check, starts.len())?;
        let safety = self
            .safety
            .as_ref()
            .map(|s| s.validate(&check))
            .transpose()?;
        let (controller, gain) = self
            .controller
            .clone()
            .unwrap_or_default()
            .validate(&check)?;
        let density = self
            .density
            .clone()
            .unwrap_or_default()
            .validate(&check, steps, dt)?;
        let path = match &self.target {
            None => TargetPath::Static {
                position: Vec2::new(1.2, 0.0),
            },
            Some(t) => t.validate(&check)?,
        };
        let told = self
            .told
            .as_ref()
            .map_or(Ok(Told::default()), |t| t.validate(&check))?;
        let sensing = self
            .sensing
            .as_ref()
            .map(|s| s.validate(&check, seed))
            .transpose()?;
        let estimation = match &self.estimation {
            None => Estimation::Told,
            Some(e) => e.validate(&check, sensing.is_some(), density.spread.sigma(0.0).0, dt)?,
        };
        let discovery = match &self.communication {
            None => Discovery::Everyone,
            Some(c) => c.validate(&check)?,
        };
        let faults = match &self.faults {
            None => FaultSchedule::default(),
            Some(f) => f.validate(&check, starts.len(), steps, seed)?,
        };
        let timing = self
            .timing
            .clone()
            .unwrap_or_default()
            .validate(&check, starts.len(), dt)?;
        Ok(Scenario {
            timing,
            name: plain_name(&check, self.name.clone().unwrap_or_else(|| stem(file)))?,
            description: self.description.clone().unwrap_or_default(),
            steps,
            dt,
            seed,
            arena,
            starts,
            dynamics: motion.dynamics,
            v_max: motion.v_max,
            controller,
            gain,
            density_height: density.height,
            density_floor: density.floor,
            target: Target {
                path,
                spread: density.spread,
            },
            told,
            discovery,
            sensing,
            start_headings: motion.headings,
            safety,
            estimation,
            faults,
        })
    }
}

fn stem(file: &Path) -> String {
    file.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scenario".into())
}

/// A number as a user reads it: plain when ordinary, in exponent form when huge or tiny.
fn shown(v: f64) -> String {
    if v != 0.0 && v.is_finite() && !(1e-4..1e6).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        v.to_string()
    }
}

/// A scenario's name names its run folder under `runs/`: letters, digits, `-`, `_` and
/// `.`, not starting with `.`, at most 64 characters (never a path).
fn plain_name(check: &Check, name: String) -> Result<String, ScenarioError> {
    let plain = !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if plain {
        Ok(name)
    } else {
        let shown: String = name.chars().take(64).collect();
        Err(check.error(
            "name",
            format!("must be a plain name (letters, digits, - _ .; not a path), got {shown:?}"),
        ))
    }
}

/// The largest arena bound, in metres: beyond it the integrals lose every digit.
const ARENA_LIMIT: f64 = 1e4;
/// The density's spread (m): beyond these its moments over a cell underflow or
/// overflow.
const SIGMA_RANGE: (f64, f64) = (1e-3, 1e3);
/// The shortest step (s): shorter, a schedule's rate over the run overflows.
const DT_MIN: f64 = 1e-6;
/// The density's height and floor: beyond this the cost over a large arena overflows.
const DENSITY_LIMIT: f64 = 1e100;
/// Speeds (m/s), relative noises and scales, and the target's and the filter's
/// positions (m): far beyond any robot or target, this keeps a step's arithmetic finite.
const LARGE: f64 = 1e6;
/// The filter's standard deviations, prior and sensed (m, m/s): beyond these its
/// covariances underflow to singular, or lose every digit when inverted.
const FILTER_SIGMA_RANGE: (f64, f64) = (1e-6, 1e6);
/// The filter's process noise (m^2/s^3) and consensus gain: beyond these its
/// estimates diverge within a run (the run stops on a non-finite covariance).
const ACCEL_NOISE_LIMIT: f64 = 100.0;
const CONSENSUS_GAIN_LIMIT: f64 = 10.0;

/// The longest loop period, jitter and silence bound (ms): an hour.
const TIMING_LIMIT_MS: f64 = 3.6e6;

impl TimingSection {
    fn validate(&self, check: &Check, agents: usize, dt: f64) -> Result<Timing, ScenarioError> {
        let ms = |field: &str, v: Option<f64>, default: f64, zero_ok: bool| {
            let v = v.unwrap_or(default);
            let v = if zero_ok {
                check.non_negative(field, v)?
            } else {
                check.positive(field, v)?
            };
            Ok::<f64, ScenarioError>(check.at_most(field, v, TIMING_LIMIT_MS)? / 1e3)
        };
        let skew = |field: &str, v: Option<f64>| {
            let v = check.finite(field, v.unwrap_or(0.0))?;
            if v.abs() >= 0.5 {
                return Err(check.error(field, format!("must be within (-0.5, 0.5), got {v}")));
            }
            Ok(v)
        };
        let base = AgentTiming {
            period: ms("timing.period_ms", self.period_ms, dt * 1e3, false)?,
            jitter: ms("timing.jitter_ms", self.jitter_ms, 0.0, true)?,
            skew: skew("timing.skew", self.skew)?,
        };
        let mut each = vec![base; agents];
        let mut set = vec![false; agents];
        for (k, e) in self.agents.iter().flatten().enumerate() {
            let field = |f: &str| format!("timing.agents[{k}].{f}");
            if e.id >= agents {
                return Err(check.error(
                    field("id"),
                    format!("names agent {}, of a run of {agents}", e.id),
                ));
            }
            if std::mem::replace(&mut set[e.id], true) {
                return Err(check.error(field("id"), format!("agent {} is set twice", e.id)));
            }
            each[e.id] = AgentTiming {
                period: match e.period_ms {
                    Some(_) => ms(&field("period_ms"), e.period_ms, 0.0, false)?,
                    None => base.period,
                },
                jitter: match e.jitter_ms {
                    Some(_) => ms(&field("jitter_ms"), e.jitter_ms, 0.0, true)?,
                    None => base.jitter,
                },
                skew: match e.skew {
                    Some(_) => skew(&field("skew"), e.skew)?,
                    None => base.skew,
                },
            };
        }
        for (i, a) in each.iter().enumerate() {
            if a.jitter >= a.period {
                let field = match self.agents.iter().flatten().position(|e| e.id == i) {
                    Some(k) => format!("timing.agents[{k}].jitter_ms"),
                    None => "timing.jitter_ms".to_string(),
                };
                return Err(check.error(
                    field,
                    format!(
                        "must be less than agent {i}'s period, {} ms, got {} ms",
                        a.period * 1e3,
                        a.jitter * 1e3
                    ),
                ));
            }
        }
        let slowest = each
            .iter()
            .map(|a| (a.period + a.jitter) / (1.0 + a.skew))
            .fold(0.0, f64::max);
        let silence = ms(
            "timing.silence_ms",
            self.silence_ms,
            (10.0 * slowest * 1e3).max(1e3),
            false,
        )?;
        if silence < slowest {
            return Err(check.error(
                "timing.silence_ms",
                format!(
                    "must be at least the slowest agent's period with its jitter, {} ms",
                    slowest * 1e3
                ),
            ));
        }
        Ok(Timing {
            agents: each,
            silence,
        })
    }
}

impl ArenaSection {
    fn validate(&self, check: &Check) -> Result<Arena, ScenarioError> {
        for (field, v) in [
            ("arena.xmin", self.xmin),
            ("arena.xmax", self.xmax),
            ("arena.ymin", self.ymin),
            ("arena.ymax", self.ymax),
        ] {
            check.within(field, v, -ARENA_LIMIT, ARENA_LIMIT, " m")?;
        }
        Arena::new(self.xmin, self.xmax, self.ymin, self.ymax)
            .map_err(|e| check.error("arena", e.to_string()))
    }
}

/// The `[dynamics]` table's values.
struct Motion {
    dynamics: Dynamics,
    v_max: f64,
    /// Radians, one per agent.
    headings: Vec<f64>,
}

impl DynamicsSection {
    fn validate(&self, check: &Check, agents: usize) -> Result<Motion, ScenarioError> {
        let (dynamics, v_max, headings) = match self {
            DynamicsSection::SingleIntegrator(s) => (Dynamics::SingleIntegrator, s.v_max, None),
            DynamicsSection::Unicycle(u) => (u.dynamics(check)?, u.v_max, u.headings_deg.as_ref()),
        };
        let headings = match headings {
            None => vec![0.0; agents],
            Some(h) if h.len() == agents => h
                .iter()
                .map(|v| {
                    check
                        .finite("dynamics.headings_deg", *v)
                        .map(f64::to_radians)
                })
                .collect::<Result<_, _>>()?,
            Some(h) => {
                return Err(check.error(
                    "dynamics.headings_deg",
                    format!("has {} headings for {agents} agents", h.len()),
                ));
            }
        };
        let v_max = check.positive("dynamics.v_max", v_max.unwrap_or(0.2))?;
        Ok(Motion {
            dynamics,
            v_max: check.at_most("dynamics.v_max", v_max, LARGE)?,
            headings,
        })
    }
}

impl UnicycleModel {
    fn dynamics(&self, check: &Check) -> Result<Dynamics, ScenarioError> {
        let projection = check.positive(
            "dynamics.projection_distance",
            self.projection_distance
                .unwrap_or(coverage_core::unicycle::PROJECTION_DISTANCE),
        )?;
        let actuator_noise = check.non_negative(
            "dynamics.actuator_noise",
            self.actuator_noise.unwrap_or(0.0),
        )?;
        Ok(Dynamics::Unicycle {
            projection: check.at_most("dynamics.projection_distance", projection, ARENA_LIMIT)?,
            actuator_noise: check.at_most("dynamics.actuator_noise", actuator_noise, LARGE)?,
            localisation_noise: check.non_negative(
                "dynamics.localisation_noise",
                self.localisation_noise.unwrap_or(0.0),
            )?,
        })
    }
}

impl CommunicationSection {
    /// Default relative widening of an adaptive range.
    const DEFAULT_MARGIN: f64 = 0.1;

    fn validate(&self, check: &Check) -> Result<Discovery, ScenarioError> {
        let radius = self
            .radius
            .map(|r| check.positive("communication.radius", r))
            .transpose()?;
        let mode = self.discovery.as_deref().unwrap_or(if radius.is_some() {
            "radius"
        } else {
            "everyone"
        });
        if self.margin.is_some() && mode != "adaptive" {
            return Err(check.error(
                "communication.margin",
                format!("applies to discovery = \"adaptive\" only, not \"{mode}\""),
            ));
        }
        match (mode, radius) {
            ("everyone", None) => Ok(Discovery::Everyone),
            ("radius", Some(r)) => Ok(Discovery::Radius(r)),
            ("radius", None) => Err(check.error(
                "communication.radius",
                "discovery = \"radius\" needs a radius (m)",
            )),
            ("everyone" | "adaptive", Some(_)) => Err(check.error(
                "communication.radius",
                format!("a fixed radius contradicts discovery = \"{mode}\""),
            )),
            ("adaptive", None) => {
                let margin = self.margin.unwrap_or(Self::DEFAULT_MARGIN);
                let margin = check.non_negative("communication.margin", margin)?;
                Ok(Discovery::Adaptive {
                    margin: check.at_most("communication.margin", margin, 10.0)?,
                })
            }
            (other, _) => Err(check.error(
                "communication.discovery",
                format!("unknown mode `{other}`: expected everyone, radius or adaptive"),
            )),
        }
    }
}

impl SafetySection {
    fn validate(&self, check: &Check) -> Result<BarrierParams, ScenarioError> {
        Ok(BarrierParams {
            gamma: check.positive("safety.gamma", self.gamma.unwrap_or(100.0))?,
            safety_radius: check.positive("safety.radius", self.radius.unwrap_or(0.17))?,
        })
    }
}

impl ControllerSection {
    fn validate(&self, check: &Check) -> Result<(Controller, f64), ScenarioError> {
        let controller = match &self.name {
            None => Controller::TvdD(1),
            Some(n) => n
                .parse()
                .map_err(|e: UnknownController| check.error("controller.name", e.to_string()))?,
        };
        Ok((
            controller,
            check.positive("controller.k", self.k.unwrap_or(0.9))?,
        ))
    }
}

/// The `[density]` table's values.
struct Density {
    height: f64,
    floor: f64,
    spread: SpreadSchedule,
}

impl DensitySection {
    fn validate(&self, check: &Check, steps: usize, dt: f64) -> Result<Density, ScenarioError> {
        let height = check.non_negative("density.a", self.a.unwrap_or(1.0))?;
        let floor = check.positive("density.b", self.b.unwrap_or(1e-5))?;
        Ok(Density {
            height: check.at_most("density.a", height, DENSITY_LIMIT)?,
            floor: check.at_most("density.b", floor, DENSITY_LIMIT)?,
            spread: match &self.spread {
                None => SpreadSchedule::Constant {
                    sigma: default_sigma(),
                },
                Some(s) => s.validate(check, steps, dt)?,
            },
        })
    }
}

impl SpreadSection {
    fn validate(
        &self,
        check: &Check,
        steps: usize,
        dt: f64,
    ) -> Result<SpreadSchedule, ScenarioError> {
        match self {
            SpreadSection::Constant(c) => {
                let sigma = match (c.gamma, c.sigma) {
                    (Some(_), Some(_)) => {
                        return Err(check
                            .error("density.spread", "give either `gamma` or `sigma`, not both"));
                    }
                    (Some(g), None) => {
                        let (lo, hi) = SIGMA_RANGE;
                        // sigma = sqrt(0.5 / gamma) within the range.
                        let g = check.within(
                            "density.spread.gamma",
                            g,
                            0.5 / (hi * hi),
                            0.5 / (lo * lo),
                            "",
                        )?;
                        (0.5 / g).sqrt()
                    }
                    (None, Some(s)) => check.within(
                        "density.spread.sigma",
                        s,
                        SIGMA_RANGE.0,
                        SIGMA_RANGE.1,
                        " m",
                    )?,
                    (None, None) => default_sigma(),
                };
                Ok(SpreadSchedule::Constant { sigma })
            }
            SpreadSection::Linear(l) => {
                let over = l.over_steps.unwrap_or(steps);
                if over == 0 {
                    return Err(check.error("density.spread.over_steps", "must be positive"));
                }
                let (lo, hi) = SIGMA_RANGE;
                Ok(SpreadSchedule::Linear {
                    start: check.within(
                        "density.spread.sigma_start",
                        l.sigma_start,
                        lo,
                        hi,
                        " m",
                    )?,
                    end: check.within("density.spread.sigma_end", l.sigma_end, lo, hi, " m")?,
                    duration: over as f64 * dt,
                })
            }
        }
    }
}

impl TargetSection {
    fn validate(&self, check: &Check) -> Result<TargetPath, ScenarioError> {
        match self {
            TargetSection::Static(s) => Ok(TargetPath::Static {
                position: check.point("target.position", s.position.unwrap_or([1.2, 0.0]))?,
            }),
            TargetSection::Lemniscate(l) => {
                let amplitude = check.positive("target.amplitude", l.amplitude.unwrap_or(1.2))?;
                let peak_speed =
                    check.non_negative("target.peak_speed", l.peak_speed.unwrap_or(0.0))?;
                Ok(TargetPath::Lemniscate {
                    centre: check.point("target.centre", l.centre.unwrap_or([0.0, 0.0]))?,
                    amplitude: check.at_most("target.amplitude", amplitude, LARGE)?,
                    peak_speed: check.at_most("target.peak_speed", peak_speed, LARGE)?,
                    phase: check.finite("target.phase", l.phase.unwrap_or(0.0))?,
                })
            }
        }
    }
}

impl ToldSection {
    fn validate(&self, check: &Check) -> Result<Told, ScenarioError> {
        let rotation = self.velocity_rotation_deg.unwrap_or(0.0);
        Ok(Told {
            velocity_scale: check.within(
                "told.velocity_scale",
                self.velocity_scale.unwrap_or(1.0),
                -LARGE,
                LARGE,
                "",
            )?,
            velocity_rotation: check
                .finite("told.velocity_rotation_deg", rotation)?
                .to_radians(),
            spread_rate: self.spread_rate.unwrap_or(true),
        })
    }
}

impl SensingSection {
    fn validate(&self, check: &Check, seed: u64) -> Result<SensorModel, ScenarioError> {
        let blackouts = self
            .blackouts
            .iter()
            .flatten()
            .enumerate()
            .map(|(k, &[start, end])| {
                if start < end {
                    Ok(Blackout { start, end })
                } else {
                    Err(check.error(
                        format!("sensing.blackouts[{k}]"),
                        format!("start {start} must be before end {end}"),
                    ))
                }
            })
            .collect::<Result<_, _>>()?;
        let sigma0 = check.finite("sensing.sigma0", self.sigma0.unwrap_or(0.02))?;
        let kappa = check.finite("sensing.kappa", self.kappa.unwrap_or(0.05))?;
        if sigma0 <= 0.0 || kappa < 0.0 {
            return Err(check.error("sensing", "need sigma0 > 0 and kappa >= 0"));
        }
        let (lo, hi) = FILTER_SIGMA_RANGE;
        Ok(SensorModel {
            sigma0: check.within("sensing.sigma0", sigma0, lo, hi, " m")?,
            kappa: check.at_most("sensing.kappa", kappa, LARGE)?,
            range: self
                .range
                .map(|r| check.positive("sensing.range", r))
                .transpose()?,
            blackouts,
            seed,
        })
    }
}

impl EstimationSection {
    /// `base_sigma` is the default spread without uncertainty (the density's at t = 0).
    fn validate(
        &self,
        check: &Check,
        sensing: bool,
        base_sigma: f64,
        dt: f64,
    ) -> Result<Estimation, ScenarioError> {
        match self {
            EstimationSection::Told(_) => Ok(Estimation::Told),
            EstimationSection::Consensus(_) if !sensing => Err(check.error(
                "estimation.source",
                "consensus estimation needs a [sensing] table",
            )),
            EstimationSection::Consensus(c) => c.validate(check, base_sigma, dt),
        }
    }
}

impl ConsensusSource {
    fn validate(
        &self,
        check: &Check,
        base_sigma: f64,
        dt: f64,
    ) -> Result<Estimation, ScenarioError> {
        let [x, y] = self.prior_position.unwrap_or([0.0, 0.0]);
        let (lo, hi) = FILTER_SIGMA_RANGE;
        let ps = check.within(
            "estimation.prior_position_sigma",
            self.prior_position_sigma.unwrap_or(1.0),
            lo,
            hi,
            " m",
        )?;
        let vs = check.within(
            "estimation.prior_velocity_sigma",
            self.prior_velocity_sigma.unwrap_or(0.2),
            lo,
            hi,
            " m/s",
        )?;
        let gain = check.finite(
            "estimation.consensus_gain",
            self.consensus_gain.unwrap_or(0.5),
        )?;
        let gain = check.at_most("estimation.consensus_gain", gain, CONSENSUS_GAIN_LIMIT)?;
        let accel_noise =
            check.positive("estimation.accel_noise", self.accel_noise.unwrap_or(0.01))?;
        let accel_noise =
            check.at_most("estimation.accel_noise", accel_noise, ACCEL_NOISE_LIMIT)?;
        Ok(Estimation::Consensus(ConsensusConfig {
            gain: gain.max(0.0),
            model: CvModel { dt, accel_noise },
            base_sigma: check.within(
                "estimation.base_sigma",
                self.base_sigma.unwrap_or(base_sigma),
                SIGMA_RANGE.0,
                SIGMA_RANGE.1,
                " m",
            )?,
            prior_mean: Vec4::new(
                check.within("estimation.prior_position", x, -LARGE, LARGE, " m")?,
                check.within("estimation.prior_position", y, -LARGE, LARGE, " m")?,
                0.0,
                0.0,
            ),
            prior_cov: Mat4::from_diagonal(&Vec4::new(ps * ps, ps * ps, vs * vs, vs * vs)),
        }))
    }
}

impl FaultsSection {
    fn validate(
        &self,
        check: &Check,
        agents: usize,
        steps: usize,
        seed: u64,
    ) -> Result<FaultSchedule, ScenarioError> {
        let mut kills: Vec<ScheduledKill> = Vec::new();
        for (i, k) in self.kill.iter().flatten().enumerate() {
            kills.push(k.validate(check, i, &kills, agents, steps)?);
        }
        // Somebody must be alive at every step for the cost to be defined.
        for k in &kills {
            let dead = kills
                .iter()
                .filter(|o| o.step <= k.step && o.restart.is_none_or(|r| r > k.step))
                .count();
            if dead >= agents {
                return Err(check.error(
                    "faults.kill",
                    format!("every agent is dead at step {}", k.step),
                ));
            }
        }
        let settle_window = self.settle_window.unwrap_or(crate::faults::SETTLE_WINDOW);
        if settle_window < 10 {
            return Err(check.error(
                "faults.settle_window",
                format!("must be at least 10 steps, got {settle_window}"),
            ));
        }
        let mut network = Vec::new();
        for (i, n) in self.network.iter().flatten().enumerate() {
            network.push(n.validate(check, i, agents, steps)?);
        }
        Ok(FaultSchedule {
            kills,
            chaos: self
                .chaos
                .as_ref()
                .map(|c| c.validate(check, agents, seed))
                .transpose()?,
            settle_window,
            network: coverage_link::netfault::NetFaults {
                seed,
                faults: network,
            },
        })
    }
}

impl KillEntry {
    /// The `i`th kill, given the ones before it.
    fn validate(
        &self,
        check: &Check,
        i: usize,
        earlier: &[ScheduledKill],
        agents: usize,
        steps: usize,
    ) -> Result<ScheduledKill, ScenarioError> {
        let field = |f: &str| format!("faults.kill[{i}].{f}");
        if self.agent >= agents {
            return Err(check.error(
                field("agent"),
                format!(
                    "agent {} does not exist: the scenario has {agents} (ids 0..{agents})",
                    self.agent
                ),
            ));
        }
        if self.step >= steps {
            return Err(check.error(
                field("step"),
                format!("step {} is past the run's {steps} steps", self.step),
            ));
        }
        if let Some(r) = self.restart
            && r <= self.step
        {
            return Err(check.error(
                field("restart"),
                format!("must come after the kill at step {}, got {r}", self.step),
            ));
        }
        // Kills of one agent must not overlap: the agent is alive at each kill.
        let overlap = earlier.iter().position(|o| {
            o.agent == self.agent && self.step >= o.step && o.restart.is_none_or(|r| self.step < r)
        });
        if let Some(j) = overlap {
            return Err(check.error(
                field("step"),
                format!(
                    "agent {} is already dead at step {} (killed by faults.kill[{j}])",
                    self.agent, self.step
                ),
            ));
        }
        Ok(ScheduledKill {
            agent: self.agent,
            step: self.step,
            restart: self.restart,
        })
    }
}

/// A network fault given field by field outside a file (`coordinator net` against a
/// live run of `agents` agents and `steps` steps), checked as a `[[faults.network]]`
/// entry would be; on error, the field (`ticks`, `from`, ...) and what is wrong.
pub fn network_fault(
    entry: &NetworkEntry,
    agents: usize,
    steps: usize,
) -> Result<coverage_link::netfault::NetFault, (String, String)> {
    let check = Check {
        file: Path::new("coordinator net"),
    };
    entry
        .validate(&check, 0, agents, steps)
        .map_err(|e| match e {
            ScenarioError::Field { field, message, .. } => {
                let name = field.rsplit('.').next().unwrap_or(&field).to_string();
                (name, message)
            }
            other => (String::new(), other.to_string()),
        })
}

impl NetworkEntry {
    /// The entry that states `f` (only the fields its kind takes).
    pub fn of(f: &coverage_link::netfault::NetFault) -> NetworkEntry {
        use coverage_link::netfault::FaultKind::*;
        let (ticks, jitter, probability, symmetric) = match f.kind {
            Delay => (
                Some(f.ticks),
                (f.jitter > 0).then_some(f.jitter),
                None,
                None,
            ),
            Reorder => (Some(f.ticks), None, Some(f.probability), None),
            Loss | Duplicate => (None, None, Some(f.probability), None),
            Partition => (None, None, None, f.symmetric.then_some(true)),
            Pause => (None, None, None, None),
        };
        NetworkEntry {
            kind: f.kind.name().to_string(),
            from: f.from.clone(),
            to: f.to.clone(),
            steps: [f.steps[0] as usize, f.steps[1] as usize],
            ticks,
            jitter,
            probability,
            symmetric,
        }
    }
}

/// `text` (a scenario file) with `faults` appended as `[[faults.network]]` entries,
/// under a comment that says where they came from: what a run that had faults added
/// live writes as its `scenario.toml`, so `simulate` plays them too.
pub fn with_live_network_faults(
    text: &str,
    faults: &[coverage_link::netfault::NetFault],
) -> Result<String, toml::ser::Error> {
    #[derive(serde::Serialize)]
    struct Faults {
        network: Vec<NetworkEntry>,
    }
    #[derive(serde::Serialize)]
    struct Tail {
        faults: Faults,
    }
    let tail = toml::to_string(&Tail {
        faults: Faults {
            network: faults.iter().map(NetworkEntry::of).collect(),
        },
    })?;
    Ok(format!(
        "{}

# Added while the run went, by `coordinator net`, at the steps it played them:
{tail}",
        text.trim_end()
    ))
}

impl NetworkEntry {
    /// The `i`th `[[faults.network]]` entry.
    fn validate(
        &self,
        check: &Check,
        i: usize,
        agents: usize,
        steps: usize,
    ) -> Result<coverage_link::netfault::NetFault, ScenarioError> {
        use coverage_link::netfault::{FaultKind, NetFault};
        let field = |f: &str| format!("faults.network[{i}].{f}");
        let kind = match self.kind.as_str() {
            "delay" => FaultKind::Delay,
            "loss" => FaultKind::Loss,
            "duplicate" => FaultKind::Duplicate,
            "reorder" => FaultKind::Reorder,
            "partition" => FaultKind::Partition,
            "pause" => FaultKind::Pause,
            other => {
                return Err(check.error(
                    field("kind"),
                    format!(
                        "unknown kind `{other}`: one of delay, loss, duplicate, reorder, partition, pause"
                    ),
                ));
            }
        };
        if kind == FaultKind::Pause {
            if self.from.is_none() {
                return Err(check.error(field("from"), "a pause names the agents it pauses"));
            }
            if self.to.is_some() {
                return Err(check.error(
                    field("to"),
                    "does not apply to a pause (the agents paused are `from`)",
                ));
            }
        }
        let ids = |name: &str, set: &Option<Vec<usize>>| -> Result<_, ScenarioError> {
            let Some(set) = set else { return Ok(None) };
            if let Some(bad) = set.iter().find(|&&a| a >= agents) {
                return Err(check.error(
                    field(name),
                    format!(
                        "agent {bad} does not exist: the scenario has {agents} (ids 0..{agents})"
                    ),
                ));
            }
            if set.is_empty() {
                return Err(check.error(
                    field(name),
                    "must name at least one agent (leave it out for all)",
                ));
            }
            Ok(Some(set.clone()))
        };
        let [start, end] = self.steps;
        if start >= end || end > steps {
            return Err(check.error(
                field("steps"),
                format!("must be [start, end) with start < end <= {steps}, got [{start}, {end}]"),
            ));
        }
        let uses = |name: &str, used: bool| -> Result<(), ScenarioError> {
            if used {
                Ok(())
            } else {
                Err(check.error(
                    field(name),
                    format!("does not apply to a {} fault", self.kind),
                ))
            }
        };
        let delays = matches!(kind, FaultKind::Delay | FaultKind::Reorder);
        let random = matches!(
            kind,
            FaultKind::Loss | FaultKind::Duplicate | FaultKind::Reorder
        );
        if self.ticks.is_some() {
            uses("ticks", delays)?;
        }
        if self.jitter.is_some() {
            uses("jitter", kind == FaultKind::Delay)?;
        }
        if self.symmetric.is_some() {
            uses("symmetric", kind == FaultKind::Partition)?;
        }
        let probability = match self.probability {
            Some(p) => {
                uses("probability", random)?;
                if !(0.0..=1.0).contains(&p) {
                    return Err(check.error(
                        field("probability"),
                        format!("must be a probability in [0, 1], got {p}"),
                    ));
                }
                p
            }
            None if random => {
                return Err(check.error(
                    field("probability"),
                    format!("a {} fault needs one", self.kind),
                ));
            }
            None => 0.0,
        };
        let ticks = self.ticks.unwrap_or(1);
        if delays && (ticks == 0 || ticks as usize > steps) {
            return Err(check.error(
                field("ticks"),
                format!("must be in 1..={steps} steps, got {ticks}"),
            ));
        }
        let jitter = self.jitter.unwrap_or(0);
        if jitter as usize > steps {
            return Err(check.error(
                field("jitter"),
                format!("must be at most {steps} steps, got {jitter}"),
            ));
        }
        Ok(NetFault {
            kind,
            from: ids("from", &self.from)?,
            to: ids("to", &self.to)?,
            steps: [start as u64, end as u64],
            ticks,
            jitter,
            probability,
            symmetric: self.symmetric.unwrap_or(false),
        })
    }
}

impl ChaosSection {
    fn validate(&self, check: &Check, agents: usize, seed: u64) -> Result<Chaos, ScenarioError> {
        if !(0.0..=1.0).contains(&self.kill_rate) {
            return Err(check.error(
                "faults.chaos.kill_rate",
                format!("must be a probability in [0, 1], got {}", self.kill_rate),
            ));
        }
        let min_alive = self.min_alive.unwrap_or(1);
        if min_alive == 0 || min_alive > agents {
            return Err(check.error(
                "faults.chaos.min_alive",
                format!("must be in 1..={agents}, got {min_alive}"),
            ));
        }
        if self.restart_after == Some(0) {
            return Err(check.error("faults.chaos.restart_after", "must be at least 1 step"));
        }
        Ok(Chaos {
            kill_rate: self.kill_rate,
            restart_after: self.restart_after,
            min_alive,
            seed: self.seed.unwrap_or(seed),
        })
    }
}
