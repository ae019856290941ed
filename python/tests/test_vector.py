"""hbl.make_vec against Gymnasium's own vector environment, the single environment and the
CLI: batched spaces, shapes and dtypes; NEXT_STEP autoreset; seeding as SyncVectorEnv over
hbl.make seeds it, so sub-environment i plays `hbl env run --seed s+i` step for step; results
that depend on the seed only, with one rayon thread or two; errors that name their argument."""

import hashlib
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import hbl
from conftest import cli_run

SIZE = 32


def random_actions(env, steps, seed=0):
    return np.random.default_rng(seed).integers(
        0, env.single_action_space.n, size=(steps, env.num_envs), dtype=np.int64
    )


@pytest.mark.parametrize(
    "env_id,mode,cameras,channels",
    [
        ("needle:two-gates", "state", "mono", 0),
        ("needle:random", "image", "mono", 3),
        ("surgery:reach", "mixed", "mono", 3),
        ("surgery:reach", "image", "stereo", 6),
    ],
)
def test_spaces_shapes_and_dtypes(env_id, mode, cameras, channels):
    n = 3
    env = hbl.make_vec(env_id, num_envs=n, obs=mode, size=SIZE, cameras=cameras)
    single = hbl.make(env_id, obs=mode, size=SIZE, cameras=cameras)
    assert isinstance(env, gym.vector.VectorEnv) and env.num_envs == n
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.single_action_space == single.action_space
    assert env.single_observation_space == single.observation_space
    assert env.action_space == spaces.MultiDiscrete([single.action_space.n] * n)
    assert env.observation_space == gym.vector.utils.batch_space(single.observation_space, n)
    obs, info = env.reset(seed=1)
    assert obs in env.observation_space
    state_dim = single.hbl_spec["state_dim"]
    if mode == "state":
        assert obs.shape == (n, state_dim) and obs.dtype == np.float32
    else:
        image = obs if mode == "image" else obs["image"]
        assert image.shape == (n, SIZE, SIZE, channels) and image.dtype == np.uint8
    if mode == "mixed":
        assert obs["state"].shape == (n, state_dim) and obs["state"].dtype == np.float32
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs in env.observation_space
    assert reward.shape == (n,) and reward.dtype == np.float64
    for flags in (terminated, truncated, info["success"], info["_success"]):
        assert flags.shape == (n,) and flags.dtype == np.bool_
    for key in ("step_index", "episode_index"):
        assert info[key].shape == (n,) and info[key].dtype == np.int64 and info[f"_{key}"].all()
    assert (info["step_index"] == 1).all() and (info["episode_index"] == 0).all()


def run_both(vec, sync, steps, seed):
    """Steps `vec` and `sync` with the same random actions; asserts every result equal."""
    obs_a, _ = vec.reset(seed=seed)
    obs_b, _ = sync.reset(seed=seed)
    ends = 0
    for actions in random_actions(vec, steps, seed):
        a = vec.step(actions)
        b = sync.step(actions)
        obs_a, obs_b = a[0], b[0]
        for x, y in ([(obs_a[k], obs_b[k]) for k in obs_a] if isinstance(obs_a, dict) else [(obs_a, obs_b)]):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        for k in (1, 2, 3):
            assert np.array_equal(a[k], b[k]), (k, a[k], b[k])
        # SyncVectorEnv's infos hold a key for the sub-environments that gave it: a reset
        # gives no success (ours: False) and no step index (ours: 0).
        for key, default in (("success", False), ("step_index", 0)):
            has = b[4].get(f"_{key}", np.zeros(vec.num_envs, bool))
            want = np.where(has, b[4].get(key, default), default)
            assert np.array_equal(a[4][key], want), (key, a[4][key], want)
        ends += int(a[2].sum() + a[3].sum())
    return ends


@pytest.mark.parametrize(
    "env_id,mode,n,steps",
    [("needle:random", "state", 8, 400), ("needle:two-gates", "image", 4, 120), ("surgery:reach", "mixed", 2, 40)],
)
def test_equals_sync_vector_env_over_hbl_make(env_id, mode, n, steps):
    vec = hbl.make_vec(env_id, num_envs=n, obs=mode, size=SIZE)
    sync = SyncVectorEnv([lambda: hbl.make(env_id, obs=mode, size=SIZE) for _ in range(n)])
    assert sync.metadata["autoreset_mode"] == vec.metadata["autoreset_mode"]
    ends = run_both(vec, sync, steps, seed=11)
    if env_id.startswith("needle"):
        assert ends > n, "no autoreset was compared"


