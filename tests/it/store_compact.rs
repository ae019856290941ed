//! `hbl store compact`: loose episodes folded into shards (format version 2) read back exactly
//! as before through every `Dataset` method; pyarrow reads every shard table; reward versions,
//! appends, deletes, merge and pack keep working on a compacted dataset; verify names a damaged
//! shard; and a compaction killed at every step leaves a dataset that opens, verifies and holds
//! every episode intact, which the next compaction finishes.
//!
//! The crash children are this test binary itself, re-run on the ignored tests
//! `compact_child` / `shard_reward_child` with `HBL_COMPACT_DIR` and `HBL_FAILPOINT` set.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use hbl::store::video::CodecProfile;
use hbl::store::{
    CompactOptions, Dataset, DatasetWriter, RewardVersion, StoreError, compact, verify,
};

use crate::common::*;

/// The reward versions a snapshot reads (others, written by a test later, are left out).
const VERSIONS: [&str; 5] = ["v1", "v2", "v3", "v4", "nope"];

/// Whether a statistics key is kept in a snapshot: every feature, rewards of `VERSIONS` only.
fn known(key: &str) -> bool {
    match key.strip_prefix("reward.") {
        Some(version) => VERSIONS.contains(&version),
        None => true,
    }
}

/// Everything a reader can get out of one episode.
#[derive(Debug, PartialEq)]
struct Snapshot {
    steps: Vec<arrow_array::RecordBatch>,
    columns: hbl::store::StepColumns,
    rows: Vec<hbl::store::StepRow>,
    observations: Vec<f32>,
    /// Reward version → bit patterns, or None where the episode lacks it.
    rewards: BTreeMap<String, Option<Vec<u64>>>,
    index: Vec<hbl::store::video::FrameIndexEntry>,
    frames: Vec<Vec<u8>>,
    frame_5: Vec<u8>,
    length: u32,
    returns: BTreeMap<String, u64>,
    stats: BTreeMap<String, String>,
}

fn snapshot(ds: &Dataset, id: u64) -> Snapshot {
    let e = ds.episode(id).unwrap();
    let mut observations = Vec::new();
    ds.read_observations(id, &mut observations).unwrap();
    let mut rewards = BTreeMap::new();
    for v in VERSIONS {
        let r = ds
            .read_rewards(id, v)
            .ok()
            .map(|r| r.iter().map(|x| x.to_bits()).collect());
        if r.is_some() {
            let loaded = ds.load_episode(id, v).unwrap();
            assert_eq!(loaded.steps, ds.read_step_columns(id).unwrap());
            assert_eq!(loaded.len(), e.length as usize);
        }
        rewards.insert(v.to_string(), r);
    }
    let mut frames = Vec::new();
    let mut frame_5 = Vec::new();
    if !ds.manifest().cameras.is_empty() {
        let mut fr = ds.frames(id, "rgb").unwrap();
        let mut buf = vec![0u8; (CAM_PX * CAM_PX * 3) as usize];
        while fr.next_rgb(&mut buf).unwrap() {
            frames.push(buf.clone());
        }
        let mut fr = ds.frames(id, "rgb").unwrap();
        fr.read_rgb(e.length.min(5), &mut buf).unwrap();
        frame_5 = buf;
    }
    Snapshot {
        steps: ds.read_steps(id).unwrap(),
        columns: ds.read_step_columns(id).unwrap(),
        rows: ds.read_step_rows(id).unwrap(),
        observations,
        rewards,
        index: if ds.manifest().cameras.is_empty() {
            vec![]
        } else {
            ds.frame_index(id, "rgb").unwrap()
        },
        frames,
        frame_5,
        length: e.length,
        returns: e
            .returns
            .iter()
            .filter(|(k, _)| VERSIONS.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.to_bits()))
            .collect(),
        stats: e
            .stats
            .iter()
            .filter(|(k, _)| known(k))
            .map(|(k, v)| (k.clone(), format!("{v:?}")))
            .collect(),
    }
}

fn snapshots(dir: &Path) -> BTreeMap<u64, Snapshot> {
    let ds = Dataset::open(dir).unwrap();
    ds.episodes()
        .iter()
        .map(|e| (e.episode_id, snapshot(&ds, e.episode_id)))
        .collect()
}

