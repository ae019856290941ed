//! `hbl store …` and the CLI's conventions: exit codes, `error: …` once on stderr, `--json`.

use hbl::store::video::CodecProfile;

use crate::common::*;

#[test]
fn help_and_version() {
    let (code, out, _) = hbl(&["--help"]);
    assert_eq!(code, 0);
    for verb in ["store", "env", "demo"] {
        assert!(out.contains(verb), "help lists {verb}: {out}");
    }
    let (code, out, _) = hbl(&["--version"]);
    assert_eq!(code, 0);
    assert_eq!(out.trim(), format!("hbl {}", env!("CARGO_PKG_VERSION")));
}

#[test]
fn bad_usage_exits_2() {
    let (code, _, err) = hbl(&["store", "frobnicate"]);
    assert_eq!(code, 2);
    assert!(err.contains("error:"), "{err}");
    let (code, _, _) = hbl(&["store", "info"]);
    assert_eq!(code, 2, "a missing argument is bad usage");
}

/// A reader that closes its end early (`hbl env list | head -1`) ends hbl by SIGPIPE, as it
/// ends any Unix tool, not by a panic's message on stderr.
#[test]
fn a_closed_stdout_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let out = std::process::Command::new(hbl_bin())
        .args(["env", "list"])
        .stdout(writer)
        .output()
        .expect("run hbl");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.is_empty(), "nothing on stderr: {err}");
    assert_eq!(out.status.signal(), Some(13), "SIGPIPE: {:?}", out.status);
}

#[test]
fn a_missing_dataset_is_one_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope");
    let (code, out, err) = hbl(&["store", "info", missing.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(out.is_empty());
    assert_eq!(err.matches("error:").count(), 1, "printed once: {err}");
    assert!(
        err.contains("nope") && err.contains("manifest.json"),
        "{err}"
    );
}

#[test]
fn info_verify_stats_on_a_good_and_a_damaged_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    write_episode(&w, None, 8, true);
    write_episode(&w, None, 6, false);
    drop(w);
    let d = dir.to_str().unwrap();

    let (code, out, err) = hbl(&["store", "info", d, "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("info --json is JSON");
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["steps"], 14);
    assert_eq!(v["success_rate"], 0.5);
    assert_eq!(v["manifest"]["env"]["name"], "test:synthetic");
    assert_eq!(v["reward_versions"][0]["name"], "v1");
    assert_eq!(v["episode_table"][1]["files"].as_array().unwrap().len(), 4);
    let (code, out, _) = hbl(&["store", "info", d]);
    assert_eq!(code, 0);
    assert!(out.contains("episodes     2 (14 steps"), "{out}");
    assert!(out.contains("libx264"), "{out}");

    let (code, out, _) = hbl(&["store", "stats", d, "--json"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["reward.v1"]["count"], 14);
    assert_eq!(v["observation[0]"]["count"], 16);

    let (code, out, _) = hbl(&["store", "verify", d]);
    assert_eq!(code, 0, "{out}");
    assert!(out.starts_with("ok: 2 of 2 episodes intact"), "{out}");

    let bad = dir.join("episodes/ep-000000000001/steps.parquet");
    flip_bit(&bad);
    let (code, out, _) = hbl(&["store", "verify", d]);
    assert_eq!(code, 1, "a check that finds problems exits 1");
    assert!(
        out.contains(&format!("damaged: {}", bad.display())),
        "{out}"
    );
    assert!(out.contains("FAILED: 1 of 2 episodes intact"), "{out}");
    let (code, out, _) = hbl(&["store", "verify", d, "--json"]);
    assert_eq!(code, 1);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["problems"].as_array().unwrap().len(), 1);
}
