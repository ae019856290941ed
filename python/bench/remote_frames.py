"""Random frame reads of an s3:// dataset against a local copy, side by side in one run (see
scripts/bench-remote-frames.sh, which starts the S3 server and records the datasets).

For each camera, READS frames drawn at random (fixed seed) over every episode are read one at a
time with `hbl.Dataset.frames(e, camera, k, k + 1)`:
- `dir`: from the local recording;
- `s3 all`: `hbl.Dataset(url)` into an empty cache (every file downloaded first; the time
  includes that download), then the reads;
- `s3 lazy`: `hbl.Dataset(url, fetch="lazy")` into an empty cache, each read fetching the
  container's head and tail and the frame's GOP by range requests, each chunk checked.
Each line: wall seconds over RUNS runs (a range), and for the lazy mirror the bytes it fetched
per frame read and as a share of the camera's videos.

    python remote_frames.py LOCAL_DIR URL CACHE_ROOT [READS] [RUNS]
"""

from __future__ import annotations

import os
import random
import sys
import time
from pathlib import Path

import hbl


def video_bytes(local: Path, camera: str) -> int:
    return sum(p.stat().st_size for p in local.glob(f"episodes/*/cam-{camera}.*") if not p.name.endswith(".parquet"))


def draws(ds: hbl.Dataset, camera: str, reads: int) -> list[tuple[int, int]]:
    episodes = ds.episodes()
    ids = episodes["episode_id"].to_pylist()
    frames = episodes[f"frames_{camera}"].to_pylist()
    rng = random.Random(7)
    return [(ids[i], rng.randrange(frames[i])) for i in (rng.randrange(len(ids)) for _ in range(reads))]


def read_all(ds: hbl.Dataset, camera: str, picks: list[tuple[int, int]]) -> None:
    for e, k in picks:
        ds.frames(e, camera, k, k + 1)


def main() -> None:
    local, url, cache_root = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
    reads = int(sys.argv[4]) if len(sys.argv) > 4 else 200
    runs = int(sys.argv[5]) if len(sys.argv) > 5 else 3
    here = hbl.Dataset(local)
    print(f"{'camera':8} {'videos B':>10} | {'dir s':13} {'s3 all s':13} {'s3 lazy s':13} | "
          f"{'lazy B/read':>11} {'lazy share':>10} {'ranges/read':>11}")
    for camera in here.cameras:
        picks = draws(here, camera, reads)
        times: dict[str, list[float]] = {"dir": [], "all": [], "lazy": []}
        fetched = None
        for run in range(runs):
            t0 = time.perf_counter()
            read_all(here, camera, picks)
            times["dir"].append(time.perf_counter() - t0)
            for fetch in ("all", "lazy"):
                os.environ["HBL_CACHE_DIR"] = str(cache_root / f"{camera}-{fetch}-{run}")
                t0 = time.perf_counter()
                ds = hbl.Dataset(url, fetch=fetch)
                read_all(ds, camera, picks)
                times[fetch].append(time.perf_counter() - t0)
                if fetch == "lazy":
                    fetched = ds.fetched
        span = lambda xs: f"{min(xs):.2f}-{max(xs):.2f}"  # noqa: E731
        total = video_bytes(local, camera)
        per_read = fetched["range_bytes"] / reads
        print(f"{camera:8} {total:>10} | {span(times['dir']):13} {span(times['all']):13} {span(times['lazy']):13} | "
              f"{per_read:>11.0f} {fetched['range_bytes'] / total:>10.2f} {fetched['range_requests'] / reads:>11.2f}")


if __name__ == "__main__":
    main()