fn copy_dir(src: &Path, dst: &Path) {
    fs::create_dir_all(dst).unwrap();
    for entry in fs::read_dir(src).unwrap() {
        let entry = entry.unwrap();
        let to = dst.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &to);
        } else if entry.file_name() != ".lock" {
            fs::copy(entry.path(), &to).unwrap();
        }
    }
}

fn files_under(dir: &Path) -> usize {
    let mut n = 0;
    for entry in fs::read_dir(dir).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_dir() {
            n += files_under(&entry.path());
        } else {
            n += 1;
        }
    }
    n
}

fn rewards_for(id: u64, len: usize, scale: f64) -> Vec<f64> {
    (0..len)
        .map(|k| scale * (k as f64 + 0.25) - id as f64)
        .collect()
}

/// A loose dataset of `n` episodes with one RGB camera, a second reward version on all of
/// them and a third on every other one (so a shard holds members with and without it).
fn loose_dataset(dir: &Path, n: u64) {
    let w = create(dir, vec![rgb_camera(CodecProfile::h264())]);
    for i in 0..n {
        write_episode(&w, None, 3 + (i as usize * 5) % 11, i % 3 != 0);
    }
    let v2 = RewardVersion::new("v2", "test/v2", serde_json::json!({"k": 2}));
    let items: Vec<(u64, Vec<f64>)> = (0..n)
        .map(|id| {
            let len = w_len(dir, id);
            (id, rewards_for(id, len, 0.5))
        })
        .collect();
    w.write_rewards_batch(&v2, &items, false).unwrap();
    w.register_reward_version(v2).unwrap();
    let v3 = RewardVersion::new("v3", "test/v3", serde_json::json!({}));
    let items: Vec<(u64, Vec<f64>)> = (0..n)
        .filter(|id| id % 2 == 1)
        .map(|id| (id, rewards_for(id, w_len(dir, id), -2.0)))
        .collect();
    w.write_rewards_batch(&v3, &items, false).unwrap();
    w.register_reward_version(v3).unwrap();
}

fn w_len(dir: &Path, id: u64) -> usize {
    let path = dir
        .join("episodes")
        .join(format!("ep-{id:012}"))
        .join("commit.json");
    let v: serde_json::Value = serde_json::from_slice(&fs::read(path).unwrap()).unwrap();
    v["length"].as_u64().unwrap() as usize
}

fn small_shards() -> CompactOptions {
    // A few episodes' tables per shard, so a test dataset spans several shards.
    CompactOptions {
        max_shard_bytes: 24_000,
        row_group_rows: 20,
    }
}

fn no_progress(_: u64, _: u64) {}

