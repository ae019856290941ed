//! Format stability: golden schemas in `schemas/vN/` and a tiny committed store of each
//! version in `datasets/fixtures/vN-tiny/` that every later hbl must still open and verify:
//! `v1-tiny` (loose episodes) and `v2-tiny` (the same store compacted into a shard).
//!
//! Regenerate the current version's fixture and golden schemas (only when the format version
//! changes, with a new directory) with
//! `HBL_BLESS=1 cargo test --release --test it fixtures::bless -- --ignored`: `v2-tiny` is made
//! by compacting a copy of the committed `v1-tiny`. `HBL_BLESS=v1` also rewrites `v1-tiny` and
//! `schemas/v1/` from scratch (loose datasets are still written as version 1).

use std::fs;
use std::path::{Path, PathBuf};

use hbl::store::video::CodecProfile;
use hbl::store::{Dataset, verify};
use parquet::file::reader::{FileReader, SerializedFileReader};

use crate::common::*;

fn fixture_dir() -> PathBuf {
    repo_root().join("datasets/fixtures/v1-tiny")
}

fn schema_dir() -> PathBuf {
    repo_root().join("schemas/v1")
}

fn v2_fixture_dir() -> PathBuf {
    repo_root().join("datasets/fixtures/v2-tiny")
}

fn v2_schema_dir() -> PathBuf {
    repo_root().join("schemas/v2")
}

/// Shard tables (format version 2) and their golden schemas.
const SHARD_TABLES: [(&str, &str); 3] = [
    ("steps.parquet", "steps.schema.txt"),
    ("reward-v1.parquet", "reward.schema.txt"),
    ("cam-rgb.index.parquet", "frame_index.schema.txt"),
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

const TABLES: [(&str, &str); 3] = [
    ("steps.parquet", "steps.schema.txt"),
    ("reward-v1.parquet", "reward.schema.txt"),
    ("cam-rgb.index.parquet", "frame_index.schema.txt"),
];

#[test]
#[ignore = "writes the fixture store and golden schemas; run with HBL_BLESS=1"]
fn bless() {
    let Ok(which) = std::env::var("HBL_BLESS") else {
        return;
    };
    let dir = fixture_dir();
    if which == "v1" {
        let _ = fs::remove_dir_all(&dir);
        let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
        write_episode(&w, None, 4, true);
        write_episode(&w, None, 3, false);
        drop(w);
        let _ = fs::remove_file(dir.join(".lock"));
        fs::create_dir_all(schema_dir()).unwrap();
        for (file, golden) in TABLES {
            let text = parquet_schema_text(&dir.join("episodes/ep-000000000000").join(file));
            fs::write(schema_dir().join(golden), text).unwrap();
        }
    }
    // v2: the committed v1 store, compacted.
    let v2 = v2_fixture_dir();
    let _ = fs::remove_dir_all(&v2);
    copy_tree(&dir, &v2);
    hbl::store::compact(&v2, &hbl::store::CompactOptions::default(), &|_, _| {}).unwrap();
    for leftover in [".lock", hbl::store::CARD_FILE] {
        let _ = fs::remove_file(v2.join(leftover));
    }
    fs::create_dir_all(v2_schema_dir()).unwrap();
    for (file, golden) in SHARD_TABLES {
        let text = parquet_schema_text(&v2.join("shards/shard-000000").join(file));
        fs::write(v2_schema_dir().join(golden), text).unwrap();
    }
}

#[test]
fn compacted_tables_match_the_golden_v2_schemas() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    write_episode(&w, None, 4, true);
    write_episode(&w, None, 2, false);
    drop(w);
    hbl::store::compact(&dir, &hbl::store::CompactOptions::default(), &|_, _| {}).unwrap();
    for (file, golden) in SHARD_TABLES {
        let want = fs::read_to_string(v2_schema_dir().join(golden)).expect("golden schema file");
        let got = parquet_schema_text(&dir.join("shards/shard-000000").join(file));
        assert_eq!(
            got, want,
            "shard {file} no longer matches schemas/v2/{golden}: a format change needs a new format version"
        );
    }
    // Steps and rewards keep the version-1 columns; only the frame index gains episode_id.
    for (file, golden) in &SHARD_TABLES[..2] {
        assert_eq!(
            fs::read_to_string(v2_schema_dir().join(golden)).unwrap(),
            fs::read_to_string(schema_dir().join(golden)).unwrap(),
            "{file}"
        );
    }
}

#[test]
fn the_committed_v2_fixture_opens_verifies_and_reads_like_v1() {
    let dir = v2_fixture_dir();
    let report = verify(&dir).expect("fixture verifies");
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.episodes_ok, 2);
    assert_eq!(report.leftovers, 0);
    let ds = Dataset::open(&dir).unwrap();
    let v1 = Dataset::open(&fixture_dir()).unwrap();
    assert_eq!(ds.manifest().format_version, 2);
    assert_eq!(ds.manifest().env, v1.manifest().env);
    assert!(ds.episodes().iter().all(|e| e.compacted.is_some()));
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
    }
}

#[test]
fn written_tables_match_the_golden_schemas() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    write_episode(&w, None, 4, true);
    drop(w);
    for (file, golden) in TABLES {
        let want = fs::read_to_string(schema_dir().join(golden)).expect("golden schema file");
        let got = parquet_schema_text(&dir.join("episodes/ep-000000000000").join(file));
        assert_eq!(
            got, want,
            "{file} no longer matches schemas/v1/{golden}: a format change needs a new format version"
        );
    }
}

#[test]
fn the_committed_v1_fixture_opens_verifies_and_reads() {
    let dir = fixture_dir();
    let report = verify(&dir).expect("fixture verifies");
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.episodes_ok, 2);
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
        let mut fr = ds.frames(e.episode_id, "rgb").unwrap();
        let mut buf = vec![0u8; (CAM_PX * CAM_PX * 3) as usize];
        let mut n = 0;
        while fr.next_rgb(&mut buf).unwrap() {
            n += 1;
        }
        assert_eq!(n, e.length + 1);
    }
}
