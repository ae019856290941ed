//! Minari export and import checked by Minari itself (`minari` 0.5, installed by
//! `scripts/setup.sh`): `minari.load_dataset` reads our export with the same observations,
//! actions, rewards, terminations and truncations as the store; a dataset written by
//! `minari.DataCollector` over Gymnasium's `CartPole-v1` comes back through import → export
//! equal, its env spec included; bad input is refused naming it, exit 2, nothing written.
//! Without the virtualenv `.venv` (scripts/setup.sh) or minari in it these tests fail, they
//! never skip.

use std::path::Path;

use hbl::store::Dataset;

use crate::common::hbl;

/// Runs a Python script with `MINARI_DATASETS_PATH` set; panics with its output unless it
/// succeeds.
fn python(minari_root: &Path, script: &str, args: &[&str]) -> String {
    crate::common::python_with(&[("MINARI_DATASETS_PATH", minari_root)], script, args)
}

fn run_ok(args: &[&str]) -> String {
    let (code, stdout, stderr) = hbl(args);
    assert_eq!(code, 0, "hbl {args:?}:\n{stdout}\n{stderr}");
    stdout
}

/// What the store holds, as the JSON the load check compares with: per episode the state
/// rows, the executed actions, the live rewards, how it ended; and each camera's decoded
/// frames in `frames-<episode>-<camera>.bin`.
fn expected(ds_dir: &Path, out: &Path) {
    let ds = Dataset::open(ds_dir).unwrap();
    let m = ds.manifest().clone();
    let (s, a) = (m.env.state_dim as usize, m.env.action.dim());
    let mut eps = Vec::new();
    for (i, e) in ds.episodes().iter().enumerate() {
        let c = ds.read_step_columns(e.episode_id).unwrap();
        let t = c.rows() - 1;
        let rows = |v: &[f32], n: usize| v.chunks(n).map(<[f32]>::to_vec).collect::<Vec<_>>();
        let actions: Vec<Vec<f64>> = c.action.chunks(a).take(t).map(<[f64]>::to_vec).collect();
        eps.push(serde_json::json!({
            "state": rows(&c.observation, s),
            "actions": actions,
            "rewards": ds.read_rewards(e.episode_id, &m.live_reward).unwrap(),
            "terminated": c.terminated,
            "truncated": c.truncated,
            "action_index": c.action_index.iter().map(|x| x.map_or(-1, i64::from)).collect::<Vec<_>>(),
            "seed": e.seed,
        }));
        for cam in &m.cameras {
            let mut r = ds.frames(e.episode_id, &cam.spec.name).unwrap();
            let mut all = vec![0u8; cam.spec.frame_bytes() * (t + 1)];
            for f in all.chunks_mut(cam.spec.frame_bytes()) {
                assert!(r.next_rgb(f).unwrap());
            }
            std::fs::write(out.join(format!("frames-{i}-{}.bin", cam.spec.name)), all).unwrap();
        }
    }
    std::fs::write(
        out.join("expected.json"),
        serde_json::to_string(&eps).unwrap(),
    )
    .unwrap();
}

/// `load_dataset(ID)` against `expected.json`: counts, and per episode every column.
const LOAD_CHECK: &str = r#"
import json, sys, pathlib
import numpy as np, minari
dataset_id, exp_dir, mode = sys.argv[1], pathlib.Path(sys.argv[2]), sys.argv[3]
exp = json.loads((exp_dir / "expected.json").read_text())
ds = minari.load_dataset(dataset_id)
assert ds.total_episodes == len(exp), (ds.total_episodes, len(exp))
assert ds.total_steps == sum(len(e["rewards"]) for e in exp)
for i, (ep, e) in enumerate(zip(ds.iterate_episodes(), exp)):
    t = len(e["rewards"])
    obs = ep.observations
    state = obs["state"] if mode == "dict" else obs
    if mode != "image":
        assert state.dtype == np.float32 and np.array_equal(state, np.array(e["state"], dtype=np.float32)), i
    if mode != "state":
        img = obs["rgb"] if mode == "dict" else obs
        frames = np.frombuffer((exp_dir / f"frames-{i}-rgb.bin").read_bytes(), dtype=np.uint8)
        assert img.dtype == np.uint8 and img.shape[0] == t + 1 and img.shape[-1] == 3, img.shape
        assert np.array_equal(img.reshape(-1), frames), i
    assert ep.actions.dtype == np.float64 and np.array_equal(ep.actions, np.array(e["actions"])), i
    assert np.array_equal(ep.rewards, np.array(e["rewards"])), i
    ends = np.zeros(t, dtype=bool); ends[-1] = True
    assert np.array_equal(ep.terminations, ends & e["terminated"]), i
    assert np.array_equal(ep.truncations, ends & e["truncated"]), i
    assert ep.infos["hbl_action_index"].tolist() == e["action_index"], i
    assert ep.infos["step"].tolist() == list(range(t + 1)), ep.infos["step"]
