//! Format stability: golden schemas in `schemas/vN/` and tiny committed stores of each version
//! in `datasets/fixtures/` that every later hbl must still open and verify: `v1-tiny` (loose
//! episodes, as version 1 wrote them), `v2-tiny` (that store compacted by version 2), and
//! `v3-tiny` / `v3-tiny-compacted` (the same episodes written loose by version 3, whose reward
//! tables gained `episode_id`, and compacted). The v1 and v2 stores are never rewritten: they
//! are what older hbl wrote. Older datasets are raised to version 3 only by what writes a table
//! of the new layout into them.
//!
//! Regenerate the current version's fixtures and golden schemas (only when the format version
//! changes, with new directories) with
//! `HBL_BLESS=1 cargo test --release --test it fixtures::bless -- --ignored`.

use std::fs;
use std::path::{Path, PathBuf};

use hbl::store::video::CodecProfile;
use hbl::store::{Dataset, DatasetWriter, FORMAT_VERSION, RewardVersion, verify};
use parquet::file::reader::{FileReader, SerializedFileReader};

use crate::common::*;

fn fixture(name: &str) -> PathBuf {
    repo_root().join("datasets/fixtures").join(name)
}

fn schemas(version: &str) -> PathBuf {
    repo_root().join("schemas").join(version)
}

/// An episode's tables and their golden schemas.
const TABLES: [(&str, &str); 3] = [
    ("steps.parquet", "steps.schema.txt"),
    ("reward-v1.parquet", "reward.schema.txt"),
    ("cam-rgb.index.parquet", "frame_index.schema.txt"),
];

/// A version-3 shard's tables and their golden schemas (steps and rewards as loose).
const SHARD_TABLES: [(&str, &str); 3] = [
    ("steps.parquet", "steps.schema.txt"),
    ("reward-v1.parquet", "reward.schema.txt"),
    ("cam-rgb.index.parquet", "shard_frame_index.schema.txt"),
];

fn copy_tree(src: &Path, dst: &Path) {
    fs::create_dir_all(dst).unwrap();
    for entry in fs::read_dir(src).unwrap() {
        let entry = entry.unwrap();
        let to = dst.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &to);
        } else {
            fs::copy(entry.path(), &to).unwrap();
        }
    }
}

/// The Parquet schema of a file as text (what every Parquet reader sees).
fn parquet_schema_text(path: &Path) -> String {
    let reader = SerializedFileReader::new(fs::File::open(path).unwrap()).unwrap();
    let mut out = Vec::new();
    parquet::schema::printer::print_schema(&mut out, reader.metadata().file_metadata().schema());
    String::from_utf8(out).unwrap()
}

/// The fixtures' episodes: the same two as `v1-tiny` (4 steps, terminated; 3, truncated).
fn write_tiny(dir: &Path) {
    let w = create(dir, vec![rgb_camera(CodecProfile::h264())]);
    write_episode(&w, None, 4, true);
    write_episode(&w, None, 3, false);
}

fn compact_default(dir: &Path) {
    hbl::store::compact(dir, &hbl::store::CompactOptions::default(), &|_, _| {}).unwrap();
}

#[test]
#[ignore = "writes the fixture stores and golden schemas; run with HBL_BLESS=1"]
fn bless() {
    if std::env::var("HBL_BLESS").is_err() {
        return;
    }
    let loose = fixture("v3-tiny");
    let packed = fixture("v3-tiny-compacted");
    for dir in [&loose, &packed] {
        let _ = fs::remove_dir_all(dir);
    }
    write_tiny(&loose);
    fs::remove_file(loose.join(".lock")).unwrap();
    fs::remove_dir(loose.join(".staging")).unwrap();
    copy_tree(&loose, &packed);
    compact_default(&packed);
    for leftover in [".lock", hbl::store::CARD_FILE] {
        let _ = fs::remove_file(packed.join(leftover));
    }
    let _ = fs::remove_dir(packed.join(".staging"));
    // Empty directories do not survive a git checkout: the fixtures must open without them.
    for dir in [&loose, &packed] {
        fs::remove_dir(dir.join("deleted")).unwrap();
    }
    fs::create_dir_all(schemas("v3")).unwrap();
    for (file, golden) in TABLES {
        let text = parquet_schema_text(&loose.join("episodes/ep-000000000000").join(file));
        fs::write(schemas("v3").join(golden), text).unwrap();
    }
    let (file, golden) = SHARD_TABLES[2];
    let text = parquet_schema_text(&packed.join("shards/shard-000000").join(file));
    fs::write(schemas("v3").join(golden), text).unwrap();
}

