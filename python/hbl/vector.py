"""`hbl.make_vec` and `HblVectorEnv`: N copies of one of hbl's environments as a
`gymnasium.vector.VectorEnv`, stepped in Rust across threads without the GIL.

Batches are numpy arrays, as `gymnasium.vector` defines them: observations `[n, state_dim]`
float32 (obs="state"), `[n, h, w, c]` uint8 (obs="image") or a dict of both (obs="mixed");
rewards float64 `[n]`; terminated and truncated bool `[n]`; actions int64 `[n]` (the
`MultiDiscrete` of `batch_space(Discrete(n_actions), n)`).

Autoreset is Gymnasium 1.x's default, `AutoresetMode.NEXT_STEP` (in `metadata`): the step after
a sub-environment's episode ended ignores its action, resets it to the next episode of its run
and returns that episode's first observation with reward 0, terminated and truncated False.

Seeding is `SyncVectorEnv`'s over `hbl.make`: `reset(seed=s)` gives sub-environment `i` run
seed `s + i` (a list gives each its own; None keeps a sub-environment's run going), so
sub-environment `i` plays episodes 0, 1, … of `hbl env run --seed s+i`, episode `k` reset
with `hbl.episode_seed(s + i, k)`. Results depend on the seeds only, whatever the number of
threads (`RAYON_NUM_THREADS`).

`info` is kept light, arrays only, each with its Gymnasium mask (`_success`, …; always all
True): `success` (bool: the task is solved in the state reached), `step_index` (int64: steps
since the sub-environment's reset, 0 on a reset) and `episode_index` (int64: the episode `k`
of its run). The simulator-state record and the executed action, which `hbl.make`'s infos
carry, are not batched; `episode_of(i)` gives a sub-environment's run seed and episode.
"""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from . import _hbl
from .env import _U64, gym_id, n_actions, observation_space