assert ds.env_spec.id.startswith("hbl/needle-two-gates-v"), ds.env_spec
# The recovered environment has the export's spaces and replays every stored episode from its
# seed with the stored (executed) actions: the same states, rewards and ending; its live frames
# are the stored ones up to the stored video's lossy coding.
env = ds.recover_environment()
assert env.observation_space == ds.observation_space, (env.observation_space, ds.observation_space)
assert env.action_space == ds.action_space, (env.action_space, ds.action_space)
for i, e in enumerate(exp):
    t = len(e["rewards"])
    obs, _ = env.reset(options={"episode_seed": e["seed"]})
    seen, rewards, ends = [obs], [], None
    for a in e["actions"]:
        obs, r, term, trunc, _ = env.step(np.array(a))
        seen.append(obs)
        rewards.append(r)
        ends = (term, trunc)
    assert ends == (e["terminated"], e["truncated"]), (i, ends)
    assert rewards == e["rewards"], i
    if mode != "image":
        states = np.array([o["state"] if mode == "dict" else o for o in seen])
        assert states.dtype == np.float32 and np.array_equal(states, np.array(e["state"], dtype=np.float32)), i
    if mode != "state":
        live = np.array([o["rgb"] if mode == "dict" else o for o in seen])
        stored = np.frombuffer((exp_dir / f"frames-{i}-rgb.bin").read_bytes(), dtype=np.uint8)
        err = np.abs(live.reshape(-1).astype(np.int16) - stored.astype(np.int16)).mean()
        space = env.observation_space["rgb"] if mode == "dict" else env.observation_space
        assert live.dtype == np.uint8 and live.shape == (t + 1,) + space.shape, live.shape
        # (H.264 at 32 px: about 3 levels of 255 on average here.)
        assert err < 5.0, (i, err)
    try:
        env.step(np.array([7.0]))
        raise SystemExit("an action outside the Box was taken")
    except ValueError as x:
        assert "not in" in str(x), x
print("ok", ds.total_episodes, ds.total_steps)
"#;

#[test]
fn minari_load_dataset_reads_our_export_in_every_observation_mode() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n).to_string_lossy().into_owned();
    let root = tmp.path().join("minari");
    run_ok(&[
        "-q",
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        "ou:expert",
        "--episodes",
        "3",
        "--size",
        "32",
        "--out",
        &d("ds"),
    ]);
    expected(&tmp.path().join("ds"), tmp.path());
    for (mode, format) in [("state", "arrow"), ("image", "parquet"), ("dict", "arrow")] {
        let id = format!("hbl/needle-{mode}-v0");
        let out = root.join(&id);
        let stdout = run_ok(&[
            "export",
            "--format",
            "minari",
            &d("ds"),
            &out.to_string_lossy(),
            "--observations",
            mode,
            "--data-format",
            format,
            "--dataset-id",
            &id,
        ]);
        assert!(
            stdout.contains("recover_environment() builds needle:two-gates")
                && stdout.contains("hbl.minari_env:make"),
            "{stdout}"
        );
        assert!(stdout.contains(&format!("({format} storage)")), "{stdout}");
        let got = python(
            &root,
            LOAD_CHECK,
            &[&id, &tmp.path().to_string_lossy(), mode],
        );
        assert!(got.starts_with("ok 3 "), "{got}");
    }
    // An hbl-written Minari dataset imports back to the same steps and frames (FFV1, lossless).
    let stdout = run_ok(&[
        "import",
        "--format",
        "minari",
        &root.join("hbl/needle-dict-v0").to_string_lossy(),
        &d("back"),
    ]);
    assert!(stdout.contains("hbl-written"), "{stdout}");
    let (a, b) = (
        Dataset::open(&tmp.path().join("ds")).unwrap(),
        Dataset::open(&tmp.path().join("back")).unwrap(),
    );
    assert_eq!(a.manifest().env, b.manifest().env);
    for (x, y) in a.episodes().iter().zip(b.episodes()) {
        assert_eq!(x.episode_id, y.episode_id);
        assert_eq!(
            a.read_step_rows(x.episode_id).unwrap(),
            b.read_step_rows(y.episode_id).unwrap()
        );
        assert_eq!(
            a.read_rewards(x.episode_id, "v1").unwrap(),
            b.read_rewards(y.episode_id, "v1").unwrap()
        );
    }
    let (code, _, stderr) = hbl(&["store", "verify", &d("back")]);
    assert_eq!(code, 0, "{stderr}");
}

