"""A Python loop over hbl.make reproduces `hbl env run --json` step for step. Arguments: the
CLI's JSON-lines output (file), the environment, the run seed, the observation mode, the
camera side. The loop replays the CLI's actions: `reset(seed=S)` then `reset()` must be the
CLI's episodes 0, 1, … of run seed S, with the same observations (as float32), executed
actions, rewards, endings, sim-state records, returns and lengths, bit for bit."""

import json
import sys

import numpy as np

import hbl

path, env_id, seed, mode, size = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
lines = [json.loads(line) for line in open(path)]
steps = [l for l in lines if "step" in l]
summaries = [l for l in lines if "return" in l]
assert summaries, "the CLI printed no episode"

env = hbl.make(env_id, obs=mode, size=size)
compared = 0
for summary in summaries:
    k = summary["episode"]
    obs, info = env.reset(seed=seed) if k == 0 else env.reset()
    assert info["episode"] == k and info["episode_seed"] == summary["seed"], (info, summary)
    total, length, success = 0.0, 0, False
    for line in (s for s in steps if s["episode"] == k):
        obs, reward, terminated, truncated, info = env.step(line["action"])
        state = obs if mode == "state" else obs["state"] if mode == "mixed" else None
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
print(f"{compared} steps of {len(summaries)} episodes equal the CLI's")
