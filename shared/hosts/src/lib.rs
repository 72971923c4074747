//! Runs that span machines. Agents on one host talk over that host's iceoryx2 shared
//! memory as in a single-host run; what crosses machines goes over zenoh, through one
//! bridge per host ([`bridge`]) that relays the run's wire messages byte for byte
//! between the host's services and the network. Agents do not know: the same agent
//! binary, the same messages and MACs, the same lockstep protocol.
//!
//! - [`net`]: zenoh sessions (explicit endpoints, scouting off) and key expressions;
//! - [`wire`]: what the coordinator and the host daemons say to each other, sealed;
//! - [`bridge`]: the relay threads of one host;
//! - [`daemon`]: `agent host`, the daemon on each machine that starts its agents;
//! - [`world`]: the coordinator's side: hosts joining, placement, starting, killing
//!   and watching remote agents, and hosts lost.

pub mod bridge;
pub mod daemon;
pub mod net;
pub mod wire;
pub mod world;
