//! The per-agent core of distributed coverage control for target tracking.
pub mod agent;
pub mod bus;
pub mod cell;
pub mod central;
pub mod controller;
pub mod cost;
pub mod density;
pub mod engine;
pub mod gaussian;
pub mod geom;
pub mod integrals;
pub mod kcf;
pub mod physics;
pub mod quadrature;
pub mod runfile;
pub mod scenario;
pub mod target;
