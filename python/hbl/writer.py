"""Recording any Gymnasium environment into an hbl dataset: `spec_from_env`, `DatasetWriter`
(with its `Episode`s) and the `RecordEpisodes` wrapper.

Episodes go through hbl's own store writer (`hbl._hbl.RawDatasetWriter`, which is
`hbl::store::DatasetWriter`): the same checks, staging, video encoding (hbl's default codec,
H.264), SHA-256 checksums and atomic commit as `hbl record`, so `hbl store verify`, `hbl store
info`, `hbl export` and `hbl.Dataset` read the result like any dataset hbl recorded.

How a Gymnasium environment maps onto the store's `EnvSpec` (`spec_from_env`):

- observation: a `Box` of any shape (flattened, stored as float32), a `Discrete` (one value) or
  a `MultiDiscrete` (one value per entry); any other space (`Dict`, `Tuple`, `Text`, `Graph`,
  `Sequence`, ...) is refused, naming it;
- action: `Discrete(n, start)` is one action dimension of n bins whose executed values are
  `start .. start + n - 1`; `MultiDiscrete(nvec, start)` one such dimension per entry (the flat
  action index is mixed radix, first dimension most significant, as everywhere in hbl); a
  `Box` only with `action_bins=K`: the executed action is stored exactly and its index is the
  nearest of K bins per dimension over the space's (finite) bounds; other spaces are refused;
- the environment is named `gym:<id>`, with a sim-state record of one field, `gym_step` (the
  row's step index): the store needs a record, and a foreign environment has no state hbl
  could recompute a reward from;
- the live reward version is named `live` (function `gym:<id>/live`): the rewards the
  environment returned. `hbl reshape` cannot recompute rewards of a `gym:` environment (no
  reward function is registered for it) and refuses, naming the environment.

The step table holds T + 1 rows for T actions: row 0 is the observation after `reset`, row k
the observation reached by action k - 1, the last row the final observation (with no action).
`Episode.add_step(obs, action, reward, terminated, truncated, next_obs)` takes one transition
at a time and writes those rows: `obs` becomes row 0 on the first call and must equal the
previous call's `next_obs` afterwards.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _hbl

STEP_FIELD = "gym_step"
"""The sim-state field of a recorded foreign environment: the row's step index."""

LIVE_REWARD = "live"
"""The name of the reward version a recorded environment's own rewards are stored under."""

_U32_MAX = 2**32 - 1


def _space_name(space: spaces.Space) -> str:
    return f"{type(space).__name__} ({space})"


def _state_dim(space: spaces.Space, where: str) -> int:
    if isinstance(space, spaces.Box):
        return int(np.prod(space.shape, dtype=np.int64)) if space.shape else 1
    if isinstance(space, spaces.Discrete):
        return 1
    if isinstance(space, spaces.MultiDiscrete):
        return int(np.prod(space.shape, dtype=np.int64))
    raise ValueError(
        f"{where}: the observation space {_space_name(space)} is not supported: hbl stores a flat "
        "float32 state vector from a Box, Discrete or MultiDiscrete observation space"
    )


def _action_dims(space: spaces.Space, action_bins: int | None, where: str) -> list[dict]:
    if isinstance(space, spaces.Discrete):
        start, n = int(space.start), int(space.n)
        return [{"name": "action", "bins": n, "low": float(start), "high": float(start + n - 1)}]
    if isinstance(space, spaces.MultiDiscrete):
        nvec = np.asarray(space.nvec).reshape(-1)
        start = np.asarray(getattr(space, "start", np.zeros_like(nvec))).reshape(-1)
        return [
            {"name": f"action_{i}", "bins": int(n), "low": float(s), "high": float(s + n - 1)}
            for i, (n, s) in enumerate(zip(nvec, start))
        ]
    if isinstance(space, spaces.Box):
        if action_bins is None:
            raise ValueError(
                f"{where}: the action space {_space_name(space)} is continuous: hbl's actions are "
                "discrete bins; pass action_bins=K to store the executed action exactly with the "
                "nearest of K bins per dimension as its index"
            )
        if int(action_bins) < 1:
            raise ValueError(f"{where}(action_bins={action_bins}): must be at least 1")
        low, high = space.low.reshape(-1), space.high.reshape(-1)
        dims = []
        for i, (lo, hi) in enumerate(zip(low, high)):
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(
                    f"{where}: the action space {_space_name(space)} has the unbounded dimension "
                    f"{i} [{lo}, {hi}]: action bins need finite bounds"
                )
            dims.append({"name": f"action_{i}", "bins": int(action_bins), "low": float(lo), "high": float(hi)})
        return dims
    raise ValueError(
        f"{where}: the action space {_space_name(space)} is not supported: hbl's actions are "
        "Discrete, MultiDiscrete or (with action_bins) Box"
    )


