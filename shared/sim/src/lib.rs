//! The world side of a run: the scenario (parsed and validated once), the physics of
//! the robots, their sensors, the fault plan, the in-process reference engine, and what
//! a wall-clock run measures about itself.
pub mod engine;
pub mod faults;
pub mod membership;
pub mod physics;
pub mod placement;
pub mod scenario;
pub mod seed;
pub mod sensing;
pub mod stepper;
pub mod wall_stats;
