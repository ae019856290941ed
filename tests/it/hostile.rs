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

/// Every file under `dir` with its bytes (but the lock file, which names its last holder):
/// equal snapshots mean nothing stored changed.
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let entry = entry.unwrap();
            let t = entry.file_type().unwrap();
            if t.is_dir() {
                stack.push(entry.path());
            } else if entry.file_name() == ".lock" {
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
    // Every writer refuses it by name before writing anything.
    let before = snapshot(&dir);
    let (code, _, err) = hbl_within(LIMIT, &["reshape", "--reward", "v2", dir.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("the staging area is not a directory")
            && err.contains(&dir.join(".staging").display().to_string()),
        "{err}"
    );
    assert_eq!(snapshot(&dir), before, "a refused writer changes nothing");
}

// ---- Lengths and sizes that come from input ----

#[test]
fn export_episode_ranges_are_resolved_against_the_episodes_present() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = fixture(tmp.path(), "v1-tiny");
    let d = dir.to_str().unwrap();
    for (i, range) in ["0-18446744073709551615", "0-100000000000", "1-100000000000"]
        .into_iter()
        .enumerate()
    {
        let out = tmp.path().join(format!("all-{i}.mcap"));
        let (code, stdout, stderr) = hbl_within(
            LIMIT,
            &[
                "export",
                "--format",
                "mcap",
                "--episodes",
                range,
                d,
                out.to_str().unwrap(),
            ],
        );
        assert_eq!(code, 0, "{stderr}");
        let n = if i == 2 { 1 } else { 2 };
        assert!(
            stdout.starts_with(&format!("exported {n} episodes")),
            "{range}: {stdout}"
        );
    }
    let out = tmp.path().join("none.mcap");
    let (code, _, stderr) = hbl_within(
        LIMIT,
        &[
            "export",
            "--format",
            "mcap",
            "--episodes",
            "5-100000000000",
            d,
            out.to_str().unwrap(),
        ],
    );
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains(&format!(
            "episode range 5-100000000000 holds no episode of {d}"
        )),
        "{stderr}"
    );
    assert!(
        stderr.contains("hint: hbl store info --json lists the episode ids to pass to --episodes"),
        "{stderr}"
    );
    assert!(!out.exists());
    // A single id still has to be there.
    let (code, _, stderr) = hbl_within(
        LIMIT,
        &[
            "export",
            "--format",
            "mcap",
            "--episodes",
            "0,7",
            d,
            out.to_str().unwrap(),
        ],
    );
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("episode 7 not found in"), "{stderr}");
    assert!(!out.exists());
}

#[test]
fn record_episode_counts_past_the_largest_id_are_refused_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ds");
    let o = out.to_str().unwrap();
    let base = [
        "record",
        "--env",
        "needle:two-gates",
        "--size",
        "32",
        "--workers",
        "1",
    ];
    let (code, _, stderr) = hbl_within(
        LIMIT,
        &[
            &base[..],
            &["--episodes", "18446744073709551615", "--out", o],
        ]
        .concat(),
    );
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("18446744073709551615 episodes from id 0 run past the largest episode id, 999999999999; hint: pass a smaller --episodes"),
        "{stderr}"
    );
    assert!(!out.exists(), "a refused record creates nothing");

    let (code, _, stderr) = hbl_within(
        LIMIT,
        &[&base[..], &["--episodes", "1", "--out", o]].concat(),
    );
    assert_eq!(code, 0, "{stderr}");
    let before = snapshot(&out);
    for episodes in ["18446744073709551614", "1000000000000"] {
        let (code, _, stderr) = hbl_within(
            LIMIT,
            &[&base[..], &["--append", "--episodes", episodes, "--out", o]].concat(),
        );
        assert_eq!(code, 2, "{stderr}");
        let message = format!("{episodes} episodes from id 1 run past the largest episode id");
        assert!(stderr.contains(&message), "{stderr}");
    }
    assert_eq!(snapshot(&out), before, "a refused append changes nothing");
}

