"""`hbl.Dataset`: an hbl episode store read from Python.

Tables arrive as `pyarrow.Table`s through the Arrow C stream interface (the record batches
hbl decoded and checked against their SHA-256, no copy through Python objects); frames are
decoded by hbl in Rust into one numpy array. Readers take no lock and see committed episodes
only, loose and compacted alike. `Dataset.sql` runs DuckDB over views of the committed step
and reward tables, which DuckDB reads from the Parquet files itself.
"""

from __future__ import annotations

import json
import os

import numpy as np

from . import _hbl


class Dataset:
    """An hbl dataset directory (what `hbl record --out DIR` writes), open for reading."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self._raw = _hbl.RawDataset(self.path)
        self.manifest = json.loads(self._raw.manifest_json)

    @property
    def spec(self) -> dict:
        """The environment's `EnvSpec` (spaces, control period, sim-state fields)."""
        return self.manifest["env"]

    @property
    def cameras(self) -> list[str]:
        """The names of the stored camera streams."""
        return [c["name"] for c in self.manifest["cameras"]]

    @property
    def reward_versions(self) -> list[str]:
        return [v["name"] for v in self.manifest["reward_versions"]]

    def episode_ids(self) -> list[int]:
        """Committed episode ids, ascending (ids are stable: never renumbered or reused)."""
        return self._raw.episode_ids()

    def __len__(self) -> int:
        return len(self._raw.episode_ids())

    def episodes(self):
        """The episode table (`pyarrow.Table`): id, env, seed, policy, length, ending, success,
        `return_<version>` per reward version, `frames_<camera>` per camera, shard."""
        import pyarrow as pa

        return pa.table(self._raw.episodes())

    def steps(self, episode: int):
        """The step table of `episode` (`pyarrow.Table`, `length + 1` rows, as stored)."""
        import pyarrow as pa

        return pa.table(self._raw.steps(_episode_id(episode)))

    def rewards(self, episode: int, version: str | None = None):
        """Reward version `version` (default: the live one) of `episode` as a `pyarrow.Table` of
        `step_index`, `reward`, aligned with the steps as stored: row k holds the reward of the
        transition k -> k + 1, the last row (the final observation) null."""
        import pyarrow as pa

        version = self.manifest["live_reward"] if version is None else version
        return pa.table(self._raw.rewards(_episode_id(episode), version))

    def frames(self, episode: int, camera: str | None = None, start: int = 0, stop: int | None = None):
        """Frames `start..stop` (default all `length + 1`) of `camera` (default: the first) of
        `episode`, decoded: `uint8 [n, h, w, 3]` RGB, or `float32 [n, h, w]` millimetres for a
        depth camera."""
        camera = self.cameras[0] if camera is None else camera
        if start < 0 or (stop is not None and stop < 0):
            raise ValueError(f"Dataset.frames(start={start}, stop={stop}): frame numbers are not negative")
        pixels, n, h, w, channels, dtype = self._raw.frames(_episode_id(episode), camera, start, stop)
        shape = (n, h, w, channels) if dtype == "uint8" else (n, h, w)
        return np.frombuffer(pixels, dtype=dtype).reshape(shape)

    def sql(self, query: str, reward: str | None = None):
        """Runs SQL `query` with DuckDB (in a connection of its own, in memory) over this
        dataset's committed tables and returns the result as a `pyarrow.Table` (None for a
        statement that returns no rows). The query sees three views:

        - `episodes`: the episode table (as `episodes()`);
        - `steps`: every step row of every committed episode (the stored columns, `episode_id`
          and `step_index` included);
        - `rewards`: `episode_id`, `step_index`, `reward` of reward version `reward` (default:
          the live one), aligned with the steps (the last row of an episode null); episodes
          that lack the version have no rows.

        DuckDB reads the Parquet files itself (lazily, only the columns and rows the query
        needs), from where each episode's commit record says its tables are, loose or in a
        shard: unlike a glob over the directory, this gives reward rows their episode, reads
        a reward version under whatever name a shard lists it, and never counts the leftovers
        of an interrupted `hbl store compact` twice. The files are not checked against their
        SHA-256 here, as hbl's own readers check them (`hbl store verify` does).
        """
        try:
            import duckdb
        except ImportError as e:
            raise ImportError("Dataset.sql needs DuckDB: pip install duckdb") from e
        import pyarrow as pa

        version = self.manifest["live_reward"] if reward is None else reward
        if version not in self.reward_versions:
            raise ValueError(
                f"Dataset.sql(reward={version!r}): no such reward version "
                f"(this dataset has: {', '.join(self.reward_versions)})"
            )
        episodes = self.episodes()
        ranges = self._table_ranges(episodes, version)
        if not ranges["steps"]:
            raise ValueError(f"Dataset.sql: {self.path} has no committed episode")
        con = duckdb.connect()
        con.register("episodes", episodes)
        for kind, rows in ranges.items():
            con.register(
                f"_hbl_{kind}_ranges",
                pa.table(
                    {
                        "file": [r[0] for r in rows],
                        "episode_id": pa.array([r[1] for r in rows], pa.uint64()),
                        "row_start": pa.array([r[2] for r in rows], pa.int64()),
                        "row_stop": pa.array([r[3] for r in rows], pa.int64()),
                    }
                ),
            )
        con.execute(_ranged_view("steps", ranges["steps"], "f.* exclude (filename, file_row_number)"))
        if ranges["rewards"]:
            con.execute(
                _ranged_view("rewards", ranges["rewards"], "r.episode_id, f.step_index, f.reward")
            )
        else:
            con.execute(
                "create view rewards as select null::ubigint as episode_id, "
                "null::uinteger as step_index, null::double as reward where false"
            )
        result = con.sql(query)
        if result is None:  # a statement, not a query
            return None
        return result.to_arrow_table() if hasattr(result, "to_arrow_table") else result.arrow()

    def _table_ranges(self, episodes, version: str) -> dict[str, list]:
        """Per committed episode, where its step rows and its `version` reward rows are:
        (absolute file, episode id, first row, end row) for `steps` and `rewards`."""
        root = os.path.abspath(self.path)
        shards: dict[str, tuple[dict, dict]] = {}
        out: dict[str, list] = {"steps": [], "rewards": []}
        for row in episodes.select(["episode_id", "length", "shard", f"return_{version}"]).to_pylist():
            e, shard = row["episode_id"], row["shard"]
            if shard is None:
                directory = os.path.join(root, "episodes", f"ep-{e:012d}")
                start, stop = 0, row["length"] + 1
                reward_file = f"reward-{version}.parquet"
            else:
                if shard not in shards:
                    with open(os.path.join(root, "shards", shard, "shard.json")) as f:
                        manifest = json.load(f)
                    members = {m["episode_id"]: m for m in manifest["episodes"]}
                    shards[shard] = (manifest, members)
                manifest, members = shards[shard]
                member = members.get(e)
                if member is None:
                    raise _hbl.HblError(
                        f"Dataset.sql: episode {e}'s commit record points at {shard}, whose "
                        f"shard.json does not list it: {root}"
                    )
                directory = os.path.join(root, "shards", shard)
                start, stop = member["row_offset"], member["row_offset"] + member["rows"]
                reward_file = manifest["rewards"].get(version, {}).get("file")
            out["steps"].append((os.path.join(directory, "steps.parquet"), e, start, stop))
            if row[f"return_{version}"] is not None and reward_file is not None:
                out["rewards"].append((os.path.join(directory, reward_file), e, start, stop))
        return out

    def __repr__(self) -> str:
        return f"<hbl.Dataset {self.path}: {len(self)} episodes of {self.spec['name']}>"


def _ranged_view(name: str, rows: list, columns: str) -> str:
    """A DuckDB view over the files of `rows` keeping, of each file, the row ranges listed in
    the registered table `_hbl_<name>_ranges`."""
    files = sorted({r[0] for r in rows})
    listed = ", ".join("'" + f.replace("'", "''") + "'" for f in files)
    return (
        f"create view {name} as select {columns} "
        f"from read_parquet([{listed}], filename = true, file_row_number = true) f "
        f"join _hbl_{name}_ranges r on f.filename = r.file "
        f"and f.file_row_number >= r.row_start and f.file_row_number < r.row_stop"
    )


def _episode_id(episode) -> int:
    e = int(episode)
    if e < 0:
        raise ValueError(f"episode={episode}: episode ids are not negative")
    return e
