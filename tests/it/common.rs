//! Shared helpers of the integration tests: a synthetic environment spec and episode writer
//! that exercise every column type without depending on a simulator.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use hbl::spec::{ActionDim, ActionSpec, CameraSpec, DType, EnvSpec, FieldSpec};
use hbl::store::video::CodecProfile;
use hbl::store::{
    CameraConfig, DatasetConfig, DatasetWriter, EpisodeMeta, Frame, RewardVersion, Shard, StepInput,
};

/// A spec with two action dimensions and every sim-state dtype, scalar and list.
pub fn synthetic_spec() -> EnvSpec {
    EnvSpec {
        name: "test:synthetic".into(),
        version: 1,
        state_dim: 6,
        state_names: vec![],
        action: ActionSpec {
            dims: vec![
                ActionDim {
                    name: "steer".into(),
                    bins: 5,
                    low: -1.0,
                    high: 1.0,
                },
                ActionDim {
                    name: "push".into(),
                    bins: 3,
                    low: 0.0,
                    high: 2.0,
                },
            ],
        },
        control_period_ns: 200_000_000,
        max_steps: 150,
        sim_state_fields: vec![
            FieldSpec::new("tip_x_px", DType::F64, 1),
            FieldSpec::new("heading_rad", DType::F32, 1),
            FieldSpec::new("next_gate", DType::I32, 1),
            FieldSpec::new("gate_status", DType::I32, 4),
            FieldSpec::new("in_tissue", DType::Bool, 1),
            FieldSpec::new("pose", DType::F64, 3),
        ],
    }
}

pub const CAM_PX: u32 = 32;

pub fn config(cameras: Vec<CameraConfig>) -> DatasetConfig {
    DatasetConfig {
        env: synthetic_spec(),
        cameras,
        fps: (5, 1),
        shard: Shard::default(),
        live_reward: RewardVersion::new("v1", "test/v1", serde_json::json!({})),
    }
}

pub fn rgb_camera(profile: CodecProfile) -> CameraConfig {
    CameraConfig {
        spec: CameraSpec::rgb("rgb", CAM_PX, CAM_PX),
        profile,
    }
}

/// A deterministic frame that changes with the step: a flat background and a moving square.
pub fn frame(step: usize) -> Vec<u8> {
    let n = CAM_PX as usize;
    let mut f = vec![0u8; n * n * 3];
    for y in 0..n {
        for x in 0..n {
            let inside = (x + step) % n < 8 && y >= 8 && y < 20;
            let px = if inside {
                [250, 216, 114]
            } else {
                [99, 153, 174]
            };
            f[(y * n + x) * 3..(y * n + x) * 3 + 3].copy_from_slice(&px);
        }
    }
    f
}

/// Deterministic step values of episode `ep` at row `k`.
pub fn obs(ep: u64, k: usize) -> Vec<f32> {
    (0..6)
        .map(|i| (ep as f32) * 0.5 + k as f32 * 0.25 - i as f32)
        .collect()
}

pub fn sim(ep: u64, k: usize) -> Vec<f64> {
    vec![
        ep as f64 + k as f64 * 0.1,
        0.5 * k as f64,
        (k % 3) as f64,
        0.0,
        1.0,
        2.0,
        -1.0,
        (k % 2) as f64,
        1.0,
        2.0,
        3.0,
    ]
}

/// Writes one episode of `len` steps (terminated if `terminated`, else truncated).
pub fn write_episode(
    w: &DatasetWriter,
    id: Option<u64>,
    len: usize,
    terminated: bool,
) -> hbl::store::CommitRecord {
    let mut ep = w
        .begin_episode(
            EpisodeMeta {
                seed: 7,
                policy: "test".into(),
            },
            id,
        )
        .expect("begin");
    let eid = ep.id();
    let cams = w.manifest().cameras.len();
    let f0 = frame(0);
    let frames: Vec<Frame> = (0..cams).map(|_| Frame::Rgb(&f0)).collect();
    ep.reset(&obs(eid, 0), &sim(eid, 0), &frames)
        .expect("reset");
    for k in 1..=len {
        let fk = frame(k);
        let frames: Vec<Frame> = (0..cams).map(|_| Frame::Rgb(&fk)).collect();
        let a = (k % 15) as u32;
        let spec = synthetic_spec();
        let action = spec.action.values(a).expect("action");
        ep.step(StepInput {
            action_index: a,
            action: &action,
            reward: k as f64 * 0.01 - 0.5,
            observation: &obs(eid, k),
            sim_state: &sim(eid, k),
            frames: &frames,
            terminated: k == len && terminated,
            truncated: k == len && !terminated,
        })
        .expect("step");
    }
    ep.commit(terminated).expect("commit")
}

pub fn create(dir: &Path, cameras: Vec<CameraConfig>) -> DatasetWriter {
    DatasetWriter::create(dir, config(cameras)).expect("create dataset")
}

pub fn hbl_bin() -> &'static str {
    env!("CARGO_BIN_EXE_hbl")
}

/// Runs `hbl` with arguments; returns (exit code, stdout, stderr).
pub fn hbl(args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(hbl_bin())
        .args(args)
        .output()
        .expect("run hbl");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The project's test virtualenv's Python (`.venv`, which `scripts/setup.sh` makes and fills
/// with the test clients and hbl's Python package).
pub fn python_bin() -> PathBuf {
    repo_root().join(".venv/bin/python")
}

/// Runs a Python script with arguments and extra environment variables; panics with its output
/// unless it succeeds.
pub fn python_with(env: &[(&str, &Path)], script: &str, args: &[&str]) -> String {
    let out = std::process::Command::new(python_bin())
        .arg("-c")
        .arg(script)
        .args(args)
        .envs(env.iter().map(|(k, v)| (*k, *v)))
        .output()
        .expect("run .venv/bin/python (scripts/setup.sh makes the virtualenv and installs the test clients)");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "python failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// Flips one bit in the middle of a file.
pub fn flip_bit(path: &Path) {
    let mut bytes = std::fs::read(path).expect("read");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x10;
    std::fs::write(path, bytes).expect("write");
}

pub fn repo_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Copies directory `from` to `to` recursively (files and directories only).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}
