"""Recording Gymnasium environments hbl did not simulate (`hbl.RecordEpisodes`,
`hbl.DatasetWriter`) through hbl's store writer, then reading them back with hbl.Dataset and
the `hbl` CLI (`store verify`, `store info`, `export --format lerobot`, and the refusals of
`reshape`, which needs an hbl environment, and of `replay-train` beyond offline learning;
`test_reshape.py` stores a reward version of such data from Python, `test_offline.py` learns
from it)."""

from __future__ import annotations

import json
import os
import subprocess

import gymnasium as gym
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from gymnasium import spaces

import hbl
from conftest import hbl_bin, run_hbl


def record(env_id: str, path, episodes: int, seed: int, **make) -> list[dict]:
    """Records `episodes` random episodes of `env_id` (reset seeds seed, seed+1, ...) through
    RecordEpisodes; returns what the loop saw per episode (observations, actions, rewards)."""
    env = hbl.RecordEpisodes(gym.make(env_id, **make), path, policy="random")
    env.action_space.seed(seed)
    seen = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        ep = {"obs": [obs], "actions": [], "rewards": [], "terminated": False}
        while True:
            a = env.action_space.sample()
            obs, r, term, trunc, _ = env.step(a)
            ep["obs"].append(obs)
            ep["actions"].append(a)
            ep["rewards"].append(r)
            if term or trunc:
                ep["terminated"] = term
                break
        seen.append(ep)
    assert env.committed == list(range(episodes))
    env.close()
    return seen


def state_rows(ds: hbl.Dataset, e: int) -> np.ndarray:
    steps = ds.steps(e)
    return steps.column("observation").combine_chunks().flatten().to_numpy().reshape(steps.num_rows, -1)


@pytest.mark.parametrize("env_id,episodes", [("CartPole-v1", 3), ("MountainCar-v0", 2)])
def test_recorded_episodes_read_back_exactly(tmp_path, env_id, episodes):
    out = tmp_path / "data"
    seen = record(env_id, out, episodes, seed=7)
    assert "ok: %d of %d episodes intact" % (episodes, episodes) in run_hbl("store", "verify", str(out))
    info = run_hbl("store", "info", str(out))
    assert f"gym:{env_id}" in info and f"episodes     {episodes} (" in info, info
    ds = hbl.Dataset(out)
    assert ds.spec["name"] == f"gym:{env_id}" and ds.manifest["live_reward"] == "live"
    table = ds.episodes().to_pylist()
    assert [r["episode_id"] for r in table] == list(range(episodes))
    for e, want in enumerate(seen):
        row = table[e]
        assert (row["seed"], row["policy"], row["length"]) == (7 + e, "random", len(want["actions"]))
        assert row["terminated"] == want["terminated"] and row["truncated"] == (not want["terminated"])
        assert np.array_equal(state_rows(ds, e), np.array(want["obs"], dtype=np.float32))
        steps = ds.steps(e)
        assert steps.column("action_index").to_pylist() == [int(a) for a in want["actions"]] + [None]
        rewards = ds.rewards(e).column("reward").to_pylist()
        assert rewards == [float(r) for r in want["rewards"]] + [None]
        assert row["return_live"] == sum(want["rewards"])


def test_reshape_and_replay_train_refuse_a_foreign_env_naming_it(tmp_path):
    out = tmp_path / "data"
    record("CartPole-v1", out, 2, seed=0)
    for args, why in (
        (["reshape", "--reward", "v2", str(out)], 'unknown environment "gym:CartPole-v1"'
         " (known: needle:two-gates, needle:random, needle:file=PATH, surgery:reach, surgery:suture);"
         " hint: a gym: dataset (recorded from Python: hbl.RecordEpisodes, hbl.DatasetWriter) has no"
         " registered reward function to recompute its rewards from; write your own in Python and"
         " store it with hbl.Dataset(DIR).reshape(NAME, fn)"),
        # At alpha 1 in state mode it learns offline (test_offline.py); anything else is refused.
        (["replay-train", "--alpha", "0.5", "--mode", "state", "--data", str(out), "--steps", "500",
          "--out", str(tmp_path / "run")], "cannot train on gym:CartPole-v1 with --alpha 0.5 --mode state:"
         " replay-train learns from a gym: dataset"),
    ):
        p = subprocess.run([hbl_bin(), *args], capture_output=True, text=True)
        assert p.returncode == 2, (args, p.returncode, p.stdout, p.stderr)
        assert why in p.stderr, p.stderr
        assert "Traceback" not in p.stderr and "panicked" not in p.stderr, p.stderr
    # The dataset is unchanged by the refusals.
    assert "ok: 2 of 2 episodes intact" in run_hbl("store", "verify", str(out))
    assert hbl.Dataset(out).reward_versions == ["live"]


