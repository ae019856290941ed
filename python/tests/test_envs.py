"""Every built-in hbl environment in every observation mode passes Gymnasium's check_env, and
bad arguments fail with exceptions that name them."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hbl

SIZE = 32
ENVS = ["needle:two-gates", "needle:random", "surgery:reach", "surgery:suture"]
CASES = [(e, m, "mono") for e in ENVS for m in ("state", "image", "mixed")]
# The other camera stacks exist on surgery only.
CASES += [("surgery:reach", "image", "stereo"), ("surgery:reach", "mixed", "mono,depth")]


def test_every_built_in_environment_is_covered():
    assert sorted(hbl.environments()) == sorted(ENVS + ["needle:file=PATH"])


@pytest.mark.parametrize("env_id,mode,cameras", CASES)
def test_check_env(env_id, mode, cameras):
    env = hbl.make(env_id, obs=mode, size=SIZE, cameras=cameras, render_mode="rgb_array")
    assert isinstance(env, gym.Env)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    # Gymnasium warns (never fails) about the unbounded state box (an EnvSpec has no bounds);
    # any other warning is a finding.
    unexpected = [
        str(w.message)
        for w in caught
        if "observation space maximum value is infinity" not in str(w.message)
        and "observation space minimum value is -infinity" not in str(w.message)
    ]
    assert not unexpected, f"{env_id} {mode} {cameras}: {unexpected}"
    obs, info = env.reset(seed=7)
    assert obs in env.observation_space
    frame = env.render()
    cam = env.cameras[0]
    assert frame.shape == (cam["height_px"], cam["width_px"], 3) and frame.dtype == np.uint8
    if mode != "state":
        image = obs if mode == "image" else obs["image"]
        channels = {"mono": 3, "stereo": 6, "mono,depth": 4}[cameras]
        assert image.shape == (SIZE, SIZE, channels), image.shape
    n = env.action_space.n
    assert n == np.prod([d["bins"] for d in env.hbl_spec["action"]["dims"]])
    _, _, _, _, info = env.step(0)
    assert len(info["executed_action"]) == len(env.hbl_spec["action"]["dims"])
    names = [f["name"] for f in env.hbl_spec["sim_state_fields"]]
    assert list(info["sim_state"]) == names
    with pytest.raises(ValueError, match=r"step\(action=\.\.\.\)"):
        env.step(n)
    env.close()


def test_render_camera_draws_every_camera():
    surgery = hbl.make("surgery:reach", size=SIZE)
    surgery.reset(seed=3)
    kinds = set()
    for cam in surgery.cameras:
        drawn = surgery.render_camera(cam["name"])
        kinds.add(cam["kind"])
        if cam["kind"] == "depth":
            assert drawn.shape == (SIZE, SIZE) and drawn.dtype == np.float32, drawn.shape
            assert np.isfinite(drawn).all() and drawn.min() > 0, (drawn.min(), drawn.max())
        else:
            assert drawn.shape == (SIZE, SIZE, 3) and drawn.dtype == np.uint8, drawn.shape
    assert "depth" in kinds
    with pytest.raises(ValueError, match="no camera 'nope'"):
        surgery.render_camera("nope")


def test_registered_gymnasium_ids():
    via_gym = gym.make("hbl/needle-two-gates-v1", obs="image", size=SIZE)
    assert via_gym.observation_space.shape == (SIZE, SIZE, 3), via_gym.observation_space
    assert hbl.make("surgery:suture").spec.id == "hbl/surgery-suture-v1"


@pytest.mark.parametrize(
    "exc,needle,kwargs",
    [
        (ValueError, "unknown environment", {"env_id": "needle:nope"}),
        (ValueError, "make(obs=...)", {"obs": "rgb"}),
        (ValueError, "make(cameras=...)", {"obs": "image", "cameras": "tri"}),
        (ValueError, "stereo", {"obs": "image", "cameras": "stereo"}),
        (ValueError, "render_mode", {"render_mode": "human"}),
    ],
)
def test_bad_arguments_name_themselves(exc, needle, kwargs):
    kwargs = {"env_id": "needle:two-gates", **kwargs}
    with pytest.raises(exc) as err:
        hbl.make(**kwargs)
    assert needle in str(err.value)


def test_step_before_reset_is_refused():
    with pytest.raises(RuntimeError, match="reset"):
        hbl.make("needle:two-gates").step(0)


def test_reset_with_an_episode_seed_replays_that_episode():
    env = hbl.make("surgery:reach", obs="state")
    obs, info = env.reset(seed=5)
    again, info2 = env.reset(options={"episode_seed": int(info["episode_seed"])})
    assert np.array_equal(obs, again) and info2["episode_seed"] == info["episode_seed"]
    other, _ = env.reset(options={"episode_seed": int(info["episode_seed"]) + 1})
    assert not np.array_equal(obs, other)
    with pytest.raises(ValueError, match="episode_seed"):
        env.reset(options={"episode_seed": -1})


@pytest.mark.parametrize(
    "env_id,observations,cameras",
    [
        ("needle:two-gates", "state", []),
        ("needle:two-gates", "image", ["rgb"]),
        ("surgery:reach", "dict", ["left", "rgb", "right"]),
    ],
)
def test_the_minari_entry_point_has_the_exports_spaces(env_id, observations, cameras):
    from hbl import minari_env

    # As Minari's recover_environment() builds it: gymnasium.make over the exported env spec.
    spec = gym.envs.registration.EnvSpec(
        id="hbl/test-minari-v0",
        entry_point="hbl.minari_env:make",
        kwargs={"env": env_id, "observations": observations, "cameras": cameras, "size": SIZE},
    )
    env = gym.make(spec, render_mode="rgb_array").unwrapped
    assert isinstance(env, minari_env.MinariEnv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert not unexpected, unexpected
    assert isinstance(env.action_space, gym.spaces.Box) and env.action_space.dtype == np.float64
    dims = env.hbl_spec["action"]["dims"]
    assert env.action_space.shape == (len(dims),)
    obs, _ = env.reset(seed=3)
    if observations == "dict":
        assert sorted(obs) == sorted(["state"] + cameras)
        assert all(obs[c].shape == (SIZE, SIZE, 3) for c in cameras)
    # A discrete action's executed values, moved by less than half a bin, step that action.
    plain = hbl.make(env_id, obs="state")
    plain.reset(seed=3)
    width = np.array([(d["high"] - d["low"]) / (d["bins"] - 1) for d in dims])
    for index, shift in ((1, 0.4), (plain.action_space.n - 2, -0.4)):
        state, r_plain, *_, info = plain.step(index)
        low, high = env.action_space.low, env.action_space.high
        obs, r, *_ = env.step(np.clip(info["executed_action"] + shift * width, low, high))
        got = obs if observations == "state" else obs.get("state") if observations == "dict" else None
        assert r == r_plain
        if got is not None:
            assert np.array_equal(got, state), index
    with pytest.raises(ValueError, match="not in"):
        env.step(env.action_space.high * 2)


def test_the_minari_entry_point_refuses_what_it_cannot_build():
    from hbl import minari_env

    with pytest.raises(ValueError, match="no RGB camera 'thermal'"):
        minari_env.make("surgery:reach", observations="image", cameras=["thermal"])
    with pytest.raises(ValueError, match="observations"):
        minari_env.make("needle:two-gates", observations="source")
