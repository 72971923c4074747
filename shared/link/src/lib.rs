//! The seam between the agents and the world. What crosses it ([`proto`]: domain
//! messages), what a transport does for each end ([`link`]: the traits and the
//! clock), the agent-side step driver written once for every transport ([`driver`]),
//! and its wall-clock counterpart without a barrier ([`wall`]),
//! network faults decided at the receiving end ([`netfault`]), the in-memory link the
//! reference engine runs on ([`memory`]), traffic counting ([`traffic`]), and
//! membership by key ([`auth`]: the run key and the MAC every transport's codec seals
//! messages with).
pub mod auth;
pub mod driver;
pub mod link;
pub mod memory;
pub mod netfault;
pub mod proto;
pub mod traffic;
pub mod wall;
