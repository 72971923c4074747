//! The seam between the agents and the world. What crosses it ([`proto`]: domain
//! messages), what a transport does for each end ([`link`]: the traits, a composable
//! receive-side filter and the clock), the agent-side step driver written once for
//! every transport ([`driver`]), the in-memory link the reference engine runs on
//! ([`memory`]), and traffic counting ([`traffic`]).
pub mod driver;
pub mod link;
pub mod memory;
pub mod proto;
pub mod traffic;
