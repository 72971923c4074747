//! The seam between the agents and the world: what crosses it (domain messages),
//! the link traits every transport implements, and traffic counting.
pub mod traffic;