#[test]
fn written_tables_match_the_golden_v3_schemas() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_tiny(&dir);
    assert_eq!(
        FORMAT_VERSION, 3,
        "a new format version needs its own golden schemas"
    );
    for (file, golden) in TABLES {
        let want = fs::read_to_string(schemas("v3").join(golden)).expect("golden schema file");
        let got = parquet_schema_text(&dir.join("episodes/ep-000000000000").join(file));
        assert_eq!(
            got, want,
            "{file} no longer matches schemas/v3/{golden}: a format change needs a new format version"
        );
    }
    compact_default(&dir);
    for (file, golden) in SHARD_TABLES {
        let want = fs::read_to_string(schemas("v3").join(golden)).expect("golden schema file");
        let got = parquet_schema_text(&dir.join("shards/shard-000000").join(file));
        assert_eq!(
            got, want,
            "shard {file} no longer matches schemas/v3/{golden}: a format change needs a new format version"
        );
    }
    // What version 3 changed: reward tables gained episode_id, nothing else did.
    let golden = |v: &str, f: &str| fs::read_to_string(schemas(v).join(f)).unwrap();
    assert_eq!(
        golden("v3", "steps.schema.txt"),
        golden("v1", "steps.schema.txt")
    );
    assert_eq!(
        golden("v3", "frame_index.schema.txt"),
        golden("v1", "frame_index.schema.txt")
    );
    assert_eq!(
        golden("v3", "shard_frame_index.schema.txt"),
        golden("v2", "frame_index.schema.txt")
    );
    assert_eq!(
        golden("v2", "reward.schema.txt"),
        golden("v1", "reward.schema.txt")
    );
    let v3 = golden("v3", "reward.schema.txt");
    assert!(
        v3.contains("REQUIRED INT64 episode_id (INTEGER(64,false));")
            && v3.replace("  REQUIRED INT64 episode_id (INTEGER(64,false));\n", "")
                == golden("v1", "reward.schema.txt"),
        "{v3}"
    );
}

/// Every episode of `ds` reads as the same episode of `v1-tiny`: steps, rewards, frame index
/// and decoded frames.
fn assert_reads_like_v1(ds: &Dataset) {
    let v1 = Dataset::open(&fixture("v1-tiny")).unwrap();
    assert_eq!(ds.manifest().env, v1.manifest().env);
    assert_eq!(ds.episodes().len(), v1.episodes().len());
    for e in v1.episodes() {
        let id = e.episode_id;
        assert_eq!(
            ds.read_step_rows(id).unwrap(),
            v1.read_step_rows(id).unwrap()
        );
        assert_eq!(
            ds.read_rewards(id, "v1").unwrap(),
            v1.read_rewards(id, "v1").unwrap()
        );
        assert_eq!(
            ds.frame_index(id, "rgb").unwrap(),
            v1.frame_index(id, "rgb").unwrap()
        );
        let mut a = ds.frames(id, "rgb").unwrap();
        let mut b = v1.frames(id, "rgb").unwrap();
        let mut fa = vec![0u8; (CAM_PX * CAM_PX * 3) as usize];
        let mut fb = fa.clone();
        while b.next_rgb(&mut fb).unwrap() {
            assert!(a.next_rgb(&mut fa).unwrap());
            assert_eq!(fa, fb);
        }
        assert!(!a.next_rgb(&mut fa).unwrap());
    }
}

fn assert_verifies(dir: &Path) {
    let report = verify(dir).expect("fixture verifies");
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.episodes_ok, 2);
    assert_eq!(report.leftovers, 0);
}

#[test]
fn the_committed_v1_fixture_opens_verifies_and_reads() {
    let dir = fixture("v1-tiny");
    assert_verifies(&dir);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.manifest().format_version, 1);
    assert_eq!(ds.manifest().env, synthetic_spec());
    let lengths: Vec<u32> = ds.episodes().iter().map(|e| e.length).collect();
    assert_eq!(lengths, vec![4, 3]);
    for e in ds.episodes() {
        let rows = ds.read_step_rows(e.episode_id).unwrap();
        for (k, r) in rows.iter().enumerate() {
            assert_eq!(r.observation, obs(e.episode_id, k));
            assert_eq!(r.sim_state, sim(e.episode_id, k));
        }
        let rewards = ds.read_rewards(e.episode_id, "v1").unwrap();
        let want: Vec<f64> = (1..=e.length).map(|k| f64::from(k) * 0.01 - 0.5).collect();
        assert_eq!(rewards, want);
        let mut fr = ds.frames(e.episode_id, "rgb").unwrap();
        let mut buf = vec![0u8; (CAM_PX * CAM_PX * 3) as usize];
        let mut n = 0;
        while fr.next_rgb(&mut buf).unwrap() {
            n += 1;
        }
        assert_eq!(n, e.length + 1);
    }
}

