//! Integration tests: one binary, one module per area.

mod architecture;
mod common;
mod fixtures;
mod store;
mod store_cli;
mod store_crash;
mod needle;
mod env_cli;
