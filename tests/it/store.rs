//! The episode store: round trips, bad input, corruption, ids, concurrency, real clients.

use std::collections::BTreeSet;
use std::fs;

use hbl::store::video::CodecProfile;
use hbl::store::{Dataset, DatasetWriter, EpisodeMeta, Frame, StepInput, StoreError, verify};
use proptest::prelude::*;

use crate::common::*;

/// A random episode: per row an observation and sim record obeying the dtypes, per step an
/// action index and a reward, and how it ended.
#[derive(Debug, Clone)]
struct RandomEpisode {
    rows: Vec<(Vec<f32>, Vec<f64>)>,
    actions: Vec<u32>,
    rewards: Vec<f64>,
    terminated: bool,
}

fn random_episode() -> impl Strategy<Value = RandomEpisode> {
    (1usize..40, any::<bool>()).prop_flat_map(|(len, terminated)| {
        let row = (
            proptest::collection::vec(-1e6f32..1e6, 6),
            (
                -1e9f64..1e9,
                -1e3f32..1e3,
                -5i32..5,
                proptest::collection::vec(-3i32..3, 4),
                any::<bool>(),
                proptest::collection::vec(proptest::num::f64::NORMAL, 3),
            ),
        )
            .prop_map(|(o, (x, h, g, gs, t, pose))| {
                let mut s = vec![x, f64::from(h), f64::from(g)];
                s.extend(gs.iter().map(|&v| f64::from(v)));
                s.push(if t { 1.0 } else { 0.0 });
                s.extend(pose);
                (o, s)
            });
        (
            proptest::collection::vec(row, len + 1),
            proptest::collection::vec(0u32..15, len),
            proptest::collection::vec(proptest::num::f64::NORMAL, len),
            Just(terminated),
        )
            .prop_map(|(rows, actions, rewards, terminated)| RandomEpisode {
                rows,
                actions,
                rewards,
                terminated,
            })
    })
}

fn write_random(w: &DatasetWriter, e: &RandomEpisode) -> u64 {
    let spec = synthetic_spec();
    let mut ep = w
        .begin_episode(
            EpisodeMeta {
                seed: 1,
                policy: "random".into(),
            },
            None,
        )
        .unwrap();
    ep.reset(&e.rows[0].0, &e.rows[0].1, &[]).unwrap();
    let len = e.actions.len();
    for k in 0..len {
        let action = spec.action.values(e.actions[k]).unwrap();
        ep.step(StepInput {
            action_index: e.actions[k],
            action: &action,
            reward: e.rewards[k],
            observation: &e.rows[k + 1].0,
            sim_state: &e.rows[k + 1].1,
            frames: &[],
            terminated: k + 1 == len && e.terminated,
            truncated: k + 1 == len && !e.terminated,
        })
        .unwrap();
    }
    ep.commit(e.terminated).unwrap().episode_id
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]
    #[test]
    fn random_episodes_round_trip_exactly(episodes in proptest::collection::vec(random_episode(), 1..4)) {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("ds");
        let w = create(&dir, vec![]);
        let ids: Vec<u64> = episodes.iter().map(|e| write_random(&w, e)).collect();
        drop(w);
        let ds = Dataset::open(&dir).unwrap();
        prop_assert_eq!(ds.episodes().len(), episodes.len());
        let spec = synthetic_spec();
        for (e, &id) in episodes.iter().zip(&ids) {
            let rows = ds.read_step_rows(id).unwrap();
            prop_assert_eq!(rows.len(), e.rows.len());
            for (k, r) in rows.iter().enumerate() {
                prop_assert_eq!(&r.observation, &e.rows[k].0);
                // Bit-exact: compare the bits so -0.0 and NaN-free values are held to the same standard.
                let got: Vec<u64> = r.sim_state.iter().map(|v| v.to_bits()).collect();
                let want: Vec<u64> = e.rows[k].1.iter().map(|v| v.to_bits()).collect();
                prop_assert_eq!(got, want);
                prop_assert_eq!(r.is_first, k == 0);
                prop_assert_eq!(r.is_last, k + 1 == e.rows.len());
                prop_assert_eq!(r.time_ns, k as i64 * 200_000_000);
                if k < e.actions.len() {
                    prop_assert_eq!(r.action_index, Some(e.actions[k]));
                    prop_assert_eq!(r.action.clone(), spec.action.values(e.actions[k]));
                    prop_assert!(!r.terminated && !r.truncated);
                } else {
                    prop_assert_eq!(r.action_index, None);
                    prop_assert_eq!(r.terminated, e.terminated);
                    prop_assert_eq!(r.truncated, !e.terminated);
                }
            }
            let rewards = ds.read_rewards(id, "v1").unwrap();
            prop_assert_eq!(&rewards, &e.rewards);
            let data = ds.load_episode(id, "v1").unwrap();
            let ts: Vec<_> = data.transitions().collect();
            prop_assert_eq!(ts.len(), e.actions.len());
            for (k, t) in ts.iter().enumerate() {
                prop_assert_eq!(t.observation, &e.rows[k].0[..]);
                prop_assert_eq!(t.next_observation, &e.rows[k + 1].0[..]);
                prop_assert_eq!(t.reward.to_bits(), e.rewards[k].to_bits());
                prop_assert_eq!(t.terminated, k + 1 == ts.len() && e.terminated);
                prop_assert_eq!(t.truncated, k + 1 == ts.len() && !e.terminated);
            }
            let mut obs = Vec::new();
            ds.read_observations(id, &mut obs).unwrap();
            let want: Vec<f32> = e.rows.iter().flat_map(|r| r.0.iter().copied()).collect();
            prop_assert_eq!(obs, want);
        }
        let report = verify(&dir).unwrap();
        prop_assert!(report.is_ok(), "{:?}", report.problems);
        // Dataset statistics are the exact merge of per-episode ones: compare with one pass.
        let stats = ds.stats();
        let all: Vec<f64> = episodes.iter().flat_map(|e| e.rows.iter().map(|r| f64::from(r.0[2]))).collect();
        let s = &stats["observation[2]"];
        prop_assert_eq!(s.count as usize, all.len());
        let mean = all.iter().sum::<f64>() / all.len() as f64;
        prop_assert!((s.mean - mean).abs() <= 1e-6 * (1.0 + mean.abs()));
        prop_assert_eq!(s.min, all.iter().cloned().fold(f64::INFINITY, f64::min));
        prop_assert_eq!(s.max, all.iter().cloned().fold(f64::NEG_INFINITY, f64::max));
    }
}

