"""hbl.Dataset reads what the store holds. Arguments: a dataset `hbl record` wrote (loose),
a compacted copy of it, a file to write episode 0's decoded camera frames to (raw uint8, for
tests/it/python.rs to compare with hbl's own decoder), a dataset with a depth camera, and a
file for its episode 0's depth frames (raw native float32 millimetres). Checks: the episode table
against every commit.json; each step and reward table equal to pyarrow's own read of the
episode's Parquet files, and the compacted copy's equal to the loose ones; frames' shape,
dtype and ranges; errors naming their argument."""

import json
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import hbl

loose_dir, compact_dir, frames_out, depth_dir, depth_out = sys.argv[1:6]
ds = hbl.Dataset(loose_dir)
compacted = hbl.Dataset(compact_dir)
ids = ds.episode_ids()
assert len(ids) >= 2 and ids == compacted.episode_ids(), (ids, compacted.episode_ids())

table = ds.episodes()
assert isinstance(table, pa.Table) and table.num_rows == len(ids)
rows = table.to_pylist()
cams = ds.cameras
for row in rows:
    e = row["episode_id"]
    episode_dir = os.path.join(loose_dir, "episodes", f"ep-{e:012d}")
    commit = json.load(open(os.path.join(episode_dir, "commit.json")))
    for key in ("env", "seed", "policy", "length", "terminated", "truncated", "success"):
        assert row[key] == commit[key], (e, key, row[key], commit[key])
    assert row["return_v1"] == commit["returns"]["v1"], (row, commit["returns"])
    for cam in cams:
        assert row[f"frames_{cam}"] == commit["frames"][cam] == commit["length"] + 1
    assert row["shard"] is None

    steps = ds.steps(e)
    stored = pq.read_table(os.path.join(episode_dir, "steps.parquet"))
    assert steps.equals(stored), f"episode {e}: steps differ from pyarrow's read of steps.parquet"
    assert steps.num_rows == commit["length"] + 1
    assert steps.column("step_index").to_pylist() == list(range(steps.num_rows))
    assert compacted.steps(e).equals(steps), f"episode {e}: compacted steps differ"

    rewards = ds.rewards(e)
    stored_rewards = pq.read_table(os.path.join(episode_dir, "reward-v1.parquet"))
    assert rewards.column("reward").equals(stored_rewards.column("reward")), e
    assert rewards.num_rows == steps.num_rows
    assert rewards.column("reward").to_pylist()[-1] is None
    values = rewards.column("reward").to_pylist()[:-1]
    assert sum(values) == row["return_v1"] or abs(sum(values) - row["return_v1"]) < 1e-9
    assert compacted.rewards(e, "v1").equals(rewards), f"episode {e}: compacted rewards differ"

    frames = ds.frames(e, cams[0])
    cam = ds.manifest["cameras"][0]
    assert frames.dtype == np.uint8 and frames.flags.writeable
    assert frames.shape == (commit["length"] + 1, cam["height_px"], cam["width_px"], 3), frames.shape
    assert np.array_equal(ds.frames(e, cams[0], 2, 5), frames[2:5])
    assert ds.frames(e, cams[0], 3, 3).shape[0] == 0
    assert np.array_equal(compacted.frames(e), frames)
    if e == ids[0]:
        with open(frames_out, "wb") as f:
            f.write(frames.tobytes())

compacted_rows = compacted.episodes().to_pylist()
assert all(r["shard"] for r in compacted_rows), compacted_rows
assert [{k: v for k, v in r.items() if k != "shard"} for r in compacted_rows] == [
    {k: v for k, v in r.items() if k != "shard"} for r in rows
]

depth_ds = hbl.Dataset(depth_dir)
assert depth_ds.cameras == ["rgb", "depth"], depth_ds.cameras
depth_cam = depth_ds.manifest["cameras"][1]
depth = depth_ds.frames(0, "depth")
length = depth_ds.episodes().column("length")[0].as_py()
assert depth.dtype == np.float32 and depth.shape == (length + 1, depth_cam["height_px"], depth_cam["width_px"])
assert np.isfinite(depth).all() and depth.min() > 0, (depth.min(), depth.max())
assert np.array_equal(depth_ds.frames(0, "depth", 1, 4), depth[1:4])
with open(depth_out, "wb") as f:
    f.write(depth.tobytes())


def expect(exc, needles, fn, *args):
    try:
        fn(*args)
    except exc as err:
        for n in needles:
            assert n in str(err), f"{exc.__name__} lacks {n!r}: {err}"
        return
    raise AssertionError(f"{fn.__name__}{args} did not raise {exc.__name__}")


expect(ValueError, ["Dataset.steps(episode=999)"], ds.steps, 999)
expect(ValueError, ["camera=\"depth\"", "rgb"], ds.frames, 0, "depth")
expect(ValueError, ["not within"], ds.frames, 0, cams[0], 0, 10_000)
expect(ValueError, ["version=\"v9\""], ds.rewards, 0, "v9")
expect(ValueError, ["Dataset(path=...)"], hbl.Dataset, os.path.join(loose_dir, "episodes"))
print(f"{len(ids)} episodes read equal to the store, loose and compacted")
