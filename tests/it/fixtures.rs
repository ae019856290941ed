//! Format stability: golden schemas in `schemas/v1/` and a tiny committed store in
//! `datasets/fixtures/v1-tiny/` that every later hbl must still open and verify.
//!
//! Regenerate both (only when the format version changes, with a new directory) with
//! `HBL_BLESS=1 cargo test --release --test it fixtures::bless -- --ignored`.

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
    if std::env::var("HBL_BLESS").is_err() {
        return;
    }
    let dir = fixture_dir();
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
