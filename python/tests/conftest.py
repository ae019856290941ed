"""Fixtures of hbl's Python tests (run by scripts/test.sh as `.venv/bin/python -m pytest
python/tests`, after `cargo test --release`, which builds `target/release/hbl`).

Every test fails, never skips, when a client (gymnasium, pyarrow, numpy, DuckDB, Polars) or
the `hbl` binary is missing, and the whole session fails while the installed package is older
than the sources (`scripts/python-package.sh --check`; scripts/setup.sh rebuilds it).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def hbl_bin() -> str:
    """The `hbl` command-line binary: `$HBL_BIN`, else `target/release/hbl`."""
    path = os.environ.get("HBL_BIN") or str(REPO / "target/release/hbl")
    if not os.access(path, os.X_OK):
        pytest.fail(f"no hbl binary at {path}: build it (cargo build --release) or set HBL_BIN")
    return path


def record_random(env_id: str, path: Path, episodes: int, action_seed: int = 0) -> Path:
    """Records `episodes` episodes of Gymnasium env `env_id` with random actions (its action
    space seeded `action_seed`, reset seeds 0, 1, ...) into a new dataset at `path` through
    hbl.RecordEpisodes; returns `path`."""
    import gymnasium as gym

    import hbl

    env = hbl.RecordEpisodes(gym.make(env_id), path, policy="random")
    env.action_space.seed(action_seed)
    for seed in range(episodes):
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    env.close()
    return path


def run_hbl(*args: str) -> str:
    """Runs `hbl ARGS`; fails the test with its stderr unless it exits 0; returns stdout."""
    out = subprocess.run([hbl_bin(), *args], capture_output=True, text=True)
    assert out.returncode == 0, f"hbl {' '.join(args)} exited {out.returncode}:\n{out.stderr}"
    return out.stdout


def cli_run(env: str, policy: str, seed: int, mode: str, size: int, episodes: int) -> list[dict]:
    """The JSON lines of `hbl env run --json` (steps and per-episode summaries)."""
    stdout = run_hbl(
        "env", "run", "--env", env, "--policy", policy, "--seed", str(seed), "--mode", mode,
        "--size", str(size), "--episodes", str(episodes), "--json",
    )
    return [json.loads(line) for line in stdout.splitlines()]


@pytest.fixture(scope="session", autouse=True)
def package_is_built_from_these_sources():
    out = subprocess.run(
        ["bash", str(REPO / "scripts/python-package.sh"), "--check"], capture_output=True, text=True
    )
    if out.returncode != 0:
        pytest.fail(out.stderr.strip(), pytrace=False)


@pytest.fixture(scope="session")
def datasets(tmp_path_factory) -> dict[str, Path]:
    """Datasets `hbl record` wrote: `loose` (needle:two-gates, 3 random episodes, a 32 px mono
    camera), `compacted` (a copy of it after `hbl store compact`) and `depth`
    (surgery:reach, 1 episode, mono and depth cameras)."""
    root = tmp_path_factory.mktemp("datasets")
    loose, compacted, depth = root / "loose", root / "compacted", root / "depth"
    run_hbl(
        "record", "--env", "needle:two-gates", "--policy", "random", "--episodes", "3",
        "--cameras", "mono", "--size", "32", "--out", str(loose), "-q",
    )
    shutil.copytree(loose, compacted)
    run_hbl("store", "compact", str(compacted), "-q")
    run_hbl(
        "record", "--env", "surgery:reach", "--policy", "random", "--episodes", "1",
        "--cameras", "mono,depth", "--size", "32", "--out", str(depth), "-q",
    )
    return {"loose": loose, "compacted": compacted, "depth": depth}
