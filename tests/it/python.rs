//! The `hbl` Python package (`python/`, built and installed into the virtualenv `.venv` by
//! `scripts/setup.sh`) from the Rust side: the installed package must be the one these sources
//! build, and its frames must be hbl's own decoder's byte for byte (that its build shares the
//! test build's compiled dependencies is `build.rs`'s). Everything else about the package —
//! Gymnasium's `check_env`, `make_vec`, the CLI equality, `hbl.Dataset` with pyarrow, SQL with
//! DuckDB and Polars, the learning smoke test — is pytest's (`python/tests`, which
//! scripts/test.sh runs after `cargo test`). Each test fails, never skips, when `.venv`, a
//! client or the package is missing.

use std::path::Path;

use crate::common::{copy_dir, hbl, python_with, repo_root};

/// The other tests exercise the installed package: it must be the one these sources build
/// (scripts/setup.sh, which scripts/test.sh runs first, rebuilds it after any edit).
#[test]
fn installed_package_is_built_from_these_sources() {
    let out = std::process::Command::new("bash")
        .arg(repo_root().join("scripts/python-package.sh"))
        .arg("--check")
        .output()
        .expect("run bash");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Decodes episode 0's frames of `camera` of the dataset at `dir` with hbl.Dataset in Python
/// and returns their raw bytes (uint8 RGB, or native float32 millimetres for depth).
fn python_frames(dir: &Path, camera: &str, out: &Path) -> Vec<u8> {
    let script = "import sys, hbl\n\
        ds = hbl.Dataset(sys.argv[1])\n\
        frames = ds.frames(0, sys.argv[2])\n\
        open(sys.argv[3], 'wb').write(frames.tobytes())\n\
        print(frames.shape, frames.dtype)";
    let printed = python_with(
        &[],
        script,
        &[dir.to_str().unwrap(), camera, out.to_str().unwrap()],
    );
    assert!(printed.contains('('), "{printed}");
    std::fs::read(out).unwrap()
}

/// hbl.Dataset's frames are hbl's own decoder's, byte for byte: RGB from a loose and a
/// compacted copy, depth millimetres. (The rest of the package's tests are pytest's:
/// python/tests, run by scripts/test.sh.)
#[test]
fn python_frames_equal_hbls_decoder_loose_and_compacted() {
    let tmp = tempfile::tempdir().unwrap();
    let loose = tmp.path().join("loose");
    let (code, _, stderr) = hbl(&[
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        "random",
        "--episodes",
        "1",
        "--cameras",
        "mono",
        "--size",
        "32",
        "--out",
        loose.to_str().unwrap(),
        "-q",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let compacted = tmp.path().join("compacted");
    copy_dir(&loose, &compacted);
    let (code, _, stderr) = hbl(&["store", "compact", compacted.to_str().unwrap(), "-q"]);
    assert_eq!(code, 0, "{stderr}");
    let depth_dir = tmp.path().join("depth");
    let (code, _, stderr) = hbl(&[
        "record",
        "--env",
        "surgery:reach",
        "--policy",
        "random",
        "--episodes",
        "1",
        "--cameras",
        "mono,depth",
        "--size",
        "32",
        "--out",
        depth_dir.to_str().unwrap(),
        "-q",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let rgb = rust_frames(&loose, 0, "rgb");
    assert!(!rgb.is_empty());
    let out = tmp.path().join("frames.bin");
    assert_eq!(python_frames(&loose, "rgb", &out), rgb);
    assert_eq!(python_frames(&compacted, "rgb", &out), rgb);
    assert_eq!(
        python_frames(&depth_dir, "depth", &out),
        rust_depth(&depth_dir, 0, "depth")
    );
}

/// Every depth frame (mm) of one camera of one episode, decoded by hbl in Rust, as native
/// bytes.
fn rust_depth(dir: &Path, episode: u64, camera: &str) -> Vec<u8> {
    let ds = hbl::store::Dataset::open(dir).unwrap();
    let mut reader = ds.frames(episode, camera).unwrap();
    let spec = reader.camera().spec.clone();
    let mut frame = vec![0f32; spec.width_px as usize * spec.height_px as usize];
    let mut all = Vec::new();
    while reader.next_depth(&mut frame).unwrap() {
        all.extend(frame.iter().flat_map(|v| v.to_ne_bytes()));
    }
    assert_eq!(all.len(), reader.len() * frame.len() * 4);
    all
}

/// Every frame of one camera of one episode, decoded by hbl's reader in Rust.
fn rust_frames(dir: &Path, episode: u64, camera: &str) -> Vec<u8> {
    let ds = hbl::store::Dataset::open(dir).unwrap();
    let mut reader = ds.frames(episode, camera).unwrap();
    let spec = reader.camera().spec.clone();
    let mut frame = vec![0u8; spec.frame_bytes()];
    let mut all = Vec::new();
    while reader.next_rgb(&mut frame).unwrap() {
        all.extend_from_slice(&frame);
    }
    assert_eq!(all.len(), reader.len() * frame.len());
    all
}
