//! Structure-aware fuzzing on stable Rust (proptest): valid inputs of every parser of outside
//! input — commit records, shard and dataset manifests (through `verify` and every reader),
//! level files of both formats, training configs, replay checkpoints — with one value or a few
//! bytes replaced by something hostile. Whatever the mutation, the parser answers with a
//! result: a panic (or abort) fails the test, and proptest keeps the input that did it in
//! `tests/proptest-regressions/`. By default a bounded smoke run (200 cases a test);
//! `HBL_FUZZ_CASES` sets a longer one. `tests/fuzz-corpus.jsonl` holds a fixed sample of
//! inputs of every target, replayed on every run. Not coverage-guided.

use std::path::{Path, PathBuf};

use proptest::prelude::*;

use crate::common::{copy_dir, repo_root};

/// Values that have broken parsers before: extremes, wrong types, names that climb out.
fn hostile_value() -> impl Strategy<Value = serde_json::Value> {
    use serde_json::json;
    prop_oneof![
        Just(json!(null)),
        Just(json!(-1)),
        Just(json!(0)),
        Just(json!(u64::MAX)),
        Just(json!(u32::MAX)),
        Just(json!(i64::MIN)),
        Just(json!(1e308)),
        Just(json!(-1e308)),
        Just(json!(0.5)),
        Just(json!("")),
        Just(json!("/dev/zero")),
        Just(json!("../../manifest.json")),
        Just(json!("inf")),
        Just(json!([])),
        Just(json!([u64::MAX, 1])),
        Just(json!({})),
        any::<u64>().prop_map(|v| json!(v)),
        any::<i32>().prop_map(|v| json!(v)),
    ]
}

/// Every leaf (and container) of a JSON value, as a path of keys and indexes.
fn paths(v: &serde_json::Value, here: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    out.push(here.clone());
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                here.push(k.clone());
                paths(x, here, out);
                here.pop();
            }
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                here.push(i.to_string());
                paths(x, here, out);
                here.pop();
            }
        }
        _ => {}
    }
}