fn shard_names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = fs::read_dir(dir.join("shards"))
        .map(|it| {
            it.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn a_compacted_dataset_reads_back_exactly_as_the_loose_one() {
    let tmp = tempfile::tempdir().unwrap();
    let loose = tmp.path().join("loose");
    let packed = tmp.path().join("packed");
    loose_dataset(&loose, 12);
    copy_dir(&loose, &packed);
    let files_loose = files_under(&packed.join("episodes"));
    let summary = compact(&packed, &small_shards(), &no_progress).unwrap();
    assert_eq!(summary.episodes_compacted, 12);
    assert!(summary.shards_written >= 3, "{summary:?}");
    assert!(summary.files_after < summary.files_before, "{summary:?}");
    assert_eq!(summary.episodes_adopted, 0);

    let report = verify(&packed).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.leftovers, 0);
    assert_eq!(report.episodes_ok, 12);
    let ds = Dataset::open(&packed).unwrap();
    assert_eq!(ds.manifest().format_version, 3);
    assert_eq!(Dataset::open(&loose).unwrap().manifest().format_version, 3);
    assert!(ds.episodes().iter().all(|e| e.compacted.is_some()));
    // Only commit records and videos remain in the episode directories.
    assert_eq!(files_under(&packed.join("episodes")), 12 * 2);
    assert!(files_loose > 12 * 5);
    assert_eq!(snapshots(&loose), snapshots(&packed));
    let lds = Dataset::open(&loose).unwrap();
    assert_eq!(lds.stats(), ds.stats());
    assert_eq!(lds.common_reward_versions(), ds.common_reward_versions());
    assert_eq!(lds.total_steps(), ds.total_steps());
    for (a, b) in lds.episodes().iter().zip(ds.episodes()) {
        assert_eq!(a.episode_id, b.episode_id);
        assert_eq!(a.returns, b.returns);
        assert_eq!(a.frames, b.frames);
        let videos: Vec<_> = a
            .files
            .iter()
            .filter(|f| f.name.ends_with(".mp4"))
            .collect();
        assert_eq!(videos, b.files.iter().collect::<Vec<_>>());
    }
    // A missing reward version is refused the same way.
    let e = ds.read_rewards(0, "v3").unwrap_err();
    assert!(matches!(e, StoreError::NoSuchReward { .. }), "{e}");
    assert!(e.to_string().contains("v1, v2"), "{e}");

    // Compacting again changes nothing.
    let again = compact(&packed, &small_shards(), &no_progress).unwrap();
    assert_eq!(again.episodes_compacted, 0);
    assert_eq!(again.shards_written, 0);
    assert_eq!(again.episodes_already_compacted, 12);
    assert_eq!(snapshots(&loose), snapshots(&packed));

    // info names the shards and the format.
    let (code, out, err) = hbl(&["store", "info", packed.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("(format v3)"), "{out}");
    assert!(out.contains("12 of 12 episodes compacted"), "{out}");
}

#[test]
fn one_shard_by_default_and_the_cli_prints_a_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    loose_dataset(&dir, 5);
    let d = dir.to_str().unwrap();
    let (code, out, err) = hbl(&["store", "compact", d]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.starts_with("compacted 5 episodes into 1 new shard(s)"),
        "{out}"
    );
    assert!(
        out.contains("files") && out.contains("bytes after"),
        "{out}"
    );
    assert_eq!(shard_names(&dir), vec!["shard-000000"]);
    let (code, out, _) = hbl(&["store", "compact", d, "--json"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes_compacted"], 0);
    assert_eq!(v["episodes_already_compacted"], 5);
    let (code, out, _) = hbl(&["store", "verify", d]);
    assert_eq!(code, 0, "{out}");
    assert!(out.starts_with("ok: 5 of 5 episodes intact"), "{out}");
}

#[test]
fn compact_refuses_a_non_dataset_a_locked_dataset_and_bad_usage() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope");
    let (code, out, err) = hbl(&["store", "compact", missing.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(out.is_empty());
    assert_eq!(err.matches("error:").count(), 1, "{err}");
    assert!(
        err.contains("nope") && err.contains("manifest.json"),
        "{err}"
    );
    assert!(!missing.exists(), "a non-dataset gains nothing");

    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![]);
    write_episode(&w, None, 4, true);
    let (code, _, err) = hbl(&["store", "compact", dir.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("being written by another process"), "{err}");
    assert!(err.contains(dir.to_str().unwrap()), "{err}");
    drop(w);
    assert!(!dir.join("shards").exists());
    let (code, _, _) = hbl(&[
        "store",
        "compact",
        dir.to_str().unwrap(),
        "--max-shard-mb",
        "0",
    ]);
    assert_eq!(code, 2, "a zero bound is bad usage");
    let (code, out, err) = hbl(&["store", "compact", dir.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(out.starts_with("compacted 1 episodes"), "{out}");
}

/// pyarrow, a real Parquet client, reads every shard table; rows line up with shard.json.
#[test]
fn pyarrow_reads_every_shard_table() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    loose_dataset(&dir, 9);
    compact(&dir, &small_shards(), &no_progress).unwrap();
    let script = r#"
import sys, os, json, pyarrow.parquet as pq
root = sys.argv[1]
total = 0
for name in sorted(os.listdir(root)):
    d = os.path.join(root, name)
    shard = json.load(open(os.path.join(d, "shard.json")))
    members = shard["episodes"]
    rows = sum(m["rows"] for m in members)
    files = {f["name"] for f in shard["files"]}
    assert files == {"steps.parquet", "cam-rgb.index.parquet"} | {r["file"] for r in shard["rewards"].values()}, files
    steps = pq.read_table(os.path.join(d, "steps.parquet"))
    assert steps.num_rows == rows, (steps.num_rows, rows)
    assert steps.column_names[:3] == ["episode_id", "step_index", "time_ns"]
    groups = shard["row_groups"]
    assert sum(groups) == len(members)
    assert pq.ParquetFile(os.path.join(d, "steps.parquet")).num_row_groups == len(groups)
    ep = steps.column("episode_id").to_pylist()
    last = steps.column("is_last").to_pylist()
    for m in members:
        a, n = m["row_offset"], m["rows"]
        assert ep[a:a + n] == [m["episode_id"]] * n
        assert steps.column("step_index").to_pylist()[a:a + n] == list(range(n))
        assert last[a + n - 1] and not any(last[a:a + n - 1])
    for v, entry in shard["rewards"].items():
        r = pq.read_table(os.path.join(d, entry["file"]))
        assert r.num_rows == rows
        assert r.column_names == ["episode_id", "step_index", "reward"], r.column_names
        assert r.column("episode_id").to_pylist() == ep
        vals = r.column("reward").to_pylist()
        for m, ret in zip(members, entry["returns"]):
            a, n = m["row_offset"], m["rows"]
            assert vals[a + n - 1] is None
            if ret is None:
                assert vals[a:a + n] == [None] * n
            else:
                assert abs(sum(vals[a:a + n - 1]) - ret) < 1e-9, (v, m, ret)
    idx = pq.read_table(os.path.join(d, "cam-rgb.index.parquet"))
    assert idx.num_rows == rows
    assert idx.column_names == ["episode_id", "frame", "pts", "dts", "keyframe", "byte_offset", "size_bytes"], idx.column_names
    assert idx.column("episode_id").to_pylist() == ep
    total += rows
print("pyarrow ok", total)
"#;
    let out = Command::new(crate::common::python_bin())
        .arg("-c")
        .arg(script)
        .arg(dir.join("shards"))
        .output()
        .expect(".venv/bin/python runs");
    assert!(
        out.status.success(),
        "pyarrow: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let steps = Dataset::open(&dir).unwrap().total_steps() + 9;
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        format!("pyarrow ok {steps}")
    );
}

#[test]
fn reward_versions_are_added_to_shards_idempotently_refused_and_forced() {
    let tmp = tempfile::tempdir().unwrap();
    let loose = tmp.path().join("loose");
    let packed = tmp.path().join("packed");
    loose_dataset(&loose, 10);
    copy_dir(&loose, &packed);
    compact(&packed, &small_shards(), &no_progress).unwrap();
    let shards_before = shard_names(&packed);
    let v4 = RewardVersion::new("v4", "test/v4", serde_json::json!({"x": 1}));
    let items: Vec<(u64, Vec<f64>)> = (0..10)
        .map(|id| (id, rewards_for(id, w_len(&loose, id), 3.0)))
        .collect();
    for dir in [&loose, &packed] {
        let w = DatasetWriter::open(dir).unwrap();
        // Half, then all (a shard's table is then rewritten with the rows kept).
        let out = w.write_rewards_batch(&v4, &items[..5], false).unwrap();
        assert_eq!(out.written, 5);
        let out = w.write_rewards_batch(&v4, &items, false).unwrap();
        assert_eq!((out.written, out.unchanged), (5, 5));
        let out = w.write_rewards_batch(&v4, &items, false).unwrap();
        assert_eq!((out.written, out.unchanged), (0, 10), "idempotent");
        w.register_reward_version(v4.clone()).unwrap();
        let other: Vec<(u64, Vec<f64>)> = items
            .iter()
            .map(|(id, r)| (*id, r.iter().map(|x| x + 1.0).collect()))
            .collect();
        let manifest_json = fs::read(dir.join("manifest.json")).unwrap();
        let e = w.write_rewards_batch(&v4, &other, false).unwrap_err();
        assert!(
            matches!(&e, StoreError::RewardsDiffer { version, .. } if version == "v4"),
            "{e}"
        );
        assert_eq!(fs::read(dir.join("manifest.json")).unwrap(), manifest_json);
        let ds = Dataset::open(dir).unwrap();
        for (id, r) in &items {
            assert_eq!(
                &ds.read_rewards(*id, "v4").unwrap(),
                r,
                "refused: unchanged"
            );
        }
        let out = w.write_rewards_batch(&v4, &other, true).unwrap();
        assert_eq!(out.written, 10);
        let ds = Dataset::open(dir).unwrap();
        for (id, r) in &other {
            assert_eq!(&ds.read_rewards(*id, "v4").unwrap(), r, "forced");
        }
        let report = verify(dir).unwrap();
        assert!(report.is_ok(), "{:?}", report.problems);
        assert_eq!(report.leftovers, 0, "superseded shard tables are removed");
    }
    assert_eq!(shard_names(&packed), shards_before);
    assert_eq!(snapshots(&loose), snapshots(&packed));
    let ds = Dataset::open(&packed).unwrap();
    assert!(ds.common_reward_versions().contains("v4"));
    // One reward table per version per shard, under a new name once rewritten.
    for s in shard_names(&packed) {
        let names: Vec<String> = fs::read_dir(packed.join("shards").join(&s))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("reward-v4"))
            .collect();
        assert_eq!(names.len(), 1, "{s}: {names:?}");
    }
}

/// `hbl reshape` on a compacted dataset stores what it stores on the loose one.
#[test]
fn reshape_after_compaction_matches_reshape_of_the_loose_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let loose = tmp.path().join("loose");
    let packed = tmp.path().join("packed");
    let (code, _, err) = hbl(&[
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        "ou:expert",
        "--episodes",
        "8",
        "--cameras",
        "none",
        "--seed",
        "5",
        "--out",
        loose.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    copy_dir(&loose, &packed);
    let (code, _, err) = hbl(&["store", "compact", packed.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    for dir in [&loose, &packed] {
        let (code, out, err) = hbl(&["reshape", "--reward", "v2", dir.to_str().unwrap()]);
        assert_eq!(code, 0, "{err}");
        assert!(out.contains("8 written"), "{out}");
        let (code, out, _) = hbl(&["reshape", "--reward", "v2", dir.to_str().unwrap()]);
        assert_eq!(code, 0);
        assert!(out.contains("0 written, 8 unchanged"), "{out}");
        let (code, out, err) = hbl(&["reshape", "--reward", "v1", dir.to_str().unwrap()]);
        assert_eq!(code, 0, "{err}");
        assert!(
            out.contains("0 written, 8 unchanged"),
            "v1 recomputed exactly: {out}"
        );
        assert!(verify(dir).unwrap().is_ok());
    }
    let (a, b) = (
        Dataset::open(&loose).unwrap(),
        Dataset::open(&packed).unwrap(),
    );
    for e in a.episodes() {
        let id = e.episode_id;
        assert_eq!(
            a.read_rewards(id, "v2").unwrap(),
            b.read_rewards(id, "v2").unwrap()
        );
        assert_eq!(
            a.read_step_columns(id).unwrap(),
            b.read_step_columns(id).unwrap()
        );
        assert_eq!(e.returns, b.episode(id).unwrap().returns);
    }
}

#[test]
fn append_after_compaction_then_compact_again() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("nm");
    let record = |extra: &[&str]| {
        let mut args = vec![
            "record",
            "--env",
            "needle:two-gates",
            "--policy",
            "ou:expert",
            "--episodes",
            "4",
            "--size",
            "32",
            "--seed",
            "9",
            "--out",
            dir.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (code, _, err) = hbl(&args);
        assert_eq!(code, 0, "{err}");
    };
    record(&[]);
    compact(&dir, &CompactOptions::default(), &no_progress).unwrap();
    record(&["--append"]);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.episodes().len(), 8);
    let compacted: Vec<bool> = ds
        .episodes()
        .iter()
        .map(|e| e.compacted.is_some())
        .collect();
    assert_eq!(
        compacted,
        [true, true, true, true, false, false, false, false]
    );
    assert!(verify(&dir).unwrap().is_ok());
    let before: BTreeMap<u64, _> = ds
        .episodes()
        .iter()
        .map(|e| (e.episode_id, ds.read_step_columns(e.episode_id).unwrap()))
        .collect();
    let s = compact(&dir, &CompactOptions::default(), &no_progress).unwrap();
    assert_eq!((s.episodes_compacted, s.shards_written), (4, 1));
    assert_eq!(shard_names(&dir), vec!["shard-000000", "shard-000001"]);
    let ds = Dataset::open(&dir).unwrap();
    for e in ds.episodes() {
        assert_eq!(
            ds.read_step_columns(e.episode_id).unwrap(),
            before[&e.episode_id]
        );
        let mut fr = ds.frames(e.episode_id, "rgb").unwrap();
        let mut buf = vec![0u8; 32 * 32 * 3];
        let mut n = 0;
        while fr.next_rgb(&mut buf).unwrap() {
            n += 1;
        }
        assert_eq!(n, e.length + 1);
    }
    let report = verify(&dir).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
}

#[test]
fn deletes_of_shard_members_keep_ids_and_emptied_shards_go() {
    let tmp = tempfile::tempdir().unwrap();
    let loose = tmp.path().join("loose");
    let dir = tmp.path().join("ds");
    loose_dataset(&loose, 8);
    copy_dir(&loose, &dir);
    compact(&dir, &small_shards(), &no_progress).unwrap();
    let shards = shard_names(&dir);
    assert!(shards.len() >= 2, "{shards:?}");
    let first =
        hbl::store::manifest::read_shard_manifest(&dir.join("shards").join(&shards[0])).unwrap();
    let first_ids: Vec<u64> = first.episodes.iter().map(|m| m.episode_id).collect();
    let w = DatasetWriter::open(&dir).unwrap();
    w.delete_episode(first_ids[0]).unwrap();
    drop(w);
    let report = verify(&dir).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    let ds = Dataset::open(&dir).unwrap();
    assert!(matches!(
        ds.episode(first_ids[0]),
        Err(StoreError::NoSuchEpisode { episode, .. }) if episode == first_ids[0]
    ));
    let reference = snapshots(&loose);
    for (id, snap) in snapshots(&dir) {
        assert_eq!(snap, reference[&id], "episode {id}");
    }
    // Delete the rest of the first shard: the next compaction removes it.
    let w = DatasetWriter::open(&dir).unwrap();
    for &id in &first_ids[1..] {
        w.delete_episode(id).unwrap();
    }
    let rec = write_episode(&w, None, 4, true);
    assert!(rec.episode_id >= 8, "ids are never reused");
    drop(w);
    assert!(verify(&dir).unwrap().is_ok());
    let s = compact(&dir, &small_shards(), &no_progress).unwrap();
    assert_eq!(s.shards_removed, 1, "{s:?}");
    assert_eq!(s.episodes_compacted, 1);
    assert!(!dir.join("shards").join(&shards[0]).exists());
    let report = verify(&dir).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.leftovers, 0);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.episodes().len(), 8 - first_ids.len() + 1);
}

#[test]
fn verify_names_a_damaged_shard_table_and_the_episode_it_holds() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    loose_dataset(&dir, 6);
    let one_per_group = CompactOptions {
        row_group_rows: 1,
        ..CompactOptions::default()
    };
    compact(&dir, &one_per_group, &no_progress).unwrap();
    let steps = dir.join("shards/shard-000000/steps.parquet");
    // A byte of the first row group (they start after the 4-byte magic): episode 0's rows.
    let mut bytes = fs::read(&steps).unwrap();
    bytes[12] ^= 0x10;
    fs::write(&steps, bytes).unwrap();
    let report = verify(&dir).unwrap();
    assert!(!report.is_ok());
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.path == steps && p.message.contains("checksum")),
        "{:?}",
        report.problems
    );
    assert!(
        report.episodes_ok < 6,
        "the episode whose rows are damaged is not intact"
    );
    // Readers refuse the damaged rows and serve the others.
    let ds = Dataset::open(&dir).unwrap();
    let bad: Vec<u64> = (0..6)
        .filter(|&id| ds.read_step_columns(id).is_err())
        .collect();
    assert_eq!(bad, vec![0], "only the damaged rows are refused");
    let e = ds.read_step_columns(0).unwrap_err();
    assert!(
        e.to_string().contains("steps.parquet") && e.to_string().contains("row group 0"),
        "{e}"
    );
    assert_eq!(report.episodes_ok, 5);
    // A damaged footer fails every member.
    let dir3 = tmp.path().join("ds3");
    loose_dataset(&dir3, 4);
    compact(&dir3, &CompactOptions::default(), &no_progress).unwrap();
    let steps3 = dir3.join("shards/shard-000000/steps.parquet");
    let mut bytes = fs::read(&steps3).unwrap();
    let n = bytes.len();
    bytes[n - 20] ^= 0x10;
    fs::write(&steps3, bytes).unwrap();
    let report = verify(&dir3).unwrap();
    assert_eq!(report.episodes_ok, 0, "{:?}", report.problems);
    let (code, out, _) = hbl(&["store", "verify", dir.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(
        out.contains(&format!("damaged: {}", steps.display())),
        "{out}"
    );

    // A stray file in a shard is named too; a truncated shard.json fails its shard.
    let dir2 = tmp.path().join("ds2");
    loose_dataset(&dir2, 3);
    compact(&dir2, &CompactOptions::default(), &no_progress).unwrap();
    let stray = dir2.join("shards/shard-000000/notes.txt");
    fs::write(&stray, "x").unwrap();
    let report = verify(&dir2).unwrap();
    assert_eq!(report.problems.len(), 1, "{:?}", report.problems);
    assert_eq!(report.problems[0].path, stray);
    fs::remove_file(&stray).unwrap();
    let json = dir2.join("shards/shard-000000/shard.json");
    let text = fs::read(&json).unwrap();
    fs::write(&json, &text[..text.len() / 2]).unwrap();
    let report = verify(&dir2).unwrap();
    assert!(!report.is_ok());
    assert!(
        report.problems.iter().any(|p| p.path == json),
        "{:?}",
        report.problems
    );
    assert_eq!(report.episodes_ok, 0);
}

#[test]
fn merge_pack_and_unpack_keep_working_on_a_compacted_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let loose = tmp.path().join("loose");
    let dir = tmp.path().join("ds");
    loose_dataset(&loose, 6);
    copy_dir(&loose, &dir);
    compact(&dir, &small_shards(), &no_progress).unwrap();
    let reference = snapshots(&loose);

    let merged = tmp.path().join("merged");
    hbl::store::merge(&[dir.clone()], &merged).unwrap();
    assert!(verify(&merged).unwrap().is_ok());
    assert_eq!(snapshots(&merged), reference, "merge writes loose episodes");
    assert_eq!(Dataset::open(&merged).unwrap().manifest().format_version, 3);

    let tar = tmp.path().join("ds.tar");
    let (code, _, err) = hbl(&[
        "store",
        "pack",
        dir.to_str().unwrap(),
        tar.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let out = tmp.path().join("unpacked");
    let (code, _, err) = hbl(&[
        "store",
        "unpack",
        tar.to_str().unwrap(),
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.join("shards/shard-000000/shard.json").exists());
    assert_eq!(snapshots(&out), reference);
}

#[test]
fn a_newer_shard_format_is_refused_with_a_hint() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    loose_dataset(&dir, 2);
    compact(&dir, &CompactOptions::default(), &no_progress).unwrap();
    let json = dir.join("shards/shard-000000/shard.json");
    let mut v: serde_json::Value = serde_json::from_slice(&fs::read(&json).unwrap()).unwrap();
    v["format_version"] = 99.into();
    fs::write(&json, serde_json::to_vec(&v).unwrap()).unwrap();
    let ds = Dataset::open(&dir).unwrap();
    assert!(ds.episodes().is_empty());
    assert_eq!(ds.damaged().len(), 2);
    assert!(
        ds.damaged()[0].1.contains("hint: upgrade hbl"),
        "{:?}",
        ds.damaged()
    );
    let report = verify(&dir).unwrap();
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.message.contains("hint: upgrade hbl")),
        "{:?}",
        report.problems
    );
    let mut m: serde_json::Value =
        serde_json::from_slice(&fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    m["format_version"] = (hbl::store::FORMAT_VERSION + 1).into();
    fs::write(dir.join("manifest.json"), serde_json::to_vec(&m).unwrap()).unwrap();
    let e = Dataset::open(&dir).unwrap_err();
    assert!(e.to_string().contains("hint: upgrade hbl"), "{e}");
}

// ---- crash safety ----

#[test]
#[ignore = "run only as the child of a_compaction_killed_at_every_step_loses_nothing"]
fn compact_child() {
    let Ok(dir) = std::env::var("HBL_COMPACT_DIR") else {
        return;
    };
    compact(Path::new(&dir), &small_shards(), &no_progress).expect("compact");
}

#[test]
#[ignore = "run only as the child of a_reward_write_into_shards_killed_at_every_step_loses_nothing"]
fn shard_reward_child() {
    let Ok(dir) = std::env::var("HBL_COMPACT_DIR") else {
        return;
    };
    let dir = PathBuf::from(dir);
    let w = DatasetWriter::open(&dir).expect("open");
    let v9 = RewardVersion::new("v9", "test/v9", serde_json::json!({}));
    let items: Vec<(u64, Vec<f64>)> = Dataset::open(&dir)
        .unwrap()
        .episodes()
        .iter()
        .map(|e| {
            (
                e.episode_id,
                rewards_for(e.episode_id, e.length as usize, 7.0),
            )
        })
        .collect();
    w.write_rewards_batch(&v9, &items, false).expect("write");
}

/// Runs a child test with `HBL_FAILPOINT` set; it must die at the failpoint.
fn run_child(test: &str, dir: &Path, failpoint: &str) {
    let out = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            test,
            "--ignored",
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .env("HBL_COMPACT_DIR", dir)
        .env("HBL_FAILPOINT", failpoint)
        .output()
        .expect("spawn the child");
    assert!(
        !out.status.success(),
        "{failpoint}: the child should have died at the failpoint: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn assert_intact(dir: &Path, reference: &BTreeMap<u64, Snapshot>, when: &str) {
    let report = verify(dir).unwrap();
    assert!(report.is_ok(), "{when}: {:?}", report.problems);
    assert_eq!(report.episodes_ok, reference.len(), "{when}");
    let got = snapshots(dir);
    assert_eq!(got.len(), reference.len(), "{when}");
    for (id, snap) in &got {
        assert_eq!(snap, &reference[id], "{when}: episode {id}");
    }
}

#[test]
fn a_compaction_killed_at_every_step_loses_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let pristine = tmp.path().join("pristine");
    loose_dataset(&pristine, 10);
    let reference = snapshots(&pristine);
    let points = [
        "compact-staged",
        "compact-renamed",
        "compact-half-committed",
        "compact-committed",
        "compact-half-deleted",
        "compact-staged:2",
        "compact-renamed:2",
        "compact-half-committed:3",
        "compact-half-deleted:2",
    ];
    for point in points {
        let dir = tmp.path().join(point.replace(':', "-"));
        copy_dir(&pristine, &dir);
        run_child("store_compact::compact_child", &dir, point);
        assert_intact(&dir, &reference, &format!("after a kill at {point}"));
        // A writer may append in between, and the next compaction finishes the job.
        let s = compact(&dir, &small_shards(), &no_progress).unwrap();
        if point.starts_with("compact-renamed") || point.starts_with("compact-half-committed") {
            assert!(s.episodes_adopted > 0, "{point}: {s:?}");
        }
        assert_intact(&dir, &reference, &format!("after finishing {point}"));
        let report = verify(&dir).unwrap();
        assert_eq!(report.leftovers, 0, "{point}: nothing left over");
        let ds = Dataset::open(&dir).unwrap();
        assert!(
            ds.episodes().iter().all(|e| e.compacted.is_some()),
            "{point}: every episode compacted"
        );
        assert_eq!(
            fs::read_dir(dir.join(".staging")).unwrap().count(),
            0,
            "{point}: staging cleared"
        );
        // Every shard is used.
        let used: std::collections::BTreeSet<String> = ds
            .episodes()
            .iter()
            .map(|e| e.compacted.as_ref().unwrap().shard.clone())
            .collect();
        assert_eq!(
            used.into_iter().collect::<Vec<_>>(),
            shard_names(&dir),
            "{point}"
        );
    }
}

#[test]
fn a_reward_write_into_shards_killed_at_every_step_loses_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let pristine = tmp.path().join("pristine");
    loose_dataset(&pristine, 8);
    compact(&pristine, &small_shards(), &no_progress).unwrap();
    let reference = snapshots(&pristine);
    for point in [
        "shard-reward-renamed",
        "shard-reward-listed",
        "shard-reward-listed:2",
    ] {
        let dir = tmp.path().join(point.replace(':', "-"));
        copy_dir(&pristine, &dir);
        run_child("store_compact::shard_reward_child", &dir, point);
        assert_intact(&dir, &reference, &format!("after a kill at {point}"));
        let w = DatasetWriter::open(&dir).unwrap();
        let v9 = RewardVersion::new("v9", "test/v9", serde_json::json!({}));
        let items: Vec<(u64, Vec<f64>)> = reference
            .iter()
            .map(|(id, s)| (*id, rewards_for(*id, s.length as usize, 7.0)))
            .collect();
        w.write_rewards_batch(&v9, &items, false).unwrap();
        drop(w);
        let report = verify(&dir).unwrap();
        assert!(report.is_ok(), "{point}: {:?}", report.problems);
        let ds = Dataset::open(&dir).unwrap();
        for (id, r) in &items {
            assert_eq!(&ds.read_rewards(*id, "v9").unwrap(), r, "{point}");
        }
        // A compaction clears what the killed writer left.
        compact(&dir, &small_shards(), &no_progress).unwrap();
        assert_eq!(verify(&dir).unwrap().leftovers, 0, "{point}");
    }
}