#[test]
fn the_committed_v2_fixture_opens_verifies_and_reads_like_v1() {
    let dir = fixture("v2-tiny");
    assert_verifies(&dir);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.manifest().format_version, 2);
    assert!(ds.episodes().iter().all(|e| e.compacted.is_some()));
    assert_reads_like_v1(&ds);
}

#[test]
fn the_committed_v3_fixtures_open_verify_and_read_like_v1() {
    for (name, compacted) in [("v3-tiny", false), ("v3-tiny-compacted", true)] {
        let dir = fixture(name);
        assert_verifies(&dir);
        let ds = Dataset::open(&dir).unwrap();
        assert_eq!(ds.manifest().format_version, 3, "{name}");
        assert!(
            ds.episodes()
                .iter()
                .all(|e| e.compacted.is_some() == compacted && e.format_version == 3),
            "{name}"
        );
        assert_reads_like_v1(&ds);
    }
}

/// Whether a stored Parquet table has an `episode_id` column, and the ids its rows hold.
fn episode_ids_in(path: &Path) -> Option<Vec<u64>> {
    use arrow_array::{Array, UInt64Array};
    let file = fs::File::open(path).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let mut ids = Vec::new();
    for batch in reader {
        let batch = batch.unwrap();
        let column = batch.column_by_name("episode_id")?;
        let column = column.as_any().downcast_ref::<UInt64Array>().unwrap();
        assert_eq!(column.null_count(), 0);
        ids.extend(column.values().iter().copied());
    }
    Some(ids)
}

fn doubled(ds: &Dataset) -> Vec<(u64, Vec<f64>)> {
    ds.episodes()
        .iter()
        .map(|e| {
            let r = ds.read_rewards(e.episode_id, "v1").unwrap();
            (e.episode_id, r.iter().map(|x| 2.0 * x).collect())
        })
        .collect()
}

#[test]
fn a_version_1_dataset_becomes_version_3_only_when_a_table_of_the_new_layout_goes_in() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    copy_tree(&fixture("v1-tiny"), &dir);
    let table = |id: u64, v: &str| dir.join(format!("episodes/ep-{id:012}/reward-{v}.parquet"));
    let old_tables: Vec<Vec<u8>> = (0..2)
        .map(|id| fs::read(table(id, "v1")).unwrap())
        .collect();
    let version = |dir: &Path| Dataset::open(dir).unwrap().manifest().format_version;

    let w = DatasetWriter::open(&dir).unwrap();
    let v1 = w.manifest().reward_versions[0].clone();
    let ds = Dataset::open(&dir).unwrap();
    let same: Vec<(u64, Vec<f64>)> = ds
        .episodes()
        .iter()
        .map(|e| (e.episode_id, ds.read_rewards(e.episode_id, "v1").unwrap()))
        .collect();
    // The same rewards again: nothing changes, although this hbl would encode other bytes.
    let out = w.write_rewards_batch(&v1, &same, false).unwrap();
    assert_eq!((out.written, out.unchanged), (0, 2));
    // Other rewards under the old name are refused before anything is written.
    let e = w
        .write_rewards_batch(&v1, &doubled(&ds), false)
        .unwrap_err();
    assert!(e.to_string().contains("episode 0"), "{e}");
    assert_eq!(version(&dir), 1);
    for id in 0..2 {
        assert_eq!(fs::read(table(id, "v1")).unwrap(), old_tables[id as usize]);
    }

    // A new version: its tables have the new layout, so the dataset and the records say 3.
    let v9 = RewardVersion::new("v9", "test/v9", serde_json::json!({}));
    let out = w.write_rewards_batch(&v9, &doubled(&ds), false).unwrap();
    assert_eq!((out.written, out.unchanged), (2, 0));
    w.register_reward_version(v9).unwrap();
    write_episode(&w, None, 2, true);
    drop(w);
    assert_eq!(version(&dir), 3);
    let report = verify(&dir).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.episodes_ok, 3);
    let ds = Dataset::open(&dir).unwrap();
    assert!(ds.episodes().iter().all(|e| e.format_version == 3));
    for id in 0..2u64 {
        assert_eq!(fs::read(table(id, "v1")).unwrap(), old_tables[id as usize]);
        assert_eq!(
            episode_ids_in(&table(id, "v1")),
            None,
            "version 1's layout, kept"
        );
        let rows = ds.episode(id).unwrap().length as usize + 1;
        assert_eq!(episode_ids_in(&table(id, "v9")), Some(vec![id; rows]));
        let v1 = ds.read_rewards(id, "v1").unwrap();
        let v9 = ds.read_rewards(id, "v9").unwrap();
        assert_eq!(v9, v1.iter().map(|x| 2.0 * x).collect::<Vec<_>>());
    }
    assert_eq!(episode_ids_in(&table(2, "v1")), Some(vec![2; 3]));

    // Forced, the same values in the old layout are rewritten in the new one: a forced write
    // may change the version's parameters, which the table's metadata names.
    let w = DatasetWriter::open(&dir).unwrap();
    let out = w.write_rewards_batch(&v1, &same, true).unwrap();
    assert_eq!((out.written, out.unchanged), (2, 0));
    drop(w);
    let ds = Dataset::open(&dir).unwrap();
    for (id, rewards) in &same {
        let rows = rewards.len() + 1;
        assert_eq!(episode_ids_in(&table(*id, "v1")), Some(vec![*id; rows]));
        assert_eq!(&ds.read_rewards(*id, "v1").unwrap(), rewards);
    }
    assert!(verify(&dir).unwrap().is_ok());
}