/// Writes `test/cartpole-v0` with `minari.DataCollector` over CartPole-v1 (a wrapper adds a
/// numeric and a text info), seeded.
const COLLECT: &str = r#"
import gymnasium as gym, minari
class Infos(gym.Wrapper):
    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.k = 0
        return obs, {**info, "score": 0.5, "note": "start"}
    def step(self, a):
        obs, r, te, tr, info = self.env.step(a)
        self.k += 1
        return obs, r, te, tr, {**info, "score": 0.5 + self.k, "note": f"step {self.k}"}
env = minari.DataCollector(Infos(gym.make("CartPole-v1")), data_format="arrow", record_infos=True)
env.action_space.seed(3)
for i in range(4):
    env.reset(seed=i)
    done = False
    while not done:
        _, _, te, tr, _ = env.step(env.action_space.sample())
        done = te or tr
ds = env.create_dataset(dataset_id="test/cartpole-v0", algorithm_name="random")
print("ok", ds.total_episodes, ds.total_steps)
"#;

/// Two datasets equal in what Minari users read, with the same env spec.
const COMPARE: &str = r#"
import sys
import gymnasium as gym, numpy as np, minari
a, b = minari.load_dataset(sys.argv[1]), minari.load_dataset(sys.argv[2])
assert (a.total_episodes, a.total_steps) == (b.total_episodes, b.total_steps)
assert a.observation_space == b.observation_space and a.action_space == b.action_space
for x, y in zip(a.iterate_episodes(), b.iterate_episodes()):
    for k in ["observations", "actions", "rewards", "terminations", "truncations"]:
        u, v = getattr(x, k), getattr(y, k)
        assert u.dtype == v.dtype and np.array_equal(u, v), (k, x.id)
    assert np.array_equal(x.infos["score"], y.infos["score"]), x.id
# The same env spec (the test's info wrapper included, so make CartPole by its id).
assert a.env_spec == b.env_spec and b.env_spec.id == "CartPole-v1", b.env_spec
assert gym.make(b.env_spec.id).spec.id == "CartPole-v1"
print("ok", b.total_episodes, b.total_steps)
"#;

#[test]
fn a_datacollector_cartpole_dataset_round_trips_through_hbl() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n).to_string_lossy().into_owned();
    let root = tmp.path().join("minari");
    let made = python(&root, COLLECT, &[]);
    assert!(made.starts_with("ok 4 "), "{made}");
    let src = root.join("test/cartpole-v0");
    let stdout = run_ok(&[
        "import",
        "--format",
        "minari",
        &src.to_string_lossy(),
        &d("cp"),
    ]);
    assert!(stdout.contains("imported 4 episodes"), "{stdout}");
    assert!(
        stdout.contains("infos[\"score\"] -> sim_state.info_score"),
        "{stdout}"
    );
    assert!(
        stdout.contains("kept beside the dataset (no place in hbl): infos note"),
        "{stdout}"
    );
    let (code, _, stderr) = hbl(&["store", "verify", &d("cp")]);
    assert_eq!(code, 0, "{stderr}");
    let ds = Dataset::open(&tmp.path().join("cp")).unwrap();
    assert_eq!(ds.manifest().env.action.n_actions(), 2);
    assert_eq!(ds.manifest().env.state_dim, 4);
    // The text infos, kept beside the dataset, read with pyarrow.
    let kept = python(
        &root,
        "import sys, pyarrow.ipc as ipc; t = ipc.open_file(sys.argv[1]).read_all(); print(t.column('note')[1])",
        &[&tmp.path().join("cp/minari/infos/0.arrow").to_string_lossy()],
    );
    assert_eq!(kept.trim(), "step 1");
    let back = root.join("test/cartpole-back-v0");
    let stdout = run_ok(&[
        "export",
        "--format",
        "minari",
        &d("cp"),
        &back.to_string_lossy(),
        "--dataset-id",
        "test/cartpole-back-v0",
    ]);
    assert!(stdout.contains("env_spec          CartPole-v1"), "{stdout}");
    assert!(!stdout.contains("needs hbl's Python package"), "{stdout}");
    let got = python(
        &root,
        COMPARE,
        &["test/cartpole-v0", "test/cartpole-back-v0"],
    );
    assert_eq!(got.trim(), format!("ok 4 {}", ds.total_steps()));
}

