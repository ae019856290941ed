"""Every built-in hbl environment in every observation mode passes Gymnasium's check_env, and
bad arguments fail with exceptions that name them. Run by tests/it/python.rs (argument: the
camera side in px); exits non-zero on the first failure."""

import sys
import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import hbl

SIZE = int(sys.argv[1]) if len(sys.argv) > 1 else 32
ENVS = ["needle:two-gates", "needle:random", "surgery:reach", "surgery:suture"]
CASES = [(e, m, "mono") for e in ENVS for m in ("state", "image", "mixed")]
# The other camera stacks exist on surgery only.
CASES += [("surgery:reach", "image", "stereo"), ("surgery:reach", "mixed", "mono,depth")]


def expect(exc, needle, fn, *args, **kwargs):
    try:
        fn(*args, **kwargs)
    except exc as e:
        assert needle in str(e), f"{exc.__name__} lacks {needle!r}: {e}"
        return
    raise AssertionError(f"{fn.__name__}{args}{kwargs} did not raise {exc.__name__}")


checked = 0
for env_id, mode, cameras in CASES:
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
    expect(ValueError, "step(action=...)", env.step, n)
    env.close()
    checked += 1
    print(f"check_env ok: {env_id} obs={mode} cameras={cameras}")

surgery = hbl.make("surgery:reach", size=SIZE)
surgery.reset(seed=3)
for cam in surgery.cameras:
    drawn = surgery.render_camera(cam["name"])
    if cam["kind"] == "depth":
        assert drawn.shape == (SIZE, SIZE) and drawn.dtype == np.float32, drawn.shape
        assert np.isfinite(drawn).all() and drawn.min() > 0, (drawn.min(), drawn.max())
    else:
        assert drawn.shape == (SIZE, SIZE, 3) and drawn.dtype == np.uint8, drawn.shape
expect(ValueError, "no camera 'nope'", surgery.render_camera, "nope")
via_gym = gym.make("hbl/needle-two-gates-v1", obs="image", size=SIZE)
assert via_gym.observation_space.shape == (SIZE, SIZE, 3), via_gym.observation_space
assert hbl.make("surgery:suture").spec.id == "hbl/surgery-suture-v1"
expect(ValueError, "unknown environment", hbl.make, "needle:nope")
expect(ValueError, "make(obs=...)", hbl.make, "needle:two-gates", obs="rgb")
expect(ValueError, "make(cameras=...)", hbl.make, "needle:two-gates", obs="image", cameras="tri")
expect(ValueError, "stereo", hbl.make, "needle:two-gates", obs="image", cameras="stereo")
expect(ValueError, "render_mode", hbl.make, "needle:two-gates", render_mode="human")
expect(RuntimeError, "reset", hbl.make("needle:two-gates").step, 0)
print(f"{checked} environments checked")