#[test]
fn a_manifest_frame_rate_out_of_range_is_refused_by_name() {
    for (fps, message) in [
        (serde_json::json!([0, 1]), "frame rate 0/1 is not positive"),
        (
            serde_json::json!([25, 0]),
            "frame rate 25/0 is not positive",
        ),
        (
            serde_json::json!([2_000_000_000u32, 1]),
            "frame rate 2000000000/1 is above 100000 frames per second",
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let dir = fixture(tmp.path(), "v1-tiny");
        edit_json(&dir.join("manifest.json"), |v| v["fps"] = fps.clone());
        let before = snapshot(&dir);
        let (code, out, err) = hbl_within(LIMIT, &["store", "verify", dir.to_str().unwrap()]);
        assert_eq!(code, 2, "{out}{err}");
        assert!(err.contains(message), "{err}");
        assert!(
            err.contains(&dir.join("manifest.json").display().to_string()),
            "{err}"
        );
        assert_eq!(snapshot(&dir), before);
    }
}

/// `hbl VERB --format lerobot FROM TO` (VERB: export or import).
fn lerobot(verb: &str, from: &Path, to: &Path) -> (i32, String, String) {
    let (from, to) = (from.to_str().unwrap(), to.to_str().unwrap());
    hbl_within(LIMIT, &[verb, "--format", "lerobot", from, to])
}

/// A LeRobot export of the `v1-tiny` fixture at `tmp/name`.
fn lerobot_source(tmp: &Path, name: &str) -> PathBuf {
    let dir = fixture(tmp, "v1-tiny");
    let src = tmp.join(name);
    let (code, _, stderr) = lerobot("export", &dir, &src);
    assert_eq!(code, 0, "{stderr}");
    src
}

#[test]
fn lerobot_import_refuses_absurd_sizes_escaping_templates_and_a_corrupt_sidecar() {
    let tmp = tempfile::tempdir().unwrap();
    let good = lerobot_source(tmp.path(), "good");
    type Edit = fn(&Path);
    let cases: [(&str, &str, Edit); 6] = [
        (
            "meta/info.json",
            "fps is not an integer from 1 to 100000",
            |src| edit_json(&src.join("meta/info.json"), |v| v["fps"] = 2e9.into()),
        ),
        (
            "meta/info.json",
            "feature \"observation.state\" has shape [100000000000], above 65536 values",
            |src| {
                edit_json(&src.join("meta/info.json"), |v| {
                    v["features"]["observation.state"]["shape"] =
                        serde_json::json!([100_000_000_000u64])
                })
            },
        ),
        (
            "meta/info.json",
            "feature \"observation.images.rgb\" has shape [100000000000,32,3]",
            |src| {
                edit_json(&src.join("meta/info.json"), |v| {
                    v["features"]["observation.images.rgb"]["shape"] =
                        serde_json::json!([100_000_000_000u64, 32, 3])
                })
            },
        ),
        ("meta/info.json", "which is not inside the dataset", |src| {
            edit_json(&src.join("meta/info.json"), |v| {
                v["data_path"] =
                    "../good/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet".into()
            })
        }),
        ("meta/info.json", "which is not inside the dataset", |src| {
            edit_json(&src.join("meta/info.json"), |v| {
                v["video_path"] = "/etc/{video_key}.mp4".into()
            })
        }),
        (
            "meta/hbl/manifest.json",
            "hbl's sidecar does not parse",
            |src| {
                std::fs::write(src.join("meta/hbl/manifest.json"), b"{\"hbl_version\": 3").unwrap()
            },
        ),
    ];
    for (i, (file, message, edit)) in cases.into_iter().enumerate() {
        let src = tmp.path().join(format!("case-{i}"));
        copy_dir(&good, &src);
        edit(&src);
        let out = tmp.path().join(format!("out-{i}"));
        let (code, _, stderr) = lerobot("import", &src, &out);
        assert_eq!(code, 2, "case {i}: {stderr}");
        assert!(stderr.contains(message), "case {i}: {stderr}");
        assert!(
            stderr.contains(&src.join(file).display().to_string()),
            "case {i}: {stderr}"
        );
        assert!(!out.exists(), "case {i}: a refused import leaves nothing");
    }
}

#[test]
fn level_files_without_bound_or_with_absurd_coordinates_are_refused() {
    let (code, _, stderr) = hbl_within(
        LIMIT,
        &[
            "env",
            "run",
            "--env",
            "needle:file=/dev/zero",
            "--policy",
            "straight",
        ],
    );
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("/dev/zero: not a level file of at most 1048576 bytes"),
        "{stderr}"
    );
    let tmp = tempfile::tempdir().unwrap();
    let two_gates = repo_root().join("datasets/levels/two-gates.json");
    let edits: [(&str, fn(&mut serde_json::Value)); 3] = [
        ("needle start pose", |v| v["needle_start"][0] = 1e308.into()),
        ("gate 0: centre or angle is off the canvas", |v| {
            v["gates"][0]["angle_rad"] = 1e308.into()
        }),
        ("gate 1: frame has a coordinate off the canvas", |v| {
            v["gates"][1]["frame_px"][2][1] = (-1e308).into()
        }),
    ];
    for (i, (message, edit)) in edits.into_iter().enumerate() {
        let level = tmp.path().join(format!("level-{i}.json"));
        std::fs::copy(&two_gates, &level).unwrap();
        edit_json(&level, edit);
        let env = format!("needle:file={}", level.display());
        let (code, _, stderr) = hbl_within(
            LIMIT,
            &["env", "run", "--env", &env, "--policy", "straight"],
        );
        assert_eq!(code, 2, "{stderr}");
        assert!(
            stderr.contains(&format!("{}: {message}", level.display())),
            "{stderr}"
        );
    }
    let big = tmp.path().join("big.txt");
    std::fs::write(&big, vec![b' '; (1 << 20) + 1]).unwrap();
    let env = format!("needle:file={}", big.display());
    let (code, _, stderr) = hbl_within(
        LIMIT,
        &["env", "run", "--env", &env, "--policy", "straight"],
    );
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("not a level file of at most 1048576 bytes"),
        "{stderr}"
    );
}

