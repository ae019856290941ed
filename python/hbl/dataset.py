"""`hbl.Dataset`: an hbl episode store read from Python.

Tables arrive as `pyarrow.Table`s through the Arrow C stream interface (the record batches
hbl decoded and checked against their SHA-256, no copy through Python objects); frames are
decoded by hbl in Rust into one numpy array. Readers take no lock and see committed episodes
only, loose and compacted alike.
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

    def __repr__(self) -> str:
        return f"<hbl.Dataset {self.path}: {len(self)} episodes of {self.spec['name']}>"


def _episode_id(episode) -> int:
    e = int(episode)
    if e < 0:
        raise ValueError(f"episode={episode}: episode ids are not negative")
    return e
