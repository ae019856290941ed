//! `--config` of `hbl train` and `hbl replay-train`: inline JSON (an argument that starts with
//! `{`) or the path of a JSON file, and errors that name the flag and the file; their other
//! run-shaping flags (`--teacher`, `--encoder`, `--pretrain-steps`, `--device`).

use crate::common::hbl;

/// A 200-step `hbl VERB` (train on two workers, or replay-train at α 0) on needle:two-gates
/// with `--config CONFIG` into `run`, and `extra` flags.
fn short_run(
    verb: &str,
    config: &str,
    run: &std::path::Path,
    extra: &[&str],
) -> (i32, String, String) {
    let mut args = vec![
        verb,
        "--env",
        "needle:two-gates",
        "--steps",
        "200",
        "--config",
        config,
        "--out",
        run.to_str().unwrap(),
    ];
    args.extend(if verb == "replay-train" {
        ["--alpha", "0"]
    } else {
        ["--workers", "2"]
    });
    args.extend(extra);
    hbl(&args)
}

fn config_json(run: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(run.join("config.json")).unwrap()).unwrap()
}

#[test]
fn inline_json_and_files_both_configure_a_run() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("c.json");
    std::fs::write(&file, r#"{"eval_every": 150, "learning_starts": 50}"#).unwrap();
    let file = file.to_str().unwrap().to_string();
    let cases: [(&str, &str, u64); 3] = [
        (
            "replay-train",
            r#" {"eval_every": 100, "learning_starts": 50}"#,
            100,
        ),
        ("replay-train", &file, 150),
        (
            "train",
            r#"{"eval_every": 100, "learning_starts": 50}"#,
            100,
        ),
    ];
    for (i, (verb, config, every)) in cases.into_iter().enumerate() {
        let run = tmp.path().join(format!("run{i}"));
        let (code, _, err) = short_run(verb, config, &run, &[]);
        assert_eq!(code, 0, "{verb} {config}: {err}");
        assert_eq!(config_json(&run)["eval_every"], every, "{verb} {config}");
    }
}

#[test]
fn bad_configs_exit_2_naming_the_flag_and_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("missing.json");
    let missing = missing.to_str().unwrap();
    for verb in ["train", "replay-train"] {
        for (config, needle) in [
            (r#"{"eval_every": }"#, "inline JSON"),
            (r#"{"eval_evry": 100}"#, "eval_evry"),
            (missing, missing),
        ] {
            let run = tmp.path().join("run");
            let mut args = vec![
                verb,
                "--env",
                "needle:two-gates",
                "--steps",
                "100",
                "--config",
                config,
                "--out",
                run.to_str().unwrap(),
            ];
            if verb == "replay-train" {
                args.extend(["--alpha", "0"]);
            }
            let (code, _, err) = hbl(&args);
            assert_eq!(code, 2, "{verb} {config}: {err}");
            assert!(
                err.contains("--config") && err.contains(needle),
                "{verb} {config}: {err:?} should name --config and {needle:?}"
            );
            if config == missing {
                assert_eq!(err.matches(missing).count(), 1, "the path once: {err:?}");
            }
            assert!(!run.exists(), "{verb} {config} created {}", run.display());
        }
    }
}

/// `--teacher checkpoint:RUN` and `--pretrain-steps`: a run keeps its teacher in `run.json`
/// and the pre-training steps in `config.json`; a teacher that is not `checkpoint:RUN`, or a
/// run that is not state-mode, is refused naming it; `--pretrain-steps` on a config that
/// cannot pre-train names the flag.
#[test]
fn teacher_and_pretrain_steps_flags() {
    let tmp = tempfile::tempdir().unwrap();
    let path = |name: &str| tmp.path().join(name).to_str().unwrap().to_string();
    let (teacher, student, image_teacher) = (path("teacher"), path("student"), path("image"));
    let (bad2, bad3) = (path("bad2"), path("bad3"));
    let train = |extra: &[&str]| {
        let mut args = vec!["train", "--env", "needle:two-gates", "--steps", "200"];
        args.extend(["--workers", "2"]);
        args.extend(extra);
        hbl(&args)
    };
    let (code, _, err) = train(&["--out", &teacher]);
    assert_eq!(code, 0, "{err}");
    let image = ["--mode", "image", "--size", "16"];
    let with_teacher = format!("checkpoint:{teacher}");
    let mut args = image.to_vec();
    args.extend(["--teacher", &with_teacher, "--pretrain-steps", "10"]);
    args.extend(["--out", &student]);
    let (code, _, err) = train(&args);
    assert_eq!(code, 0, "{err}");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("student/run.json")).unwrap())
            .unwrap();
    assert_eq!(info["teacher"], teacher.as_str());
    assert_eq!(
        config_json(&tmp.path().join("student"))["pretrain_steps"],
        10
    );

    let (code, _, err) = train(&["--teacher", &teacher, "--out", &path("bad")]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("expected checkpoint:RUN"), "{err}");
    let mut args = image.to_vec();
    args.extend(["--out", &image_teacher]);
    assert_eq!(train(&args).0, 0);
    let not_state = format!("checkpoint:{image_teacher}");
    let mut args = image.to_vec();
    args.extend(["--teacher", &not_state, "--out", &bad2]);
    let (code, _, err) = train(&args);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains(&image_teacher) && err.contains("a teacher must be a state-mode run"),
        "{err}"
    );
    let config = r#"{"net": {"freeze_encoder": false}, "pretrain_steps": 0}"#;
    let mut args = image.to_vec();
    args.extend(["--pretrain-steps", "5", "--config", config, "--out", &bad3]);
    let (code, _, err) = train(&args);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("--pretrain-steps") && err.contains("freeze_encoder"),
        "{err}"
    );
}

