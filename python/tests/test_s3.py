"""hbl.Dataset on an s3:// dataset, against moto's S3 server (installed into .venv by
scripts/setup.sh) started on the loopback interface for this module: the dataset `hbl record
--out s3://…` uploaded reads as the same recording in a directory, steps, frames and SQL over
its mirror's files included; a damaged object is refused, naming it; a reward version of one's
own is added to it in place (`Dataset.reshape`) and read by a fresh mirror."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import boto3
import duckdb
import numpy as np
import pytest

import hbl
from conftest import hbl_bin, run_hbl

BUCKET = "hbl-py"


@pytest.fixture(scope="module")
def s3(tmp_path_factory, monkeypatch_module):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen(
        [str(Path(sys.executable).parent / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    endpoint = f"http://127.0.0.1:{port}"
    env = {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": endpoint,
        "HBL_CACHE_DIR": str(tmp_path_factory.mktemp("cache")),
    }
    for k, v in env.items():
        monkeypatch_module.setenv(k, v)
    client = boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1")
    deadline = time.time() + 60
    while True:
        try:
            client.create_bucket(Bucket=BUCKET)
            break
        except Exception:
            if time.time() > deadline:
                server.kill()
                raise
            time.sleep(0.2)
    yield client
    server.kill()
    server.wait()


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def record(out: str) -> None:
    run_hbl("record", "--env", "needle:two-gates", "--policy", "random", "--episodes", "3",
            "--seed", "6", "--size", "32", "--out", out)


def test_an_s3_dataset_reads_as_the_same_recording_in_a_directory(s3, tmp_path):
    local = tmp_path / "local"
    record(str(local))
    url = f"s3://{BUCKET}/same"
    record(url)
    remote, here = hbl.Dataset(url), hbl.Dataset(local)
    assert remote.url == url and remote.path != url and os.path.isdir(remote.path)
    assert remote.episode_ids() == here.episode_ids() == [0, 1, 2]
    for e in here.episode_ids():
        assert remote.steps(e).equals(here.steps(e))
        assert np.array_equal(remote.frames(e, "rgb"), here.frames(e, "rgb"))
    one_line = "select episode_id, sum(reward) from '{root}/**/reward-v1.parquet' group by 1 order by 1"
    assert (
        duckdb.sql(one_line.format(root=remote.path)).fetchall()
        == duckdb.sql(one_line.format(root=local)).fetchall()
    )


def test_a_reward_version_of_ones_own_is_added_to_an_s3_dataset_in_place(s3, tmp_path, monkeypatch):
    url = f"s3://{BUCKET}/mine"
    record(url)
    local = tmp_path / "local"
    record(str(local))
    remote = hbl.Dataset(url)
    double = lambda steps: 2 * steps.rewards  # noqa: E731
    assert remote.reshape("double", double) == {"episodes": 3, "written": 3, "unchanged": 0}
    keys = {o["Key"] for o in s3.list_objects_v2(Bucket=BUCKET, Prefix="mine/")["Contents"]}
    assert all(f"mine/episodes/ep-{e:012d}/reward-double.parquet" in keys for e in range(3))
    # A fresh mirror reads the version, the same as a reshape of the recording in a directory.
    here = hbl.Dataset(local)
    here.reshape("double", double)
    monkeypatch.setenv("HBL_CACHE_DIR", str(tmp_path / "other-cache"))
    fresh = hbl.Dataset(url)
    assert "double" in fresh.reward_versions
    for e in fresh.episode_ids():
        assert fresh.rewards(e, "double").equals(here.rewards(e, "double"))
    # Again: nothing written; force=True would overwrite committed objects, so it is refused.
    assert fresh.reshape("double", double)["written"] == 0
    with pytest.raises(ValueError, match="never overwrites an object"):
        fresh.reshape("double", lambda steps: 3 * steps.rewards, force=True)
    # A pulled copy whose tables of that version were replaced locally (force=True, the same
    # name, function and params) pushes nothing over the committed episodes: they differ from it
    # by more than files added.
    pulled = tmp_path / "pulled"
    run_hbl("store", "pull", url, str(pulled))
    copy = hbl.Dataset(pulled)
    copy.reshape("double", lambda steps: 3 * steps.rewards, force=True)
    before = s3.list_objects_v2(Bucket=BUCKET, Prefix="mine/")["Contents"]
    out = subprocess.run([hbl_bin(), "store", "push", str(pulled), url], capture_output=True, text=True)
    assert out.returncode == 2, out.stderr
    assert "episode 0 differs from the remote's other than by files added (its reward-double.parquet differs)" in out.stderr
    assert s3.list_objects_v2(Bucket=BUCKET, Prefix="mine/")["Contents"] == before


def test_a_damaged_object_is_refused_naming_it(s3, tmp_path, monkeypatch):
    url = f"s3://{BUCKET}/damaged"
    record(url)
    key = "damaged/episodes/ep-000000000001/steps.parquet"
    body = bytearray(s3.get_object(Bucket=BUCKET, Key=key)["Body"].read())
    body[len(body) // 2] ^= 0x10
    s3.put_object(Bucket=BUCKET, Key=key, Body=bytes(body))
    monkeypatch.setenv("HBL_CACHE_DIR", str(tmp_path / "fresh-cache"))
    with pytest.raises(hbl.HblError, match=f"SHA-256.*s3://{BUCKET}/{key}"):
        hbl.Dataset(url)


def record_reach(url: str, local: Path, episodes: int, seed: int) -> None:
    """The same reach recording (224 px H.264 and FFV1 depth: videos of several chunks) into
    `url` and into `local`."""
    args = ("record", "--env", "surgery:reach", "--policy", "random", "--episodes", str(episodes),
            "--seed", str(seed), "--cameras", "mono,depth")
    run_hbl(*args, "--out", url)
    run_hbl(*args, "--out", str(local))


def test_a_lazy_s3_dataset_reads_a_frame_by_fetching_its_part_of_the_video(s3, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    url = f"s3://{BUCKET}/lazy"
    local = tmp_path / "local"
    record_reach(url, local, episodes=2, seed=3)
    here = hbl.Dataset(local)
    with pytest.raises(ValueError, match='"sometimes" is not "all" or "lazy"'):
        hbl.Dataset(url, fetch="sometimes")
    monkeypatch.setenv("HBL_CACHE_DIR", str(tmp_path / "lazy-cache"))
    lazy = hbl.Dataset(url, fetch="lazy")
    assert here.fetched is None
    assert lazy.fetched == {"file_requests": 0, "file_bytes": 0, "range_requests": 0, "range_bytes": 0}
    video = local / "episodes" / "ep-000000000000" / "cam-depth.mkv"
    size = video.stat().st_size
    n = here.episodes()["frames_depth"][0].as_py()
    k = n // 2
    assert np.array_equal(lazy.frames(0, "depth", k, k + 1), here.frames(0, "depth", k, k + 1))
    one = lazy.fetched
    # The frame index came whole; of the video, its head, tail and frame k's GOP, by range.
    assert one["file_requests"] == 1, one
    assert 1 <= one["range_requests"] <= 3 and 0 < one["range_bytes"] * 2 < size, (one, size)
    # The rest of the episode fetches the rest of the video, each byte once.
    assert np.array_equal(lazy.frames(0, "depth"), here.frames(0, "depth"))
    assert lazy.fetched["range_bytes"] == size, (lazy.fetched, size)
    assert os.path.exists(os.path.join(lazy.path, "episodes", "ep-000000000000", "cam-depth.mkv"))
    # SQL over a lazy mirror fetches the tables it reads first, and no video.
    query = "select episode_id, count(*), sum(reward) from steps join rewards using (episode_id, step_index) group by 1 order by 1"
    before = lazy.fetched
    assert lazy.sql(query).equals(here.sql(query))
    after = lazy.fetched
    assert after["file_requests"] - before["file_requests"] == 4, (before, after)  # 2 episodes × 2 tables
    assert after["range_bytes"] == before["range_bytes"]
    # A chunk damaged in the bucket is refused when frame k needs it, naming the object.
    index = pq.read_table(local / "episodes" / "ep-000000000001" / "cam-depth.index.parquet")
    at = index["byte_offset"][k].as_py() + 10
    key = "lazy/episodes/ep-000000000001/cam-depth.mkv"
    body = bytearray(s3.get_object(Bucket=BUCKET, Key=key)["Body"].read())
    body[at] ^= 0x10
    s3.put_object(Bucket=BUCKET, Key=key, Body=bytes(body))
    with pytest.raises(hbl.HblError, match=rf"chunk {at // 16384} \(bytes .*SHA-256.*s3://{BUCKET}/{key}"):
        lazy.frames(1, "depth", k, k + 1)


def test_readers_in_several_processes_share_one_lazy_mirror(s3, tmp_path, monkeypatch):
    url = f"s3://{BUCKET}/shared"
    local = tmp_path / "local"
    record_reach(url, local, episodes=3, seed=4)
    cache = tmp_path / "shared-cache"
    monkeypatch.setenv("HBL_CACHE_DIR", str(cache))
    # Each process reads random frames of every camera, then one episode whole, and compares
    # them with the local recording; they race for the same partial copies.
    reader = (
        "import random, sys, numpy as np, hbl\n"
        "here, ds = hbl.Dataset(sys.argv[1]), hbl.Dataset(sys.argv[2], fetch='lazy')\n"
        "rng = random.Random(int(sys.argv[3]))\n"
        "for _ in range(40):\n"
        "    e = rng.choice(here.episode_ids()); k = rng.randrange(here.episodes()['frames_depth'][e].as_py())\n"
        "    for cam in ('depth', 'rgb'):\n"
        "        assert np.array_equal(ds.frames(e, cam, k, k + 1), here.frames(e, cam, k, k + 1)), (e, cam, k)\n"
        "e = int(sys.argv[3]) % 3\n"
        "assert np.array_equal(ds.frames(e, 'depth'), here.frames(e, 'depth'))\n"
    )
    procs = [subprocess.Popen([sys.executable, "-c", reader, str(local), url, str(seed)], stderr=subprocess.PIPE,
                              text=True) for seed in range(4)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    mirror = cache / "s3" / BUCKET / "shared" / "episodes"
    assert sorted(p.name for p in mirror.glob("*/cam-depth.mkv")) == ["cam-depth.mkv"] * 3
    assert not list(mirror.glob("*/.partial-cam-depth.mkv"))