#[test]
fn frames_round_trip_sequentially_and_by_index() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::ffv1())]);
    let rec = write_episode(&w, None, 23, true);
    drop(w);
    assert_eq!(rec.frames["rgb"], 24);
    let ds = Dataset::open(&dir).unwrap();
    let mut fr = ds.frames(rec.episode_id, "rgb").unwrap();
    assert_eq!(fr.len(), 24);
    let mut buf = vec![0u8; (CAM_PX * CAM_PX * 3) as usize];
    let mut k = 0;
    while fr.next_rgb(&mut buf).unwrap() {
        assert_eq!(buf, frame(k), "lossless frame {k}");
        k += 1;
    }
    assert_eq!(k, 24);
    for k in [17u32, 3, 23, 0, 11] {
        fr.read_rgb(k, &mut buf).unwrap();
        assert_eq!(buf, frame(k as usize), "random access to frame {k}");
    }
    assert!(verify(&dir).unwrap().is_ok());
}

#[test]
fn h264_frames_stay_close_and_frame_k_matches_sequential_decode() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    let rec = write_episode(&w, None, 30, false);
    drop(w);
    let ds = Dataset::open(&dir).unwrap();
    let index = ds.frame_index(rec.episode_id, "rgb").unwrap();
    assert_eq!(index.len(), 31);
    assert!(
        index[0].keyframe && index[10].keyframe && !index[5].keyframe,
        "keyframes every 10 frames"
    );
    let mut fr = ds.frames(rec.episode_id, "rgb").unwrap();
    let n = (CAM_PX * CAM_PX * 3) as usize;
    let mut seq = Vec::new();
    let mut buf = vec![0u8; n];
    while fr.next_rgb(&mut buf).unwrap() {
        seq.push(buf.clone());
    }
    assert_eq!(seq.len(), 31);
    for (k, f) in seq.iter().enumerate() {
        let err: f64 = f
            .iter()
            .zip(frame(k))
            .map(|(&a, b)| (f64::from(a) - f64::from(b)).abs())
            .sum::<f64>()
            / n as f64;
        assert!(err < 6.0, "frame {k}: mean abs error {err}");
    }
    for k in [29u32, 4, 30, 12] {
        fr.read_rgb(k, &mut buf).unwrap();
        assert_eq!(
            buf, seq[k as usize],
            "frame {k} by index equals frame {k} decoded in sequence"
        );
    }
}

