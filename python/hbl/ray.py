"""`hbl.ray`: one `hbl record` run fanned out over a Ray cluster, then joined.

    import hbl.ray
    report = hbl.ray.record("data/nm", shards=16, env="needle:two-gates",
                            policy="ou:expert:sigma=0.2", episodes=2000, size=64)

or from a shell, with the `hbl record` flags after `--`:

    python -m hbl.ray --out data/nm --shards 16 -- --env needle:two-gates --episodes 2000

Shard K of N is one Ray task that runs `hbl record --shard K/N` (the episode ids ≡ K mod N of
the whole run) into a directory of its own; when all N are done, one `hbl store merge` joins
them into `out`. An episode's content depends only on the run seed and its id, so the merged
dataset holds the same step tables, frames and rewards, byte for byte, as one unsharded
`hbl record` of the same flags. A shard whose task fails (a non-zero exit, a killed process,
a lost worker) is run again from scratch into a fresh directory, up to `retries` times, so a
retry leaves nothing of the failed attempt behind and the result stays byte-identical; each
failure and each finished shard is logged (`logging`, logger `hbl.ray`) and counted in the
report.

Ray schedules; hbl records. Every node needs the `hbl` binary (`hbl_bin`, else `$HBL_BIN`,
else `hbl` on the node's PATH) and `out`'s parent on a file system they all see (NFS, a
cluster volume). The same fan-out without Ray, as a Kubernetes Indexed Job or a Slurm array,
is in docs/fan-out.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("hbl.ray")

# Flags `record` sets itself; passing them in `extra` would contradict it.
_OWN_FLAGS = ("--out", "--shard", "--append")


@dataclass
class ShardReport:
    """One shard's outcome: `attempts` tasks ran (the last succeeded), the failed ones' errors."""

    shard: int
    episodes: int
    steps: int
    bytes: int
    wall_s: float
    attempts: int
    errors: list[str] = field(default_factory=list)


@dataclass
class RecordReport:
    """The merged dataset `out` and each shard's report, in shard order."""

    out: str
    episodes: int
    steps: int
    shards: list[ShardReport]
    record_wall_s: float
    merge_wall_s: float


def _hbl(hbl_bin: str | None) -> str:
    return hbl_bin or os.environ.get("HBL_BIN") or "hbl"


def _record_shard(hbl_bin: str, args: list[str], shard: int, count: int, dest: str) -> dict:
    """Body of one Ray task: `hbl record ARGS --shard K/N` into a fresh attempt directory
    beside `dest`, renamed to `dest` once it succeeded; returns the shard's `store info`."""
    dest_path = Path(dest)
    attempt = dest_path.with_name(f"{dest_path.name}.attempt-{uuid.uuid4().hex[:8]}")
    cmd = [hbl_bin, "-q", "record", *args, "--shard", f"{shard}/{count}", "--out", str(attempt)]
    start = time.monotonic()
    try:
        run = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as e:
        raise RuntimeError(f"shard {shard}/{count}: cannot run {hbl_bin}: {e}") from e
    if run.returncode != 0:
        shutil.rmtree(attempt, ignore_errors=True)
        last = run.stderr.strip().splitlines()[-1:] or ["no message"]
        how = f"was killed by signal {-run.returncode}" if run.returncode < 0 else f"exited {run.returncode}"
        raise RuntimeError(f"shard {shard}/{count}: hbl record {how}: {last[0]}")
    wall_s = time.monotonic() - start
    shutil.rmtree(dest_path, ignore_errors=True)
    os.replace(attempt, dest_path)
    info = subprocess.run([hbl_bin, "store", "info", "--json", str(dest_path)], capture_output=True, text=True)
    if info.returncode != 0:
        raise RuntimeError(f"shard {shard}/{count}: hbl store info {dest_path}: {info.stderr.strip()}")
    meta = json.loads(info.stdout)
    return {"episodes": meta["episodes"], "steps": meta["steps"], "bytes": meta["bytes"], "wall_s": wall_s}


