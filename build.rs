//! Build script. For the optional LibTorch features (`cuda`, `tch`) it writes the directory of
//! the PyTorch libraries that torch-sys links into the binaries' run path, so that an `hbl`
//! built against a venv's torch starts in a new shell without `LD_LIBRARY_PATH` (the loader
//! otherwise stops at "libtorch_cuda.so: cannot open shared object file"). It finds the
//! directory as torch-sys does: `$LIBTORCH/lib`, or with `LIBTORCH_USE_PYTORCH` set, what the
//! Python on `PATH` (`python` in a virtualenv, else `python3`) says torch's is. The default
//! build does nothing here.

use std::env;
use std::path::PathBuf;
use std::process::Command;

/// What torch-sys's build asks the Python for, cut down to the library directories.
const PRINT_TORCH_LIB: &str =
    "from torch.utils import cpp_extension\nfor p in cpp_extension.library_paths(): print(p)";

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if env::var_os("CARGO_FEATURE_CUDA").is_none() && env::var_os("CARGO_FEATURE_TCH").is_none() {
        return;
    }
    for name in ["LIBTORCH", "LIBTORCH_USE_PYTORCH", "VIRTUAL_ENV"] {
        println!("cargo:rerun-if-env-changed={name}");
    }
    for dir in torch_lib_dirs() {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
}

fn torch_lib_dirs() -> Vec<PathBuf> {
    if let Some(root) = env::var_os("LIBTORCH") {
        return vec![PathBuf::from(root).join("lib")];
    }
    if env::var_os("LIBTORCH_USE_PYTORCH").is_none() {
        return Vec::new();
    }
    let python = if env::var_os("VIRTUAL_ENV").is_some() {
        "python"
    } else {
        "python3"
    };
    match Command::new(python).args(["-c", PRINT_TORCH_LIB]).output() {
        Ok(out) if out.status.success() => String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter(|l| !l.is_empty())
            .map(PathBuf::from)
            .collect(),
        // torch-sys's own build stops with the reason; nothing to add to it here.
        _ => {
            println!(
                "cargo:warning={python} could not name torch's library directory; run hbl with it on LD_LIBRARY_PATH"
            );
            Vec::new()
        }
    }
}