/// `v` with the `pick`-th place (modulo their number) replaced by `with`.
fn mutate(v: &serde_json::Value, pick: usize, with: serde_json::Value) -> serde_json::Value {
    let mut all = Vec::new();
    paths(v, &mut Vec::new(), &mut all);
    let path = &all[pick % all.len()];
    let mut out = v.clone();
    let mut slot = &mut out;
    for key in path {
        slot = match slot {
            serde_json::Value::Array(a) => &mut a[key.parse::<usize>().unwrap()],
            other => &mut other[key.as_str()],
        };
    }
    *slot = with;
    out
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// Opens and reads everything of a dataset the way a user would: verify, then each episode's
/// steps, rewards and frame indexes. Errors are fine; this must return.
fn read_everything(dir: &Path) {
    let _ = hbl::store::verify(dir);
    if let Ok(ds) = hbl::store::Dataset::open(dir) {
        for e in ds.episodes() {
            let _ = ds.read_step_columns(e.episode_id);
            for v in e.returns.keys() {
                let _ = ds.read_rewards(e.episode_id, v);
            }
            let _ = ds.frame_index(e.episode_id, "rgb");
        }
    }
}

const DATASET_FILES: [(&str, &str); 5] = [
    ("v1-tiny", "manifest.json"),
    ("v1-tiny", "episodes/ep-000000000000/commit.json"),
    ("v2-tiny", "episodes/ep-000000000001/commit.json"),
    ("v2-tiny", "shards/shard-000000/shard.json"),
    ("v2-tiny", "manifest.json"),
];

/// Cases per test: 200, or `HBL_FUZZ_CASES` for a longer run
/// (`HBL_FUZZ_CASES=20000 cargo test --release --locked --test it fuzz::`).
fn cases() -> u32 {
    std::env::var("HBL_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200)
}

/// One fuzz input of any target: what proptest draws, and a line of the committed corpus
/// (`tests/fuzz-corpus.jsonl`, replayed by `the_committed_corpus_reads_without_panic`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(tag = "target", rename_all = "snake_case")]
enum Case {
    /// `DATASET_FILES[file]` with its `pick`-th JSON place replaced by `with`.
    Dataset {
        file: usize,
        pick: usize,
        with: serde_json::Value,
    },
    /// The default training config with one place replaced.
    Config {
        pick: usize,
        with: serde_json::Value,
    },
    /// `datasets/levels/two-gates.json` with one place replaced.
    JsonLevel {
        pick: usize,
        with: serde_json::Value,
    },
    /// An original-format level of `datasets/levels/original/` with one token replaced.
    OriginalLevel {
        file: usize,
        pick: usize,
        with: String,
    },
    /// The saved replay ring with byte `at` set to `byte`, or cut there.
    Replay { at: usize, byte: u8, cut: bool },
}

/// Feeds `case` to its parser; a panic fails the test, and so does a parser that accepts
/// something it must not (an insane config, unbounded geometry).
fn run(case: &Case) -> Result<(), TestCaseError> {
    keep(case);
    match case {
        Case::Dataset { file, pick, with } => {
            let (fixture, rel) = DATASET_FILES[*file % DATASET_FILES.len()];
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path().join(fixture);
            copy_dir(&repo_root().join("datasets/fixtures").join(fixture), &dir);
            let path = dir.join(rel);
            let mutated = mutate(&read_json(&path), *pick, with.clone());
            std::fs::write(&path, serde_json::to_vec(&mutated).unwrap()).unwrap();
            read_everything(&dir);
        }
        Case::Config { pick, with } => {
            let default: serde_json::Value =
                serde_json::from_str(&hbl::rl::config::DdqnConfig::default().to_json()).unwrap();
            let text = mutate(&default, *pick, with.clone()).to_string();
            if let Ok(c) = hbl::rl::config::DdqnConfig::from_json_str(&text) {
                prop_assert!(c.validate().is_ok());
                prop_assert!(c.replay_capacity <= hbl::rl::config::MAX_REPLAY_CAPACITY);
                prop_assert!(c.batch_size <= hbl::rl::config::MAX_BATCH_SIZE);
            }
        }
        Case::JsonLevel { pick, with } => {
            let level = read_json(&repo_root().join("datasets/levels/two-gates.json"));
            let text = mutate(&level, *pick, with.clone()).to_string();
            if let Ok(l) = hbl::sim::needle::Level::from_json(&text, "fuzz.json") {
                let (w, h) = (l.width(), l.height());
                prop_assert!(l.start.x_px.abs() <= 2.0 * w && l.start.y_up_px.abs() <= 2.0 * h);
            }
        }
        Case::OriginalLevel { file, pick, with } => {
            let name = ORIGINAL_LEVELS[*file % ORIGINAL_LEVELS.len()];
            let path = repo_root().join("datasets/levels/original").join(name);
            let text = std::fs::read_to_string(path).unwrap();
            // Replace one token (a run between separators) with the hostile one.
            let tokens: Vec<&str> = text.split_inclusive([',', ':', '\n']).collect();
            let i = pick % tokens.len();
            let mut mutated = String::new();
            for (k, t) in tokens.iter().enumerate() {
                if k == i {
                    let sep = t.chars().last().filter(|c| [',', ':', '\n'].contains(c));
                    mutated.push_str(with);
                    mutated.extend(sep);
                } else {
                    mutated.push_str(t);
                }
            }
            if let Ok(l) = hbl::sim::needle::import::parse_original(&mutated, name) {
                prop_assert!(l.validate(name).is_ok() || l.gates.len() <= 8);
            }
        }
        Case::Replay { at, byte, cut } => {
            let path = replay_file();
            let mut bytes = std::fs::read(&path).unwrap();
            let i = at % bytes.len();
            if *cut {
                bytes.truncate(i);
            } else {
                bytes[i] = *byte;
            }
            let tmp = tempfile::tempdir().unwrap();
            let p = tmp.path().join("replay.bin");
            std::fs::write(&p, &bytes).unwrap();
            if let Ok(mut rb) = hbl::rl::replay::ReplayBuffer::load(&p) {
                // A buffer that loads is one a learner can sample from.
                use rand::SeedableRng;
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
                for net in 0..2 {
                    if let Some(ts) = rb.sample(net, 8, &mut rng) {
                        let mut batch = hbl::rl::replay::Batch::default();
                        rb.fill_batch(&ts, &mut batch);
                    }
                }
            }
        }
    }
    Ok(())
}

const ORIGINAL_LEVELS: [&str; 3] = ["empty.txt", "tilted.txt", "two-gates.txt"];

/// With `HBL_FUZZ_CORPUS_OUT=FILE`, appends every case run to FILE as a JSON line: how the
/// committed corpus was drawn (`HBL_FUZZ_CASES=60 HBL_FUZZ_CORPUS_OUT=tests/fuzz-corpus.jsonl
/// PROPTEST_RNG_SEED=15 cargo test --release --locked --test it fuzz:: -- --skip corpus
/// --test-threads 1`, into an empty FILE).
fn keep(case: &Case) {
    use std::io::Write;
    let Ok(out) = std::env::var("HBL_FUZZ_CORPUS_OUT") else {
        return;
    };
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(out)
        .unwrap();
    writeln!(f, "{}", serde_json::to_string(case).unwrap()).unwrap();
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), .. ProptestConfig::default() })]

    #[test]
    fn datasets_with_one_hostile_json_value_are_read_without_panic(
        file in 0..DATASET_FILES.len(),
        pick in any::<usize>(),
        with in hostile_value(),
    ) {
        run(&Case::Dataset { file, pick, with })?;
    }

    #[test]
    fn training_configs_with_one_hostile_value_are_refused_or_sane(
        pick in any::<usize>(),
        with in hostile_value(),
    ) {
        run(&Case::Config { pick, with })?;
    }

    #[test]
    fn json_levels_with_one_hostile_value_are_refused_or_bounded(
        pick in any::<usize>(),
        with in hostile_value(),
    ) {
        run(&Case::JsonLevel { pick, with })?;
    }

    #[test]
    fn original_levels_with_one_hostile_token_are_refused_or_bounded(
        file in 0..ORIGINAL_LEVELS.len(),
        pick in any::<usize>(),
        with in prop_oneof![
            Just("1e308".to_string()), Just("-1e308".to_string()), Just("NaN".to_string()),
            Just("18446744073709551615".to_string()), Just("".to_string()), Just(",".to_string()),
            Just("x:y".to_string()), Just("\n".to_string()), "[ -~]{0,8}",
        ],
    ) {
        run(&Case::OriginalLevel { file, pick, with })?;
    }

    #[test]
    fn replay_checkpoints_with_flipped_or_cut_bytes_load_or_are_refused(
        at in any::<usize>(),
        byte in any::<u8>(),
        cut in any::<bool>(),
    ) {
        run(&Case::Replay { at, byte, cut })?;
    }
}

