//! hbl: lean reinforcement learning for surgical robotics, centred on an episode store.
//!
//! The crate is one package whose modules are drawn as if they were crates; who may use whom
//! is written in `ARCHITECTURE.md` and enforced by `tests/it/architecture.rs`.

pub mod cli;
pub mod env;
pub mod export;
pub mod hybrid;
pub mod record;
pub mod remote;
pub mod rl;
pub mod sim;
pub mod spec;
pub mod store;
