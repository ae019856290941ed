"""`hbl.Dataset.reshape`: a reward version computed by a Python reward function, stored through
hbl's own writer, for data hbl did not simulate (a Gymnasium env recorded with
RecordEpisodes) and for hbl's own datasets, loose and compacted; then read by hbl.Dataset, the
`hbl` CLI (`store verify`, `export --format lerobot --reward`) and DuckDB."""

from __future__ import annotations

import json
import shutil

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import hbl
from conftest import record_random, run_hbl


def upright(ep: hbl.EpisodeSteps) -> np.ndarray:
    """CartPole's pole angle after each action, as a penalty."""
    return -np.abs(ep.obs[1:, 2]).astype(np.float64)


@pytest.fixture
def cartpole(tmp_path):
    return record_random("CartPole-v1", tmp_path / "cartpole", 3, action_seed=1)


def test_a_python_reward_function_becomes_a_reward_version_of_a_gym_dataset(cartpole, tmp_path):
    ds = hbl.Dataset(cartpole)
    seen = []

    def shaped(ep):
        seen.append(ep)
        return upright(ep) + ep.rewards

    out = ds.reshape("upright", shaped, params={"weight": 1})
    assert out == {"episodes": 3, "written": 3, "unchanged": 0}
    assert ds.reward_versions == ["live", "upright"]
    version = ds.manifest["reward_versions"][1]
    assert version["function"] == "python:test_reshape.test_a_python_reward_function_becomes_a_reward_version_of_a_gym_dataset.<locals>.shaped"
    assert version["params"] == {"weight": 1}
    table = ds.episodes().to_pylist()
    for ep, row in zip(seen, table):
        e, t = row["episode_id"], row["length"]
        assert ep.episode_id == e and ep.seed == row["seed"] and ep.terminated == row["terminated"]
        assert ep.obs.shape == (t + 1, 4) and ep.actions.shape == (t, 1) and ep.action_index.shape == (t,)
        assert np.array_equal(ep.obs, ds.steps(e).column("observation").combine_chunks().flatten().to_numpy().reshape(t + 1, 4))
        assert ep.rewards.tolist() == [1.0] * t  # CartPole's live reward
        got = ds.rewards(e, "upright").column("reward").to_pylist()
        want = (-np.abs(ep.obs[1:, 2]).astype(np.float64) + 1.0).tolist()
        assert got == want + [None]
        assert row["return_upright"] == pytest.approx(sum(want), abs=1e-9)
    assert run_hbl("store", "verify", str(cartpole)).startswith("ok: 3 of 3 episodes intact")
    # The version is a table like any other: a glob sums it per episode, export takes it.
    sums = dict(duckdb.sql(f"select episode_id, sum(reward) from '{cartpole}/**/reward-upright.parquet' group by 1").fetchall())
    assert sums.keys() == {0, 1, 2}
    for row in table:
        assert sums[row["episode_id"]] == pytest.approx(row["return_upright"], abs=1e-9)
    lr = tmp_path / "lerobot"
    run_hbl("export", "--format", "lerobot", "--reward", "upright", str(cartpole), str(lr))
    data = pa.concat_tables([pq.read_table(p) for p in sorted((lr / "data").glob("*/*.parquet"))])
    rewards = data.column("next.reward").to_pylist()
    assert sum(rewards) == pytest.approx(sum(r["return_upright"] for r in table), abs=1e-6)


