"""Steps per second of hbl.make_vec against Gymnasium's SyncVectorEnv over hbl.make, on the
same environment, mode and number of sub-environments, in one run (scripts/bench-python-vec.sh).

Each case is measured `--repeats` times (each at least `--seconds` of stepping after a
warm-up); the output gives the range and the ratio of medians. Actions are random, drawn in
advance into one int64 table whose rows are cycled, so neither side pays for drawing them.
EnvPool (C++) cannot run hbl's environments; where it imports, its CartPole-v1 rate, and
SyncVectorEnv's over Gymnasium's CartPole-v1, are printed beside as a reference point for
what a C++ vector environment gains over SyncVectorEnv on this machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import gymnasium as gym
import numpy as np

import hbl


def rate(step, actions, seconds: float) -> float:
    """Steps per second of `step(row)` over the cycled rows of `actions`, for `seconds`."""
    rows, n = actions.shape
    for k in range(min(rows, 20)):  # warm-up
        step(actions[k])
    calls, k = 0, 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(16):
            step(actions[k])
            k = (k + 1) % rows
        calls += 16
        now = time.perf_counter()
        if now >= deadline:
            return calls * n / (now - start)


def measure(make, n_actions: int, n: int, repeats: int, seconds: float, seed=0) -> list[float]:
    env = make()
    env.reset(seed=seed)
    actions = np.random.default_rng(0).integers(0, n_actions, size=(1024, n), dtype=np.int64)
    rates = [rate(env.step, actions, seconds) for _ in range(repeats)]
    env.close()
    return rates


def fmt(rates: list[float]) -> str:
    return f"{min(rates):>12,.0f} .. {max(rates):>12,.0f} steps/s (median {statistics.median(rates):,.0f})"


def hbl_case(label, env_id, n, repeats, seconds, **kwargs):
    n_actions = hbl.make(env_id, **kwargs).action_space.n
    ours = measure(lambda: hbl.make_vec(env_id, num_envs=n, **kwargs), n_actions, n, repeats, seconds)
    sync = measure(
        lambda: gym.vector.SyncVectorEnv([lambda: hbl.make(env_id, **kwargs) for _ in range(n)]),
        n_actions,
        n,
        repeats,
        seconds,
    )
    ratio = statistics.median(ours) / statistics.median(sync)
    print(f"{label}: {env_id} {kwargs}, {n} envs")
    print(f"  hbl.make_vec               {fmt(ours)}")
    print(f"  SyncVectorEnv(hbl.make)    {fmt(sync)}")
    print(f"  ratio make_vec / SyncVectorEnv: {ratio:,.1f}x")
    return ours


def envpool_case(n, repeats, seconds):
    try:
        import envpool
    except ImportError as e:
        print(f"EnvPool: not measured: it does not import here ({e}); "
              "scripts/bench-python-vec.sh tries `pip install envpool` into .venv")
        return
    threads = os.cpu_count() or 1
    pool = measure(
        lambda: envpool.make("CartPole-v1", env_type="gymnasium", num_envs=n, batch_size=n,
                             num_threads=threads, seed=0),
        2, n, repeats, seconds, seed=None,  # EnvPool takes its seed in make
    )
    sync = measure(lambda: gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="sync"),
                   2, n, repeats, seconds)
    print(f"reference (not hbl's environments; EnvPool cannot run them): CartPole-v1, {n} envs")
    print(f"  EnvPool {envpool.__version__} ({threads} threads) {fmt(pool)}")
    print(f"  SyncVectorEnv(CartPole-v1) {fmt(sync)}")
    print(f"  ratio EnvPool / SyncVectorEnv: {statistics.median(pool) / statistics.median(sync):,.1f}x")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seconds", type=float, default=2.0, help="stepping time per repeat")
    p.add_argument("--env", default="needle:two-gates")
    p.add_argument("--state-envs", type=int, default=256)
    p.add_argument("--image-envs", type=int, default=64)
    p.add_argument("--image-size", type=int, default=64)
    args = p.parse_args()
    if args.repeats < 3:
        p.error("--repeats: at least 3")
    print(f"{os.cpu_count()} CPUs, RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    state = hbl_case("state", args.env, args.state_envs, args.repeats, args.seconds, obs="state")
    image = hbl_case("image", args.env, args.image_envs, args.repeats, args.seconds,
                     obs="image", size=args.image_size)
    envpool_case(args.state_envs, args.repeats, args.seconds)
    for label, rates, target in (("state", state, 1_000_000), ("image", image, 20_000)):
        verdict = "meets" if min(rates) >= target else "is short of"
        print(f"target: {label} mode {verdict} {target:,} steps/s (slowest repeat {min(rates):,.0f})")


if __name__ == "__main__":
    main()