def test_autoreset_is_next_step():
    env = hbl.make_vec("needle:random", num_envs=4)
    obs, info = env.reset(seed=2)
    actions = random_actions(env, 400, seed=2)
    checked = 0
    ended = np.zeros(4, bool)
    for t, a in enumerate(actions):
        before = info["episode_index"]
        obs, reward, terminated, truncated, info = env.step(a)
        for i in np.nonzero(ended)[0]:
            # The step after an ending: the next episode's first observation, reward 0.
            assert reward[i] == 0.0 and not terminated[i] and not truncated[i]
            assert info["step_index"][i] == 0 and info["episode_index"][i] == before[i] + 1
            single = hbl.make("needle:random")
            run_seed, k = env.episode_of(i)
            assert run_seed == 2 + i and k == info["episode_index"][i]
            first, _ = single.reset(seed=run_seed)
            for _ in range(k):
                first, _ = single.reset()
            assert np.array_equal(obs[i], first)
            checked += 1
        live = ~ended
        assert (info["step_index"][live] >= 1).all()
        ended = terminated | truncated
    assert checked >= 4, "too few autoresets seen"


def test_sub_environment_i_plays_env_run_with_seed_s_plus_i():
    """Sub-environment i, driven by the actions `hbl env run --seed s+i` took, reproduces
    that run's observations, rewards and endings, its episodes one after another."""
    s, n, episodes = 40, 3, 2
    runs = [cli_run("needle:random", "random", s + i, "state", 64, episodes) for i in range(n)]
    steps = [[line for line in run if "step" in line] for run in runs]
    env = hbl.make_vec("needle:random", num_envs=n)
    env.reset(seed=s)
    pos = [0] * n
    pending = np.zeros(n, bool)
    compared = 0
    while any(pos[i] < len(steps[i]) for i in range(n)):
        actions = np.array(
            [steps[i][pos[i]]["action"] if pos[i] < len(steps[i]) and not pending[i] else 0 for i in range(n)]
        )
        obs, reward, terminated, truncated, info = env.step(actions)
        for i in range(n):
            if pending[i] or pos[i] >= len(steps[i]):
                continue
            line = steps[i][pos[i]]
            want = np.array(line["observation"], dtype=np.float32)
            assert np.array_equal(obs[i], want), (i, line)
            assert reward[i] == line["reward"] and info["episode_index"][i] == line["episode"]
            assert (terminated[i], truncated[i]) == (line["terminated"], line["truncated"])
            assert info["step_index"][i] == line["step"]
            pos[i] += 1
            compared += 1
        pending = terminated | truncated
    assert compared == sum(len(x) for x in steps)
    assert all(len({line["episode"] for line in x}) == episodes for x in steps)


def test_seeding():
    env = hbl.make_vec("needle:random", num_envs=3)
    actions = random_actions(env, 60, seed=5)

    def trajectory(seed):
        out = [env.reset(seed=seed)[0]]
        out += [env.step(a)[0] for a in actions]
        return np.stack(out)

    a, b = trajectory(7), trajectory(7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, trajectory(8))
    # A list seeds each sub-environment; seed=7 is the list [7, 8, 9].
    assert np.array_equal(trajectory([7, 8, 9]), a)
    # reset() without a seed: the next episode of each run.
    env.reset(seed=[7, None, 9])  # None keeps sub-environment 1's run (seed 8) going
    assert [env.episode_of(i) for i in range(3)] == [(7, 0), (8, 1), (9, 0)]
    _, info = env.reset()
    assert info["episode_index"].tolist() == [1, 2, 1]
    # Never seeded: the run seeds come from the vector's np_random.
    fresh = hbl.make_vec("needle:random", num_envs=2)
    fresh.np_random, _ = gym.utils.seeding.np_random(3)
    fresh.reset()
    seeds = [fresh.episode_of(i)[0] for i in range(2)]
    assert seeds[0] != seeds[1]


DIGEST = """
import hashlib, numpy as np, hbl
h = hashlib.sha256()
for mode, n, steps in (("state", 64, 300), ("image", 8, 60)):
    env = hbl.make_vec("needle:random", num_envs=n, obs=mode, size=32)
    obs, _ = env.reset(seed=123)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs, r, te, tr, info = env.step(rng.integers(0, 51, size=n))
        for x in (obs, r, te, tr, info["success"], info["episode_index"]):
            h.update(x.tobytes())
print(h.hexdigest())
"""


def test_results_do_not_depend_on_the_thread_count():
    digests = []
    for threads in ("1", "2"):
        out = subprocess.run(
            [sys.executable, "-c", DIGEST],
            env={**os.environ, "RAYON_NUM_THREADS": threads},
            capture_output=True,
            text=True,
        )
        assert out.returncode == 0, out.stderr
        digests.append(out.stdout.strip())
    assert len(digests[0]) == 64 and digests[0] == digests[1], digests


