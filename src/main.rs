//! The `hbl` binary: parses arguments and hands them to `hbl::cli`, which owns everything else.

use std::process::ExitCode;

/// mimalloc instead of glibc's allocator: a learner update allocates and frees hundreds of
/// tensors, and glibc's trimming and page faults cost a state-network update ~20 %
/// (`cargo bench --bench learner -- state`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    hbl::cli::main()
}
