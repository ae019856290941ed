"""`hbl.Dataset`: an hbl episode store read from Python.

Tables arrive as `pyarrow.Table`s through the Arrow C stream interface (the record batches
hbl decoded and checked against their SHA-256, no copy through Python objects); frames are
decoded by hbl in Rust into one numpy array. Readers take no lock and see committed episodes
only, loose and compacted alike. `Dataset.sql` runs DuckDB over views of the committed step
and reward tables, which DuckDB reads from the Parquet files itself. `Dataset.reshape` stores
the rewards of a Python reward function as a new reward version, through hbl's own writer.
"""

from __future__ import annotations

import json
import os
from typing import NamedTuple

import numpy as np

from . import _hbl


class EpisodeSteps(NamedTuple):
    """One stored episode of `T` transitions, as `Dataset.reshape` hands it to a reward
    function: `obs[k]` is observation k (`T + 1` rows), `actions[k]` / `action_index[k]` the
    action executed from it, `rewards[k]` the stored reward of transition k -> k + 1."""

    episode_id: int
    seed: int
    obs: np.ndarray
    actions: np.ndarray
    action_index: np.ndarray
    rewards: np.ndarray
    terminated: bool
    truncated: bool
    success: bool


class Dataset:
    """An hbl dataset directory (what `hbl record --out DIR` writes), open for reading."""

    def __init__(self, path: str | os.PathLike, fetch: str = "all"):
        path = os.fspath(path)
        self._raw = _hbl.RawDataset(path, fetch)
        # An s3://bucket/prefix dataset (credentials and endpoint from AWS_*) is read from its
        # mirror in the cache ($HBL_CACHE_DIR, else ~/.cache/hbl; bound $HBL_CACHE_MAX_MB):
        # every file fetched here (fetch="all"), or each file when first read (fetch="lazy"),
        # `frames(episode, camera, start, stop)` then fetching only the part of the video those
        # frames need (their GOPs, by range requests, each 16 KiB or more checked against its
        # SHA-256). `sql` on a lazy mirror fetches every step table and that reward version's
        # tables first, never a video.
        self.url = path if path.startswith("s3://") else None
        self.path = os.fspath(self._raw.dir)
        self.manifest = json.loads(self._raw.manifest_json)

    @property
    def fetched(self) -> dict | None:
        """What a lazy mirror (`fetch="lazy"`) fetched so far: `file_requests`, `file_bytes`,
        `range_requests`, `range_bytes`; None for a directory or a whole mirror."""
        return self._raw.fetched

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
        `episode_id`, `step_index`, `reward`, aligned with the steps as stored: row k holds the
        reward of the transition k -> k + 1, the last row (the final observation) null."""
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

    def transitions(
        self,
        seed: int = 0,
        shuffle: bool = True,
        reward: str | None = None,
        action: str = "index",
        camera: str | None = None,
        episodes: list[int] | None = None,
    ) -> Transitions:
        """Every transition of the committed episodes (or of `episodes`) as a `Transitions`
        sequence of numpy tuples `(obs, action, reward, next_obs, terminated)`: the float32
        state before and after, the action taken (`action="index"`: its flat int64 index;
        `"vector"`: the float64 executed action), reward version `reward` (default: the live
        one) and whether the transition terminated the episode (a truncating one did not).
        With `camera`, each tuple also holds that camera's uint8 frames of both rows
        (`frame, next_frame`), decoded once here and kept in memory.

        It has `__len__` and `__getitem__` (so a `torch.utils.data.DataLoader` takes it as a
        map-style dataset, its sampler shuffling) and `__iter__`, which visits every transition
        once in an order drawn from `seed` and the number of iterations so far (`shuffle=False`:
        stored order). This package never imports torch."""
        if action not in ("index", "vector"):
            raise ValueError(f"Dataset.transitions(action={action!r}): must be 'index' or 'vector'")
        version = self.manifest["live_reward"] if reward is None else reward
        if version not in self.reward_versions:
            raise ValueError(
                f"Dataset.transitions(reward={version!r}): no such reward version "
                f"(this dataset has: {', '.join(self.reward_versions)})"
            )
        if camera is not None and camera not in self.cameras:
            raise ValueError(
                f"Dataset.transitions(camera={camera!r}): no such camera "
                f"(this dataset has: {', '.join(self.cameras) or 'none'})"
            )
        if int(seed) < 0:
            raise ValueError(f"Dataset.transitions(seed={seed}): seeds are not negative")
        ids = self.episode_ids() if episodes is None else [_episode_id(e) for e in episodes]
        return Transitions(self, ids, version, action, camera, int(seed), bool(shuffle))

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
        shard: unlike a glob over the directory, this reads a reward version under whatever
        name a shard lists it, never counts the leftovers of an interrupted `hbl store
        compact` twice, and gives their episode to the rows of reward tables written before
        format version 3 (which have no `episode_id` column). The files are not checked
        against their SHA-256 here, as hbl's own readers check them (`hbl store verify` does).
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
        if self.fetched is not None:
            # A lazy mirror: the tables the views read come first (checked), never a video.
            self._raw.fetch_tables(version)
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

    def reshape(
        self, name: str, fn, params: dict | None = None, force: bool = False, base: str | None = None
    ) -> dict:
        """Stores the rewards `fn` computes as reward version `name` of every committed episode:
        `hbl reshape` for any dataset, with a reward function of your own (for data recorded
        from Python, whose `gym:` environment hbl cannot recompute rewards for, or to try a
        shaping on an hbl dataset). `fn(steps)` gets one episode as an `EpisodeSteps` (numpy
        arrays: `obs` `[T + 1, state_dim]`, `actions` `[T, action_dim]`, `action_index` `[T]`,
        `rewards` `[T]` of reward version `base`, default the live one; and `episode_id`,
        `seed`, `terminated`, `truncated`, `success`) and returns its `T` rewards, one per
        transition, finite.

        The write is hbl's own: taken under the dataset's lock, crash-safe (each episode keeps
        its old reward tables or gains the complete new one), loose and compacted alike. The
        version is recorded in the manifest as function `python:<module>.<qualname>` with
        `params` (a JSON-serialisable dict naming what the function depends on; default `{}`).
        Running it again with the same rewards changes nothing; other rewards or other params
        under an existing name raise `ValueError` unless `force=True` (the live version is
        never replaced). Returns `{"episodes", "written", "unchanged"}`. An episode committed
        while `fn` runs is left without the version (`hbl store verify` names what lacks it).
        On an `s3://` dataset the version is written into its mirror under the mirror's lock and
        pushed as `hbl reshape s3://...` does (the new reward tables, then each commit record
        replaced only if unchanged since, the manifest last); `force=True` is refused there.
        """
        if not callable(fn):
            raise TypeError(f"Dataset.reshape(fn={fn!r}): fn must be callable")
        try:
            params_json = json.dumps({} if params is None else params, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(f"Dataset.reshape(params={params!r}): not JSON-serialisable: {e}") from e
        qualname = getattr(fn, "__qualname__", type(fn).__name__)
        function = f"python:{getattr(fn, '__module__', None) or '?'}.{qualname}"
        base = self.manifest["live_reward"] if base is None else base
        if base not in self.reward_versions:
            raise ValueError(
                f"Dataset.reshape(base={base!r}): no such reward version "
                f"(this dataset has: {', '.join(self.reward_versions)})"
            )
        computed = []
        rows = self.episodes().select(["episode_id", "seed", "terminated", "truncated", "success"])
        for row in rows.to_pylist():
            e = row["episode_id"]
            obs, actions, action_index, rewards = _episode_columns(self, e, base)
            ep = EpisodeSteps(
                episode_id=e,
                seed=row["seed"],
                obs=obs,
                actions=actions,
                action_index=action_index,
                rewards=rewards,
                terminated=bool(row["terminated"]),
                truncated=bool(row["truncated"]),
                success=bool(row["success"]),
            )
            out = np.asarray(fn(ep), dtype=np.float64)
            t = len(rewards)
            if out.shape != (t,):
                raise ValueError(
                    f"Dataset.reshape: fn returned shape {out.shape} for episode {e}, which has "
                    f"{t} transitions (one reward each: shape ({t},))"
                )
            # Non-finite rewards are refused by hbl's writer, naming the episode and step.
            computed.append((e, out.tolist()))
        episodes, written, unchanged = _hbl.write_reward_version(
            self.path, name, function, params_json, computed, force, self.url
        )
        self._raw = _hbl.RawDataset(self.path)
        self.manifest = json.loads(self._raw.manifest_json)
        return {"episodes": episodes, "written": written, "unchanged": unchanged}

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


class Transitions:
    """The transitions of some episodes of a dataset (see `Dataset.transitions`): a sequence of
    `(obs, action, reward, next_obs, terminated[, frame, next_frame])` numpy tuples. The
    columns are also attributes (`obs`, `actions`, `rewards`, `next_obs`, `terminated`,
    `episode_id`, `step_index`), one row per transition in stored order."""

    def __init__(self, ds: Dataset, ids: list[int], version: str, action: str, camera, seed: int, shuffle: bool):
        ended = {
            row["episode_id"]: row["terminated"]
            for row in ds.episodes().select(["episode_id", "terminated"]).to_pylist()
        }
        cols: dict[str, list] = {k: [] for k in ("obs", "next", "act", "rew", "term", "ep", "step")}
        self._frames: list[np.ndarray] = []
        self._frame_row: list[np.ndarray] = []
        d = ds.spec["state_dim"]
        for e in ids:
            if e not in ended:
                raise ValueError(f"Dataset.transitions(episodes): no committed episode {e} in {ds.path}")
            state, vectors, indices, rewards = _episode_columns(ds, e, version)
            n = len(rewards)
            cols["obs"].append(state[:-1])
            cols["next"].append(state[1:])
            cols["act"].append(indices if action == "index" else vectors)
            cols["rew"].append(rewards)
            term = np.zeros(n, dtype=bool)
            if n > 0:
                term[-1] = bool(ended[e])
            cols["term"].append(term)
            cols["ep"].append(np.full(n, e, dtype=np.uint64))
            cols["step"].append(np.arange(n, dtype=np.int64))
            if camera is not None:
                self._frame_row.append(np.full(n, len(self._frames), dtype=np.int64))
                self._frames.append(ds.frames(e, camera))
        empty_act = np.zeros((0,) if action == "index" else (0, len(ds.spec["action"]["dims"])))
        cat = lambda k, empty: np.concatenate(cols[k]) if cols[k] else empty  # noqa: E731
        self.obs = cat("obs", np.zeros((0, d), np.float32))
        self.next_obs = cat("next", np.zeros((0, d), np.float32))
        self.actions = cat("act", empty_act)
        self.rewards = cat("rew", np.zeros(0))
        self.terminated = cat("term", np.zeros(0, bool))
        self.episode_id = cat("ep", np.zeros(0, np.uint64))
        self.step_index = cat("step", np.zeros(0, np.int64))
        self._which = np.concatenate(self._frame_row) if self._frame_row else np.zeros(0, np.int64)
        self.camera = camera
        self.seed = seed
        self.shuffle = shuffle
        self._epoch = 0

    def __len__(self) -> int:
        return len(self.rewards)

    def __getitem__(self, i: int) -> tuple:
        n = len(self)
        i = int(i)
        if not -n <= i < n:
            raise IndexError(f"Transitions[{i}]: there are {n} transitions")
        i %= n
        out = (self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i], self.terminated[i])
        if self.camera is None:
            return out
        frames, k = self._frames[self._which[i]], self.step_index[i]
        return (*out, frames[k], frames[k + 1])

    def order(self, epoch: int) -> np.ndarray:
        """The indices iteration `epoch` (0, 1, ...) visits: a permutation drawn from
        `(seed, epoch)`, or stored order without shuffling."""
        if not self.shuffle:
            return np.arange(len(self))
        return np.random.default_rng([self.seed, epoch]).permutation(len(self))

    def __iter__(self):
        order = self.order(self._epoch)
        self._epoch += 1
        for i in order:
            yield self[i]

    def __repr__(self) -> str:
        return f"<hbl.Transitions: {len(self)} transitions>"


def _episode_columns(ds: Dataset, episode: int, version: str) -> tuple:
    """Episode `episode` of `T` transitions as stored, in numpy: observations `float32 [T + 1,
    state_dim]`, executed actions `float64 [T, action_dim]`, action indices `int64 [T]` and
    the rewards of reward version `version`, `float64 [T]`."""
    steps = ds.steps(episode)
    t = steps.num_rows - 1
    d = ds.spec["state_dim"]
    obs = steps.column("observation").combine_chunks().flatten().to_numpy().reshape(t + 1, d)
    actions = steps.column("action").slice(0, t).combine_chunks().flatten().to_numpy()
    indices = steps.column("action_index").slice(0, t).to_numpy().astype(np.int64)
    rewards = ds.rewards(episode, version).column("reward").slice(0, t).to_numpy().astype(np.float64)
    return obs, actions.reshape(t, -1).astype(np.float64), indices, rewards


def _ranged_view(name: str, rows: list, columns: str) -> str:
    """A DuckDB view over the files of `rows` keeping, of each file, the row ranges listed in
    the registered table `_hbl_<name>_ranges`."""
    files = sorted({r[0] for r in rows})
    listed = ", ".join("'" + f.replace("'", "''") + "'" for f in files)
    return (
        f"create view {name} as select {columns} "
        # By name: a reward table written before format version 3 has no episode_id column.
        f"from read_parquet([{listed}], filename = true, file_row_number = true, union_by_name = true) f "
        f"join _hbl_{name}_ranges r on f.filename = r.file "
        f"and f.file_row_number >= r.row_start and f.file_row_number < r.row_stop"
    )


def _episode_id(episode) -> int:
    e = int(episode)
    if e < 0:
        raise ValueError(f"episode={episode}: episode ids are not negative")
    return e