def test_lerobot_export_of_a_recorded_env_reads_with_pyarrow(tmp_path):
    out, lr = tmp_path / "data", tmp_path / "lerobot"
    seen = record("CartPole-v1", out, 2, seed=3)
    run_hbl("export", "--format", "lerobot", str(out), str(lr))
    info = json.loads((lr / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50
    data = pa.concat_tables([pq.read_table(p) for p in sorted((lr / "data").glob("*/*.parquet"))])
    steps = sum(len(w["actions"]) for w in seen)
    assert data.num_rows == info["total_frames"] == steps + 2  # + each final observation
    state = np.array(data.column("observation.state").to_pylist(), dtype=np.float32)
    assert np.array_equal(state, np.concatenate([np.array(w["obs"], np.float32) for w in seen]))
    assert data.column("hbl.action_index").to_pylist() == [
        v for w in seen for v in [int(a) for a in w["actions"]] + [-1]
    ]


class Blink(gym.Env):
    """A user's own simulator: a 2-D point nudged by 3 actions, rendered as a 32x48 image
    whose colour encodes the step, truncated after 6 steps."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode=None, size=(32, 48)):
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = spaces.Discrete(3, start=-1)
        self.render_mode = render_mode
        self.size = size

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.x = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.x.copy(), {}

    def step(self, action):
        self.t += 1
        self.x = np.clip(self.x + 0.1 * int(action), -1, 1).astype(np.float32)
        return self.x.copy(), float(-np.abs(self.x).sum()), False, self.t >= 6, {"is_success": self.t % 2 == 0}

    def render(self):
        img = np.zeros((*self.size, 3), np.uint8)
        img[..., 0] = 30 * self.t
        img[: self.size[0] // 2, :, 1] = 200
        return img


def test_camera_frames_are_encoded_and_decoded(tmp_path):
    out = tmp_path / "data"
    env = hbl.RecordEpisodes(Blink(render_mode="rgb_array"), out, camera="rgb", policy="mine")
    env.action_space.seed(0)
    rendered = []
    for k in range(2):
        env.reset(seed=k)
        frames = [env.unwrapped.render()]
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            frames.append(env.unwrapped.render())
            done = term or trunc
        rendered.append(np.array(frames))
    env.close()
    assert "ok: 2 of 2 episodes intact" in run_hbl("store", "verify", str(out))
    ds = hbl.Dataset(out)
    assert ds.cameras == ["rgb"] and ds.manifest["cameras"][0]["profile"]["codec"] == "h264"
    table = ds.episodes().to_pylist()
    assert [r["success"] for r in table] == [True, True]  # info["is_success"] of the last step
    assert table[0]["frames_rgb"] == 7
    # The Discrete(3, start=-1) action: executed values -1, 0, 1, indices 0, 1, 2.
    steps = ds.steps(0)
    idx = steps.column("action_index").to_pylist()[:-1]
    vec = [a[0] for a in steps.column("action").to_pylist()[:-1]]
    assert vec == [i - 1.0 for i in idx]
    for e in range(2):
        decoded = ds.frames(e)
        assert decoded.shape == rendered[e].shape == (7, 32, 48, 3)
        # H.264 is lossy: close, not equal.
        err = np.abs(decoded.astype(int) - rendered[e].astype(int)).mean()
        assert err < 4, err


def test_a_frame_of_the_wrong_shape_is_refused_naming_it(tmp_path):
    spec = hbl.spec_from_env(Blink())
    with hbl.DatasetWriter(tmp_path / "data", spec, cameras={"rgb": (32, 48)}) as w:
        ep = w.episode(seed=1)
        ok = np.zeros((32, 48, 3), np.uint8)
        x = np.zeros(2, np.float32)
        with pytest.raises(ValueError, match=r"camera rgb's frame is uint8 \(48, 32, 3\), expected uint8 \(32, 48, 3\)"):
            ep.add_step(x, 0, 0.0, False, False, x, frame=np.zeros((48, 32, 3), np.uint8), next_frame=ok)
        with pytest.raises(ValueError, match=r"next_frame\): camera rgb's frame is float32"):
            ep.add_step(x, 0, 0.0, False, False, x, frame=ok, next_frame=ok.astype(np.float32))
        with pytest.raises(ValueError, match="need a frame each"):
            ep.add_step(x, 0, 0.0, False, False, x)
        ep.abort()
    with pytest.raises(ValueError, match="size 48x33 must be even"):
        hbl.DatasetWriter(tmp_path / "odd", spec, cameras={"rgb": (33, 48)})


def test_an_exception_inside_the_episode_discards_it(tmp_path):
    out = tmp_path / "data"
    spec = hbl.spec_from_env(gym.make("CartPole-v1"))
    x = np.arange(4, dtype=np.float32)
    with hbl.DatasetWriter(out, spec) as w:
        with w.episode(seed=3, policy="p") as ep:
            ep.add_step(x, 1, 1.0, False, False, x + 1)
            ep.add_step(x + 1, 0, 1.0, True, False, x + 2)
        assert ep.id == 0
        with pytest.raises(KeyError, match="boom"):
            with w.episode(seed=4) as ep:
                ep.add_step(x, 1, 1.0, False, False, x + 1)
                ep.add_step(x + 1, 0, 1.0, True, False, x + 2)
                raise KeyError("boom")
        with pytest.raises(RuntimeError, match="without terminating or truncating; it was discarded"):
            with w.episode(seed=5) as ep:
                ep.add_step(x, 1, 1.0, False, False, x + 1)
        with pytest.raises(ValueError, match="differs from the previous step's next_obs"):
            with w.episode(seed=6) as ep:
                ep.add_step(x, 1, 1.0, False, False, x + 1)
                ep.add_step(x, 1, 1.0, True, False, x + 1)
        with pytest.raises(ValueError, match=r"action=2\): dimension 0 \(action\) value 2 is outside 0..1"):
            with w.episode(seed=7) as ep:
                ep.add_step(x, 2, 1.0, True, False, x + 1)
        with pytest.raises(ValueError, match=r"observation\[1\] is NaN"):
            with w.episode(seed=8) as ep:
                ep.add_step(x, 1, 1.0, True, False, np.array([0, np.nan, 0, 0]))
        assert os.listdir(out / ".staging") == []
    assert os.listdir(out / "episodes") == ["ep-000000000000"]
    assert "ok: 1 of 1 episodes intact" in run_hbl("store", "verify", str(out))
    ds = hbl.Dataset(out)
    assert ds.episode_ids() == [0]
    assert state_rows(ds, 0).tolist() == [x.tolist(), (x + 1).tolist(), (x + 2).tolist()]
    # Appending to an existing dataset is refused: a DatasetWriter creates one.
    with pytest.raises(ValueError, match="a dataset already exists"):
        hbl.DatasetWriter(out, spec)


class Failing(gym.Wrapper):
    """Raises on the `fail_at`-th step of every episode."""

    def __init__(self, env, fail_at):
        super().__init__(env)
        self.fail_at = fail_at

    def reset(self, **kw):
        self.n = 0
        return self.env.reset(**kw)

    def step(self, action):
        self.n += 1
        if self.n == self.fail_at:
            raise RuntimeError("the simulator broke")
        return self.env.step(action)


def test_record_episodes_discards_an_episode_cut_by_an_exception_or_close(tmp_path):
    out = tmp_path / "data"
    env = hbl.RecordEpisodes(Failing(gym.make("CartPole-v1"), fail_at=1000), out)
    env.reset(seed=0)
    while True:
        *_, term, trunc, _ = env.step(0)
        if term or trunc:
            break
    env.env.fail_at = 3
    env.reset(seed=1)
    env.step(0)
    env.step(0)
    with pytest.raises(RuntimeError, match="the simulator broke"):
        env.step(0)
    with pytest.raises(RuntimeError, match="call reset first"):
        env.step(0)
    env.env.fail_at = 1000
    env.reset(seed=2)
    env.step(1)
    env.reset(seed=3)  # cuts episode seed 2 short
    env.step(1)
    env.close()  # cuts episode seed 3 short
    ds = hbl.Dataset(out)
    assert [r["seed"] for r in ds.episodes().to_pylist()] == [0]
    assert "ok: 1 of 1 episodes intact" in run_hbl("store", "verify", str(out))


@pytest.mark.parametrize(
    "obs_space,action_space,named",
    [
        (spaces.Dict({"a": spaces.Box(0, 1, (2,))}), spaces.Discrete(2), "observation space Dict"),
        (spaces.Tuple((spaces.Discrete(2),)), spaces.Discrete(2), "observation space Tuple"),
        (spaces.Text(5), spaces.Discrete(2), "observation space Text"),
        (spaces.Box(0, 1, (2,)), spaces.Tuple((spaces.Discrete(2),)), "action space Tuple"),
        (spaces.Box(0, 1, (2,)), spaces.MultiBinary(3), "action space MultiBinary"),
        (spaces.Box(0, 1, (2,)), spaces.Box(-1, 1, (2,)), "action space Box.*is continuous.*action_bins"),
    ],
)
def test_unsupported_spaces_are_refused_naming_them(obs_space, action_space, named):
    class Env(gym.Env):
        observation_space = obs_space

    Env.action_space = action_space
    with pytest.raises(ValueError, match=named):
        hbl.spec_from_env(Env())


def test_a_box_action_space_is_recorded_with_bins(tmp_path):
    out = tmp_path / "data"
    env = hbl.RecordEpisodes(gym.make("Pendulum-v1", max_episode_steps=20), out, action_bins=5)
    env.action_space.seed(0)
    env.reset(seed=0)
    actions = []
    for _ in range(20):
        a = env.action_space.sample()
        actions.append(a)
        env.step(a)
    env.close()
    ds = hbl.Dataset(out)
    assert ds.spec["action"]["dims"] == [{"name": "action_0", "bins": 5, "low": -2.0, "high": 2.0}]
    steps = ds.steps(0)
    stored = [a[0] for a in steps.column("action").to_pylist()[:-1]]
    assert stored == [float(a[0]) for a in actions]  # the executed action, exactly
    idx = steps.column("action_index").to_pylist()[:-1]
    assert idx == [int(np.round((float(a[0]) + 2) / 4 * 4)) for a in actions]
    with pytest.raises(ValueError, match=r"unbounded dimension 0"):
        class Free(gym.Env):
            observation_space = spaces.Box(0, 1, (2,))
            action_space = spaces.Box(-np.inf, np.inf, (1,))

        hbl.spec_from_env(Free(), action_bins=3)


def test_spec_from_env_maps_spaces_timing_and_limits(tmp_path):
    spec = hbl.spec_from_env(gym.make("CartPole-v1"))
    assert spec["name"] == "gym:CartPole-v1" and spec["state_dim"] == 4
    assert spec["action"] == {"dims": [{"name": "action", "bins": 2, "low": 0.0, "high": 1.0}]}
    assert (spec["control_period_ns"], spec["max_steps"]) == (20_000_000, 500)  # render_fps 50
    assert spec["sim_state_fields"] == [{"name": "gym_step", "dtype": "i32", "len": 1}]
    assert hbl.spec_from_env(gym.make("CartPole-v1"), fps=np.int64(25))["control_period_ns"] == 40_000_000
    with pytest.raises(ValueError, match=r"fps=0.0\): must be a positive number"):
        hbl.spec_from_env(gym.make("CartPole-v1"), fps=0)

    class Grid(gym.Env):
        observation_space = spaces.Box(0, 1, (2, 3), np.float32)
        action_space = spaces.MultiDiscrete([3, 2], start=[-1, 0])

    g = hbl.spec_from_env(Grid(), name="my:grid")
    assert g["name"] == "my:grid" and g["state_dim"] == 6 and g["max_steps"] == 2**32 - 1
    assert g["action"]["dims"] == [
        {"name": "action_0", "bins": 3, "low": -1.0, "high": 1.0},
        {"name": "action_1", "bins": 2, "low": 0.0, "high": 1.0},
    ]
    with hbl.DatasetWriter(tmp_path / "grid", g) as w:
        with w.episode(seed=2) as ep:
            x = np.zeros((2, 3), np.float32)
            ep.add_step(x, np.array([1, 0]), 0.5, True, False, x + 1)  # bins (2, 0): index 2*2+0
        ds = hbl.Dataset(w.path)
        assert ds.steps(ep.id).column("action_index").to_pylist() == [4, None]
        assert ds.steps(ep.id).column("action").to_pylist()[0] == [1.0, 0.0]
