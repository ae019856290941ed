//! The `hbl` binary: parses arguments and hands them to `hbl::cli`, which owns everything else.

use std::process::ExitCode;

/// mimalloc instead of glibc's allocator: a learner update allocates and frees hundreds of
/// tensors, and glibc's trimming and page faults cost a state-network update ~20 %
/// (`cargo bench --bench learner -- state`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    // Rust ignores SIGPIPE, so a reader that stops early (`hbl store info D | head -3`) made
    // the next `println!` panic; with the default disposition hbl ends quietly on it, as
    // other Unix tools do. Nothing of hbl writes to a pipe it must survive losing.
    // The first statement of main, before any thread starts.
    sigpipe::reset();
    hbl::cli::main()
}