// ---- Training configs ----

#[test]
fn absurd_training_configs_exit_2_naming_the_field_before_a_run_starts() {
    let tmp = tempfile::tempdir().unwrap();
    for (i, (config, message)) in [
        (
            r#"{"replay_capacity": 18446744073709551615}"#,
            "replay_capacity 18446744073709551615 is outside 2..=1073741824",
        ),
        (
            r#"{"batch_size": 1000000000000}"#,
            "batch_size 1000000000000 is outside 1..=65536",
        ),
        (
            r#"{"net": {"hidden": [1000000]}}"#,
            "net.hidden [1000000] must be at most 16 widths of at most 65536",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let run = tmp.path().join(format!("run-{i}"));
        let (code, _, stderr) = hbl_within(
            LIMIT,
            &[
                "train",
                "--env",
                "needle:two-gates",
                "--steps",
                "10",
                "--config",
                config,
                "--out",
                run.to_str().unwrap(),
            ],
        );
        assert_eq!(code, 2, "{stderr}");
        assert!(stderr.contains("--config"), "{stderr}");
        assert!(stderr.contains(message), "{stderr}");
        assert!(!run.exists(), "a refused config starts no run");
    }
}

// ---- Concurrent writers ----

/// Whether a writer that lost a race said so (exit 2; the holder is named when its lock file
/// already says who it is).
fn lost_to_the_lock(code: i32, stderr: &str) -> bool {
    code == 2 && stderr.contains("dataset is being written by another process")
}

#[test]
fn record_append_reshape_and_compact_racing_leave_every_episode_with_every_reward_version() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let d = dir.to_str().unwrap().to_string();
    let record = |append: bool| {
        let mut args = vec![
            "record",
            "--env",
            "needle:two-gates",
            "--episodes",
            "2",
            "--size",
            "32",
            "--workers",
            "1",
            "--out",
            &d,
        ];
        if append {
            args.push("--append");
        }
        args.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let run = |args: &[String]| {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        hbl_within(LIMIT, &args)
    };
    let (code, _, stderr) = run(&record(false));
    assert_eq!(code, 0, "{stderr}");
    let reshape: Vec<String> = ["reshape", "--reward", "v2", &d].map(String::from).to_vec();
    let compact: Vec<String> = ["store", "compact", &d].map(String::from).to_vec();
    let mut finished = [0usize; 3];
    // Six rounds at least; more (up to 18) until the recorder and the reshaper have each won
    // once, for which of three racing processes takes the lock is up to the scheduler. Each
    // round starts them in another order.
    let mut round = 0;
    while round < 6 || ((finished[0] == 0 || finished[1] == 0) && round < 18) {
        let jobs = [record(true), reshape.clone(), compact.clone()];
        let order: Vec<usize> = (0..3).map(|k| (k + round) % 3).collect();
        let mut results: Vec<(i32, String, String)> = vec![Default::default(); 3];
        let (jobs_ref, run_ref) = (&jobs, &run);
        std::thread::scope(|s| {
            let handles: Vec<_> = order
                .iter()
                .map(|&i| (i, s.spawn(move || run_ref(&jobs_ref[i]))))
                .collect();
            for (i, h) in handles {
                results[i] = h.join().unwrap();
            }
        });
        for (i, (code, _, stderr)) in results.iter().enumerate() {
            assert!(
                *code == 0 || lost_to_the_lock(*code, stderr),
                "round {round}, {:?}: exit {code}: {stderr}",
                jobs[i]
            );
            finished[i] += usize::from(*code == 0);
        }
        // Whatever won, the dataset is whole and serves every version it lists.
        let (code, out, err) = hbl_within(LIMIT, &["store", "verify", &d, "--json"]);
        assert_eq!(code, 0, "round {round}: {out}{err}");
        let report: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(
            report["rewards_missing"],
            serde_json::json!({}),
            "round {round}: {out}"
        );
        let ds = hbl::store::Dataset::open(&dir).unwrap();
        let versions: Vec<&str> = ds
            .manifest()
            .reward_versions
            .iter()
            .map(|v| v.name.as_str())
            .collect();
        for e in ds.episodes() {
            for v in &versions {
                assert!(
                    e.returns.contains_key(*v),
                    "round {round}: episode {} lacks {v}",
                    e.episode_id
                );
                ds.read_rewards(e.episode_id, v).unwrap();
            }
        }
        round += 1;
    }
    assert!(
        finished[0] > 0 && finished[1] > 0,
        "the recorder and the reshaper each won at least once in {round} rounds: {finished:?}"
    );
}

#[test]
fn the_lock_names_its_holder_by_pid_and_host() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = crate::common::create(&dir, vec![]);
    let lock = std::fs::read_to_string(dir.join(".lock")).unwrap();
    let pid = format!("pid {} on ", std::process::id());
    assert!(lock.starts_with(&pid), "{lock}");
    assert!(lock.len() > pid.len(), "the host is named: {lock}");
    let (code, _, stderr) =
        hbl_within(LIMIT, &["reshape", "--reward", "v2", dir.to_str().unwrap()]);
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains(&format!("being written by another process ({lock})")),
        "{stderr}"
    );
    drop(w);
}

