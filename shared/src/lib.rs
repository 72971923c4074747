//! The per-agent core of distributed coverage control for target tracking.
pub mod cell;
pub mod controller;
pub mod density;
pub mod geom;
pub mod integrals;
pub mod quadrature;