def spec_from_env(
    env: gym.Env,
    *,
    name: str | None = None,
    action_bins: int | None = None,
    fps: float | None = None,
) -> dict:
    """The `EnvSpec` (as a dict) of a Gymnasium environment, for `DatasetWriter`.

    `name` defaults to `gym:<env.spec.id>` (`gym:<class name>` without a registered id);
    `action_bins` discretises a `Box` action space (refused without it); `fps` is the control
    rate (default: `env.metadata["render_fps"]`, else 30), which sets the step timestamps and
    the video frame rate. Raises ValueError naming any space hbl cannot store."""
    where = "spec_from_env"
    gym_spec = getattr(env, "spec", None)
    if name is None:
        env_id = gym_spec.id if gym_spec is not None else type(env.unwrapped).__name__
        name = f"gym:{env_id}"
    if fps is None:
        fps = (getattr(env, "metadata", None) or {}).get("render_fps") or 30
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        fps = math.nan
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"{where}(fps={fps!r}): must be a positive number of steps per second")
    max_steps = getattr(gym_spec, "max_episode_steps", None) if gym_spec is not None else None
    return {
        "name": name,
        "version": 1,
        "state_dim": _state_dim(env.observation_space, where),
        "state_names": [],
        "action": {"dims": _action_dims(env.action_space, action_bins, where)},
        "control_period_ns": max(1, round(1e9 / fps)),
        "max_steps": min(int(max_steps), _U32_MAX) if max_steps else _U32_MAX,
        "sim_state_fields": [{"name": STEP_FIELD, "dtype": "i32", "len": 1}],
    }


class DatasetWriter:
    """A new hbl dataset at `path` (a new or empty directory) that episodes of the environment
    `spec` (an `EnvSpec` dict, e.g. `spec_from_env(env)`) are recorded into.

    `cameras` maps camera names (`[a-z0-9_]+`) to `(height, width)`: each step then takes one
    `uint8 (height, width, 3)` RGB frame per camera, encoded by hbl's video writer (even sizes
    of 16 to 8192 pixels). Use it as a context manager, or `close()` it, to release the
    dataset's write lock."""

    def __init__(self, path: str | os.PathLike, spec: dict, cameras: dict[str, tuple[int, int]] | None = None):
        self.path = os.fspath(path)
        self.spec = dict(spec)
        self.cameras = {str(k): (int(h), int(w)) for k, (h, w) in (cameras or {}).items()}
        camera_specs = [
            {"name": name, "kind": "rgb", "width_px": w, "height_px": h}
            for name, (h, w) in self.cameras.items()
        ]
        self._raw = _hbl.RawDatasetWriter(
            self.path, json.dumps(self.spec), json.dumps(camera_specs), LIVE_REWARD
        )
        self.manifest = json.loads(self._raw.manifest_json)
        self.spec = self.manifest["env"]
        self._auto_sim_state = [f["name"] for f in self.spec["sim_state_fields"]] == [STEP_FIELD]

    def episode(self, seed: int = 0, policy: str = "unknown") -> Episode:
        """Begins an episode (the next free id), recorded with `seed` by `policy` (both stored
        in the episode table). Use it as `with writer.episode(...) as ep:`: the episode is
        committed when the block ends after a terminated or truncated step, and discarded
        (nothing committed) when the block raises."""
        if not 0 <= int(seed) < 2**64:
            raise ValueError(f"DatasetWriter.episode(seed={seed}): must be in 0..2**64")
        return Episode(self, self._raw.begin_episode(int(seed), str(policy)))

    def close(self) -> None:
        """Releases the dataset (its lock goes once no episode is in flight)."""
        self._raw.close()

    @property
    def closed(self) -> bool:
        return self._raw.closed

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<hbl.DatasetWriter {self.path}: {self.spec['name']}>"