/// `--encoder checkpoint:RUN` on `hbl train` and `hbl replay-train`: a run keeps the encoder's
/// run in `run.json` and says that it does not pre-train; a value that is not
/// `checkpoint:RUN`, or a state-mode run, is refused naming it, and no run directory (nor a
/// `--record` dataset) is left.
#[test]
fn encoder_flag_starts_a_run_from_another_runs_encoder() {
    let tmp = tempfile::tempdir().unwrap();
    let path = |name: &str| tmp.path().join(name).to_str().unwrap().to_string();
    let common = ["--env", "needle:two-gates", "--steps", "200"];
    let image = ["--mode", "image", "--size", "16"];
    let run = |verb: &str, extra: &[&str]| {
        let mut args = vec![verb];
        args.extend(common);
        args.extend(match verb {
            "train" => ["--workers", "2"],
            _ => ["--alpha", "0"],
        });
        args.extend(extra);
        hbl(&args)
    };
    let source = path("source");
    let mut args = image.to_vec();
    args.extend([
        "--pretrain-steps",
        "10",
        "--config",
        r#"{"pretrain_after": 100}"#,
    ]);
    args.extend(["--out", &source]);
    let (code, _, err) = run("train", &args);
    assert_eq!(code, 0, "{err}");
    let from = format!("checkpoint:{source}");
    for verb in ["train", "replay-train"] {
        let out = path(&format!("{verb}-reuse"));
        let mut args = image.to_vec();
        args.extend(["--encoder", &from, "--out", &out]);
        let (code, _, err) = run(verb, &args);
        assert_eq!(code, 0, "{verb}: {err}");
        assert!(
            err.contains("Q-learning on the pre-trained encoder of") && err.contains(&source),
            "{verb}: {err}"
        );
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(tmp.path().join(&out).join("run.json")).unwrap())
                .unwrap();
        assert_eq!(info["encoder"], source.as_str(), "{verb}");
    }

    let bad = path("bad");
    let mut args = image.to_vec();
    args.extend(["--encoder", &source, "--out", &bad]);
    let (code, _, err) = run("train", &args);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("expected checkpoint:RUN (an image or mixed run directory)"),
        "{err}"
    );
    let state = path("state");
    assert_eq!(run("train", &["--out", &state]).0, 0);
    let from_state = format!("checkpoint:{state}");
    for verb in ["train", "replay-train"] {
        let mut args = image.to_vec();
        args.extend(["--encoder", &from_state, "--out", &bad]);
        let (code, _, err) = run(verb, &args);
        assert_eq!(code, 2, "{verb}: {err}");
        assert!(
            err.contains(&state) && err.contains("is a state run: it has no image encoder"),
            "{verb}: {err}"
        );
        assert!(!std::path::Path::new(&bad).exists(), "{verb} made {bad}");
    }
    // `hbl train --record` makes its dataset first; a refused run removes it again.
    let data = path("record-data");
    let mut args = image.to_vec();
    args.extend(["--record-size", "16", "--record", &data]);
    args.extend(["--encoder", &from_state, "--out", &bad]);
    let (code, _, err) = run("train", &args);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("is a state run: it has no image encoder"),
        "{err}"
    );
    assert!(
        !std::path::Path::new(&data).exists() && !std::path::Path::new(&bad).exists(),
        "a refused recording run left {data} or {bad}"
    );
    // A --record directory that was there (empty) before stays, emptied.
    std::fs::create_dir(&data).unwrap();
    let (code, _, err) = run("train", &args);
    assert_eq!(code, 2, "{err}");
    let left: Vec<_> = std::fs::read_dir(&data).unwrap().collect();
    assert!(left.is_empty(), "{data} holds {left:?}");
}

