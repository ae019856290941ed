"""`hbl.make` and `HblEnv`: one of hbl's registered environments as a `gymnasium.Env`.

Spaces come from the environment's `EnvSpec`: the action space is `Discrete(n_actions)` (the
flat index of hbl's discrete action bins); the observation space is a float32 `Box` of
`state_dim` values (obs="state"), a uint8 `Box` of `(size, size, channels)` pixels
(obs="image"; 3 channels mono, 6 stereo, 4 mono+depth), or a `Dict` of both (obs="mixed").

Seeding follows `hbl env run`: `reset(seed=S)` starts episode 0 of run seed S, and every
`reset()` after it the next episode of that run, each simulator reset with
`hbl.episode_seed(S, k)` (in `info["episode_seed"]`); a first `reset()` without a seed draws
the run seed from `self.np_random`. `reset(options={"episode_seed": E})` resets the simulator
with E itself (a stored episode's `seed`), to replay that episode.
"""

from __future__ import annotations

import json
import re
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _hbl

_U64 = 2**64


def observation_space(hbl_spec: dict, cameras: list, mode: str, channels: int) -> spaces.Space:
    """The observation space of one environment of `hbl_spec` in observation mode `mode`: a
    float32 state `Box`, a uint8 `(h, w, channels)` image `Box` of the first camera's size, or
    a `Dict` of both (`image`, `state`)."""
    state = spaces.Box(low=-np.inf, high=np.inf, shape=(hbl_spec["state_dim"],), dtype=np.float32)
    if mode == "state":
        return state
    cam = cameras[0]
    image = spaces.Box(
        low=0, high=255, shape=(cam["height_px"], cam["width_px"], channels), dtype=np.uint8
    )
    if mode == "image":
        return image
    return spaces.Dict({"image": image, "state": state})


def n_actions(hbl_spec: dict) -> int:
    """The number of flat discrete actions: the product of every action dimension's bins."""
    n = 1
    for d in hbl_spec["action"]["dims"]:
        n *= d["bins"]
    return n


