//! `hbl record`, `hbl reshape` and `hbl store merge` end to end, through the binary.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hbl::store::{Dataset, verify};

use crate::common::hbl;

fn record(out: &Path, extra: &[&str]) -> (i32, String, String) {
    let mut args = vec![
        "record",
        "--env",
        "needle:two-gates",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    hbl(&args)
}

/// Episode id → SHA-256 of its step table.
fn step_hashes(dir: &Path) -> BTreeMap<u64, String> {
    Dataset::open(dir)
        .unwrap()
        .episodes()
        .iter()
        .map(|e| {
            (
                e.episode_id,
                e.file("steps.parquet").unwrap().sha256.clone(),
            )
        })
        .collect()
}

#[test]
fn record_verify_reshape_v1_exactly_then_v2_and_info_lists_both() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("nm");
    let (code, stdout, err) = record(
        &out,
        &[
            "--policy",
            "ou:expert",
            "--episodes",
            "12",
            "--size",
            "64",
            "--seed",
            "3",
        ],
    );
    assert_eq!(code, 0, "{err}");
    assert!(stdout.starts_with("recorded 12 episodes"), "{stdout}");
    let report = verify(&out).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    let ds = Dataset::open(&out).unwrap();
    assert_eq!(ds.episodes().len(), 12);
    assert_eq!(
        ds.manifest().cameras.len(),
        1,
        "a state-mode run stores camera frames too"
    );
    for e in ds.episodes() {
        assert_eq!(e.frames["rgb"], e.length + 1);
        assert_eq!(e.policy, ds.episodes()[0].policy);
    }
    let live: Vec<Vec<f64>> = ds
        .episodes()
        .iter()
        .map(|e| ds.read_rewards(e.episode_id, "v1").unwrap())
        .collect();

    // v1 recomputed from the stored sim-state records equals the live rewards, bit for bit:
    // the store finds the recomputed tables identical and writes nothing.
    let (code, stdout, err) = hbl(&["reshape", "--reward", "v1", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("0 written, 12 unchanged"), "{stdout}");
    let resolved = hbl::sim::resolve_reward("needle:two-gates", "v1", None).unwrap();
    for (e, live) in ds.episodes().iter().zip(&live) {
        let c = ds.read_step_columns(e.episode_id).unwrap();
        let w = ds.manifest().env.sim_state_len();
        for (k, r) in live.iter().enumerate() {
            let again = (resolved.reward)(
                &c.sim_state[k * w..(k + 1) * w],
                &c.sim_state[(k + 1) * w..(k + 2) * w],
                &c.action[k..k + 1],
            )
            .unwrap();
            assert_eq!(
                again.to_bits(),
                r.to_bits(),
                "episode {} step {k}",
                e.episode_id
            );
        }
    }

    let (code, stdout, err) = hbl(&["reshape", "--reward", "v2", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("12 written"), "{stdout}");
    let before = std::fs::read(out.join("manifest.json")).unwrap();
    let (code, stdout, _) = hbl(&["reshape", "--reward", "v2", out.to_str().unwrap()]);
    assert_eq!(code, 0);
    assert!(
        stdout.contains("0 written, 12 unchanged"),
        "reshaping twice changes nothing: {stdout}"
    );
    assert_eq!(
        std::fs::read(out.join("manifest.json")).unwrap(),
        before,
        "not even the manifest"
    );

    // A different parameter set under an existing name is refused unless --force.
    let params = tmp.path().join("w.toml");
    std::fs::write(&params, "gate_pass = 50.0\n").unwrap();
    let (code, _, err) = hbl(&[
        "reshape",
        "--reward",
        "v2",
        "--params",
        params.to_str().unwrap(),
        "--name",
        "v2",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("--force"), "{err}");
    let (code, stdout, err) = hbl(&[
        "reshape",
        "--reward",
        "v2",
        "--params",
        params.to_str().unwrap(),
        "--name",
        "v2-half",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("12 written"), "{stdout}");

    let (code, stdout, _) = hbl(&["store", "info", out.to_str().unwrap()]);
    assert_eq!(code, 0);
    for v in [
        "reward       v1 (needle/v1)",
        "reward       v2 (needle/v2)",
        "reward       v2-half (needle/v2)",
    ] {
        assert!(stdout.contains(v), "info lists {v}: {stdout}");
    }
    assert!(
        stdout.contains("mean return") && stdout.contains("success"),
        "{stdout}"
    );
    assert!(verify(&out).unwrap().is_ok());
    // Step tables were never rewritten.
    let ds2 = Dataset::open(&out).unwrap();
    for (a, b) in ds.episodes().iter().zip(ds2.episodes()) {
        assert_eq!(a.file("steps.parquet"), b.file("steps.parquet"));
    }
}

#[test]
fn step_tables_are_byte_identical_whatever_the_worker_count() {
    let tmp = tempfile::tempdir().unwrap();
    let mut hashes = Vec::new();
    for workers in ["1", "2", "3"] {
        let out = tmp.path().join(format!("w{workers}"));
        let (code, _, err) = record(
            &out,
            &[
                "--policy",
                "ou:random",
                "--episodes",
                "9",
                "--workers",
                workers,
                "--cameras",
                "none",
                "--seed",
                "11",
            ],
        );
        assert_eq!(code, 0, "{err}");
        hashes.push(step_hashes(&out));
    }
    assert_eq!(hashes[0].len(), 9);
    assert_eq!(hashes[0], hashes[1]);
    assert_eq!(hashes[0], hashes[2]);
}

/// `hbl record` on its default policy (`noisy-expert`) records successful episodes on every
/// built-in task, which playback of successful episodes needs; the paper's OU σ 0.5 around the
/// expert recorded none on needle:two-gates and surgery:suture (0 of 40, seed 3).
#[test]
fn the_default_policy_records_successes_on_every_built_in_task() {
    let tmp = tempfile::tempdir().unwrap();
    for (env, at_least_pct) in [
        ("needle:two-gates", 15.0),
        ("needle:random", 40.0),
        ("surgery:reach", 60.0),
        ("surgery:suture", 50.0),
    ] {
        let out = tmp.path().join(env.replace(':', "-"));
        let (code, stdout, err) = hbl(&[
            "record",
            "--env",
            env,
            "--episodes",
            "20",
            "--cameras",
            "none",
            "--seed",
            "3",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{err}");
        let pct: f64 = stdout
            .split("success ")
            .nth(1)
            .and_then(|rest| rest.split('%').next())
            .and_then(|p| p.parse().ok())
            .unwrap_or_else(|| panic!("no success rate in {stdout:?}"));
        assert!(
            pct >= at_least_pct,
            "{env}: {pct}% successful on the default policy"
        );
    }
}

/// (episode id, file name) → SHA-256 of every file of every episode of the dataset at `dir`.
fn episode_file_hashes(dir: &Path) -> BTreeMap<(u64, String), String> {
    Dataset::open(dir)
        .unwrap()
        .episodes()
        .iter()
        .flat_map(|e| {
            e.files
                .iter()
                .map(|f| ((e.episode_id, f.name.clone()), f.sha256.clone()))
        })
        .collect()
}

/// Every file of every episode, videos included, is the same bytes whatever the output path,
/// the worker count and the cores the process may use (`taskset -c 0`: a one-core machine).
/// Before: x264's AVX-512 functions read memory they never wrote (an output path one character
/// longer changed an episode's video), its output followed its thread count, which followed
/// the cores, and Matroska's UIDs were random (every FFV1 file differed between two runs).
#[test]
fn episode_files_are_byte_identical_whatever_the_path_workers_and_cores() {
    let tmp = tempfile::tempdir().unwrap();
    for (codec, runs) in [("h264", 8), ("ffv1", 3)] {
        let mut hashes = Vec::new();
        for k in 0..runs {
            let out = tmp
                .path()
                .join(format!("{codec}-{}", "r".repeat(1 + 11 * k)));
            let workers = if k % 2 == 0 { "1" } else { "2" };
            let one_core = k % 4 >= 2;
            let mut cmd = if one_core {
                let mut c = Command::new("taskset");
                c.args(["-c", "0", crate::common::hbl_bin()]);
                c
            } else {
                Command::new(crate::common::hbl_bin())
            };
            let run = cmd
                .args([
                    "record",
                    "--env",
                    "needle:two-gates",
                    "--policy",
                    "ou:expert",
                ])
                .args([
                    "--episodes",
                    "8",
                    "--size",
                    "32",
                    "--seed",
                    "5",
                    "--codec",
                    codec,
                ])
                .args(["--workers", workers, "--out", out.to_str().unwrap()])
                .output()
                .expect("run hbl (taskset is util-linux's, on every Debian)");
            assert!(
                run.status.success(),
                "{}",
                String::from_utf8_lossy(&run.stderr)
            );
            hashes.push((out.clone(), one_core, episode_file_hashes(&out)));
        }
        let (first, _, want) = &hashes[0];
        assert_eq!(want.len(), 8 * 4, "{want:?}");
        for (out, one_core, files) in &hashes[1..] {
            assert_eq!(
                files,
                want,
                "{codec}: {} (one core: {one_core}) and {}",
                out.display(),
                first.display()
            );
        }
    }
}

#[test]
fn shards_merge_into_the_unsharded_run() {
    let tmp = tempfile::tempdir().unwrap();
    let whole = tmp.path().join("whole");
    let common = [
        "--policy",
        "ou:expert",
        "--episodes",
        "7",
        "--size",
        "32",
        "--seed",
        "5",
    ];
    assert_eq!(record(&whole, &common).0, 0);
    let mut shards = Vec::new();
    for k in 0..3 {
        let dir = tmp.path().join(format!("shard{k}"));
        let shard = format!("{k}/3");
        let mut args = common.to_vec();
        args.extend_from_slice(&["--shard", &shard]);
        let (code, _, err) = record(&dir, &args);
        assert_eq!(code, 0, "{err}");
        shards.push(dir);
    }
    let merged = tmp.path().join("merged");
    let mut args = vec!["store", "merge"];
    args.extend(shards.iter().map(|p| p.to_str().unwrap()));
    args.push(merged.to_str().unwrap());
    let (code, stdout, err) = hbl(&args);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("7 episodes"), "{stdout}");
    assert_eq!(
        step_hashes(&merged),
        step_hashes(&whole),
        "same ids, same bytes"
    );
    assert!(verify(&merged).unwrap().is_ok());
    // Merging a dataset with itself would duplicate ids: refused, nothing written.
    let again = tmp.path().join("again");
    let (code, _, err) = hbl(&[
        "store",
        "merge",
        shards[0].to_str().unwrap(),
        shards[0].to_str().unwrap(),
        again.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(
        err.contains("is in both")
            && err.contains("hint: record shards with hbl record --shard K/N"),
        "{err}"
    );
    assert!(!again.exists());
    // Different specs do not merge.
    let other = tmp.path().join("other");
    assert_eq!(
        hbl(&[
            "record",
            "--env",
            "needle:random",
            "--episodes",
            "1",
            "--size",
            "32",
            "--out",
            other.to_str().unwrap()
        ])
        .0,
        0
    );
    let (code, _, err) = hbl(&[
        "store",
        "merge",
        whole.to_str().unwrap(),
        other.to_str().unwrap(),
        again.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("different environment spec"), "{err}");
    assert!(!again.exists());
}

#[test]
fn append_adds_episodes_and_refuses_another_spec() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("nm");
    assert_eq!(record(&out, &["--episodes", "3", "--cameras", "none"]).0, 0);
    let (code, _, err) = record(&out, &["--episodes", "3", "--cameras", "none"]);
    assert_eq!(code, 2, "an existing dataset needs --append");
    assert!(err.contains("--append"), "{err}");
    assert_eq!(
        record(&out, &["--episodes", "2", "--cameras", "none", "--append"]).0,
        0
    );
    let ids: Vec<u64> = Dataset::open(&out)
        .unwrap()
        .episodes()
        .iter()
        .map(|e| e.episode_id)
        .collect();
    assert_eq!(ids, vec![0, 1, 2, 3, 4]);
    let before = step_hashes(&out);
    let (code, _, err) = record(&out, &["--episodes", "2", "--cameras", "mono", "--append"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("camera") && err.contains("hint: record into a new --out"),
        "{err}"
    );
    assert_eq!(step_hashes(&out), before, "nothing changed");
    // A dataset another writer holds: `hbl record` hints at shards (the store names no flag).
    let held = hbl::store::DatasetWriter::open(&out).unwrap();
    let (code, _, err) = record(&out, &["--episodes", "2", "--cameras", "none", "--append"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("another process") && err.contains("--shard K/N"),
        "{err}"
    );
    drop(held);
    assert_eq!(step_hashes(&out), before, "nothing changed");
}

#[test]
fn bad_input_exits_2_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--env", "needle:nowhere"], "unknown environment"),
        (
            vec!["--env", "needle:two-gates", "--policy", "genius"],
            "unknown policy",
        ),
        (
            vec!["--env", "needle:two-gates", "--shard", "3/2"],
            "--shard",
        ),
        (
            vec!["--env", "needle:two-gates", "--cameras", "stereo"],
            "stereo",
        ),
        (
            vec!["--env", "needle:two-gates", "--cameras", "thermal"],
            "thermal",
        ),
        (vec!["--env", "needle:two-gates", "--size", "33"], "33"),
    ];
    for (i, (args, needle)) in cases.iter().enumerate() {
        let out = tmp.path().join(format!("case{i}"));
        let mut full = vec!["record", "--episodes", "2", "--out", out.to_str().unwrap()];
        full.extend_from_slice(args);
        let (code, _, err) = hbl(&full);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: error {err:?} should mention {needle:?}"
        );
        assert_eq!(err.matches("error:").count(), 1, "{err}");
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
    // Counts the library refuses get this verb's flags in the hint.
    for (args, hint) in [
        (
            ["--episodes", "0", "--workers", "1"],
            "hint: pass --episodes 1 or more",
        ),
        (
            ["--episodes", "1", "--workers", "0"],
            "hint: pass --workers 1 or more",
        ),
    ] {
        let out = tmp.path().join("counts");
        let (code, _, err) = record(&out, &args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(hint), "{args:?}: {err}");
        assert!(!out.exists(), "{args:?}");
    }
    // An output directory holding something that is not a dataset.
    let junk = tmp.path().join("junk");
    std::fs::create_dir_all(&junk).unwrap();
    std::fs::write(junk.join("notes.txt"), "mine").unwrap();
    let (code, _, err) = record(&junk, &["--episodes", "1"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("not a dataset") && err.contains("hint: choose a new or empty --out"),
        "{err}"
    );
    assert_eq!(std::fs::read_dir(&junk).unwrap().count(), 1);
    // A reward version of another task, or none at all.
    let out = tmp.path().join("nm");
    assert_eq!(record(&out, &["--episodes", "1", "--cameras", "none"]).0, 0);
    let before = std::fs::read(out.join("manifest.json")).unwrap();
    for bad in ["v9", "reach/v1"] {
        let (code, _, err) = hbl(&["reshape", "--reward", bad, out.to_str().unwrap()]);
        assert_eq!(code, 2, "{bad}: {err}");
        assert!(
            err.contains("unknown reward version") || err.contains("reward"),
            "{err}"
        );
    }
    assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), before);
}

/// Waits until the dataset at `dir` holds at least `n` committed episodes.
fn wait_for_episodes(dir: &Path, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if let Ok(ds) = Dataset::open(dir)
            && ds.episodes().len() >= n
        {
            return;
        }
        assert!(Instant::now() < deadline, "no {n} episodes in time");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn spawn_record(out: &Path) -> std::process::Child {
    Command::new(crate::common::hbl_bin())
        .args([
            "record",
            "--env",
            "needle:two-gates",
            "--policy",
            "ou:random",
            "--episodes",
            "100000",
            "--size",
            "64",
            "--out",
            out.to_str().unwrap(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn kill9_during_record_keeps_committed_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("nm");
    let mut child = spawn_record(&out);
    wait_for_episodes(&out, 5);
    child.kill().unwrap();
    child.wait().unwrap();
    let before = Dataset::open(&out).unwrap().episodes().len();
    assert!(before >= 5);
    let report = verify(&out).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    // Appending continues after the crash.
    assert_eq!(
        record(
            &out,
            &[
                "--policy",
                "ou:random",
                "--episodes",
                "2",
                "--size",
                "64",
                "--append"
            ]
        )
        .0,
        0
    );
    assert_eq!(Dataset::open(&out).unwrap().episodes().len(), before + 2);
}

#[test]
fn sigint_stops_cleanly_with_exit_130() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("nm");
    let child = spawn_record(&out);
    wait_for_episodes(&out, 3);
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let output = child.wait_with_output().unwrap();
    assert_eq!(
        output.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.starts_with("recorded "),
        "the summary is printed: {stdout}"
    );
    let report = verify(&out).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(
        report.leftovers, 0,
        "in-flight episodes were discarded, not left behind"
    );
    assert!(Dataset::open(&out).unwrap().episodes().len() >= 3);
}

#[test]
fn surgery_tasks_record_with_stereo_and_depth_and_reshape_v1_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    for task in ["surgery:reach", "surgery:suture"] {
        let out = tmp.path().join(task.replace(':', "-"));
        let (code, _, err) = hbl(&[
            "record",
            "--env",
            task,
            "--policy",
            "ou:expert",
            "--episodes",
            "3",
            "--cameras",
            "mono,stereo,depth",
            "--size",
            "32",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{task}: {err}");
        let report = verify(&out).unwrap();
        assert!(report.is_ok(), "{task}: {:?}", report.problems);
        let ds = Dataset::open(&out).unwrap();
        let names: Vec<&str> = ds
            .manifest()
            .cameras
            .iter()
            .map(|c| c.spec.name.as_str())
            .collect();
        assert_eq!(names, vec!["rgb", "left", "right", "depth"], "{task}");
        // Depth went through the lossless path and decodes to millimetres.
        let e = &ds.episodes()[0];
        let mut fr = ds.frames(e.episode_id, "depth").unwrap();
        let mut depth = vec![0f32; 32 * 32];
        assert!(fr.next_depth(&mut depth).unwrap());
        assert!(
            depth.iter().all(|d| d.is_finite() && *d > 0.0),
            "{task}: depth in mm"
        );
        let (code, stdout, err) = hbl(&["reshape", "--reward", "v1", out.to_str().unwrap()]);
        assert_eq!(code, 0, "{task}: {err}");
        assert!(
            stdout.contains("0 written, 3 unchanged"),
            "{task}: v1 from stored state equals the live rewards: {stdout}"
        );
    }
}

/// `--sim-latency-ms` and `--reset-latency-ms` reach the recording environments (they
/// emulate a slow simulator; the paper's took 600 ms a step): a run takes at least its steps'
/// and resets' latency (one worker: they add up).
#[test]
fn simulator_latency_options_slow_the_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("slow");
    let started = std::time::Instant::now();
    let (code, stdout, err) = hbl(&[
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        "straight",
        "--episodes",
        "2",
        "--workers",
        "1",
        "--cameras",
        "none",
        "--sim-latency-ms",
        "10",
        "--reset-latency-ms",
        "200",
        "--out",
        out.to_str().unwrap(),
    ]);
    let elapsed_ms = started.elapsed().as_millis() as u64;
    assert_eq!(code, 0, "{err}");
    let steps: u64 = ::hbl::store::Dataset::open(&out)
        .unwrap()
        .episodes()
        .iter()
        .map(|e| u64::from(e.length))
        .sum();
    assert!(steps > 0, "{stdout}");
    assert!(
        elapsed_ms >= steps * 10 + 2 * 200,
        "{steps} steps and 2 resets in {elapsed_ms} ms"
    );
}

/// `hbl record --policy checkpoint:RUN` of an image run whose frames are another size than
/// `--size` (one camera size serves the network and the dataset): refused before anything is
/// written, naming the size to pass; at that size, or storing no camera, it records.
#[test]
fn a_checkpoint_policy_of_another_frame_size_is_refused_before_the_dataset_is_made() {
    let tmp = tempfile::tempdir().unwrap();
    let path = |name: &str| tmp.path().join(name).to_str().unwrap().to_string();
    let run = path("image-run");
    let (code, _, err) = hbl(&[
        "train",
        "--env",
        "needle:two-gates",
        "--mode",
        "image",
        "--size",
        "16",
        "--steps",
        "100",
        "--out",
        &run,
    ]);
    assert_eq!(code, 0, "{err}");
    let policy = format!("checkpoint:{run}");
    let record = |extra: &[&str], out: &str| {
        let mut args = vec!["record", "--env", "needle:two-gates", "--policy", &policy];
        args.extend(["--episodes", "1", "--out", out]);
        args.extend(extra);
        hbl(&args)
    };
    let refused = path("refused");
    let (code, _, err) = record(&[], &refused);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("reads 16 px frames")
            && err.contains("at 224 px")
            && err.contains("pass --size 16"),
        "{err}"
    );
    assert!(
        !std::path::Path::new(&refused).exists(),
        "{refused} was made"
    );
    // At the frames' size it records; with no camera stored, any --size does.
    for (extra, name) in [
        (&["--size", "16"][..], "data"),
        (&["--cameras", "none"], "no-frames"),
    ] {
        let data = path(name);
        let (code, out, err) = record(extra, &data);
        assert_eq!(code, 0, "{extra:?}: {err}");
        assert!(out.contains("recorded 1 episodes"), "{extra:?}: {out}");
    }
}

/// `hbl record --policy epsilon=E:checkpoint:RUN`: at 0 it records the greedy policy's
/// episodes exactly; at 1 other ones, the same again for the same seed; an E outside [0, 1] or
/// not a number is refused, naming it, before the dataset is made.
#[test]
fn an_epsilon_greedy_checkpoint_policy_is_greedy_at_0_seeded_and_checks_its_epsilon() {
    let tmp = tempfile::tempdir().unwrap();
    let path = |name: &str| tmp.path().join(name).to_str().unwrap().to_string();
    let run = path("state-run");
    let (code, _, err) = hbl(&[
        "train",
        "--env",
        "needle:two-gates",
        "--mode",
        "state",
        "--steps",
        "200",
        "--out",
        &run,
    ]);
    assert_eq!(code, 0, "{err}");
    let record = |policy: &str, name: &str| {
        let out = path(name);
        let args = [
            "--policy",
            policy,
            "--episodes",
            "3",
            "--seed",
            "4",
            "--cameras",
            "none",
        ];
        (record(Path::new(&out), &args), out)
    };
    let recorded = |policy: &str, name: &str| {
        let ((code, _, err), out) = record(policy, name);
        assert_eq!(code, 0, "{policy}: {err}");
        step_hashes(Path::new(&out))
    };
    let greedy = recorded(&format!("checkpoint:{run}"), "greedy");
    assert_eq!(
        recorded(&format!("epsilon=0:checkpoint:{run}"), "eps0"),
        greedy
    );
    let random = recorded(&format!("epsilon=1:checkpoint:{run}"), "eps1");
    assert_ne!(random, greedy);
    assert_eq!(
        recorded(&format!("epsilon=1:checkpoint:{run}"), "eps1-again"),
        random
    );
    for (eps, says) in [
        ("2", "epsilon 2 is outside [0, 1]"),
        ("x", "epsilon `x` is not a number"),
    ] {
        let ((code, _, err), out) = record(&format!("epsilon={eps}:checkpoint:{run}"), eps);
        assert_eq!(code, 2, "{err}");
        assert!(err.contains(says), "{err}");
        assert!(!Path::new(&out).exists(), "{out} was made");
    }
}

#[test]
fn stored_rewards_of_a_caller_name_committed_episodes_once_each_or_nothing_is_written() {
    use hbl::record::reshape::store_rewards;
    use hbl::store::RewardVersion;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let (code, _, err) = record(&dir, &["--policy", "random", "--episodes", "2", "-q"]);
    assert_eq!(code, 0, "{err}");
    let ds = Dataset::open(&dir).unwrap();
    let items: Vec<(u64, Vec<f64>)> = ds
        .episodes()
        .iter()
        .map(|e| (e.episode_id, vec![0.5; e.length as usize]))
        .collect();
    let version = RewardVersion::new("half", "test/half", serde_json::json!({}));
    let manifest = std::fs::read(dir.join("manifest.json")).unwrap();
    let twice = [items.clone(), items[..1].to_vec()].concat();
    let e = store_rewards(&dir, version.clone(), &twice, false, &|_, _| {}).unwrap_err();
    assert!(
        e.to_string().starts_with("episode 0 is given twice: "),
        "{e}"
    );
    let unknown = [items.clone(), vec![(7, vec![0.5])]].concat();
    let e = store_rewards(&dir, version.clone(), &unknown, false, &|_, _| {}).unwrap_err();
    assert!(e.to_string().starts_with("episode 7 not found in "), "{e}");
    assert_eq!(std::fs::read(dir.join("manifest.json")).unwrap(), manifest);
    let s = store_rewards(&dir, version, &items, false, &|_, _| {}).unwrap();
    assert_eq!((s.episodes, s.written, s.unchanged), (2, 2, 0));
    let ds = Dataset::open(&dir).unwrap();
    for e in ds.episodes() {
        assert_eq!(
            ds.read_rewards(e.episode_id, "half").unwrap(),
            vec![0.5; e.length as usize]
        );
        assert_eq!(e.returns["half"], 0.5 * f64::from(e.length));
    }
    assert!(verify(&dir).unwrap().is_ok());
}