fn expect_bad_step(e: StoreError, field: &str) {
    let msg = e.to_string();
    assert!(matches!(e, StoreError::BadStep { .. }), "{msg}");
    assert!(msg.contains(field), "message {msg:?} should name {field:?}");
}

#[test]
fn bad_input_is_refused_with_the_field_named_and_nothing_changes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    let committed = write_episode(&w, None, 5, true);
    let spec = synthetic_spec();
    let mut ep = w
        .begin_episode(
            EpisodeMeta {
                seed: 0,
                policy: "x".into(),
            },
            None,
        )
        .unwrap();
    let f = frame(0);
    let fr = [Frame::Rgb(&f)];
    let mut nan_obs = obs(0, 0);
    nan_obs[3] = f32::NAN;
    expect_bad_step(
        ep.reset(&nan_obs, &sim(0, 0), &fr).unwrap_err(),
        "observation[3]",
    );
    expect_bad_step(
        ep.reset(&obs(0, 0)[..5], &sim(0, 0), &fr).unwrap_err(),
        "observation",
    );
    let mut bad_sim = sim(0, 0);
    bad_sim[2] = 1.5; // next_gate is i32
    expect_bad_step(
        ep.reset(&obs(0, 0), &bad_sim, &fr).unwrap_err(),
        "sim_state.next_gate",
    );
    let mut inf_sim = sim(0, 0);
    inf_sim[0] = f64::INFINITY;
    expect_bad_step(
        ep.reset(&obs(0, 0), &inf_sim, &fr).unwrap_err(),
        "sim_state.tip_x_px",
    );
    expect_bad_step(
        ep.reset(&obs(0, 0), &sim(0, 0), &[Frame::Rgb(&f[..100])])
            .unwrap_err(),
        "frame of camera rgb",
    );
    expect_bad_step(ep.reset(&obs(0, 0), &sim(0, 0), &[]).unwrap_err(), "frames");
    // After refused input the episode is still usable.
    ep.reset(&obs(0, 0), &sim(0, 0), &fr).unwrap();
    let action = spec.action.values(1).unwrap();
    let good = StepInput {
        action_index: 1,
        action: &action,
        reward: 0.0,
        observation: &obs(0, 1),
        sim_state: &sim(0, 1),
        frames: &fr,
        terminated: false,
        truncated: false,
    };
    expect_bad_step(
        ep.step(StepInput {
            action_index: 15,
            ..good
        })
        .unwrap_err(),
        "action_index",
    );
    expect_bad_step(
        ep.step(StepInput {
            reward: f64::NAN,
            ..good
        })
        .unwrap_err(),
        "reward",
    );
    expect_bad_step(
        ep.step(StepInput {
            action: &[0.0],
            ..good
        })
        .unwrap_err(),
        "action",
    );
    ep.step(good).unwrap();
    let e = ep.commit(false).unwrap_err();
    assert!(
        e.to_string().contains("without terminating or truncating"),
        "{e}"
    );
    // The refused episode left nothing behind; the committed one is untouched.
    assert_eq!(fs::read_dir(dir.join(".staging")).unwrap().count(), 0);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.episodes().len(), 1);
    assert_eq!(ds.episodes()[0], committed);
    assert!(verify(&dir).unwrap().is_ok());
}