def test_copy():
    env = hbl.make_vec("needle:two-gates", num_envs=2)
    first, _ = env.reset(seed=0)
    second = env.step(np.array([0, 50]))[0]
    assert first is not second and not np.array_equal(first, second)
    shared = hbl.make_vec("needle:two-gates", num_envs=2, copy=False)
    a, _ = shared.reset(seed=0)
    b = shared.step(np.array([0, 50]))[0]
    assert a is b and np.array_equal(b, second)


def test_gymnasium_make_vec():
    env = gym.make_vec("hbl/needle-two-gates-v1", num_envs=3, obs="state")
    assert isinstance(env, hbl.HblVectorEnv) and env.num_envs == 3
    sync = gym.make_vec("hbl/needle-two-gates-v1", num_envs=3, vectorization_mode="sync")
    assert isinstance(sync, SyncVectorEnv)
    assert run_both(env, sync, 50, seed=4) > 0


def test_gymnasium_vector_wrappers():
    env = gym.wrappers.vector.RecordEpisodeStatistics(hbl.make_vec("needle:random", num_envs=4))
    env = gym.wrappers.vector.DictInfoToList(env)
    env.reset(seed=0)
    finished = []
    for a in random_actions(env, 200):
        _, _, terminated, truncated, infos = env.step(a)
        assert len(infos) == 4 and all("success" in i for i in infos)
        finished += [i["episode"]["l"] for i, d in zip(infos, terminated | truncated) if d]
    assert finished and all(1 <= length <= 150 for length in finished)


def test_render():
    env = hbl.make_vec("needle:two-gates", num_envs=2, size=SIZE, render_mode="rgb_array")
    env.reset(seed=0)
    frames = env.render()
    assert isinstance(frames, tuple) and len(frames) == 2
    assert all(f.shape == (SIZE, SIZE, 3) and f.dtype == np.uint8 for f in frames)
    single = hbl.make("needle:two-gates", size=SIZE, render_mode="rgb_array")
    single.reset(seed=1)
    assert np.array_equal(frames[1], single.render())


def test_errors_name_their_argument():
    env = hbl.make_vec("needle:two-gates", num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0, 0]))
    env.reset(seed=0)
    for actions, needle in [
        (np.array([0, 51]), r"actions\[1\] = 51 is not in 0..51"),
        (np.array([-1, 0]), r"actions\[0\] = -1"),
        (np.array([0, 0, 0]), r"step\(actions=\.\.\.\): needs one action per environment"),
        (np.array([0.0, 1.0]), "integer actions"),
    ]:
        with pytest.raises(ValueError, match=needle):
            env.step(actions)
    for seed, needle in [([1], "list of 2"), (-1, "not in 0..2"), ([0, -3], r"seed\[1\]")]:
        with pytest.raises(ValueError, match=needle):
            env.reset(seed=seed)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"reset_mask": np.array([True, False])})
    with pytest.raises(ValueError, match="num_envs"):
        hbl.make_vec("needle:two-gates", num_envs=0)
    with pytest.raises(ValueError, match=r"make_vec\(obs=\.\.\.\)"):
        hbl.make_vec("needle:two-gates", num_envs=2, obs="rgb")
    with pytest.raises(ValueError, match="unknown environment"):
        hbl.make_vec("needle:nope", num_envs=2)



CONCURRENT = """
import sys, threading, time, numpy as np, hbl
if sys.argv[1] == "vector":
    env, action = hbl.make_vec("surgery:reach", num_envs=2, sim_latency_ms=400), np.zeros(2, dtype=np.int64)
else:
    env, action = hbl.make("surgery:reach", sim_latency_ms=400), 0
env.reset(seed=0)
worker = threading.Thread(target=env.step, args=(action,))
worker.start()
time.sleep(0.1)  # the worker is inside step, without the GIL
try:
    env.step(action)
    print("no error")
except RuntimeError as e:
    print("refused:", e)
worker.join()
env.step(action)  # free again
print("done")
"""


@pytest.mark.parametrize("kind", ["vector", "single"])
def test_a_second_thread_is_refused_not_deadlocked(kind):
    # Waiting for the lock while holding the GIL would deadlock with the call inside, which
    # takes the GIL back to return; the second call is refused instead (hbl.make too).
    out = subprocess.run(
        [sys.executable, "-c", CONCURRENT, kind], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert "refused: another thread is inside a call" in out.stdout, out.stdout
    assert "done" in out.stdout, out.stdout
