"""The peers of hbl's compacted state-only read: pyarrow and DuckDB reading the observation
column of the same shard tables, in steps/s (rows of the step tables per second).

`cargo bench --bench store` runs this on the compacted copy it has just measured and prints the
figures beside its own; it can also be run alone: `.venv/bin/python python/bench/state_read.py
DIR` on a compacted dataset. Each peer reads every `shards/*/steps.parquet` file's
`observation` column (a fixed-size list of float32) into one contiguous float32 array, with no
checksum: hbl's figure includes reading and checking the SHA-256 of each row group it decodes
(every column's bytes of it), theirs do not. Each peer runs `--repeats` times after one
warm-up, so every read is from the page cache, as hbl's are.
"""

from __future__ import annotations

import argparse
import glob
import os

from dataset import timed  # python/bench/dataset.py, beside this script


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dir", help="a compacted hbl dataset")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=os.cpu_count(), help="threads each peer may use")
    args = p.parse_args()
    files = sorted(glob.glob(os.path.join(args.dir, "shards", "shard-*", "steps.parquet")))
    if not files:
        raise SystemExit(f"{args.dir}: no shards/*/steps.parquet (not a compacted dataset)")

    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    pa.set_cpu_count(args.threads)
    pa.set_io_thread_count(args.threads)

    def pyarrow_read() -> int:
        table = pq.read_table(files, columns=["observation"], use_threads=args.threads > 1)
        obs = table.column("observation").combine_chunks()
        values = np.asarray(obs.flatten().to_numpy(zero_copy_only=False), dtype=np.float32)
        assert values.size % len(obs) == 0
        return len(obs)

    results = {f"pyarrow {pa.__version__}": timed(pyarrow_read, args.repeats)}
    try:
        import duckdb

        con = duckdb.connect()
        con.execute(f"SET threads = {args.threads}")
        listed = "[" + ", ".join("'" + f.replace("'", "''") + "'" for f in files) + "]"

        def duckdb_read() -> int:
            table = con.sql(f"SELECT observation FROM read_parquet({listed})").arrow()
            if isinstance(table, pa.RecordBatchReader):  # duckdb >= 1.4 answers a reader
                table = table.read_all()
            obs = table.column("observation").combine_chunks()
            values = np.asarray(obs.flatten().to_numpy(zero_copy_only=False), dtype=np.float32)
            assert values.size % len(obs) == 0
            return len(obs)

        results[f"DuckDB {duckdb.__version__}"] = timed(duckdb_read, args.repeats)
    except ImportError as e:
        results["DuckDB"] = str(e)
    for name, rates in results.items():
        if isinstance(rates, str):
            print(f"peer {name}: not measured ({rates})")
        else:
            print(f"peer {name}: {min(rates):.0f} {max(rates):.0f}")


if __name__ == "__main__":
    main()