#[test]
fn ids_are_stable_deletes_never_renumber_and_ids_are_never_reused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![]);
    for _ in 0..4 {
        write_episode(&w, None, 3, true);
    }
    w.delete_episode(1).unwrap();
    assert!(matches!(
        w.delete_episode(1),
        Err(StoreError::NoSuchEpisode { .. })
    ));
    drop(w);
    let ds = Dataset::open(&dir).unwrap();
    let ids: Vec<u64> = ds.episodes().iter().map(|e| e.episode_id).collect();
    assert_eq!(ids, vec![0, 2, 3]);
    assert_eq!(ds.read_step_columns(2).unwrap().episode_id, 2);
    let w = DatasetWriter::open(&dir).unwrap();
    let next = write_episode(&w, None, 3, true);
    assert_eq!(next.episode_id, 4);
    assert!(
        w.begin_episode(
            EpisodeMeta {
                seed: 0,
                policy: "x".into()
            },
            Some(1)
        )
        .err()
        .is_some_and(|e| matches!(&e, StoreError::BadEpisode { episode: 1, message } if message == "id is already taken")),
        "a deleted id is not reused"
    );
    assert!(
        w.begin_episode(
            EpisodeMeta {
                seed: 0,
                policy: "x".into()
            },
            Some(2)
        )
        .err()
        .is_some_and(|e| matches!(&e, StoreError::BadEpisode { episode: 2, message } if message == "id is already taken")),
        "a committed id is not reused"
    );
    let explicit = write_episode(&w, Some(10), 2, true);
    assert_eq!(explicit.episode_id, 10);
    assert_eq!(
        w.append_base_id(),
        11,
        "an appended run starts after every id ever used"
    );
    drop(w);
    assert!(verify(&dir).unwrap().is_ok());
}

#[test]
fn a_second_writer_is_refused_while_the_first_holds_the_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![]);
    let e = DatasetWriter::open(&dir).unwrap_err();
    assert!(matches!(e, StoreError::Locked { .. }), "{e}");
    // The store names no flag; `hbl record` adds the shard hint (tests/it/record.rs).
    assert!(
        e.to_string().contains("another process") && e.to_string().ends_with(dir.to_str().unwrap()),
        "the error names the dataset last: {e}"
    );
    drop(w);
    DatasetWriter::open(&dir).expect("free again once the first writer is gone");
}

#[test]
fn shards_use_disjoint_ids() {
    let tmp = tempfile::tempdir().unwrap();
    let mut seen = BTreeSet::new();
    for k in 0..3 {
        let dir = tmp.path().join(format!("shard{k}"));
        let mut cfg = config(vec![]);
        cfg.shard = hbl::store::Shard { index: k, count: 3 };
        let w = DatasetWriter::create(&dir, cfg).unwrap();
        for _ in 0..4 {
            let id = write_episode(&w, None, 2, true).episode_id;
            assert_eq!(id % 3, u64::from(k));
            assert!(seen.insert(id));
        }
        assert!(
            w.begin_episode(
                EpisodeMeta {
                    seed: 0,
                    policy: "x".into()
                },
                Some(u64::from(k) + 1)
            )
            .err()
            .is_some_and(|e| matches!(&e, StoreError::BadEpisode { message, .. } if message.contains("does not belong to shard")))
        );
        assert_eq!(
            w.append_base_id(),
            12,
            "the next multiple of 3 after id {}",
            9 + k
        );
    }
}

#[test]
fn threads_write_episodes_concurrently_through_one_writer() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    std::thread::scope(|s| {
        for t in 0..4u64 {
            let w = &w;
            s.spawn(move || {
                for i in 0..3u64 {
                    write_episode(w, Some(t * 100 + i), 4 + i as usize, i % 2 == 0);
                }
            });
        }
    });
    drop(w);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.episodes().len(), 12);
    let report = verify(&dir).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    for e in ds.episodes() {
        let c = ds.read_step_columns(e.episode_id).unwrap();
        assert_eq!(
            c.observation[..6],
            obs(e.episode_id, 0)[..],
            "episode {} holds its own data",
            e.episode_id
        );
    }
}

/// Builds a dataset with one episode and a camera, damages one file, and checks that verify
/// names exactly that file and reading it fails cleanly.
fn damaged(name: &str, how: fn(&std::path::Path)) -> (tempfile::TempDir, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    write_episode(&w, None, 12, true);
    write_episode(&w, None, 12, true);
    drop(w);
    let path = dir.join("episodes/ep-000000000000").join(name);
    how(&path);
    (tmp, path)
}

fn truncate(path: &std::path::Path) {
    let bytes = fs::read(path).unwrap();
    fs::write(path, &bytes[..bytes.len() / 2]).unwrap();
}

fn remove(path: &std::path::Path) {
    fs::remove_file(path).unwrap();
}

