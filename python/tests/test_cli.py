"""A Python loop over hbl.make reproduces `hbl env run --json` step for step: replaying the
CLI's actions, `reset(seed=S)` then `reset()` are the CLI's episodes 0, 1, … of run seed S,
with the same observations (as float32), executed actions, rewards, endings, sim-state
records, returns and lengths, bit for bit."""

import numpy as np
import pytest

import hbl
from conftest import cli_run


def state_of(obs, mode):
    return obs if mode == "state" else obs["state"] if mode == "mixed" else None


@pytest.mark.parametrize(
    "env_id,policy,seed,mode,size,episodes",
    [
        ("needle:two-gates", "expert", 5, "state", 64, 2),
        ("needle:random", "random", 9, "image", 32, 3),
        ("surgery:reach", "expert", 3, "mixed", 32, 1),
        ("surgery:suture", "random", 1, "state", 32, 1),
    ],
)
def test_python_loop_equals_env_run(env_id, policy, seed, mode, size, episodes):
    lines = cli_run(env_id, policy, seed, mode, size, episodes)
    steps = [line for line in lines if "step" in line]
    summaries = [line for line in lines if "return" in line]
    assert len(summaries) == episodes and steps
    env = hbl.make(env_id, obs=mode, size=size)
    compared = 0
    for summary in summaries:
        k = summary["episode"]
        obs, info = env.reset(seed=seed) if k == 0 else env.reset()
        assert info["episode"] == k and info["episode_seed"] == summary["seed"], (info, summary)
        total, length, success = 0.0, 0, False
        for line in (s for s in steps if s["episode"] == k):
            obs, reward, terminated, truncated, info = env.step(line["action"])
            state = state_of(obs, mode)
            if state is not None:
                want = np.array([np.float32(v) for v in line["observation"]], dtype=np.float32)
                assert np.array_equal(state, want), (k, line["step"], state, want)
            assert info["step_index"] == line["step"]
            assert info["executed_action"].tolist() == line["executed_action"], (info, line)
            assert reward == line["reward"], (k, line["step"], reward, line["reward"])
            assert (terminated, truncated) == (line["terminated"], line["truncated"]), line
            for name, value in line["sim_state"].items():
                got = info["sim_state"][name]
                got = got.tolist() if isinstance(got, np.ndarray) else got
                same_type = isinstance(got, list) or type(got) is type(value)
                assert got == value and same_type, (k, line["step"], name, got, value)
            # The CLI's JSON object sorts its keys.
            assert sorted(info["sim_state"]) == sorted(line["sim_state"])
            total += reward
            length += 1
            success = info["success"]
            compared += 1
        assert length == summary["length"] and success == summary["success"], (length, summary)
        assert total == summary["return"], (total, summary)
    assert compared == len(steps)