#[test]
fn datasets_created_at_once_in_one_directory_leave_one_dataset() {
    use hbl::store::{DatasetWriter, StoreError};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let outcomes: Vec<Result<DatasetWriter, StoreError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..8)
            .map(|_| s.spawn(|| DatasetWriter::create(&dir, crate::common::config(vec![]))))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut created = 0;
    for o in &outcomes {
        match o {
            Ok(_) => created += 1,
            Err(StoreError::AlreadyExists { path } | StoreError::Locked { path, .. }) => {
                assert_eq!(path, &dir)
            }
            Err(StoreError::Config(m)) => assert!(m.contains("exists and is not empty"), "{m}"),
            Err(e) => panic!("{e}"),
        }
    }
    assert_eq!(created, 1, "exactly one creator wins");
    drop(outcomes);
    let report = hbl::store::verify(&dir).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
}

#[test]
fn a_damaged_replay_checkpoint_is_refused_on_resume_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let r = run.to_str().unwrap();
    let config = r#"{"learning_starts": 50, "eval_every": 100, "eval_episodes": 1}"#;
    let (code, _, stderr) = hbl_within(
        LIMIT,
        &[
            "-q",
            "train",
            "--env",
            "needle:two-gates",
            "--steps",
            "100",
            "--workers",
            "1",
            "--config",
            config,
            "--out",
            r,
        ],
    );
    assert_eq!(code, 0, "{stderr}");
    let replay = run.join("checkpoint/replay.bin");
    // The header claims a ring far larger than the file holds.
    let bytes = std::fs::read(&replay).unwrap();
    let len = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[16..16 + len]).unwrap();
    header["states_len"] = (1u64 << 40).into();
    let json = serde_json::to_vec(&header).unwrap();
    let mut out = bytes[..8].to_vec();
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[16 + len..]);
    std::fs::write(&replay, out).unwrap();
    let before = snapshot(&run);
    let (code, _, stderr) = hbl_within(LIMIT, &["-q", "train", "--steps", "200", "--resume", r]);
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("damaged replay checkpoint: ")
            && stderr.contains(&format!("({})", replay.display())),
        "{stderr}"
    );
    assert_eq!(
        snapshot(&run),
        before,
        "a refused resume changes nothing in the run"
    );
}
