"""Offline learning on data hbl did not simulate: `hbl replay-train --alpha 1 --mode state` on a
`gym:` dataset recorded from Python (no hbl environment to explore in or evaluate on), then
`hbl.Policy` acting greedily in the Gymnasium environment the data came from.

The learning outcome is pinned: from 300 random CartPole episodes (about 22 steps each), 10,000
transitions of playback (3–4 s here) must give a greedy policy that balances for a mean of at
least 100 steps over 20 fixed episodes. Seeds 1–3 gave 135, 208 and 145 when this was written;
a random policy gives about 22."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess

import gymnasium as gym
import numpy as np
import pytest

import hbl
from conftest import hbl_bin, record_random, run_hbl


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    return record_random("CartPole-v1", tmp_path_factory.mktemp("offline") / "cartpole", 300)


def episode_lengths(act, episodes: int = 20) -> list[int]:
    env = gym.make("CartPole-v1")
    lengths = []
    for seed in range(1000, 1000 + episodes):
        obs, _ = env.reset(seed=seed)
        n, done = 0, False
        while not done:
            obs, _, term, trunc, _ = env.step(act(obs))
            n, done = n + 1, term or trunc
        lengths.append(n)
    return lengths


def test_replay_train_learns_cartpole_offline_and_the_policy_balances_it(cartpole, tmp_path):
    run = tmp_path / "run"
    out = run_hbl(
        "replay-train", "--alpha", "1", "--mode", "state", "--data", str(cartpole),
        "--steps", "10000", "--seed", "1", "--out", str(run),
    )
    assert "10000 transitions (10000 playback, 0 live, alpha 1.000)" in out, out
    assert "last eval success -, return -" in out, out
    summary = json.loads((run / "summary.json").read_text())
    assert summary["transitions"] == 10000 and summary["playback_pool"] == 300
    assert summary["last"] is None and not summary.get("evaluations") and summary["updates"] > 0
    # Without an evaluation, the training figures are still logged: a row every eval_every
    # transitions, the evaluation columns NaN.
    metrics = list(csv.DictReader((run / "metrics.csv").open()))
    every = json.loads((run / "config.json").read_text())["eval_every"]
    assert [int(r["env_steps"]) for r in metrics] == list(range(every, 10001, every)), metrics
    for r in metrics:
        assert r["eval_episodes"] == "0" and r["eval_success_rate"] == r["eval_return_mean"] == "NaN", r
        assert np.isfinite(float(r["loss"])) and np.isfinite(float(r["q_mean"])), r
    assert int(metrics[-1]["updates"]) == summary["updates"]
    hybrid = list(csv.DictReader((run / "hybrid.csv").open()))
    assert [r["transitions"] for r in hybrid] == [r["env_steps"] for r in metrics]
    assert not (run / "best").exists()
    run_info = json.loads((run / "run.json").read_text())
    assert run_info["env"] == "gym:CartPole-v1" and run_info["workers"] == 0

    policy = hbl.Policy(run)
    assert policy.spec["name"] == "gym:CartPole-v1"
    assert [policy.action_values(k).tolist() for k in range(2)] == [[0.0], [1.0]]
    learnt = episode_lengths(policy.act)
    rng = np.random.default_rng(0)
    random = episode_lengths(lambda obs: int(rng.integers(2)))
    assert np.mean(random) < 40, random
    assert np.mean(learnt) >= 100, (learnt, random)
    # A batch of observations gives the actions one at a time would.
    obs = np.random.default_rng(1).normal(0.0, [1.0, 1.0, 0.1, 1.0], size=(256, 4)).astype(np.float32)
    acts = policy.act(obs)
    assert acts.tolist() == [policy.act(o) for o in obs[:16]] + acts.tolist()[16:]
    assert 0 < acts.sum() < len(acts)  # both actions are chosen somewhere
    # The seed fixes the result whatever the thread count.
    one = tmp_path / "one-thread"
    p = subprocess.run(
        [hbl_bin(), "-q", "replay-train", "--alpha", "1", "--mode", "state", "--data", str(cartpole),
         "--steps", "10000", "--seed", "1", "--out", str(one)],
        capture_output=True, text=True, env={**os.environ, "RAYON_NUM_THREADS": "1"},
    )
    assert p.returncode == 0, p.stderr
    assert hbl.Policy(one).act(obs).tolist() == acts.tolist()


@pytest.mark.parametrize(
    "flags,why",
    [
        (["--alpha", "0.5", "--mode", "state"], "cannot train on gym:CartPole-v1 with --alpha 0.5 --mode state"),
        (["--alpha", "1", "--mode", "image"], "cannot train on gym:CartPole-v1 with --alpha 1 --mode image"),
        (["--alpha", "1", "--mode", "state", "--record"], "--mode state --record: "),
    ],
)
def test_other_settings_on_a_gym_dataset_are_refused_before_anything_is_made(cartpole, tmp_path, flags, why):
    run = tmp_path / "run"
    before = sorted(str(p) for p in cartpole.rglob("*"))
    p = subprocess.run(
        [hbl_bin(), "replay-train", *flags, "--data", str(cartpole), "--steps", "500", "--out", str(run)],
        capture_output=True, text=True,
    )
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert why in p.stderr and "there is no hbl environment to explore in or evaluate on" in p.stderr, p.stderr
    assert "hint: pass --alpha 1 --mode state" in p.stderr and "hbl.Policy(RUN)" in p.stderr, p.stderr
    assert not run.exists()
    assert sorted(str(p) for p in cartpole.rglob("*")) == before


def test_a_gym_environment_without_its_dataset_is_refused(tmp_path):
    p = subprocess.run(
        [hbl_bin(), "replay-train", "--alpha", "0", "--env", "gym:CartPole-v1", "--steps", "500",
         "--out", str(tmp_path / "run")],
        capture_output=True, text=True,
    )
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "gym:CartPole-v1 is not an hbl environment; replay-train learns from a gym: dataset" in p.stderr, p.stderr
    assert "hint: pass --data DIR of that dataset with --alpha 1 --mode state" in p.stderr, p.stderr
    assert not (tmp_path / "run").exists()


def test_policy_refusals_name_what_is_wrong(cartpole, tmp_path):
    with pytest.raises(hbl.HblError, match="Policy"):
        hbl.Policy(tmp_path / "nothing-here")
    run = tmp_path / "run"
    run_hbl("replay-train", "--alpha", "1", "--mode", "state", "--data", str(cartpole), "--steps", "300",
            "--seed", "2", "--out", str(run), "-q")
    policy = hbl.Policy(run)
    with pytest.raises(ValueError, match=r"Policy.act: an observation of shape \(3,\); the run's states have 4 values"):
        policy.act([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="Policy.act: observation 0 is not finite"):
        policy.act([0.0, float("nan"), 0.0, 0.0])
    with pytest.raises(ValueError, match=r"Policy.action_values\(2\): the run has 2 actions"):
        policy.action_values(2)
    # An offline run never evaluated, so it has no best network.
    with pytest.raises(hbl.HblError, match=r"Policy\(.*run.*\): .*best"):
        hbl.Policy(run, best=True)
    # A run of another mode is refused before its network is read.
    image = tmp_path / "image-run"
    shutil.copytree(run, image)
    info = json.loads((image / "run.json").read_text())
    info["mode"] = "image"
    (image / "run.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"is a run in image mode; hbl.Policy acts on state vectors, so only on runs in state mode \(--mode state\)"):
        hbl.Policy(image)
