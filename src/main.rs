//! The `hbl` binary: parses arguments and hands them to `hbl::cli`, which owns everything else.

use std::process::ExitCode;

fn main() -> ExitCode {
    hbl::cli::main()
}