def test_reshape_again_changes_nothing_and_other_rewards_need_force(cartpole):
    scale = [1.0]

    def scaled(ep):  # what it depends on, `scale`, is not in its params: a user's slip
        return scale[0] * upright(ep)

    files = lambda: {str(p): p.read_bytes() for p in cartpole.rglob("*") if p.is_file() and p.name != ".lock"}  # noqa: E731
    ds = hbl.Dataset(cartpole)
    assert ds.reshape("upright", scaled)["written"] == 3
    before = files()
    assert ds.reshape("upright", scaled) == {"episodes": 3, "written": 0, "unchanged": 3}
    # Other params under the name: refused, naming both.
    with pytest.raises(ValueError, match=r'Dataset.reshape\(name="upright"\): .*scaled \{\}, here .*scaled \{"scale":2\}'):
        ds.reshape("upright", scaled, params={"scale": 2})
    # The same function and params giving other rewards: refused too.
    scale[0] = 2.0
    with pytest.raises(ValueError, match="episode 0: reward version \"upright\" already holds different rewards"):
        ds.reshape("upright", scaled)
    assert files() == before
    # force=True replaces them.
    assert ds.reshape("upright", scaled, force=True)["written"] == 3
    for e in ds.episode_ids():
        r = ds.rewards(e, "upright").column("reward").to_pylist()[:-1]
        assert r == (2 * upright(_steps(ds, e))).tolist()
    assert run_hbl("store", "verify", str(cartpole)).startswith("ok: 3 of 3 episodes intact")
    # The live version is never replaced, not even with force.
    with pytest.raises(ValueError, match="\"live\" is the live reward recorded with the episodes and cannot be replaced"):
        ds.reshape("live", scaled, force=True)


def _steps(ds, e):
    t = ds.steps(e).num_rows - 1
    obs = ds.steps(e).column("observation").combine_chunks().flatten().to_numpy().reshape(t + 1, -1)
    return hbl.EpisodeSteps(e, 0, obs, None, None, None, False, False, False)


@pytest.mark.parametrize(
    "fn,kwargs,message",
    [
        (lambda ep: upright(ep)[:-1], {}, r"fn returned shape \(\d+,\) for episode 0, which has \d+ transitions"),
        (lambda ep: np.full(len(ep.rewards), np.nan), {}, r'Dataset.reshape\(name="upright"\): episode 0, step 0: reward upright is NaN'),
        (upright, {"base": "v9"}, r"Dataset.reshape\(base='v9'\): no such reward version \(this dataset has: live\)"),
        (upright, {"params": {"f": object()}}, "not JSON-serialisable"),
        (upright, {"name": "live"}, r"reward version \"live\" already exists with other parameters"),
        (upright, {"name": "bad/name"}, "bad/name"),
    ],
)
def test_bad_reward_functions_and_arguments_are_refused_and_nothing_is_written(cartpole, fn, kwargs, message):
    before = {str(p): p.read_bytes() for p in cartpole.rglob("*") if p.is_file() and p.name != ".lock"}
    name = kwargs.pop("name", "upright")
    with pytest.raises(ValueError, match=message):
        hbl.Dataset(cartpole).reshape(name, fn, **kwargs)
    after = {str(p): p.read_bytes() for p in cartpole.rglob("*") if p.is_file() and p.name != ".lock"}
    assert after == before
    assert hbl.Dataset(cartpole).reward_versions == ["live"]


@pytest.mark.parametrize("layout", ["loose", "compacted"])
def test_reshape_writes_hbl_datasets_loose_and_compacted(datasets, tmp_path, layout):
    root = tmp_path / layout
    shutil.copytree(datasets[layout], root)
    ds = hbl.Dataset(root)

    def progress(ep):  # the needle tip's x after each action, from the stored state
        return ep.obs[1:, 0].astype(np.float64)

    assert ds.reshape("tip-x", progress) == {"episodes": 3, "written": 3, "unchanged": 0}
    for e in ds.episode_ids():
        t = ds.steps(e).num_rows - 1
        obs = ds.steps(e).column("observation").combine_chunks().flatten().to_numpy().reshape(t + 1, -1)
        assert ds.rewards(e, "tip-x").column("reward").to_pylist() == obs[1:, 0].astype(np.float64).tolist() + [None]
    if layout == "compacted":
        shard = json.loads(next(root.glob("shards/*/shard.json")).read_text())
        assert shard["rewards"]["tip-x"]["file"] == "reward-tip-x.parquet"
    assert run_hbl("store", "verify", str(root)).startswith("ok: 3 of 3 episodes intact")
    # The registered hbl versions stay what they were.
    assert hbl.Dataset(root).reward_versions == ["v1", "tip-x"]
