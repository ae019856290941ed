"""SQL over a dataset's Parquet files, with the real clients: DuckDB and Polars read the step
and reward tables directly, loose and compacted, and their per-episode sums equal the rewards
hbl.Dataset reads (and the episode table's returns).

A reward table has no episode_id column: it is aligned row for row with the step table beside
it (an episode's directory when loose, its shard's when compacted), whose episode_id column
says which episode each row belongs to. So the queries join each reward file to the step file
in the same directory on the row number, which works for either layout and a mix of both."""

import duckdb
import polars as pl
import pytest

import hbl

# The queries of README's "SQL over a dataset", as written there.
DUCKDB_RETURNS = """
select s.episode_id, sum(r.reward) as return
from read_parquet('{root}/**/steps.parquet', filename = true, file_row_number = true) s
join read_parquet('{root}/**/reward-v1.parquet', filename = true, file_row_number = true) r
  on parse_dirpath(s.filename) = parse_dirpath(r.filename) and s.file_row_number = r.file_row_number
group by 1 order by 1
"""


def polars_returns(root):
    def scan(name, column):
        return pl.scan_parquet(f"{root}/**/{name}", include_file_paths="file").select(
            pl.col("file").str.replace(r"/[^/]+$", "").alias("dir"),
            pl.int_range(pl.len()).over("file").alias("row"),
            column,
        )

    return (
        scan("steps.parquet", "episode_id")
        .join(scan("reward-v1.parquet", "reward"), on=["dir", "row"])
        .group_by("episode_id")
        .agg(pl.col("reward").sum())
        .sort("episode_id")
        .collect()
    )


def dataset_returns(path):
    ds = hbl.Dataset(path)
    sums = {}
    for e in ds.episode_ids():
        values = ds.rewards(e, "v1").column("reward").to_pylist()
        assert values[-1] is None  # the final observation's row
        sums[e] = sum(values[:-1])
    returns = {r["episode_id"]: r["return_v1"] for r in ds.episodes().to_pylist()}
    assert sums.keys() == returns.keys() and len(sums) == 3
    for e in sums:
        assert sums[e] == pytest.approx(returns[e], abs=1e-9)
    return sums


def check(rows, want):
    got = {int(e): r for e, r in rows}
    assert got.keys() == want.keys(), (got, want)
    for e in want:
        assert got[e] == pytest.approx(want[e], abs=1e-9), (e, got[e], want[e])


@pytest.mark.parametrize("layout", ["loose", "compacted"])
def test_duckdb_sums_rewards_by_episode(datasets, layout):
    root = datasets[layout]
    has_shards = (root / "shards").is_dir()
    assert has_shards == (layout == "compacted")
    check(duckdb.sql(DUCKDB_RETURNS.format(root=root)).fetchall(), dataset_returns(root))


@pytest.mark.parametrize("layout", ["loose", "compacted"])
def test_polars_sums_rewards_by_episode(datasets, layout):
    root = datasets[layout]
    check(polars_returns(root).rows(), dataset_returns(root))


@pytest.mark.parametrize("layout", ["loose", "compacted"])
def test_duckdb_counts_steps(datasets, layout):
    # One step row per observation: length + 1 per episode.
    want = {r["episode_id"]: r["length"] + 1 for r in hbl.Dataset(datasets["loose"]).episodes().to_pylist()}
    root = datasets[layout]
    rows = duckdb.sql(
        f"select episode_id, count(*) from '{root}/**/steps.parquet' group by 1 order by 1"
    ).fetchall()
    assert dict(rows) == want, (layout, rows)