/// The committed corpus (`tests/fuzz-corpus.jsonl`): inputs of every target drawn once with a
/// fixed seed, replayed exactly on every run, beside the fresh draws above.
#[test]
fn the_committed_corpus_reads_without_panic() {
    let path = repo_root().join("tests/fuzz-corpus.jsonl");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut per_target = std::collections::BTreeMap::new();
    for (n, line) in text.lines().enumerate() {
        let case: Case = serde_json::from_str(line)
            .unwrap_or_else(|e| panic!("{}:{}: {e}", path.display(), n + 1));
        let target = line.split('"').nth(3).unwrap_or_default().to_string();
        *per_target.entry(target).or_insert(0usize) += 1;
        if let Err(e) = run(&case) {
            panic!("{}:{}: {e} ({line})", path.display(), n + 1);
        }
    }
    assert_eq!(
        per_target.len(),
        5,
        "every target has cases: {per_target:?}"
    );
    assert!(per_target.values().all(|&n| n >= 50), "{per_target:?}");
}

/// A small saved replay ring with frames, n-step queues of both networks and open streams.
fn replay_file() -> PathBuf {
    static FILE: std::sync::OnceLock<(tempfile::TempDir, PathBuf)> = std::sync::OnceLock::new();
    FILE.get_or_init(|| {
        use hbl::env::{Frame, Observation};
        let obs = |v: f32| Observation {
            state: vec![v, -v],
            image: Some(Frame {
                width_px: 8,
                height_px: 8,
                channels: 3,
                pixels: vec![(v as u8).wrapping_mul(7); 8 * 8 * 3],
            }),
        };
        let mut rb = hbl::rl::replay::ReplayBuffer::new(6, 2, Some((8, 8)), 0.9, 2).unwrap();
        for t in 0..9u32 {
            let (o, o2) = (obs(t as f32), obs(t as f32 + 0.5));
            let step = hbl::rl::replay::StepRecord {
                obs: &o,
                action: t,
                reward: 0.5,
                next_obs: &o2,
                terminated: t % 4 == 3,
                truncated: false,
            };
            rb.add_transition(0, t as usize % 2, step).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.bin");
        rb.save(&path).unwrap();
        (dir, path)
    })
    .1
    .clone()
}