def record(
    out: str | os.PathLike,
    shards: int,
    *,
    env: str,
    episodes: int,
    policy: str | None = None,
    seed: int = 0,
    size: int | None = None,
    cameras: str | None = None,
    workers: int = 1,
    extra: list[str] | tuple[str, ...] = (),
    retries: int = 2,
    hbl_bin: str | None = None,
    shard_dir: str | os.PathLike | None = None,
    keep_shards: bool = False,
) -> RecordReport:
    """Records `episodes` episodes of `env` as `shards` Ray tasks and merges them into the new
    dataset `out` (it must not exist). `policy`, `seed`, `size`, `cameras` and `workers` (each
    task's environments) are `hbl record`'s flags, `extra` any others. The shards are written
    under `shard_dir` (default: `OUT.shards` beside `out`) and removed after the merge unless
    `keep_shards`. Uses the running Ray cluster, or starts a local one (`ray.init()`).

    Raises `ValueError` for bad arguments before any task starts, and `RuntimeError` naming the
    shard when one still fails after `retries` retries (the finished shards are kept then, and
    `out` is not written)."""
    import ray

    out = Path(out)
    if shards < 1:
        raise ValueError(f"shards {shards}: at least 1")
    if episodes < shards:
        raise ValueError(f"episodes {episodes} < shards {shards}: a shard would record nothing")
    if retries < 0:
        raise ValueError(f"retries {retries}: at least 0")
    if out.exists():
        raise ValueError(f"{out} exists: the merged dataset must be a new directory")
    taken = [f for f in extra if f.split("=")[0] in _OWN_FLAGS]
    if taken:
        raise ValueError(f"extra flags {taken}: hbl.ray.record sets --out and --shard itself")
    args = ["--env", env, "--episodes", str(episodes), "--seed", str(seed), "--workers", str(workers)]
    for flag, value in (("--policy", policy), ("--size", size), ("--cameras", cameras)):
        if value is not None:
            args += [flag, str(value)]
    args += list(extra)
    exe = _hbl(hbl_bin)
    root = Path(shard_dir) if shard_dir is not None else out.with_name(out.name + ".shards")
    root.mkdir(parents=True, exist_ok=True)
    dests = [str((root / f"shard-{k:04}-of-{shards:04}").resolve()) for k in range(shards)]

    if not ray.is_initialized():
        ray.init(logging_level="ERROR", include_dashboard=False)
    task = ray.remote(num_cpus=workers, max_retries=0)(_record_shard)
    start = time.monotonic()
    pending = {task.remote(exe, args, k, shards, dests[k]): k for k in range(shards)}
    attempts = [1] * shards
    errors: list[list[str]] = [[] for _ in range(shards)]
    done: dict[int, dict] = {}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        ref = ready[0]
        k = pending.pop(ref)
        try:
            done[k] = ray.get(ref)
        except Exception as e:  # a task's own error, a killed worker, a lost node
            message = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
            errors[k].append(message)
            if attempts[k] > retries:
                for other in pending:
                    ray.cancel(other)
                raise RuntimeError(
                    f"shard {k}/{shards} failed {attempts[k]} times; last: {message} "
                    f"(finished shards kept in {root})"
                ) from e
            attempts[k] += 1
            log.warning("shard %d/%d failed (attempt %d): %s; running it again", k, shards, attempts[k] - 1, message)
            pending[task.remote(exe, args, k, shards, dests[k])] = k
            continue
        log.info(
            "shard %d/%d done: %d episodes, %d steps in %.1f s (%d of %d shards)",
            k, shards, done[k]["episodes"], done[k]["steps"], done[k]["wall_s"], len(done), shards,
        )
    record_wall_s = time.monotonic() - start

    start = time.monotonic()
    merge = subprocess.run([exe, "-q", "store", "merge", *dests, str(out)], capture_output=True, text=True)
    if merge.returncode != 0:
        raise RuntimeError(f"hbl store merge into {out} exited {merge.returncode}: {merge.stderr.strip()}")
    merge_wall_s = time.monotonic() - start
    if not keep_shards:
        shutil.rmtree(root, ignore_errors=True)
    reports = [
        ShardReport(k, d["episodes"], d["steps"], d["bytes"], d["wall_s"], attempts[k], errors[k])
        for k, d in sorted(done.items())
    ]
    return RecordReport(
        out=str(out),
        episodes=sum(r.episodes for r in reports),
        steps=sum(r.steps for r in reports),
        shards=reports,
        record_wall_s=record_wall_s,
        merge_wall_s=merge_wall_s,
    )


def main(argv: list[str] | None = None) -> int:
    """`python -m hbl.ray --out DIR --shards N [--retries R] [--hbl PATH] -- RECORD-FLAGS`."""
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:
        cut = argv.index("--")
        own, rest = argv[:cut], argv[cut + 1 :]
    else:
        own, rest = argv, []
    parser = argparse.ArgumentParser(
        prog="python -m hbl.ray",
        description="hbl record fanned out over a Ray cluster: N shards, then one hbl store merge. "
        "The hbl record flags (--env and --episodes at least) follow `--`.",
    )
    parser.add_argument("--out", required=True, help="the merged dataset (a new directory)")
    parser.add_argument("--shards", type=int, required=True, help="number of Ray tasks (shards)")
    parser.add_argument("--retries", type=int, default=2, help="retries of a failed shard (default 2)")
    parser.add_argument("--hbl", default=None, help="the hbl binary on every node (default $HBL_BIN, else hbl)")
    parser.add_argument("--keep-shards", action="store_true", help="keep the shard directories after the merge")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: the running one, else a local one)")
    ns = parser.parse_args(own)
    rec = argparse.ArgumentParser(prog="hbl record flags", add_help=False)
    rec.add_argument("--env", required=True)
    rec.add_argument("--episodes", type=int, required=True)
    rec.add_argument("--policy")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--size", type=int)
    rec.add_argument("--cameras")
    rec.add_argument("--workers", type=int, default=1)
    flags, extra = rec.parse_known_args(rest)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if ns.address is not None:
        import ray

        ray.init(address=ns.address, logging_level="ERROR")
    try:
        report = record(
            ns.out, ns.shards, env=flags.env, episodes=flags.episodes, policy=flags.policy,
            seed=flags.seed, size=flags.size, cameras=flags.cameras, workers=flags.workers,
            extra=extra, retries=ns.retries, hbl_bin=ns.hbl, keep_shards=ns.keep_shards,
        )
    except (ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2 if isinstance(e, ValueError) else 1
    retried = sum(r.attempts - 1 for r in report.shards)
    print(
        f"recorded {report.episodes} episodes, {report.steps} steps in {len(report.shards)} shards "
        f"({report.record_wall_s:.1f} s, {retried} retries), merged in {report.merge_wall_s:.1f} s into {report.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
