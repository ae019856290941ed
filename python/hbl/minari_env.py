"""`hbl.minari_env:make`, the entry point of the env spec that `hbl export --format minari`
writes, so that Minari's `dataset.recover_environment()` builds the environment the episodes
were recorded in, with the export's own spaces rather than `hbl.make`'s:

- actions are a float64 `Box` of the executed values (one per action dimension, over its
  range), as the export stores them; `step` takes each dimension's nearest bin (as hbl's
  `ActionDim::nearest_bin` does) and steps the flat discrete action they make;
- observations are what the export's `--observations` said: the float32 state vector
  (`state`), one RGB camera's `(h, w, 3)` uint8 frame (`image`), or a `Dict` of `state` and
  each exported camera by name (`dict`), the cameras rendered live at the dataset's size.

The env spec's kwargs say which: `env` (hbl's name), `observations`, `reward` (the reward
version the export carries; the environment computes it live, so it must be one that hbl
computes live), `cameras` (the exported camera names), `size` (their side in px) and, for a
surgery environment, `step_mm` (its step size: the range of the translation actions). Exports
made before this module existed name the entry point `hbl.gym:make`, which never did: export
them again.

`reset(seed=S)` starts episode 0 of run seed S, as `hbl.make`'s environments do;
`reset(options={"episode_seed": E})` resets the simulator with seed E itself, the `seed` of
an exported episode's metadata, so a stored episode can be replayed step for step.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .env import HblEnv


class MinariEnv(gym.Env):
    """An hbl environment with the spaces of a Minari export (build it with `make`)."""

    metadata = HblEnv.metadata

    def __init__(
        self,
        env: str,
        observations: str = "state",
        reward: str = "v1",
        cameras: list[str] | None = None,
        size: int = 64,
        step_mm: float = 1.0,
        render_mode: str | None = None,
    ):
        if observations not in ("state", "image", "dict"):
            raise ValueError(
                f"make(observations=...): {observations!r} is not state, image or dict "
                "(an export of a dataset hbl imported from Minari keeps its source's env spec)"
            )
        cameras = list(cameras or [])
        if observations == "image" and len(cameras) != 1:
            raise ValueError(f"make(observations='image') needs one camera, got {cameras!r}")
        inner = HblEnv(
            env, obs="state", size=size, reward=reward, step_mm=step_mm, render_mode=render_mode
        )
        self._env = inner
        self.render_mode = render_mode
        self.metadata = inner.metadata
        self.hbl_spec = inner.hbl_spec
        known = {c["name"]: c for c in inner.cameras}
        for name in cameras:
            spec = known.get(name)
            if spec is None or spec["kind"] != "rgb":
                rgb = ", ".join(n for n, c in known.items() if c["kind"] == "rgb")
                raise ValueError(f"make(cameras=...): {env} has no RGB camera {name!r} (it has: {rgb})")
        self._mode = observations
        self._cameras = cameras
        dims = inner.hbl_spec["action"]["dims"]
        self.action_space = spaces.Box(
            low=np.array([d["low"] for d in dims], dtype=np.float64),
            high=np.array([d["high"] for d in dims], dtype=np.float64),
            dtype=np.float64,
        )
        image = {
            name: spaces.Box(
                low=0,
                high=255,
                shape=(known[name]["height_px"], known[name]["width_px"], 3),
                dtype=np.uint8,
            )
            for name in cameras
        }
        if observations == "state":
            self.observation_space = inner.observation_space
        elif observations == "image":
            self.observation_space = image[cameras[0]]
        else:
            # Gymnasium sorts a Dict's keys, as the export's layout does.
            self.observation_space = spaces.Dict({"state": inner.observation_space, **image})

    def _observation(self, state: np.ndarray):
        if self._mode == "state":
            return state
        frames = {name: self._env.render_camera(name) for name in self._cameras}
        if self._mode == "image":
            return frames[self._cameras[0]]
        return {"state": state, **frames}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, info = self._env.reset(seed=seed, options=options)
        return self._observation(obs), info

    def step(self, action):
        if not self.action_space.contains(np.asarray(action, dtype=np.float64)):
            raise ValueError(f"step(action=...): {action!r} is not in {self.action_space}")
        # hbl's own rule for a value's bin (`ActionDim::nearest_bin`), in Rust.
        index = self._env._raw.action_index([float(v) for v in np.asarray(action).reshape(-1)])
        obs, reward, terminated, truncated, info = self._env.step(index)
        return self._observation(obs), reward, terminated, truncated, info

    def render(self):
        return self._env.render()

    def close(self):
        self._env.close()
        super().close()


def make(
    env: str,
    observations: str = "state",
    reward: str = "v1",
    cameras: list[str] | None = None,
    size: int = 64,
    **kwargs,
) -> MinariEnv:
    """The environment of an hbl Minari export, with its spaces (see the module's text)."""
    return MinariEnv(env, observations=observations, reward=reward, cameras=cameras, size=size, **kwargs)
