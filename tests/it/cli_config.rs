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
