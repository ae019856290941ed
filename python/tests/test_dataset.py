"""hbl.Dataset reads what the store holds, loose and compacted: the episode table against
every commit.json; each step and reward table equal to pyarrow's own read of the episode's
Parquet files, and the compacted copy's equal to the loose ones; frames' shape, dtype and
ranges (a depth camera as float32 millimetres); errors naming their argument. (That the frames
equal hbl's own decoder byte for byte is tests/it/python.rs's check.)"""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import hbl


def commit_of(root, e):
    path = root / "episodes" / f"ep-{e:012d}"
    return path, json.loads((path / "commit.json").read_text())


def test_episode_table_matches_the_commit_records(datasets):
    ds = hbl.Dataset(datasets["loose"])
    ids = ds.episode_ids()
    assert len(ids) == len(ds) == 3
    table = ds.episodes()
    assert isinstance(table, pa.Table) and table.num_rows == len(ids)
    for row in table.to_pylist():
        _, commit = commit_of(datasets["loose"], row["episode_id"])
        for key in ("env", "seed", "policy", "length", "terminated", "truncated", "success"):
            assert row[key] == commit[key], (row["episode_id"], key, row[key], commit[key])
        assert row["return_v1"] == commit["returns"]["v1"], (row, commit["returns"])
        for cam in ds.cameras:
            assert row[f"frames_{cam}"] == commit["frames"][cam] == commit["length"] + 1
        assert row["shard"] is None


def test_compacted_episode_table_names_its_shards(datasets):
    rows = hbl.Dataset(datasets["loose"]).episodes().to_pylist()
    compacted = hbl.Dataset(datasets["compacted"]).episodes().to_pylist()
    assert all(r["shard"] for r in compacted), compacted
    drop = lambda rs: [{k: v for k, v in r.items() if k != "shard"} for r in rs]  # noqa: E731
    assert drop(compacted) == drop(rows)


def test_steps_and_rewards_equal_the_parquet_files(datasets):
    ds, compacted = hbl.Dataset(datasets["loose"]), hbl.Dataset(datasets["compacted"])
    assert ds.episode_ids() == compacted.episode_ids()
    for row in ds.episodes().to_pylist():
        e = row["episode_id"]
        episode_dir, commit = commit_of(datasets["loose"], e)
        steps = ds.steps(e)
        assert steps.equals(pq.read_table(episode_dir / "steps.parquet")), e
        assert steps.num_rows == commit["length"] + 1
        assert steps.column("step_index").to_pylist() == list(range(steps.num_rows))
        assert compacted.steps(e).equals(steps), f"episode {e}: compacted steps differ"

        rewards = ds.rewards(e)
        stored = pq.read_table(episode_dir / "reward-v1.parquet")
        assert rewards.column("reward").equals(stored.column("reward")), e
        assert rewards.num_rows == steps.num_rows
        values = rewards.column("reward").to_pylist()
        assert values[-1] is None
        assert sum(values[:-1]) == pytest.approx(row["return_v1"], abs=1e-9)
        assert compacted.rewards(e, "v1").equals(rewards), f"episode {e}: compacted rewards differ"


def test_frames(datasets):
    ds, compacted = hbl.Dataset(datasets["loose"]), hbl.Dataset(datasets["compacted"])
    cam = ds.manifest["cameras"][0]
    for row in ds.episodes().to_pylist():
        e = row["episode_id"]
        frames = ds.frames(e, ds.cameras[0])
        assert frames.dtype == np.uint8 and frames.flags.writeable
        assert frames.shape == (row["length"] + 1, cam["height_px"], cam["width_px"], 3)
        assert np.array_equal(ds.frames(e, ds.cameras[0], 2, 5), frames[2:5])
        assert ds.frames(e, ds.cameras[0], 3, 3).shape[0] == 0
        assert np.array_equal(compacted.frames(e), frames)


def test_depth_frames_are_millimetres(datasets):
    ds = hbl.Dataset(datasets["depth"])
    assert ds.cameras == ["rgb", "depth"], ds.cameras
    cam = ds.manifest["cameras"][1]
    depth = ds.frames(0, "depth")
    length = ds.episodes().column("length")[0].as_py()
    assert depth.dtype == np.float32
    assert depth.shape == (length + 1, cam["height_px"], cam["width_px"])
    assert np.isfinite(depth).all() and depth.min() > 0, (depth.min(), depth.max())
    assert np.array_equal(ds.frames(0, "depth", 1, 4), depth[1:4])


def test_errors_name_their_argument(datasets):
    ds = hbl.Dataset(datasets["loose"])
    cases = [
        (["Dataset.steps(episode=999)"], ds.steps, (999,)),
        (['camera="depth"', "rgb"], ds.frames, (0, "depth")),
        (["not within"], ds.frames, (0, ds.cameras[0], 0, 10_000)),
        (['version="v9"'], ds.rewards, (0, "v9")),
        (["Dataset(path=...)"], hbl.Dataset, (datasets["loose"] / "episodes",)),
    ]
    for needles, fn, args in cases:
        with pytest.raises(ValueError) as err:
            fn(*args)
        for n in needles:
            assert n in str(err.value), (n, str(err.value))
