//! Integration tests: one binary, one module per area.

mod architecture;
mod build;
mod cli_config;
mod common;
mod env_cli;
mod export;
mod fixtures;
mod fuzz;
mod hostile;
mod hybrid;
mod learner;
mod minari;
mod needle;
mod python;
mod ranged;
mod record;
mod remote;
mod replay_train;
mod store;
mod store_cli;
mod store_compact;
mod store_crash;
mod surgery;
