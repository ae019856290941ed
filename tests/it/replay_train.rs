//! `hbl replay-train` end to end: α held to its target, determinism, curriculum from
//! state-recorded data into image mode, checkpoints usable by `hbl record`, refusals.

use std::path::Path;

use crate::common::hbl;

fn record(out: &Path, extra: &[&str]) {
    let mut args = vec![
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        "ou:expert",
        "--episodes",
        "24",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (code, _, err) = hbl(&args);
    assert_eq!(code, 0, "{err}");
}

fn config(dir: &Path) -> String {
    let p = dir.join("fast.json");
    std::fs::write(&p, r#"{"eval_every": 500, "eval_episodes": 2, "train_freq": 4, "batch_size": 32, "learning_starts": 100}"#).unwrap();
    p.to_str().unwrap().to_string()
}

fn hybrid_rows(run: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(run.join("hybrid.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

#[test]
fn alpha_is_held_runs_are_deterministic_and_checkpoints_act() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nm");
    record(&data, &["--cameras", "none"]);
    let cfg = config(tmp.path());
    let mut rows = Vec::new();
    for name in ["a", "b"] {
        let run = tmp.path().join(name);
        let (code, stdout, err) = hbl(&[
            "replay-train",
            "--alpha",
            "0.8",
            "--data",
            data.to_str().unwrap(),
            "--mode",
            "state",
            "--steps",
            "2000",
            "--config",
            &cfg,
            "--seed",
            "4",
            "--out",
            run.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{err}");
        assert!(
            stdout.contains("2000 transitions (1600 playback, 400 live, alpha 0.800)"),
            "{stdout}"
        );
        let r = hybrid_rows(&run);
        assert_eq!(r.len(), 4, "an evaluation every 500 transitions");
        for row in &r {
            let alpha_window: f64 = row[3].parse().unwrap();
            assert!(
                (alpha_window - 0.8).abs() <= 0.02,
                "alpha {alpha_window} held within 0.02"
            );
        }
        assert!(run.join("metrics.csv").exists() && run.join("checkpoint").is_dir());
        rows.push(r);
    }
    // Same seed, same run: counts, updates and evaluation results agree (times differ).
    let strip = |r: &Vec<Vec<String>>| -> Vec<Vec<String>> {
        r.iter()
            .map(|row| [&row[0..6], &row[11..13]].concat())
            .collect()
    };
    assert_eq!(strip(&rows[0]), strip(&rows[1]));
    // The trained network drives `hbl record`.
    let out = tmp.path().join("by-checkpoint");
    let policy = format!("checkpoint:{}", tmp.path().join("a").display());
    let (code, stdout, err) = hbl(&[
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        &policy,
        "--episodes",
        "2",
        "--cameras",
        "none",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.starts_with("recorded 2 episodes"), "{stdout}");
}

#[test]
fn state_recorded_frames_train_an_image_network() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nm");
    // A state-mode policy (the expert with OU noise) recorded with camera frames.
    record(&data, &["--cameras", "mono", "--size", "64"]);
    let run = tmp.path().join("img");
    let cfg = config(tmp.path());
    let (code, stdout, err) = hbl(&[
        "replay-train",
        "--alpha",
        "0.96",
        "--data",
        data.to_str().unwrap(),
        "--mode",
        "image",
        "--size",
        "32",
        "--steps",
        "500",
        "--config",
        &cfg,
        "--out",
        run.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("500 transitions (480 playback, 20 live"),
        "{stdout}"
    );
    let run_json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(run_json["mode"], "image");
}

#[test]
fn datasets_that_cannot_serve_the_run_are_refused_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nm");
    record(&data, &["--cameras", "none"]);
    let other = tmp.path().join("random");
    let (code, _, _) = hbl(&[
        "record",
        "--env",
        "needle:random",
        "--episodes",
        "2",
        "--cameras",
        "none",
        "--out",
        other.to_str().unwrap(),
    ]);
    assert_eq!(code, 0);
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "--data".into(),
                data.display().to_string(),
                "--mode".into(),
                "image".into(),
            ],
            "--cameras mono",
        ),
        (
            vec![
                "--data".into(),
                data.display().to_string(),
                "--reward".into(),
                "v9".into(),
            ],
            "hbl reshape --reward v9",
        ),
        (
            vec![
                "--data".into(),
                other.display().to_string(),
                "--env".into(),
                "needle:two-gates".into(),
            ],
            "needle:random",
        ),
        (vec!["--env".into(), "needle:two-gates".into()], "--data"),
        (
            vec![
                "--data".into(),
                data.display().to_string(),
                "--alpha".into(),
                "1.5".into(),
            ],
            "1.5",
        ),
    ];
    for (i, (extra, needle)) in cases.iter().enumerate() {
        let run = tmp.path().join(format!("run{i}"));
        let mut args: Vec<String> = vec![
            "replay-train".into(),
            "--steps".into(),
            "100".into(),
            "--out".into(),
            run.display().to_string(),
        ];
        if !extra.iter().any(|a| a == "--alpha") {
            args.extend(["--alpha".into(), "0.9".into()]);
        }
        args.extend(extra.iter().cloned());
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let (code, _, err) = hbl(&refs);
        assert_eq!(code, 2, "{extra:?}: {err}");
        assert!(
            err.contains(needle),
            "{extra:?}: {err:?} should mention {needle:?}"
        );
        assert!(!run.exists(), "{extra:?} created {}", run.display());
    }
}

/// Every episode's commit record of the loose dataset at `data`.
fn commits(data: &Path) -> Vec<serde_json::Value> {
    std::fs::read_dir(data.join("episodes"))
        .unwrap()
        .map(|entry| {
            let commit = entry.unwrap().path().join("commit.json");
            serde_json::from_slice(&std::fs::read(&commit).unwrap()).unwrap()
        })
        .collect()
}

fn episode_policies(data: &Path) -> Vec<(u64, String, u64)> {
    let mut out: Vec<_> = commits(data)
        .iter()
        .map(|v| {
            (
                v["episode_id"].as_u64().unwrap(),
                v["policy"].as_str().unwrap().to_string(),
                v["frames"]["rgb"].as_u64().unwrap_or(0),
            )
        })
        .collect();
    out.sort();
    out
}

#[test]
fn record_commits_live_episodes_with_every_reward_version_and_they_join_playback() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nm");
    record(&data, &["--cameras", "mono", "--size", "32"]);
    let (code, _, err) = hbl(&["reshape", "--reward", "v2", data.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    let copy = tmp.path().join("nm-copy");
    crate::common::copy_dir(&data, &copy);
    let cfg = config(tmp.path());
    let mut outputs = Vec::new();
    for (name, dir) in [("a", &data), ("b", &copy)] {
        let run = tmp.path().join(name);
        let (code, stdout, err) = hbl(&[
            "replay-train",
            "--alpha",
            "0.5",
            "--data",
            dir.to_str().unwrap(),
            "--reward",
            "v2",
            "--record",
            "--steps",
            "3000",
            "--config",
            &cfg,
            "--seed",
            "2",
            "--out",
            run.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{err}");
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(run.join("summary.json")).unwrap()).unwrap();
        let recorded = summary["recorded_episodes"].as_u64().unwrap();
        assert!(
            recorded >= 5,
            "1500 live steps end several episodes: {summary}"
        );
        assert_eq!(summary["recorded_joined"].as_u64(), Some(recorded));
        assert!(
            stdout.contains(&format!("recorded {recorded} live episodes")),
            "{stdout}"
        );
        let eps = episode_policies(dir);
        let live: Vec<_> = eps
            .iter()
            .filter(|e| e.1 == format!("replay-train:{name}"))
            .collect();
        // Every live episode that finished was committed (the in-flight ones at the end may
        // have finished after the last consumed step), each with its frames.
        assert!(live.len() as u64 >= recorded, "{eps:?}");
        assert_eq!(eps.len(), 24 + live.len());
        assert!(live.iter().all(|e| e.2 > 1), "frames stored: {live:?}");
        // The dataset verifies, and reshaping v2 again changes nothing: the recorded v2
        // rewards are exactly the registry's.
        let (code, out, err) = hbl(&["store", "verify", dir.to_str().unwrap()]);
        assert_eq!(code, 0, "{out}{err}");
        let (code, out, err) = hbl(&["reshape", "--reward", "v2", dir.to_str().unwrap()]);
        assert_eq!(code, 0, "{err}");
        assert!(out.contains(" 0 written"), "{out}");
        let card = std::fs::read_to_string(dir.join("README.md")).unwrap();
        assert!(card.contains(&format!("replay-train:{name}")), "{card}");
        let ids: Vec<u64> = live.iter().map(|e| e.0).collect();
        outputs.push((hybrid_rows(&run), ids));
    }
    // Same seed, same data: the same live episodes, under the same ids, and the same run.
    let strip = |r: &Vec<Vec<String>>| -> Vec<Vec<String>> {
        r.iter()
            .map(|row| [&row[0..6], &row[11..13]].concat())
            .collect()
    };
    assert_eq!(strip(&outputs[0].0), strip(&outputs[1].0));
    assert_eq!(outputs[0].1, outputs[1].1);
}

#[test]
fn record_is_refused_when_the_live_camera_cannot_match_the_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nm");
    record(&data, &["--cameras", "mono", "--size", "32"]);
    let before = episode_policies(&data);
    let run = tmp.path().join("run");
    let (code, _, err) = hbl(&[
        "replay-train",
        "--alpha",
        "0.5",
        "--data",
        data.to_str().unwrap(),
        "--mode",
        "image",
        "--size",
        "48",
        "--record",
        "--steps",
        "100",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("32×32") && err.contains("--size 32"), "{err}");
    assert!(!run.exists(), "nothing written");
    assert_eq!(episode_policies(&data), before);
    let (code, _, err) = hbl(&[
        "replay-train",
        "--alpha",
        "0",
        "--env",
        "needle:two-gates",
        "--record",
        "--steps",
        "100",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("--record needs --data"), "{err}");
    // Live episodes of another environment are refused by the recorder, with the hint.
    let (code, _, err) = hbl(&[
        "replay-train",
        "--alpha",
        "0",
        "--data",
        data.to_str().unwrap(),
        "--env",
        "needle:random",
        "--record",
        "--steps",
        "100",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("the live environment (needle:random")
            && err.contains("is not the one the dataset holds (needle:two-gates")
            && err.contains("hint: --record adds to --data"),
        "{err}"
    );
    assert!(!run.exists(), "nothing written");
    assert_eq!(episode_policies(&data), before);
}

#[test]
fn batch_mix_holds_alpha_and_is_deterministic() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nm");
    record(&data, &["--cameras", "none"]);
    let cfg = config(tmp.path());
    let mut rows = Vec::new();
    for name in ["a", "b"] {
        let run = tmp.path().join(name);
        let (code, stdout, err) = hbl(&[
            "replay-train",
            "--alpha",
            "0.8",
            "--mix",
            "batch",
            "--batch-offline-share",
            "0.5",
            "--data",
            data.to_str().unwrap(),
            "--steps",
            "2000",
            "--config",
            &cfg,
            "--seed",
            "4",
            "--out",
            run.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{err}");
        assert!(
            stdout.contains("2000 transitions (1600 playback, 400 live, alpha 0.800)"),
            "{stdout}"
        );
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(run.join("summary.json")).unwrap()).unwrap();
        assert_eq!(summary["mix"]["mix"], "batch", "{summary}");
        assert_eq!(summary["mix"]["offline_share"], 0.5, "{summary}");
        rows.push(hybrid_rows(&run));
    }
    let strip = |r: &Vec<Vec<String>>| -> Vec<Vec<String>> {
        r.iter()
            .map(|row| [&row[0..6], &row[11..13]].concat())
            .collect()
    };
    assert_eq!(strip(&rows[0]), strip(&rows[1]));
    let (code, _, err) = hbl(&[
        "replay-train",
        "--alpha",
        "0.8",
        "--batch-offline-share",
        "0.5",
        "--data",
        data.to_str().unwrap(),
        "--steps",
        "10",
        "--out",
        tmp.path().join("c").to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(
        err.contains("--batch-offline-share needs --mix batch"),
        "{err}"
    );
}

#[test]
fn the_demo_runs_end_to_end_at_a_small_scale() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let (code, stdout, err) = hbl(&[
        "demo",
        "--record-steps",
        "1500",
        "--train-steps",
        "1200",
        "--state-steps",
        "1200",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    for step in [
        "training episodes of a state learner (1500 steps",
        "2. verified  ",
        "3. reshaped",
        "4. trained",
        "5. trained",
    ] {
        assert!(stdout.contains(step), "{step:?} missing from:\n{stdout}");
    }
    assert!(stdout.contains("1200 transitions ("), "{stdout}");
    // Every episode the state learner recorded is verified.
    let recorded: u64 = stdout
        .split("1. recorded  ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(recorded >= 5, "{stdout}");
    assert!(
        stdout.contains(&format!("2. verified  {recorded} of {recorded}")),
        "{stdout}"
    );
    // Step 4 says what playback drew: the successful episodes, or all when none succeeded.
    assert!(
        stdout.contains(&format!(
            "on playback of all {recorded} state-recorded episodes"
        )) || stdout.contains(&format!(
            "successful of the {recorded} state-recorded episodes"
        )),
        "{stdout}"
    );
    // The last lines say plainly whether each run reached 90%, then name the plot.
    let last: Vec<&str> = stdout.lines().rev().take(3).collect();
    assert!(
        last[0].starts_with("plot ") && last[0].ends_with("curves.png"),
        "{stdout}"
    );
    for (line, label) in [(last[2], "image run"), (last[1], "state run (same data)")] {
        assert!(
            line.starts_with(label)
                && line.contains("best greedy success")
                && (line.contains("reached 90% at") || line.contains("did NOT reach 90%")),
            "{line:?} in:\n{stdout}"
        );
    }
    assert!(tmp.path().join("demo-run").join("curves.png").is_file());
    // The runs' checkpoints hold the networks, not the replay ring (nobody resumes a demo).
    let checkpoint = tmp.path().join("demo-run").join("checkpoint");
    assert!(checkpoint.join("target0.bpk").is_file());
    assert!(!checkpoint.join("replay.bin").exists());
    assert!(
        tmp.path()
            .join("demo-run-state")
            .join("metrics.csv")
            .is_file()
    );
}

#[test]
fn runs_keep_the_best_network_and_count_finished_live_episodes() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("nm");
    record(&data, &["--cameras", "none"]);
    let run = tmp.path().join("run");
    let cfg = config(tmp.path());
    // --record commits every live episode the loop consumes the end of, so the count of
    // recorded episodes is the count of finished live episodes.
    let (code, _, err) = hbl(&[
        "replay-train",
        "--alpha",
        "0.5",
        "--data",
        data.to_str().expect("utf-8"),
        "--mode",
        "state",
        "--record",
        "--steps",
        "2000",
        "--config",
        &cfg,
        "--seed",
        "3",
        "--out",
        run.to_str().expect("utf-8"),
    ]);
    assert_eq!(code, 0, "{err}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("summary.json")).expect("summary"))
            .expect("summary.json");
    let finished = summary["recorded_episodes"]
        .as_u64()
        .expect("recorded_episodes");
    assert!(finished >= 5, "1000 live steps end several episodes");
    let rows = hbl::rl::metrics::read(&run.join("metrics.csv")).expect("metrics.csv");
    assert_eq!(rows.len(), 4, "an evaluation every 500 transitions");
    let episodes: Vec<u64> = rows.iter().map(|r| r.episodes).collect();
    assert!(episodes.is_sorted(), "{episodes:?}");
    assert_eq!(
        episodes.last().copied(),
        Some(finished),
        "episodes counts finished live episodes, not evaluation rounds"
    );
    // best/: network 0 at the best evaluation, which `CheckpointPolicy::load_best` reads.
    assert!(run.join("best").join("q0.bpk").is_file());
    let best: hbl::rl::MetricsRow = serde_json::from_slice(
        &std::fs::read(run.join("best").join("metrics_row.json")).expect("row"),
    )
    .expect("best/metrics_row.json");
    assert!(rows.iter().any(|r| r.env_steps == best.env_steps));
    let (info, _) = hbl::rl::train::load_run(&run).expect("run.json");
    hbl::rl::CheckpointPolicy::load_best(&run, &info.spec).expect("best/ loads");
}

/// Every file under `dir` with its length and modification time.
fn snapshot(dir: &Path) -> Vec<(std::path::PathBuf, u64, std::time::SystemTime)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let p = entry.unwrap().path();
            let m = std::fs::metadata(&p).unwrap();
            if m.is_dir() {
                stack.push(p);
            } else {
                out.push((p, m.len(), m.modified().unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn settings_are_refused_before_the_dataset_is_opened_or_locked() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nm");
    record(&data, &["--cameras", "none"]);
    let before = snapshot(&data);
    let run = tmp.path().join("run");
    let cases: [(&[&str], &str); 3] = [
        (&["--alpha", "1.5", "--record"], "--alpha"),
        (&["--alpha", "NaN", "--record"], "--alpha"),
        (&["--alpha", "0.5", "--live", "0", "--record"], "--live"),
    ];
    for (extra, flag) in cases {
        let mut args = vec![
            "replay-train",
            "--data",
            data.to_str().unwrap(),
            "--steps",
            "100",
            "--out",
            run.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (code, _, err) = hbl(&args);
        assert_eq!(code, 2, "{extra:?}: {err}");
        assert!(
            err.contains("hint:") && err.contains(flag),
            "{extra:?}: {err}"
        );
        assert!(!run.exists(), "{extra:?} created {}", run.display());
        assert_eq!(
            snapshot(&data),
            before,
            "{extra:?} touched {}",
            data.display()
        );
    }
    // The writer lock is free (a process that took it has exited anyway; this checks that
    // nothing left the dataset unopenable for writing).
    assert!(::hbl::store::DatasetWriter::open(&data).is_ok());
}

/// `hbl train --record DIR`: a state learner's training episodes land in a new dataset with
/// their frames — the curriculum's data — that verifies and that an image learner then replays;
/// an existing dataset is refused by name and left as it was.
#[test]
fn train_record_stores_the_chosen_cameras_and_refuses_one_the_task_lacks() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path());
    let train = |env: &str, cameras: &str, name: &str| {
        let data = tmp.path().join(format!("{name}-data"));
        let out = hbl(&[
            "train",
            "--env",
            env,
            "--steps",
            "300",
            "--workers",
            "1",
            "--config",
            &cfg,
            "--out",
            tmp.path().join(name).to_str().unwrap(),
            "--record",
            data.to_str().unwrap(),
            "--record-size",
            "32",
            "--record-cameras",
            cameras,
        ]);
        (out, data)
    };
    let ((code, _, err), data) = train("surgery:reach", "stereo", "stereo");
    assert_eq!(code, 0, "{err}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("manifest.json")).unwrap()).unwrap();
    let names: Vec<&str> = manifest["cameras"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["left", "right"], "{manifest}");
    let (code, out, err) = hbl(&["store", "verify", data.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    // An image learner reads them as a stereo stack.
    let (code, _, err) = hbl(&[
        "replay-train",
        "--alpha",
        "1",
        "--data",
        data.to_str().unwrap(),
        "--mode",
        "image",
        "--size",
        "32",
        "--cameras",
        "stereo",
        "--steps",
        "200",
        "--pretrain-steps",
        "20",
        "--config",
        &cfg,
        "--out",
        tmp.path().join("image").to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    // Needle Master has no stereo pair: refused, naming the flag, and nothing is left.
    let ((code, _, err), data) = train("needle:two-gates", "stereo", "needle");
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--record"), "{err}");
    assert!(err.contains("stereo"), "{err}");
    assert!(!data.exists(), "no dataset from a refused run");
    let ((code, _, err), _) = train("needle:two-gates", "thermal", "thermal");
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("--record-cameras") && err.contains("thermal"),
        "{err}"
    );
}

#[test]
fn train_record_stores_the_state_learners_episodes_for_an_image_learner() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("learned");
    let run = tmp.path().join("state");
    let cfg = config(tmp.path());
    let (code, stdout, err) = hbl(&[
        "train",
        "--env",
        "needle:two-gates",
        "--steps",
        "1500",
        "--workers",
        "2",
        "--config",
        &cfg,
        "--out",
        run.to_str().unwrap(),
        "--record",
        data.to_str().unwrap(),
        "--record-size",
        "32",
        "--record-codec",
        "ffv1",
    ]);
    assert_eq!(code, 0, "{err}");
    let eps = episode_policies(&data);
    assert!(eps.len() >= 5, "1500 steps end several episodes: {eps:?}");
    assert!(
        stdout.contains(&format!("recorded {} training episodes", eps.len())),
        "{stdout}"
    );
    assert!(
        eps.iter().all(|e| e.1 == "train:state" && e.2 > 1),
        "{eps:?}"
    );
    let (code, out, err) = hbl(&["store", "verify", data.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["cameras"][0]["width_px"], 32, "{manifest}");
    assert_eq!(
        manifest["cameras"][0]["profile"]["codec"], "ffv1",
        "{manifest}"
    );
    // The image learner replays them.
    let image = tmp.path().join("image");
    let (code, _, err) = hbl(&[
        "replay-train",
        "--alpha",
        "0.9",
        "--data",
        data.to_str().unwrap(),
        "--mode",
        "image",
        "--size",
        "32",
        "--steps",
        "600",
        "--config",
        &cfg,
        "--out",
        image.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    // A second run into the same dataset is refused before anything is written.
    let before = episode_policies(&data);
    let again = tmp.path().join("again");
    let (code, _, err) = hbl(&[
        "train",
        "--env",
        "needle:two-gates",
        "--steps",
        "500",
        "--out",
        again.to_str().unwrap(),
        "--record",
        data.to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("a dataset already exists at") && err.contains(data.to_str().unwrap()),
        "{err}"
    );
    assert!(!again.exists(), "no run directory for a refused run");
    assert_eq!(episode_policies(&data), before);
    // So is a run directory in use, before any dataset is created.
    let fresh = tmp.path().join("fresh");
    let (code, _, err) = hbl(&[
        "train",
        "--env",
        "needle:two-gates",
        "--steps",
        "500",
        "--out",
        run.to_str().unwrap(),
        "--record",
        fresh.to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("exists and is not empty"), "{err}");
    assert!(!fresh.exists(), "no dataset for a refused run");
}

/// How many stored episodes of `data` succeeded, and how many there are.
fn successes(data: &Path) -> (u64, u64) {
    let all = commits(data);
    let won = all
        .iter()
        .filter(|v| v["success"].as_bool().unwrap())
        .count();
    (won as u64, all.len() as u64)
}

/// Playback draws the successful episodes by default, every one with `--all-episodes`, and
/// all of them (with a warning) from data where none succeeded; `--only-success` refuses such
/// data, naming it, and the two flags together are refused.
#[test]
fn playback_draws_the_successful_episodes_unless_told_otherwise() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path());
    let record_with = |out: &Path, policy: &str, episodes: &str| {
        let (code, _, err) = hbl(&[
            "record",
            "--env",
            "needle:two-gates",
            "--policy",
            policy,
            "--episodes",
            episodes,
            "--seed",
            "3",
            "--cameras",
            "none",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{err}");
    };
    let mixed = tmp.path().join("mixed");
    record_with(&mixed, "ou:expert:sigma=0.2", "24");
    let (won, all) = successes(&mixed);
    assert!(0 < won && won < all, "{won} of {all} succeeded");
    let failed = tmp.path().join("failed");
    record_with(&failed, "random", "6");
    assert_eq!(successes(&failed), (0, 6));
    // A state-mode run at `alpha` for `steps` transitions: exit code, summary, stderr.
    let train = |data: &Path, name: &str, alpha: &str, steps: &str, extra: &[&str]| {
        let out = tmp.path().join(name);
        let mut args = vec![
            "replay-train",
            "--alpha",
            alpha,
            "--data",
            data.to_str().unwrap(),
            "--mode",
            "state",
            "--steps",
            steps,
            "--config",
            &cfg,
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (code, _, err) = hbl(&args);
        let summary = std::fs::read(out.join("summary.json"))
            .ok()
            .map(|b| serde_json::from_slice::<serde_json::Value>(&b).unwrap());
        (code, summary, err)
    };
    // Playback alone: exit code, the playback pool's size, stderr.
    let run = |data: &Path, name: &str, extra: &[&str]| {
        let (code, summary, err) = train(data, name, "1", "300", extra);
        let pool = summary.map(|v| v["playback_pool"].as_u64().unwrap());
        (code, pool, err)
    };
    let (code, pool, err) = run(&mixed, "default", &[]);
    assert_eq!((code, pool), (0, Some(won)), "{err}");
    assert!(
        err.contains(&format!(
            "playing back the {won} successful of {all} episodes"
        )),
        "{err}"
    );
    let (code, pool, err) = run(&mixed, "all", &["--all-episodes"]);
    assert_eq!((code, pool), (0, Some(all)), "{err}");
    let (code, pool, err) = run(&mixed, "only", &["--only-success"]);
    assert_eq!((code, pool), (0, Some(won)), "{err}");
    let (code, pool, err) = run(&failed, "fallback", &[]);
    assert_eq!((code, pool), (0, Some(6)), "{err}");
    assert!(
        err.contains("succeeded: playing back all 6 of them"),
        "{err}"
    );
    // With --episode-range too, the fallback is the failed episodes in the range.
    let (code, pool, err) = run(&failed, "ranged", &["--episode-range", "0..3"]);
    assert_eq!((code, pool), (0, Some(3)), "{err}");
    let (code, pool, err) = run(&failed, "refused", &["--only-success"]);
    assert_eq!((code, pool), (2, None), "{err}");
    assert!(
        err.contains(&format!(
            "none of the 6 episodes of {} that pass the other filters succeeded (--only-success)",
            failed.display()
        )),
        "{err}"
    );
    let (code, pool, err) = run(&mixed, "both", &["--only-success", "--all-episodes"]);
    assert_eq!((code, pool), (2, None), "{err}");
    assert!(err.contains("cannot be used with"), "{err}");
    // Live episodes recorded with --record join playback by the same rule: only the
    // successful ones where playback draws the successful stored ones.
    let (code, summary, err) = train(&mixed, "rec", "0.5", "1200", &["--record"]);
    assert_eq!(code, 0, "{err}");
    let summary = summary.expect("summary.json");
    let recorded = summary["recorded_episodes"].as_u64().unwrap();
    let live_won = commits(&mixed)
        .iter()
        .filter(|v| v["policy"] == "replay-train:rec" && v["success"] == true)
        .count() as u64;
    assert!(
        live_won < recorded,
        "a failed live episode to keep out: {summary}"
    );
    assert_eq!(
        summary["recorded_joined"].as_u64(),
        Some(live_won),
        "{summary}"
    );
}

/// A surgery dataset recorded at another step size says so in its spec (the translation
/// actions' range is the step in mm, and the stored executed actions are millimetres): an
/// append at the default step is refused and leaves it as it was, and replay-train's live
/// environments move as its episodes did.
#[test]
fn a_surgery_datasets_step_size_is_kept_by_append_and_live_environments() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("half");
    let rec = |extra: &[&str]| {
        let mut args = vec![
            "record",
            "--env",
            "surgery:reach",
            "--policy",
            "random",
            "--episodes",
            "2",
            "--cameras",
            "none",
            "--out",
            data.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        hbl(&args)
    };
    let (code, _, err) = rec(&["--step-mm", "0.5"]);
    assert_eq!(code, 0, "{err}");
    let ds = ::hbl::store::Dataset::open(&data).unwrap();
    let dims = &ds.manifest().env.action.dims;
    assert!(
        dims.iter().all(|d| (d.low, d.high) == (-0.5, 0.5)),
        "{dims:?}"
    );
    let cols = ds.read_step_columns(ds.episodes()[0].episode_id).unwrap();
    let moved: Vec<f64> = cols
        .action
        .iter()
        .copied()
        .filter(|a| a.is_finite())
        .collect();
    assert!(!moved.is_empty() && moved.iter().all(|a| [-0.5, 0.0, 0.5].contains(a)));
    assert!(
        moved.contains(&0.5),
        "a random policy steps +0.5 mm somewhere: {moved:?}"
    );
    // At the default step, an append is refused; nothing is added.
    let (code, _, err) = rec(&["--append"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cannot append"), "{err}");
    assert_eq!(
        ::hbl::store::Dataset::open(&data).unwrap().episodes().len(),
        2
    );
    let (code, _, err) = rec(&["--append", "--step-mm", "0.5"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        ::hbl::store::Dataset::open(&data).unwrap().episodes().len(),
        4
    );
    // Live environments beside its playback step 0.5 mm too.
    let run = tmp.path().join("run");
    let (code, _, err) = hbl(&[
        "replay-train",
        "--alpha",
        "0.5",
        "--data",
        data.to_str().unwrap(),
        "--all-episodes",
        "--steps",
        "300",
        "--config",
        &config(tmp.path()),
        "--out",
        run.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["spec"]["action"]["dims"][0]["high"], 0.5, "{info}");
}

/// Ctrl-C while `hbl replay-train` pre-trains its encoder (many minutes on surgery data) stops
/// the run at once, with exit 130, its checkpoint written and a line that says so.
#[test]
fn sigint_during_pretraining_stops_the_run_at_once() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nm");
    record(&data, &["--cameras", "mono", "--size", "32"]);
    let cfg = tmp.path().join("long.json");
    // Far more updates than the test waits for: only a stop ends this pre-training.
    std::fs::write(
        &cfg,
        r#"{"pretrain_steps": 100000000, "pretrain_after": 200, "eval_every": 500, "eval_episodes": 2}"#,
    )
    .unwrap();
    let run = tmp.path().join("run");
    let mut child = Command::new(crate::common::hbl_bin())
        .args(["replay-train", "--alpha", "0.96", "--data"])
        .arg(&data)
        .args(["--mode", "image", "--size", "32", "--steps", "5000"])
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut seen = String::new();
    loop {
        let mut line = String::new();
        assert!(
            stderr.read_line(&mut line).unwrap() > 0,
            "the run ended before pre-training: {seen}"
        );
        seen.push_str(&line);
        if line.contains("pre-training the encoder") {
            break;
        }
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let code = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status.code();
        }
        if std::time::Instant::now() > deadline {
            child.kill().unwrap();
            panic!("replay-train went on pre-training for 60 s after SIGINT: {seen}");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stderr, &mut rest).unwrap();
    seen.push_str(&rest);
    assert_eq!(code, Some(130), "{seen}");
    assert!(seen.contains("pre-training stopped after"), "{seen}");
    assert!(
        seen.contains("interrupted after 200 of 5000 transitions"),
        "{seen}"
    );
    let mut stdout = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take().unwrap(), &mut stdout).unwrap();
    assert!(stdout.contains("replay-train: 200 transitions"), "{stdout}");
    assert!(run.join("checkpoint").join("learner.json").is_file());
}
