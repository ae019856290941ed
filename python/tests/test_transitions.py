"""`Dataset.transitions`: the transitions of a recorded Gymnasium environment as numpy tuples,
exactly the numbers written, in an order a seed fixes, usable map-style (len, indices) and as
an iterable, without torch."""

from __future__ import annotations

import itertools
import sys

import numpy as np
import pytest

import hbl
from test_writer import Blink, record


@pytest.mark.parametrize("env_id,episodes", [("CartPole-v1", 3), ("MountainCar-v0", 2)])
def test_transitions_are_the_recorded_numbers(tmp_path, env_id, episodes):
    out = tmp_path / "data"
    seen = record(env_id, out, episodes, seed=7)
    ds = hbl.Dataset(out)
    t = ds.transitions(seed=0, shuffle=False)
    assert len(t) == sum(len(w["actions"]) for w in seen)
    want_obs = np.concatenate([np.array(w["obs"][:-1], np.float32) for w in seen])
    want_next = np.concatenate([np.array(w["obs"][1:], np.float32) for w in seen])
    assert np.array_equal(t.obs, want_obs) and np.array_equal(t.next_obs, want_next)
    assert t.actions.tolist() == [int(a) for w in seen for a in w["actions"]]
    assert t.rewards.tolist() == [float(r) for w in seen for r in w["rewards"]]
    ends = [(i == len(w["actions"]) - 1) and w["terminated"] for w in seen for i in range(len(w["actions"]))]
    assert t.terminated.tolist() == ends


def test_transitions_are_a_seeded_map_style_and_iterable_dataset(tmp_path):
    out = tmp_path / "data"
    record("CartPole-v1", out, 3, seed=1)
    ds = hbl.Dataset(out)
    a, b, c = ds.transitions(seed=5), ds.transitions(seed=5), ds.transitions(seed=6)
    n = len(a)
    assert n > 20
    first = [x[0] for x in a]  # one iteration: every transition once
    assert len(first) == n
    assert np.array_equal(np.array(first), a.obs[a.order(0)])
    assert sorted(map(int, a.order(0))) == list(range(n))
    assert np.array_equal(a.order(0), b.order(0)) and not np.array_equal(a.order(0), c.order(0))
    assert not np.array_equal(a.order(0), a.order(1))  # each iteration draws a new order
    # itertools over the iterator, tuple shapes and dtypes
    batch = list(itertools.islice(iter(b), 4))
    assert len(batch) == 4
    for obs, action, reward, next_obs, terminated in batch:
        assert obs.dtype == np.float32 and obs.shape == (4,) and next_obs.shape == (4,)
        assert isinstance(action, np.integer) and isinstance(reward, np.floating)
        assert isinstance(terminated, np.bool_)
    # map-style access, as torch's DataLoader uses it (len, integer indices)
    i = int(a.order(0)[0])
    want = (a.obs[i], a.actions[i], a.rewards[i], a.next_obs[i], a.terminated[i])
    assert len(a[i]) == 5 and all(np.array_equal(x, y) for x, y in zip(a[i], want))
    assert np.array_equal(a[i][0], first[0])
    assert np.array_equal(a[-1][0], a.obs[n - 1])
    with pytest.raises(IndexError, match=f"there are {n} transitions"):
        a[n]
    v = ds.transitions(action="vector", shuffle=False)
    assert v.actions.shape == (n, 1) and v.actions.dtype == np.float64
    assert np.array_equal(v.actions[:, 0], a.actions.astype(np.float64))  # Discrete(2) executes 0/1
    with pytest.raises(ValueError, match="reward='v9'"):
        ds.transitions(reward="v9")
    assert "torch" not in sys.modules


def test_transitions_carry_frames_of_both_rows(tmp_path):
    out = tmp_path / "data"
    env = hbl.RecordEpisodes(Blink(render_mode="rgb_array"), out, camera="rgb")
    env.action_space.seed(0)
    env.reset(seed=0)
    while not env.step(env.action_space.sample())[3]:
        pass
    env.close()
    ds = hbl.Dataset(out)
    t = ds.transitions(camera="rgb", shuffle=False)
    decoded = ds.frames(0)
    assert len(t) == 6 and decoded.shape == (7, 32, 48, 3)
    for i in range(len(t)):
        obs, action, reward, next_obs, term, frame, next_frame = t[i]
        assert np.array_equal(frame, decoded[i]) and np.array_equal(next_frame, decoded[i + 1])


def test_transitions_of_a_recorded_hbl_dataset_match_its_tables_loose_and_compacted(datasets):
    loose = hbl.Dataset(datasets["loose"]).transitions(shuffle=False)
    compacted = hbl.Dataset(datasets["compacted"]).transitions(shuffle=False)
    ds = hbl.Dataset(datasets["loose"])
    rows = sum(ds.steps(e).num_rows - 1 for e in ds.episode_ids())
    assert len(loose) == len(compacted) == rows > 0
    for name in ("obs", "actions", "rewards", "next_obs", "terminated", "episode_id", "step_index"):
        assert np.array_equal(getattr(loose, name), getattr(compacted, name)), name
    e = ds.episode_ids()[0]
    n = ds.steps(e).num_rows - 1
    assert loose.rewards[:n].tolist() == ds.rewards(e).column("reward").to_pylist()[:-1]
    assert loose.actions[:n].tolist() == ds.steps(e).column("action_index").to_pylist()[:-1]