#[test]
fn a_version_2_shard_takes_a_new_reward_version_in_the_new_layout_beside_the_old() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    copy_tree(&fixture("v2-tiny"), &dir);
    let shard = dir.join("shards/shard-000000");
    let w = DatasetWriter::open(&dir).unwrap();
    let ds = Dataset::open(&dir).unwrap();
    let v9 = RewardVersion::new("v9", "test/v9", serde_json::json!({}));
    let out = w.write_rewards_batch(&v9, &doubled(&ds), false).unwrap();
    assert_eq!((out.written, out.unchanged), (2, 0));
    w.register_reward_version(v9).unwrap();
    drop(w);
    let json: serde_json::Value =
        serde_json::from_slice(&fs::read(shard.join("shard.json")).unwrap()).unwrap();
    assert_eq!(json["format_version"], 3);
    assert_eq!(json["rewards"]["v9"]["file"], "reward-v9.parquet");
    assert_eq!(episode_ids_in(&shard.join("reward-v1.parquet")), None);
    assert_eq!(
        episode_ids_in(&shard.join("reward-v9.parquet")),
        Some([vec![0; 5], vec![1; 4]].concat())
    );
    let report = verify(&dir).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.manifest().format_version, 3);
    assert_reads_like_v1(&ds);
    for e in ds.episodes() {
        let v1 = ds.read_rewards(e.episode_id, "v1").unwrap();
        let v9 = ds.read_rewards(e.episode_id, "v9").unwrap();
        assert_eq!(v9, v1.iter().map(|x| 2.0 * x).collect::<Vec<_>>());
    }
}

#[test]
fn a_reward_table_that_names_another_episode_is_refused_naming_the_file() {
    // Two episodes of equal length and equal rewards: before version 3, swapping their reward
    // tables went unnoticed; now each row names its episode.
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![]);
    write_episode(&w, None, 3, true);
    write_episode(&w, None, 3, true);
    drop(w);
    let ep = |id: u64| dir.join(format!("episodes/ep-{id:012}"));
    let (a, b) = (
        ep(0).join("reward-v1.parquet"),
        ep(1).join("reward-v1.parquet"),
    );
    let (bytes_a, bytes_b) = (fs::read(&a).unwrap(), fs::read(&b).unwrap());
    assert_ne!(bytes_a, bytes_b);
    fs::write(&a, &bytes_b).unwrap();
    fs::write(&b, &bytes_a).unwrap();
    // Fix the commit records' sizes and digests, so only the contents are wrong.
    for id in 0..2 {
        let path = ep(id).join("commit.json");
        let mut record: serde_json::Value =
            serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
        let table = fs::read(ep(id).join("reward-v1.parquet")).unwrap();
        for f in record["files"].as_array_mut().unwrap() {
            if f["name"] == "reward-v1.parquet" {
                f["size_bytes"] = table.len().into();
                f["sha256"] = hbl::store::manifest::sha256_hex(&table).into();
            }
        }
        fs::write(&path, serde_json::to_vec_pretty(&record).unwrap()).unwrap();
    }
    let ds = Dataset::open(&dir).unwrap();
    let e = ds.read_rewards(0, "v1").unwrap_err().to_string();
    assert!(
        e.contains("rows of episode 1 where episode 0 was expected")
            && e.contains(&a.display().to_string()),
        "{e}"
    );
    let report = verify(&dir).unwrap();
    assert_eq!(report.episodes_ok, 0, "{:?}", report.problems);
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.path == b && p.message.contains("rows of episode 0 where episode 1")),
        "{:?}",
        report.problems
    );
}
