//! The iceoryx2 transport of a run on one host.
pub mod bus;
pub mod codec;
pub mod guard;
pub mod runfile;