class HblEnv(gym.Env):
    """A built-in hbl environment (build it with `hbl.make`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        env_id: str,
        obs: str = "state",
        size: int = 64,
        cameras: str = "mono",
        reward: str = "v1",
        render_mode: str | None = None,
        step_mm: float = 1.0,
        sim_latency_ms: int = 0,
        reset_latency_ms: int = 0,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"make(render_mode=...): {render_mode!r} is not one of {self.metadata['render_modes']}"
            )
        self._raw = _hbl.RawEnv(
            env_id,
            obs=obs,
            size=size,
            cameras=cameras,
            reward=reward,
            step_mm=step_mm,
            sim_latency_ms=sim_latency_ms,
            reset_latency_ms=reset_latency_ms,
        )
        self.env_id = env_id
        self.obs_mode = self._raw.mode
        self.render_mode = render_mode
        self.hbl_spec = json.loads(self._raw.spec_json)
        self.cameras = json.loads(self._raw.cameras_json)
        period_ns = self.hbl_spec["control_period_ns"]
        self.metadata = {**HblEnv.metadata, "render_fps": 1e9 / period_ns}
        self._fields = [
            (f["name"], f["dtype"], f["len"]) for f in self.hbl_spec["sim_state_fields"]
        ]
        self.action_space = spaces.Discrete(n_actions(self.hbl_spec))
        self.observation_space = self._observation_space()
        self._run_seed: int | None = None
        self._episode = 0

    def _observation_space(self) -> spaces.Space:
        return observation_space(
            self.hbl_spec, self.cameras, self.obs_mode, self._raw.image_channels
        )

    def _observation(self, state, image):
        s = np.asarray(state, dtype=np.float32)
        if self.obs_mode == "state":
            return s
        shape = self.observation_space["image"].shape if self.obs_mode == "mixed" else (
            self.observation_space.shape
        )
        img = np.frombuffer(image, dtype=np.uint8).reshape(shape)
        if self.obs_mode == "image":
            return img
        return {"image": img, "state": s}

    def sim_state(self) -> dict[str, Any]:
        """The current simulator-state record by field: ints, bools and floats as typed, a
        field of several values as a numpy array of its dtype."""
        flat = self._raw.sim_state()
        out: dict[str, Any] = {}
        offset = 0
        for name, dtype, n in self._fields:
            values = flat[offset : offset + n]
            offset += n
            if dtype == "i32":
                typed = [int(v) for v in values]
            elif dtype == "bool":
                typed = [v != 0.0 for v in values]
            else:
                typed = list(values)
            if n == 1:
                out[name] = typed[0]
            else:
                np_dtype = {"i32": np.int32, "bool": np.bool_, "f32": np.float32}.get(
                    dtype, np.float64
                )
                out[name] = np.asarray(typed, dtype=np_dtype)
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            if not 0 <= int(seed) < _U64:
                raise ValueError(f"reset(seed=...): {seed} is not in 0..2**64")
            self._run_seed, self._episode = int(seed), 0
        elif self._run_seed is None:
            self._run_seed, self._episode = int(self.np_random.integers(0, 2**63)), 0
        else:
            self._episode += 1
        if options and "episode_seed" in options:
            # A stored episode's own simulator seed (its `seed` in the episode table).
            episode_seed = int(options["episode_seed"])
            if not 0 <= episode_seed < _U64:
                raise ValueError(
                    f"reset(options={{'episode_seed': ...}}): {episode_seed} is not in 0..2**64"
                )
        else:
            episode_seed = _hbl.episode_seed(self._run_seed, self._episode)
        state, image = self._raw.reset(episode_seed)
        info = {
            # A numpy uint64, so SyncVectorEnv batches it (a Python int over 2**63 overflows
            # the int64 array it would make).
            "episode_seed": np.uint64(episode_seed),
            "episode": self._episode,
            "sim_state": self.sim_state(),
        }
        return self._observation(state, image), info

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"step(action=...): {action!r} is not in {self.action_space}")
        index = int(action)
        state, image, reward, terminated, truncated, executed, success, step_index = (
            self._raw.step(index)
        )
        info = {
            "action_index": index,
            "executed_action": np.asarray(executed, dtype=np.float64),
            "success": success,
            "step_index": step_index,
            "sim_state": self.sim_state(),
        }
        return self._observation(state, image), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() without a render_mode: make the environment with render_mode='rgb_array'"
            )
            return None
        return self.render_camera()

    def render_camera(self, camera: str | None = None) -> np.ndarray:
        """The current state drawn by `camera` (default: the first): `(h, w, 3)` uint8 RGB, or
        `(h, w)` float32 millimetres for a depth camera."""
        spec = self.cameras[0] if camera is None else next(
            (c for c in self.cameras if c["name"] == camera), None
        )
        if spec is None:
            names = ", ".join(c["name"] for c in self.cameras)
            raise ValueError(f"render_camera(camera=...): no camera {camera!r} (this environment has: {names})")
        pixels = self._raw.render(spec["name"])
        h, w = spec["height_px"], spec["width_px"]
        if spec["kind"] == "depth":
            return np.frombuffer(pixels, dtype="<f4").astype(np.float32).reshape(h, w)
        return np.frombuffer(pixels, dtype=np.uint8).reshape(h, w, 3)

    def __repr__(self) -> str:
        return f"<HblEnv {self.env_id} obs={self.obs_mode}>"


_BUILT_IN = ["needle:two-gates", "needle:random", "surgery:reach", "surgery:suture"]


def gym_id(env_id: str, version: int | None = None) -> str:
    """The Gymnasium id of an hbl environment, as `hbl export --format minari` names it in a
    dataset's env spec: `needle:two-gates` is `hbl/needle-two-gates-v1` (characters outside
    `[A-Za-z0-9_.-]` become `-`; the version is the `EnvSpec`'s). The built-in ones are
    registered on import, so `gymnasium.make("hbl/needle-two-gates-v1", obs="image")` works, and
    `gymnasium.make_vec(id, num_envs=N)` builds `hbl.make_vec`'s vector environment
    (`vectorization_mode="sync"`: Gymnasium's `SyncVectorEnv` over `hbl.make`)."""
    if version is None:
        version = json.loads(_hbl.RawEnv(env_id).spec_json)["version"]
    return f"hbl/{re.sub(r'[^A-Za-z0-9_.-]', '-', env_id)}-v{version}"


def _register() -> None:
    for name in _BUILT_IN:
        gid = gym_id(name)
        if gid not in gym.registry:
            gym.register(
                id=gid,
                entry_point="hbl.env:HblEnv",
                vector_entry_point="hbl.vector:HblVectorEnv",
                kwargs={"env_id": name},
            )


def make(env_id: str, obs: str = "state", **kwargs) -> HblEnv:
    """Builds an hbl environment as a `gymnasium.Env`.

    `env_id` is a registry name (`needle:two-gates`, `needle:random`, `needle:file=PATH`,
    `surgery:reach`, `surgery:suture`); `obs` is `state`, `image` or `mixed`; keyword
    arguments: `size` (camera side, px, default 64), `cameras` (`mono`, `stereo`,
    `mono,depth`), `reward` (reward version, default `v1`), `render_mode` (`rgb_array`),
    `step_mm`, `sim_latency_ms`, `reset_latency_ms` (surgery, as `hbl env run`'s options).
    """
    env = HblEnv(env_id, obs=obs, **kwargs)
    # The spec Gymnasium's tools rebuild the environment from (check_env, wrappers' repr).
    env.spec = gym.envs.registration.EnvSpec(
        id=gym_id(env_id, env.hbl_spec["version"]),
        entry_point="hbl.env:HblEnv",
        kwargs={"env_id": env_id, "obs": obs, **kwargs},
    )
    return env