class HblVectorEnv(gym.vector.VectorEnv):
    """`num_envs` copies of a built-in hbl environment (build it with `hbl.make_vec`)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"]}

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        obs: str = "state",
        size: int = 64,
        cameras: str = "mono",
        reward: str = "v1",
        render_mode: str | None = None,
        step_mm: float = 1.0,
        sim_latency_ms: int = 0,
        reset_latency_ms: int = 0,
        copy: bool = True,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"make_vec(num_envs={num_envs!r}): needs an integer of at least 1")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"make_vec(render_mode=...): {render_mode!r} is not one of {self.metadata['render_modes']}"
            )
        self._raw = _hbl.RawVecEnv(
            env_id,
            int(num_envs),
            obs=obs,
            size=size,
            cameras=cameras,
            reward=reward,
            step_mm=step_mm,
            sim_latency_ms=sim_latency_ms,
            reset_latency_ms=reset_latency_ms,
        )
        self.env_id = env_id
        self.num_envs = int(num_envs)
        self.obs_mode = self._raw.mode
        self.render_mode = render_mode
        self.copy = copy
        self.hbl_spec = json.loads(self._raw.spec_json)
        self.cameras = json.loads(self._raw.cameras_json)
        self.metadata = {**HblVectorEnv.metadata, "render_fps": 1e9 / self.hbl_spec["control_period_ns"]}
        self.single_action_space = spaces.Discrete(n_actions(self.hbl_spec))
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = observation_space(
            self.hbl_spec, self.cameras, self.obs_mode, self._raw.image_channels
        )
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._bind()
        self._seeded = np.zeros(self.num_envs, dtype=bool)

    def _bind(self) -> None:
        n = self.num_envs
        space = self.single_observation_space
        state_space = space["state"] if self.obs_mode == "mixed" else space
        image_space = space["image"] if self.obs_mode == "mixed" else space
        self._state = (
            None if self.obs_mode == "image" else np.zeros((n, *state_space.shape), np.float32)
        )
        self._image = (
            None if self.obs_mode == "state" else np.zeros((n, *image_space.shape), np.uint8)
        )
        self._reward = np.zeros(n, np.float64)
        self._terminated = np.zeros(n, np.bool_)
        self._truncated = np.zeros(n, np.bool_)
        self._success = np.zeros(n, np.bool_)
        self._step_index = np.zeros(n, np.int64)
        self._episode = np.zeros(n, np.int64)
        self._mask = np.ones(n, np.bool_)
        self._mask.flags.writeable = False
        # Rust writes bools as 0/1 bytes through uint8 views of the bool arrays.
        self._raw.bind_outputs(
            self._state,
            self._image,
            self._reward,
            self._terminated.view(np.uint8),
            self._truncated.view(np.uint8),
            self._success.view(np.uint8),
            self._step_index,
            self._episode,
        )

    def _observations(self):
        copy = self.copy
        if self.obs_mode == "state":
            return self._state.copy() if copy else self._state
        if self.obs_mode == "image":
            return self._image.copy() if copy else self._image
        if copy:
            return {"image": self._image.copy(), "state": self._state.copy()}
        return {"image": self._image, "state": self._state}

    def _info(self) -> dict[str, Any]:
        mask = self._mask
        return {
            "success": self._success.copy(),
            "_success": mask,
            "step_index": self._step_index.copy(),
            "_step_index": mask,
            "episode_index": self._episode.copy(),
            "_episode_index": mask,
        }

    def _checked_seeds(self, seed) -> list[int | None]:
        n = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            s = int(seed)
            if not 0 <= s or s + n > _U64:
                raise ValueError(f"reset(seed=...): {seed} + {n} environments is not in 0..2**64")
            seeds = [s + i for i in range(n)]
        elif isinstance(seed, (list, tuple)) and len(seed) == n:
            seeds = []
            for i, s in enumerate(seed):
                if s is not None and (isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= s < _U64):
                    raise ValueError(f"reset(seed=...): seed[{i}] = {s!r} is not None or in 0..2**64")
                seeds.append(None if s is None else int(s))
        else:
            raise ValueError(
                f"reset(seed=...): {seed!r} is not None, an int or a list of {n} ints or Nones"
            )
        return seeds

    def _drawn_seeds(self, seeds: list[int | None]) -> list[int | None]:
        # A sub-environment never seeded draws its run seed from the vector's np_random, as
        # hbl.make draws it from its own.
        for i in range(self.num_envs):
            if seeds[i] is None and not self._seeded[i]:
                seeds[i] = int(self.np_random.integers(0, 2**63))
        return seeds

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Resets every sub-environment; see the module's doc for `seed`. `options` must be
        empty (hbl's environments take none)."""
        if options:
            raise ValueError(f"reset(options=...): hbl environments take no reset options, got {sorted(options)}")
        explicit = self._checked_seeds(seed)
        super().reset(seed=int(seed) if isinstance(seed, (int, np.integer)) else None)
        seeds = self._drawn_seeds(explicit)
        self._raw.reset(seeds)
        self._seeded[:] = True
        return self._observations(), self._info()

    def step(self, actions):
        """Steps every sub-environment with its action (an int array of shape `(num_envs,)`); a
        sub-environment whose episode ended at the last step is reset instead."""
        if type(actions) is not np.ndarray or actions.dtype != np.int64:
            a = np.asarray(actions)
            if a.dtype.kind not in "iu":
                raise ValueError(f"step(actions=...): needs integer actions, got dtype {a.dtype}")
            actions = a.astype(np.int64)
        self._raw.step(actions)
        return (
            self._observations(),
            self._reward.copy(),
            self._terminated.copy(),
            self._truncated.copy(),
            self._info(),
        )

    def episode_of(self, index: int) -> tuple[int, int]:
        """The run seed and episode index `k` of sub-environment `index`: its episode is reset
        with `hbl.episode_seed(run_seed, k)`, episode `k` of `hbl env run --seed run_seed`."""
        return self._raw.episode_of(index)

    def render(self):
        """Each sub-environment's current state drawn by its first camera: a tuple of `(h, w, 3)`
        uint8 frames (Gymnasium's vector `render`), or None without `render_mode`."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() without a render_mode: make the environment with render_mode='rgb_array'"
            )
            return None
        cam = self.cameras[0]
        shape = (cam["height_px"], cam["width_px"], 3)
        return tuple(
            np.frombuffer(self._raw.render(i), dtype=np.uint8).reshape(shape)
            for i in range(self.num_envs)
        )

    def __repr__(self) -> str:
        return f"<HblVectorEnv {self.env_id} obs={self.obs_mode} num_envs={self.num_envs}>"


def make_vec(env_id: str, num_envs: int = 1, obs: str = "state", **kwargs) -> HblVectorEnv:
    """Builds `num_envs` copies of an hbl environment as a `gymnasium.vector.VectorEnv`.

    `env_id`, `obs` and the keyword arguments as `hbl.make`'s (`size`, `cameras`, `reward`,
    `render_mode`, `step_mm`, `sim_latency_ms`, `reset_latency_ms`), plus `copy` (default True:
    each call returns fresh observation arrays; False returns the same arrays, overwritten by
    the next call).
    """
    env = HblVectorEnv(env_id, num_envs, obs=obs, **kwargs)
    env.spec = gym.envs.registration.EnvSpec(
        id=gym_id(env_id, env.hbl_spec["version"]),
        entry_point="hbl.env:HblEnv",
        vector_entry_point="hbl.vector:HblVectorEnv",
        kwargs={"env_id": env_id, "obs": obs, **kwargs},
    )
    return env
