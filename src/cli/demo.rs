//! `hbl demo`: the README's main job on a built-in default.

use super::Outcome;

#[derive(Debug, clap::Args)]
pub(crate) struct Args {}

pub(crate) fn run(_args: Args) -> anyhow::Result<Outcome> {
    Ok(Outcome::Ok)
}