#[test]
fn corruption_of_each_file_kind_is_named_by_verify() {
    for name in [
        "steps.parquet",
        "reward-v1.parquet",
        "cam-rgb.index.parquet",
        "cam-rgb.mp4",
    ] {
        for (how_name, how) in [
            ("bit flip", flip_bit as fn(&std::path::Path)),
            ("truncation", truncate),
            ("removal", remove),
        ] {
            let (tmp, path) = damaged(name, how);
            let dir = tmp.path().join("ds");
            let report = verify(&dir).unwrap();
            assert!(!report.is_ok(), "{how_name} of {name} went unnoticed");
            assert!(
                report.problems.iter().all(|p| p.path == path),
                "{how_name} of {name}: {:?}",
                report.problems
            );
            assert_eq!(report.episodes_ok, 1, "the other episode is intact");
            let ds = Dataset::open(&dir).unwrap();
            let read = match name {
                "steps.parquet" => ds.read_step_columns(0).map(|_| ()),
                "reward-v1.parquet" => ds.read_rewards(0, "v1").map(|_| ()),
                _ => ds.frames(0, "rgb").map(|_| ()),
            };
            let e = read.expect_err("reading a damaged file fails");
            assert!(
                e.to_string().contains(name),
                "{how_name} of {name}: error {e} names the file"
            );
            ds.read_step_columns(1)
                .expect("the other episode still reads");
        }
    }
}

#[test]
fn damaged_commit_record_and_manifest_are_reported() {
    let (tmp, path) = damaged("commit.json", |p| {
        let s = fs::read_to_string(p).unwrap();
        fs::write(p, &s[..s.len() / 2]).unwrap();
    });
    let dir = tmp.path().join("ds");
    let report = verify(&dir).unwrap();
    assert_eq!(report.problems.len(), 1, "{:?}", report.problems);
    assert_eq!(report.problems[0].path, path);
    assert_eq!(Dataset::open(&dir).unwrap().episodes().len(), 1);

    fs::write(dir.join("manifest.json"), b"{ not json").unwrap();
    let e = Dataset::open(&dir).unwrap_err();
    assert!(
        matches!(e, StoreError::BadManifest { .. }) && e.to_string().contains("manifest.json"),
        "{e}"
    );

    fs::write(dir.join("manifest.json"), br#"{"format_version": 99}"#).unwrap();
    let e = Dataset::open(&dir).unwrap_err();
    assert!(
        matches!(e, StoreError::NewerFormat { found: 99, .. }),
        "{e}"
    );
    assert!(
        matches!(
            DatasetWriter::open(&dir),
            Err(StoreError::NewerFormat { found: 99, .. })
        ),
        "a writer refuses a newer format too"
    );

    let e = Dataset::open(tmp.path()).unwrap_err();
    assert!(matches!(e, StoreError::NotADataset { .. }), "{e}");
}

#[test]
fn a_schema_that_does_not_match_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![]);
    write_episode(&w, None, 3, true);
    drop(w);
    // Change the manifest's spec so that the stored step table no longer matches it.
    let path = dir.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
    m["env"]["state_dim"] = serde_json::json!(7);
    fs::write(&path, serde_json::to_vec(&m).unwrap()).unwrap();
    let ds = Dataset::open(&dir).unwrap();
    let e = ds.read_step_columns(0).unwrap_err();
    assert!(matches!(e, StoreError::Schema { .. }), "{e}");
    assert!(
        e.to_string().contains("observation") && e.to_string().contains("steps.parquet"),
        "{e}"
    );
    assert!(!verify(&dir).unwrap().is_ok());
}

#[test]
fn reward_versions_are_added_beside_the_steps_without_rewriting_them() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![]);
    let rec = write_episode(&w, None, 5, true);
    let steps_sha = rec.file("steps.parquet").unwrap().sha256.clone();
    let v2 = hbl::store::RewardVersion::new("v2", "test/v2", serde_json::json!({"alpha": 2.0}));
    let r2 = vec![1.0, 2.0, 3.0, 4.0, 5.5];
    assert!(w.write_rewards(0, &v2, &r2, false).unwrap());
    assert!(
        !w.write_rewards(0, &v2, &r2, false).unwrap(),
        "the same rewards again change nothing"
    );
    assert!(
        matches!(
            w.write_rewards(0, &v2, &[0.0; 5], false),
            Err(StoreError::RewardsDiffer { episode: 0, ref version }) if version == "v2"
        ),
        "different rewards under a name need force"
    );
    let e = w.write_rewards(0, &v2, &[0.0; 4], true).unwrap_err();
    assert!(
        matches!(&e, StoreError::BadEpisode { episode: 0, message } if message.contains("4 rewards for an episode of 5 steps")),
        "length must match: {e}"
    );
    w.register_reward_version(v2).unwrap();
    drop(w);
    let ds = Dataset::open(&dir).unwrap();
    let e = &ds.episodes()[0];
    assert_eq!(e.file("steps.parquet").unwrap().sha256, steps_sha);
    assert_eq!(e.returns["v2"], 15.5);
    assert_eq!(ds.read_rewards(0, "v2").unwrap(), r2);
    assert_eq!(ds.manifest().reward_versions.len(), 2);
    let missing = ds.read_rewards(0, "v3").unwrap_err();
    assert!(missing.to_string().contains("v1, v2"), "{missing}");
    assert!(verify(&dir).unwrap().is_ok());
}

