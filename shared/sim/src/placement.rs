//! Where the agents start: the scenario's `[agents]` table (explicit `starts`, or
//! `count` agents placed at random or on a grid) and the start points it gives.
//!
//! Contract: a table and a seed always give the same points, every one inside the
//! arena, at most [`MAX_AGENTS`]; random points are at least `min_spacing` apart and
//! from the walls. Errors name the file and the field (`agents.starts[2]`, ...).

use crate::scenario::de::Tagged;
use crate::scenario::validate::Check;
use crate::scenario::{MAX_AGENTS, ScenarioError};
use coverage_core::geom::{Arena, Vec2};
use rand::{Rng, SeedableRng, rngs::StdRng};
use serde::{Deserialize, Deserializer, Serialize};

/// Either explicit `starts`, or `count` agents placed by `placement`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum AgentsSection {
    Starts(Starts),
    Placed(Placement),
}

/// `starts = [[x, y], ...]`, one point per agent.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Starts {
    pub starts: Vec<[f64; 2]>,
}

/// `placement = "random"` (the default) or `placement = "grid"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "placement", rename_all = "kebab-case")]
pub enum Placement {
    Random(RandomPlacement),
    Grid(GridPlacement),
}

/// Uniform, seeded, at least `min_spacing` apart (default: half the side of each
/// agent's share of the arena).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RandomPlacement {
    pub count: usize,
    pub min_spacing: Option<f64>,
}

/// Cell centres of the most square grid that fits.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GridPlacement {
    pub count: usize,
}

#[derive(Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
enum PlacementTag {
    #[default]
    Random,
    Grid,
}

impl<'de> Deserialize<'de> for AgentsSection {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let t = Tagged::read(d, "placement")?;
        match (t.has("starts"), t.has("count")) {
            (true, true) => Err(t.error("", "give either `starts` or `count`, not both")),
            (false, false) => Err(t.error("", "give `starts` or `count`")),
            (true, false) => t
                .untagged("places `count` agents: not with `starts`")
                .map(Self::Starts),
            (false, true) => match t.kind()? {
                PlacementTag::Random => t.variant().map(|p| Self::Placed(Placement::Random(p))),
                PlacementTag::Grid => t.variant().map(|p| Self::Placed(Placement::Grid(p))),
            },
        }
    }
}

impl AgentsSection {
    /// `count` agents at seeded random points (what `--agents` asks for).
    pub fn random(count: usize) -> Self {
        AgentsSection::Placed(Placement::Random(RandomPlacement {
            count,
            min_spacing: None,
        }))
    }

    /// The start points in `arena`; `seed` drives the random placement.
    pub(crate) fn starts(
        &self,
        check: &Check,
        arena: &Arena,
        seed: u64,
    ) -> Result<Vec<Vec2>, ScenarioError> {
        match self {
            AgentsSection::Starts(s) => s.points(check, arena),
            AgentsSection::Placed(p) => p.points(check, arena, seed),
        }
    }
}

impl Starts {
    fn points(&self, check: &Check, arena: &Arena) -> Result<Vec<Vec2>, ScenarioError> {
        let n = self.starts.len();
        if n == 0 || n > MAX_AGENTS {
            return Err(check.error(
                "agents.starts",
                format!("needs 1..={MAX_AGENTS} agents, got {n}"),
            ));
        }
        self.starts
            .iter()
            .enumerate()
            .map(|(i, &[x, y])| {
                let p = Vec2::new(x, y);
                if x.is_finite() && y.is_finite() && arena.contains(p, 0.0) {
                    Ok(p)
                } else {
                    Err(check.error(
                        format!("agents.starts[{i}]"),
                        format!("({x}, {y}) is not a finite point inside the arena"),
                    ))
                }
            })
            .collect()
    }
}

impl Placement {
    fn points(&self, check: &Check, arena: &Arena, seed: u64) -> Result<Vec<Vec2>, ScenarioError> {
        let count = match self {
            Placement::Random(r) => r.count,
            Placement::Grid(g) => g.count,
        };
        if count == 0 || count > MAX_AGENTS {
            return Err(check.error(
                "agents.count",
                format!("must be in 1..={MAX_AGENTS}, got {count}"),
            ));
        }
        match self {
            Placement::Grid(_) => Ok(grid(count, arena)),
            Placement::Random(r) => r.points(check, arena, seed),
        }
    }
}

impl RandomPlacement {
    fn points(&self, check: &Check, arena: &Arena, seed: u64) -> Result<Vec<Vec2>, ScenarioError> {
        let count = self.count;
        let area = arena.width() * arena.height();
        let spacing = self
            .min_spacing
            .unwrap_or(0.5 * (area / count as f64).sqrt());
        if !spacing.is_finite() || spacing < 0.0 {
            return Err(check.error("agents.min_spacing", "must be >= 0"));
        }
        random_points(count, arena, spacing, seed).ok_or_else(|| {
            check.error(
                "agents.min_spacing",
                format!("cannot place {count} agents {spacing} m apart in the arena"),
            )
        })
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

/// Uniform points at least `spacing` apart and from the walls, by seeded rejection;
/// `None` when 200000 draws do not place them all.
fn random_points(count: usize, arena: &Arena, spacing: f64, seed: u64) -> Option<Vec<Vec2>> {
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

#[cfg(test)]
mod tests {
    use crate::scenario::tests::{field_of, parse};

    #[test]
    fn random_placements_are_seeded_and_spaced() {
        let text = "seed = 7\n[agents]\ncount = 16\nplacement = \"random\"\n";
        let a = parse(text).unwrap();
        assert_eq!(a.starts, parse(text).unwrap().starts);
        assert_ne!(a.starts, parse(&text.replace("7", "8")).unwrap().starts);
        // No tag: random, the default.
        assert_eq!(
            a.starts,
            parse("seed = 7\n[agents]\ncount = 16\n").unwrap().starts
        );
        for (i, p) in a.starts.iter().enumerate() {
            assert!(a.arena.contains(*p, 0.0));
            for q in &a.starts[i + 1..] {
                assert!((p - q).norm() > 0.1);
            }
        }
    }

    #[test]
    fn grids_fill_the_arena() {
        let g = parse("[agents]\ncount = 64\nplacement = \"grid\"\n").unwrap();
        assert_eq!(g.agents(), 64);
        assert!(g.starts.iter().all(|p| g.arena.contains(*p, 0.0)));
    }

    #[test]
    fn agents_errors_name_the_field() {
        let agents = |body: &str| field_of(&format!("[agents]\n{body}\n"));
        assert_eq!(
            agents("count = 64\nplacement = \"hex\""),
            "agents.placement"
        );
        assert_eq!(
            agents("count = 500\nmin_spacing = 1.0"),
            "agents.min_spacing"
        );
        assert_eq!(agents("count = 0"), "agents.count");
        assert_eq!(
            agents("count = 4\nplacement = \"grid\"\nmin_spacing = 1.0"),
            "agents.min_spacing"
        );
        assert_eq!(agents("starts = []"), "agents.starts");
        assert_eq!(
            agents("starts = [[0.0, 0.0], [0.0, 7.0]]"),
            "agents.starts[1]"
        );
        assert_eq!(agents("starts = [[0.0, \"x\"]]"), "agents.starts[0][1]");
        assert_eq!(
            agents("starts = [[0.0, 0.0]]\nplacement = \"grid\""),
            "agents.placement"
        );
        assert_eq!(agents("starts = [[0.0, 0.0]]\ncount = 1"), "agents");
        assert_eq!(agents("min_spacing = 1.0"), "agents");
    }
}
