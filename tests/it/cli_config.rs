//! `--config` of `hbl train` and `hbl replay-train`: inline JSON (an argument that starts with
//! `{`) or the path of a JSON file, and errors that name the flag and the file.

use crate::common::hbl;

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
        if verb == "replay-train" {
            args.extend(["--alpha", "0"]);
        } else {
            args.extend(["--workers", "2"]);
        }
        let (code, _, err) = hbl(&args);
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