/// pyarrow, a real Parquet client, reads the step table with the values we wrote.
#[test]
fn pyarrow_reads_every_table() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    write_episode(&w, None, 9, true);
    drop(w);
    let ep = dir.join("episodes/ep-000000000000");
    let script = r#"
import sys, pyarrow.parquet as pq
ep = sys.argv[1]
t = pq.read_table(ep + "/steps.parquet")
assert t.num_rows == 10, t.num_rows
cols = t.column_names
assert cols[:3] == ["episode_id", "step_index", "time_ns"], cols
obs = t.column("observation").to_pylist()
assert obs[0] == [0.0, -1.0, -2.0, -3.0, -4.0, -5.0], obs[0]
assert t.column("action_index").to_pylist()[-1] is None
assert t.column("terminated").to_pylist() == [False] * 9 + [True]
sim = t.column("sim_state").to_pylist()
assert sim[1]["gate_status"] == [0, 1, 2, -1], sim[1]
assert sim[1]["in_tissue"] is True
r = pq.read_table(ep + "/reward-v1.parquet")
assert r.num_rows == 10 and r.column("reward").to_pylist()[-1] is None
assert r.column_names == ["episode_id", "step_index", "reward"], r.column_names
assert r.column("episode_id").to_pylist() == [0] * 10
i = pq.read_table(ep + "/cam-rgb.index.parquet")
assert i.num_rows == 10 and i.column("keyframe").to_pylist()[0] is True
print("pyarrow ok", t.num_rows)
"#;
    let out = std::process::Command::new(crate::common::python_bin())
        .arg("-c")
        .arg(script)
        .arg(&ep)
        .output()
        .expect(".venv/bin/python runs");
    assert!(
        out.status.success(),
        "pyarrow: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("pyarrow ok 10"));
}

/// ffprobe, a real video client, counts as many frames as there are steps.
#[test]
fn ffprobe_counts_the_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![rgb_camera(CodecProfile::h264())]);
    write_episode(&w, None, 17, false);
    drop(w);
    let video = dir.join("episodes/ep-000000000000/cam-rgb.mp4");
    let out = std::process::Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-count_frames",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=nb_read_frames,codec_name,has_b_frames",
            "-of",
            "csv=p=0",
        ])
        .arg(&video)
        .output()
        .expect("ffprobe runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8_lossy(&out.stdout);
    let fields: Vec<&str> = s.trim().split(',').collect();
    assert_eq!(
        fields,
        vec!["h264", "0", "18"],
        "codec, B-frames, frames: {s}"
    );
}

/// A reward table that an interrupted reshape renamed into place before replacing the commit
/// record is harmless debris: verify counts it as a leftover and rereading stays correct, while
/// any other unlisted file is a problem.
#[test]
fn unlisted_reward_tables_are_leftovers_other_unlisted_files_are_problems() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let w = create(&dir, vec![]);
    write_episode(&w, None, 3, true);
    drop(w);
    let ep = dir.join("episodes/ep-000000000000");
    fs::copy(ep.join("reward-v1.parquet"), ep.join("reward-v9.parquet")).unwrap();
    let report = verify(&dir).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.leftovers, 1);
    assert!(
        matches!(
            Dataset::open(&dir).unwrap().read_rewards(0, "v9"),
            Err(StoreError::NoSuchReward { episode: 0, ref name, .. }) if name == "v9"
        ),
        "an unlisted table is not a reward version"
    );
    fs::write(ep.join("notes.txt"), "stray").unwrap();
    let report = verify(&dir).unwrap();
    assert_eq!(report.problems.len(), 1);
    assert_eq!(report.problems[0].path, ep.join("notes.txt"));
}
