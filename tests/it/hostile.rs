//! Hostile input: datasets and arguments well-formed enough to pass the first checks that then
//! ask for something absurd (a listed name outside its directory, a count that overflows, a
//! range of 2^64 episodes). Each test feeds one, and asserts a clear refusal — exit 2, or 1 for
//! a check, naming the file or argument — within a time limit, and that nothing stored changed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::common::{copy_dir, hbl_bin, repo_root};

/// Runs `hbl` with `args`, killing it after `limit`: (exit code, stdout, stderr). A hang is
/// a test failure, not a stuck suite.
pub fn hbl_within(limit: Duration, args: &[&str]) -> (i32, String, String) {
    let mut child = Command::new(hbl_bin())
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run hbl");
    let started = Instant::now();
    loop {
        if child.try_wait().expect("wait for hbl").is_some() {
            break;
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("hbl {args:?} still ran after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().expect("collect hbl's output");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

const LIMIT: Duration = Duration::from_secs(60);

/// Every file under `dir` with its bytes: equal snapshots mean nothing changed.
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let entry = entry.unwrap();
            let t = entry.file_type().unwrap();
            if t.is_dir() {
                stack.push(entry.path());
            } else if t.is_file() {
                out.insert(entry.path(), std::fs::read(entry.path()).unwrap());
            } else {
                out.insert(entry.path(), b"(not a file)".to_vec());
            }
        }
    }
    out
}

/// A copy of a committed fixture dataset (`v1-tiny`: two loose episodes; `v2-tiny`: compacted).
fn fixture(tmp: &Path, name: &str) -> PathBuf {
    let dir = tmp.join(name);
    copy_dir(&repo_root().join("datasets/fixtures").join(name), &dir);
    dir
}

/// Edits a JSON file in place.
fn edit_json(path: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(path).unwrap()).expect("JSON");
    f(&mut v);
    std::fs::write(path, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

const EP0: &str = "episodes/ep-000000000000/commit.json";

/// `verify` exits 1 naming `file` with `message`; `pack` exits 2 and writes no archive; nothing
/// in the dataset changed.
fn assert_refused(dir: &Path, file: &Path, message: &str) {
    let before = snapshot(dir);
    let d = dir.to_str().unwrap();
    let (code, out, err) = hbl_within(LIMIT, &["store", "verify", d]);
    assert_eq!(code, 1, "{out}{err}");
    let line = out
        .lines()
        .find(|l| l.contains(&file.display().to_string()))
        .unwrap_or_else(|| panic!("verify does not name {}: {out}", file.display()));
    assert!(line.contains(message), "{line}");
    let tar = dir.with_extension("tar");
    let (code, _, err) = hbl_within(LIMIT, &["store", "pack", d, tar.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("fails verification"), "{err}");
    assert!(err.contains(message), "{err}");
    assert!(!tar.exists(), "a refused pack leaves no archive");
    assert_eq!(snapshot(dir), before, "a refusal changes nothing");
}

#[test]
fn commit_record_names_outside_the_episode_directory_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    for (i, name) in [
        "/dev/zero",
        "../../manifest.json",
        "sub/cam-rgb.mp4",
        ".",
        "..",
    ]
    .into_iter()
    .enumerate()
    {
        let dir = fixture(tmp.path(), "v1-tiny");
        let dir = {
            let renamed = tmp.path().join(format!("names-{i}"));
            std::fs::rename(&dir, &renamed).unwrap();
            renamed
        };
        edit_json(&dir.join(EP0), |v| v["files"][1]["name"] = name.into());
        assert_refused(
            &dir,
            &dir.join(EP0),
            &format!("file name {name:?} is not a plain file name inside its directory"),
        );
    }
}

#[test]
fn commit_record_reward_and_shard_names_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = fixture(tmp.path(), "v1-tiny");
    edit_json(&dir.join(EP0), |v| {
        let returns = v["returns"].as_object_mut().unwrap();
        let r = returns.remove("v1").unwrap();
        returns.insert("../../x".into(), r);
    });
    assert_refused(
        &dir,
        &dir.join(EP0),
        "reward version name \"../../x\" must be",
    );

    let tmp = tempfile::tempdir().unwrap();
    let dir = fixture(tmp.path(), "v2-tiny");
    edit_json(&dir.join(EP0), |v| {
        v["compacted"]["shard"] = "../../etc".into()
    });
    assert_refused(
        &dir,
        &dir.join(EP0),
        "shard name \"../../etc\" is not a shard directory name",
    );
}

#[test]
fn shard_manifest_names_outside_the_shard_are_refused() {
    let shard_json = "shards/shard-000000/shard.json";
    for (field, name) in [("file", "/dev/zero"), ("reward", "../../../manifest.json")] {
        let tmp = tempfile::tempdir().unwrap();
        let dir = fixture(tmp.path(), "v2-tiny");
        edit_json(&dir.join(shard_json), |v| match field {
            "file" => v["files"][0]["name"] = name.into(),
            _ => v["rewards"]["v1"]["file"] = name.into(),
        });
        assert_refused(
            &dir,
            &dir.join(shard_json),
            &format!("file name {name:?} is not a plain file name inside its directory"),
        );
    }
}

#[test]
fn shard_manifest_counts_that_overflow_are_refused() {
    let shard_json = "shards/shard-000000/shard.json";
    let cases: [(&str, fn(&mut serde_json::Value)); 3] = [
        ("expected to start at", |v| {
            v["episodes"][0]["rows"] = u64::MAX.into();
        }),
        ("expected to start at", |v| {
            v["episodes"][1]["row_offset"] = u64::MAX.into();
        }),
        (
            "row groups hold 4294967296 members, the shard lists 2",
            |v| {
                v["row_groups"] = serde_json::json!([u32::MAX, 1]);
            },
        ),
    ];
    for (message, edit) in cases {
        let tmp = tempfile::tempdir().unwrap();
        let dir = fixture(tmp.path(), "v2-tiny");
        edit_json(&dir.join(shard_json), edit);
        assert_refused(&dir, &dir.join(shard_json), message);
    }
}

#[test]
fn a_commit_record_length_of_u32_max_is_a_problem_not_an_abort() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = fixture(tmp.path(), "v1-tiny");
    edit_json(&dir.join(EP0), |v| v["length"] = u32::MAX.into());
    assert_refused(
        &dir,
        &dir.join("episodes/ep-000000000000/steps.parquet"),
        "the commit record says 4294967296 rows",
    );
}

#[cfg(unix)]
#[test]
fn a_listed_file_that_is_a_device_is_not_read() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = fixture(tmp.path(), "v1-tiny");
    let video = dir.join("episodes/ep-000000000000/cam-rgb.mp4");
    std::fs::remove_file(&video).unwrap();
    std::os::unix::fs::symlink("/dev/zero", &video).unwrap();
    assert_refused(&dir, &video, "not a regular file");
}

#[test]
fn a_file_at_staging_fails_verify_and_names_it() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = fixture(tmp.path(), "v1-tiny");
    let _ = std::fs::remove_dir_all(dir.join(".staging"));
    std::fs::write(dir.join(".staging"), b"not a directory").unwrap();
    assert_refused(&dir, &dir.join(".staging"), "is not a directory");
}
