//! One agent's coverage-control logic, free of any transport or file format: the
//! geometry of its Voronoi cell, the density and its integrals, the controllers, the
//! barrier certificates, the consensus filter, and [`agent::AgentCore`], the agent's
//! step. Every other crate of the project builds on this one; it imports none of them.
pub mod agent;
pub mod barrier;
pub mod cell;
pub mod central;
pub mod controller;
pub mod cost;
pub mod density;
pub mod discovery;
pub mod gaussian;
pub mod geom;
pub mod integrals;
pub mod kcf;
pub mod normal;
pub mod quadrature;
#[cfg(test)]
mod reference;
pub mod seed;
pub mod shared_edge;
pub mod target;
pub mod unicycle;
