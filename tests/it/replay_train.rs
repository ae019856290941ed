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
