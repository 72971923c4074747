//! Seeds for the world's random draws: the mixer is `coverage_core::seed`'s, shared
//! with the link layer's network faults.
pub use coverage_core::seed::splitmix64;