#[test]
fn bad_minari_input_is_refused_naming_it_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n).to_string_lossy().into_owned();
    run_ok(&[
        "-q",
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        "random",
        "--episodes",
        "2",
        "--cameras",
        "none",
        "--out",
        &d("ds"),
    ]);
    run_ok(&["export", "--format", "minari", &d("ds"), &d("good")]);
    let refused = |name: &str, edit: &dyn Fn(&Path), says: &[&str]| {
        let src = tmp.path().join(name);
        crate::common::copy_dir(&tmp.path().join("good"), &src);
        edit(&src.join("data"));
        let out = tmp.path().join(format!("{name}-out"));
        let (code, stdout, stderr) = hbl(&[
            "import",
            "--format",
            "minari",
            &src.to_string_lossy(),
            &out.to_string_lossy(),
        ]);
        assert_eq!(code, 2, "{name}: {stdout}\n{stderr}");
        for s in says {
            assert!(stderr.contains(s), "{name}: {stderr}");
        }
        assert!(!out.exists(), "{name}: {} was left behind", out.display());
    };
    refused(
        "text-space",
        &|data| {
            let p = data.join("metadata.json");
            let mut m: serde_json::Value =
                serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
            m["observation_space"] =
                r#"{"type": "Text", "max_length": 4, "min_length": 1, "charset": "ab"}"#.into();
            std::fs::write(&p, m.to_string()).unwrap();
        },
        &[
            "observation_space is a Text space, which hbl cannot represent",
            "metadata.json",
        ],
    );
    refused(
        "truncated",
        &|data| {
            let p = data.join("1/part-0.arrow");
            let bytes = std::fs::read(&p).unwrap();
            std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        },
        &["not a readable arrow file", "1/part-0.arrow"],
    );
    refused(
        "no-metadata",
        &|data| std::fs::remove_file(data.join("metadata.json")).unwrap(),
        &[
            "reading the Minari dataset's metadata",
            "data/metadata.json",
        ],
    );
    // Hostile input: a device where a file should be is not read, and a space whose size
    // overflows is refused before anything is allocated.
    #[cfg(unix)]
    refused(
        "device-metadata",
        &|data| {
            std::fs::remove_file(data.join("metadata.json")).unwrap();
            std::os::unix::fs::symlink("/dev/zero", data.join("metadata.json")).unwrap();
        },
        &["not a regular file", "data/metadata.json"],
    );
    #[cfg(unix)]
    refused(
        "device-episode",
        &|data| {
            std::fs::remove_file(data.join("0/part-0.arrow")).unwrap();
            std::os::unix::fs::symlink("/dev/zero", data.join("0/part-0.arrow")).unwrap();
        },
        &["not a regular file", "0/part-0.arrow"],
    );
    refused(
        "huge-space",
        &|data| {
            let p = data.join("metadata.json");
            let mut m: serde_json::Value =
                serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
            m["observation_space"] = r#"{"type": "Box", "dtype": "float32", "shape": [4294967296, 4294967296], "low": [], "high": []}"#.into();
            std::fs::write(&p, m.to_string()).unwrap();
        },
        &[
            "a Box space of shape [4294967296, 4294967296], too many values",
            "metadata.json",
        ],
    );
    // An export that cannot be written leaves nothing either.
    let (code, _, stderr) = hbl(&[
        "export",
        "--format",
        "minari",
        &d("ds"),
        &d("img"),
        "--observations",
        "image",
    ]);
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("image observations need an RGB camera"),
        "{stderr}"
    );
    assert!(!tmp.path().join("img").exists());
}