class Episode:
    """One episode being recorded (from `DatasetWriter.episode`)."""

    def __init__(self, writer: DatasetWriter, raw):
        self._writer = writer
        self._raw = raw
        self._spec = writer.spec
        self._dims = writer.spec["action"]["dims"]
        self._rows = 0
        self._last_obs: np.ndarray | None = None
        self.ended = False
        self.success = False
        """Stored in the episode table at commit (set it before the `with` block ends)."""

    @property
    def id(self) -> int:
        """The episode's id in the dataset."""
        return self._raw.id

    def __len__(self) -> int:
        """Transitions (actions) written so far."""
        return max(0, self._rows - 1)

    def add_step(
        self,
        obs,
        action,
        reward: float,
        terminated: bool,
        truncated: bool,
        next_obs,
        *,
        frame=None,
        next_frame=None,
        sim_state=None,
        next_sim_state=None,
    ) -> None:
        """Writes one transition: `action` taken from `obs`, its `reward`, and `next_obs` reached.

        On the first call `obs` (with `frame`, its camera frames) becomes the episode's first
        row; afterwards `obs` must equal the previous `next_obs` (and `frame` is not read).
        `action` is the Gymnasium action: an int (or ints, one per dimension) for a
        Discrete/MultiDiscrete space, a float array for a Box space recorded with bins.
        Frames are a `uint8 (H, W, 3)` array for a single camera or a dict camera -> array.
        `sim_state`/`next_sim_state` (flat lists in the spec's field order) are needed only
        for a spec whose record is not `spec_from_env`'s `gym_step`."""
        where = "episode.add_step"
        if self.ended:
            raise RuntimeError(f"{where}: the episode already ended (terminated or truncated)")
        obs_v = self._observation(obs, "obs")
        next_v = self._observation(next_obs, "next_obs")
        index, executed = self._action(action)
        reward = float(reward)
        if self._rows == 0:
            self._raw.reset(obs_v.tolist(), self._sim_state(sim_state, 0, "sim_state"), self._frames(frame, "frame"))
            self._rows = 1
            self._last_obs = obs_v
        elif not np.array_equal(obs_v, self._last_obs):
            raise ValueError(
                f"{where}(obs): differs from the previous step's next_obs (an episode's "
                "transitions must follow one another)"
            )
        self._raw.step(
            index,
            executed,
            reward,
            next_v.tolist(),
            self._sim_state(next_sim_state, self._rows, "next_sim_state"),
            self._frames(next_frame, "next_frame"),
            bool(terminated),
            bool(truncated),
        )
        self._rows += 1
        self._last_obs = next_v
        self.ended = bool(terminated) or bool(truncated)

    def commit(self, success: bool | None = None) -> int:
        """Commits the episode atomically (it must have terminated or truncated); returns its
        id. `with` blocks call it."""
        if not self.ended:
            n = len(self)
            self.abort()
            raise RuntimeError(
                f"episode.commit: the episode ended after {n} steps without terminating or "
                "truncating; it was discarded"
            )
        return self._raw.commit(bool(self.success if success is None else success))

    def abort(self) -> None:
        """Discards the episode: nothing of it is committed. Idempotent."""
        self._raw.abort()

    def __enter__(self) -> Episode:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        if not self._raw.done:
            self.commit()

    def _observation(self, obs, name: str) -> np.ndarray:
        v = np.asarray(obs, dtype=np.float32).reshape(-1)
        if v.size != self._spec["state_dim"]:
            raise ValueError(
                f"episode.add_step({name}): has {v.size} values (shape {np.shape(obs)}), the "
                f"spec's state_dim is {self._spec['state_dim']}"
            )
        return v

    def _action(self, action) -> tuple[int, list[float]]:
        a = np.asarray(action)
        dims = self._dims
        if a.size != len(dims):
            raise ValueError(
                f"episode.add_step(action={action!r}): has {a.size} values, the spec has "
                f"{len(dims)} action dimensions"
            )
        a = a.reshape(-1)
        bins = []
        if np.issubdtype(a.dtype, np.integer) or a.dtype == np.bool_:
            executed = [float(v) for v in a]
            for i, (v, d) in enumerate(zip(a, dims)):
                k = int(v) - int(round(d["low"]))
                if not 0 <= k < d["bins"]:
                    raise ValueError(
                        f"episode.add_step(action={action!r}): dimension {i} ({d['name']}) value "
                        f"{int(v)} is outside {int(d['low'])}..{int(d['low']) + d['bins'] - 1}"
                    )
                bins.append(k)
        elif np.issubdtype(a.dtype, np.floating):
            executed = [float(v) for v in a]
            for d, v in zip(dims, executed):
                if not math.isfinite(v):
                    raise ValueError(f"episode.add_step(action={action!r}): is not finite")
                bins.append(_nearest_bin(d, v))
        else:
            raise ValueError(f"episode.add_step(action={action!r}): not a number (dtype {a.dtype})")
        index = 0
        for k, d in zip(bins, dims):
            index = index * d["bins"] + k
        return index, executed

    def _sim_state(self, given, row: int, name: str) -> list[float]:
        if given is not None:
            return [float(v) for v in np.asarray(given, dtype=np.float64).reshape(-1)]
        if self._writer._auto_sim_state:
            return [float(row)]
        raise ValueError(
            f"episode.add_step({name}): the spec's sim-state record "
            f"({', '.join(f['name'] for f in self._spec['sim_state_fields'])}) must be given"
        )

    def _frames(self, frame, name: str) -> list[bytes]:
        cameras = self._writer.cameras
        if not cameras:
            if frame is not None:
                raise ValueError(f"episode.add_step({name}): the dataset has no camera")
            return []
        if frame is None:
            raise ValueError(
                f"episode.add_step({name}): the dataset's cameras ({', '.join(cameras)}) need a frame each"
            )
        if not isinstance(frame, dict):
            if len(cameras) != 1:
                raise ValueError(
                    f"episode.add_step({name}): give a dict camera -> frame for the cameras {', '.join(cameras)}"
                )
            frame = {next(iter(cameras)): frame}
        if set(frame) != set(cameras):
            raise ValueError(
                f"episode.add_step({name}): frames for {sorted(frame)}, the cameras are {sorted(cameras)}"
            )
        out = []
        for cam, (h, w) in cameras.items():
            f = np.asarray(frame[cam])
            if f.shape != (h, w, 3) or f.dtype != np.uint8:
                raise ValueError(
                    f"episode.add_step({name}): camera {cam}'s frame is {f.dtype} {f.shape}, "
                    f"expected uint8 {(h, w, 3)}"
                )
            out.append(np.ascontiguousarray(f).tobytes())
        return out


