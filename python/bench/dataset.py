"""Reading a dataset from Python: hbl.Dataset against the peers a user would otherwise reach for,
on the same files, in one run (scripts/bench-python-dataset.sh).

- Steps: `hbl.Dataset.steps(e)` (hbl decodes the Parquet in Rust after checking its SHA-256,
  and hands the record batches over through the Arrow C stream interface) against
  `pyarrow.parquet.read_table` and `pyarrow.parquet.ParquetFile(...).read()` of the same
  `steps.parquet` files (no checksum), in steps/s.
- Frames: `hbl.Dataset.frames(e, camera)` (decoded in Rust into one uint8 array) against PyAV
  decoding the same video files to `rgb24` numpy arrays, and OpenCV's `VideoCapture` where it
  imports, in frames/s.

Each case runs `--repeats` times over every episode; the output gives the range and the ratio
of medians. Without `--data`, the dataset is recorded first (`hbl record`, needle:two-gates,
random policy, a 64 px mono camera) into a temporary directory.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tempfile
import time

import numpy as np

import hbl


def timed(fn, repeats: int) -> list[float]:
    """Items per second of `fn()` (which returns how many it read), `repeats` times after one
    warm-up run."""
    fn()
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - start))
    return rates


def report(label: str, unit: str, ours: list[float], peers: dict[str, list[float] | str]) -> None:
    lo, hi = min(ours), max(ours)
    print(f"{label}: hbl.Dataset {lo:,.0f}–{hi:,.0f} {unit}")
    for name, rates in peers.items():
        if isinstance(rates, str):
            print(f"  {name}: not measured ({rates})")
            continue
        ratio = statistics.median(ours) / statistics.median(rates)
        print(f"  {name} {min(rates):,.0f}–{max(rates):,.0f} {unit}; hbl / {name} = {ratio:.2f}")


def episode_dir(root: str, e: int) -> str:
    return os.path.join(root, "episodes", f"ep-{e:012d}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="a loose dataset with an RGB camera (default: record one)")
    p.add_argument("--episodes", type=int, default=200, help="episodes to record without --data")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            root = os.path.join(tmp, "data")
            hbl_bin = os.environ.get("HBL_BIN", "target/release/hbl")
            subprocess.run(
                [hbl_bin, "-q", "record", "--env", "needle:two-gates", "--policy", "random",
                 "--episodes", str(args.episodes), "--cameras", "mono", "--size", "64",
                 "--seed", "1", "--out", root],
                check=True,
            )
        ds = hbl.Dataset(root)
        ids = ds.episode_ids()
        camera = ds.cameras[0]
        table = ds.episodes()
        if any(s is not None for s in table.column("shard").to_pylist()):
            raise SystemExit(f"{root} is compacted: the peers read per-episode files, give a loose dataset")
        rows = sum(table.column("length").to_pylist()) + len(ids)
        ext = next(f for f in os.listdir(episode_dir(root, ids[0])) if f.startswith(f"cam-{camera}.") and not f.endswith(".parquet"))
        print(f"dataset {root}: {len(ids)} episodes, {rows:,} step rows and frames, camera {camera} ({ext}), "
              f"{os.cpu_count()} CPUs, {args.repeats} repeats each")

        def hbl_steps() -> int:
            return sum(ds.steps(e).num_rows for e in ids)

        import pyarrow.parquet as pq

        def pyarrow_steps() -> int:
            return sum(pq.read_table(os.path.join(episode_dir(root, e), "steps.parquet")).num_rows for e in ids)

        def parquet_file_steps() -> int:  # no dataset discovery: pyarrow's lighter path
            return sum(pq.ParquetFile(os.path.join(episode_dir(root, e), "steps.parquet")).read().num_rows for e in ids)

        report("steps", "steps/s", timed(hbl_steps, args.repeats), {
            "pyarrow.parquet.read_table": timed(pyarrow_steps, args.repeats),
            "pyarrow.parquet.ParquetFile.read": timed(parquet_file_steps, args.repeats),
        })

        def hbl_frames() -> int:
            return sum(len(ds.frames(e, camera)) for e in ids)

        peers: dict[str, list[float] | str] = {}
        try:
            import av

            def pyav_frames() -> int:
                n = 0
                for e in ids:
                    with av.open(os.path.join(episode_dir(root, e), ext)) as c:
                        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
                        n += len(np.stack(frames))
                return n

            peers[f"PyAV {av.__version__}"] = timed(pyav_frames, args.repeats)
        except ImportError as e:
            peers["PyAV"] = str(e)
        try:
            import cv2

            def opencv_frames() -> int:
                n = 0
                for e in ids:
                    cap = cv2.VideoCapture(os.path.join(episode_dir(root, e), ext))
                    frames = []
                    while True:
                        ok, f = cap.read()
                        if not ok:
                            break
                        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
                    cap.release()
                    n += len(np.stack(frames))
                return n

            peers[f"OpenCV {cv2.__version__}"] = timed(opencv_frames, args.repeats)
        except ImportError as e:
            peers["OpenCV"] = str(e)
        report("frames", "frames/s", timed(hbl_frames, args.repeats), peers)


if __name__ == "__main__":
    main()