/// The defaults an image learner starts from are its environment's: a surgery scene's encoder
/// pre-trains four times as long as Needle Master's (`DdqnConfig::fine_pretraining`), whether
/// `--env` names the environment or the dataset does; state mode keeps the plain defaults;
/// `--config` and then `--pretrain-steps` override field by field.
#[test]
fn image_runs_start_from_their_environments_defaults_and_flags_override_them() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("reach-data");
    let (code, _, err) = hbl(&[
        "record",
        "--env",
        "surgery:reach",
        "--policy",
        "random",
        "--episodes",
        "1",
        "--size",
        "16",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let data = data.to_str().unwrap().to_string();
    // (arguments, pretrain_after, pretrain_steps, pretrain_halves)
    let cases: [(&[&str], u64, u64, bool); 6] = [
        (
            &["--env", "surgery:reach", "--mode", "image"],
            80_000,
            24_000,
            true,
        ),
        (&["--data", &data, "--mode", "image"], 80_000, 24_000, true),
        (&["--data", &data, "--mode", "mixed"], 80_000, 24_000, true),
        (&["--data", &data, "--mode", "state"], 60_000, 12_000, true),
        (
            &["--env", "needle:two-gates", "--mode", "image"],
            60_000,
            12_000,
            true,
        ),
        (
            &[
                "--data",
                &data,
                "--mode",
                "image",
                "--config",
                r#"{"pretrain_after": 3000, "pretrain_halves": false}"#,
                "--pretrain-steps",
                "7",
            ],
            3_000,
            7,
            false,
        ),
    ];
    for (i, (flags, after, steps, halves)) in cases.into_iter().enumerate() {
        let run = tmp.path().join(format!("run{i}"));
        let mut args = vec![
            "replay-train",
            "--alpha",
            "0",
            "--size",
            "16",
            "--steps",
            "40",
            "--out",
            run.to_str().unwrap(),
        ];
        args.extend(flags);
        let (code, _, err) = hbl(&args);
        assert_eq!(code, 0, "{flags:?}: {err}");
        let c = config_json(&run);
        assert_eq!(
            (
                &c["pretrain_after"],
                &c["pretrain_steps"],
                &c["pretrain_halves"]
            ),
            (&after.into(), &steps.into(), &halves.into()),
            "{flags:?}"
        );
    }
    // `hbl train` reads the same defaults.
    let run = tmp.path().join("train");
    let (code, _, err) = hbl(&[
        "train",
        "--env",
        "surgery:reach",
        "--mode",
        "image",
        "--size",
        "16",
        "--steps",
        "40",
        "--workers",
        "1",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(config_json(&run)["pretrain_steps"], 24_000);
    assert_eq!(config_json(&run)["pretrain_lr_end"], 0.1);
}

/// `--device` of `hbl train`, `hbl replay-train` and `hbl demo`: `cpu` trains; in a binary built without
/// the `cuda` feature (the tests' build), `cuda` and `cuda:N` are refused before anything is
/// written, naming the flag and the build that has it; a word that is no device is a usage
/// error naming the flag and the accepted forms.
#[test]
fn device_flag_trains_on_the_cpu_and_refuses_cuda_without_the_feature() {
    let tmp = tempfile::tempdir().unwrap();
    let run_with = |verb: &str, run: &std::path::Path, extra: &[&str]| {
        short_run(
            verb,
            r#"{"eval_every": 100, "learning_starts": 50}"#,
            run,
            extra,
        )
    };
    for verb in ["train", "replay-train"] {
        let run = tmp.path().join(format!("{verb}-cpu"));
        let (code, _, err) = run_with(verb, &run, &["--device", "cpu"]);
        assert_eq!(code, 0, "{verb} --device cpu: {err}");
        assert!(run.join("metrics.csv").is_file(), "{verb}: no metrics");

        for device in ["cuda", "cuda:1"] {
            let run = tmp.path().join(format!("{verb}-{device}"));
            let data = tmp.path().join(format!("{verb}-{device}-data"));
            let mut extra = vec!["--device", device];
            if verb == "train" {
                extra.extend(["--record", data.to_str().unwrap()]);
            }
            let (code, out, err) = run_with(verb, &run, &extra);
            assert_eq!(code, 2, "{verb} --device {device}: {out}{err}");
            assert!(
                err.contains(&format!("--device {device}"))
                    && err.contains("built without CUDA support")
                    && err.contains(
                        "cargo build --release --locked --features cuda --target-dir target/cuda"
                    ),
                "{verb} --device {device}: {err}"
            );
            assert!(
                !run.exists(),
                "{verb} --device {device} made {}",
                run.display()
            );
            assert!(
                !data.exists(),
                "{verb} --device {device} made {}",
                data.display()
            );
        }

        let run = tmp.path().join(format!("{verb}-gpu"));
        let (code, _, err) = run_with(verb, &run, &["--device", "gpu"]);
        assert_eq!(code, 2, "{verb} --device gpu: {err}");
        assert!(
            err.contains("--device") && err.contains("'gpu' is not a device: cpu, cuda or cuda:N"),
            "{verb} --device gpu: {err}"
        );
        assert!(!run.exists(), "{verb} --device gpu made {}", run.display());
    }
    let demo = tmp.path().join("demo");
    let (code, _, err) = hbl(&["demo", "--device", "cuda", "--out", demo.to_str().unwrap()]);
    assert_eq!(code, 2, "demo --device cuda: {err}");
    assert!(err.contains("built without CUDA support"), "demo: {err}");
    assert!(!demo.exists() && !tmp.path().join("demo-learner").exists());
}