def _nearest_bin(d: dict, value: float) -> int:
    """hbl's `ActionDim::nearest_bin`: the nearest bin (ties to the lower one), clamped."""
    bins, low, high = d["bins"], d["low"], d["high"]
    if bins <= 1 or high == low:
        return 0
    t = min(1.0, max(0.0, (value - low) / (high - low)))
    return min(int(np.round(t * (bins - 1))), bins - 1)


class RecordEpisodes(gym.Wrapper):
    """A Gymnasium wrapper that records every episode of `env` into a new hbl dataset at
    `path`: `reset` begins an episode, each `step` writes a transition, and the step that
    terminates or truncates commits it. An episode cut short — by another `reset`, `close()`,
    or an exception in the environment or the writer — is discarded.

    With `camera="rgb"` (a camera name) each row also stores `env.render()`, which must return
    a `uint8 (H, W, 3)` array (make the environment with `render_mode="rgb_array"`); the
    camera's size is that of the first frame. `policy` is stored with every episode; its
    seed is the `seed` given to `reset` (0 when none was). `spec` overrides `spec_from_env(env,
    action_bins=...)`. The dataset is created at the first `reset` and closed by `close()`."""

    def __init__(
        self,
        env: gym.Env,
        path: str | os.PathLike,
        *,
        camera: str | None = None,
        policy: str = "unknown",
        action_bins: int | None = None,
        spec: dict | None = None,
    ):
        super().__init__(env)
        self.path = os.fspath(path)
        self.camera = camera
        self.policy = policy
        self._spec = spec if spec is not None else spec_from_env(env, action_bins=action_bins)
        self.writer: DatasetWriter | None = None
        self._episode: Episode | None = None
        self._obs = None
        self._frame = None
        self.committed: list[int] = []
        """Ids of the episodes committed so far, in order."""

    def _render(self):
        if self.camera is None:
            return None
        frame = self.env.render()
        if frame is None:
            raise ValueError(
                f"RecordEpisodes(camera={self.camera!r}): env.render() returned None; make the "
                "environment with render_mode='rgb_array'"
            )
        return np.asarray(frame)

    def _discard(self) -> None:
        if self._episode is not None:
            self._episode.abort()
            self._episode = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._discard()
        obs, info = self.env.reset(seed=seed, options=options)
        frame = self._render()
        if self.writer is None:
            cameras = None
            if self.camera is not None:
                if frame.ndim != 3 or frame.shape[2] != 3:
                    raise ValueError(
                        f"RecordEpisodes(camera={self.camera!r}): env.render() gave shape "
                        f"{frame.shape}, expected (H, W, 3) RGB"
                    )
                cameras = {self.camera: frame.shape[:2]}
            self.writer = DatasetWriter(self.path, self._spec, cameras=cameras)
        self._episode = self.writer.episode(seed=0 if seed is None else seed, policy=self.policy)
        self._obs, self._frame = obs, frame
        return obs, info

    def step(self, action):
        if self._episode is None:
            raise RuntimeError("RecordEpisodes.step: call reset first (or again after the episode ended)")
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
            frame = self._render()
            self._episode.add_step(
                self._obs, action, reward, terminated, truncated, obs,
                frame=self._frame, next_frame=frame,
            )
            if terminated or truncated:
                success = info.get("is_success", info.get("success", False))
                self.committed.append(self._episode.commit(bool(success)))
                self._episode = None
        except BaseException:
            self._discard()
            raise
        self._obs, self._frame = obs, frame
        return obs, reward, terminated, truncated, info

    def close(self):
        self._discard()
        if self.writer is not None:
            self.writer.close()
        return super().close()
