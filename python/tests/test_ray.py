"""hbl.ray.record on a local Ray cluster (`ray.init(num_cpus=2)`): four shards, one of them
SIGKILLed halfway through its first attempt, merge into a dataset whose every episode file is
byte-identical to one unsharded `hbl record` of the same flags; bad arguments are refused
before any task starts; a shard that fails on every attempt is named."""

from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path

import pytest
import ray

import hbl
import hbl.ray
from conftest import hbl_bin, run_hbl

FLAGS = ["--env", "needle:two-gates", "--policy", "ou:expert", "--episodes", "8", "--size", "32", "--seed", "5"]


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    yield
    ray.shutdown()


def episode_files(root: Path) -> dict[str, str]:
    """sha256 of every file of every episode, by `ep-ID/NAME`."""
    return {
        f"{p.parent.name}/{p.name}": hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted((root / "episodes").glob("*/*"))
    }


def killing_wrapper(tmp: Path, shard: str) -> Path:
    """An `hbl` that, on its first `record --shard SHARD` only, SIGKILLs the real binary after
    its first committed episode (so the attempt leaves a half-written dataset behind)."""
    marker = tmp / "killed-once"
    script = tmp / "hbl-killing"
    script.write_text(
        f"""#!/bin/bash
if [[ " $* " == *" --shard {shard} "* && ! -e {marker} ]]; then
  touch {marker}
  out="${{@: -1}}"
  "{hbl_bin()}" "$@" &
  pid=$!
  until compgen -G "$out/episodes/*/commit.json" >/dev/null; do sleep 0.01; done
  kill -9 $pid
  wait $pid
  exit $?
fi
exec "{hbl_bin()}" "$@"
"""
    )
    script.chmod(0o755)
    return script


def test_four_shards_with_one_killed_merge_into_the_unsharded_run(cluster, tmp_path):
    whole = tmp_path / "whole"
    run_hbl("record", *FLAGS, "--workers", "1", "--out", str(whole))
    wrapper = killing_wrapper(tmp_path, "1/4")
    out = tmp_path / "fanned"
    # 5 ms of latency a step keeps each shard running long enough to be killed mid-way.
    report = hbl.ray.record(
        out, 4, env="needle:two-gates", policy="ou:expert", episodes=8, size=32, seed=5,
        extra=["--sim-latency-ms", "5"], hbl_bin=str(wrapper),
    )
    assert (tmp_path / "killed-once").exists(), "the wrapper never killed shard 1"
    assert [r.attempts for r in report.shards] == [1, 2, 1, 1]
    assert "hbl record exited 137" in report.shards[1].errors[0], report.shards[1].errors
    assert [r.episodes for r in report.shards] == [2, 2, 2, 2]
    assert report.episodes == 8
    files = episode_files(out)
    assert len(files) == 8 * 5
    assert files == episode_files(whole), "the merged shards differ from the unsharded run"
    ds, ref = hbl.Dataset(out), hbl.Dataset(whole)
    assert ds.episodes().to_pylist() == ref.episodes().to_pylist()
    assert report.steps == sum(ref.episodes().column("length").to_pylist())
    assert not out.with_name("fanned.shards").exists(), "shard directories left after the merge"
    verify = subprocess.run([hbl_bin(), "store", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"shards": 0}, "shards 0: at least 1"),
        ({"shards": 9}, "episodes 8 < shards 9"),
        ({"retries": -1}, "retries -1"),
        ({"extra": ["--out", "x"]}, "sets --out and --shard itself"),
    ],
)
def test_bad_arguments_are_refused_before_any_task(tmp_path, kwargs, message):
    args = {"shards": 2, "env": "needle:two-gates", "episodes": 8, **kwargs}
    shards = args.pop("shards")
    with pytest.raises(ValueError, match=message):
        hbl.ray.record(tmp_path / "out", shards, **args)
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.shards").exists()


def test_an_existing_output_is_refused_and_left_alone(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep").write_text("mine")
    with pytest.raises(ValueError, match="exists"):
        hbl.ray.record(out, 2, env="needle:two-gates", episodes=4)
    assert (out / "keep").read_text() == "mine"


def test_a_shard_failing_every_attempt_is_named_and_nothing_is_merged(cluster, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match=r"shard \d/2 failed 2 times; last: .*no-such-env"):
        hbl.ray.record(out, 2, env="no-such-env", episodes=4, retries=1, hbl_bin=hbl_bin())
    assert not out.exists()


def test_the_command_line_records_and_merges(cluster, tmp_path):
    out = tmp_path / "cli"
    env = {**os.environ, "RAY_ADDRESS": ray.get_runtime_context().gcs_address}
    run = subprocess.run(
        [
            os.sys.executable, "-m", "hbl.ray", "--out", str(out), "--shards", "2", "--hbl", hbl_bin(),
            "--", *FLAGS,
        ],
        capture_output=True, text=True, env=env,
    )
    assert run.returncode == 0, run.stderr
    assert "recorded 8 episodes" in run.stdout and "in 2 shards" in run.stdout, run.stdout
    whole = tmp_path / "whole"
    run_hbl("record", *FLAGS, "--out", str(whole))
    assert episode_files(out) == episode_files(whole)
    bad = subprocess.run(
        [os.sys.executable, "-m", "hbl.ray", "--out", str(tmp_path / "x"), "--shards", "2", "--", "--env", "needle:two-gates"],
        capture_output=True, text=True, env=env,
    )
    assert bad.returncode == 2 and "--episodes" in bad.stderr, bad.stderr
