"""SQL over a dataset's Parquet files, with the real clients: DuckDB and Polars read the step
and reward tables directly, loose and compacted, and their per-episode sums equal the rewards
hbl.Dataset reads (and the episode table's returns); hbl.Dataset.sql gives the same through
views over the committed tables, also where a glob over the files goes wrong.

Since format version 3 every row of a reward table names its episode (`episode_id`), so one
line of DuckDB or Polars over a glob of `reward-v1.parquet` sums rewards per episode. Reward
tables written before version 3 have no episode_id column: they are aligned row for row with
the step table beside them (an episode's directory when loose, its shard's when compacted),
whose episode_id column says which episode each row belongs to. The join of each reward file
to the step file in the same directory on the row number works on either, and on a mix."""

import shutil

import duckdb
import polars as pl
import pyarrow as pa
import pytest

import hbl
from conftest import run_hbl

# The queries of README's "SQL over a dataset", as written there.
DUCKDB_RETURNS = """
select s.episode_id, sum(r.reward) as return
from read_parquet('{root}/**/steps.parquet', filename = true, file_row_number = true) s
join read_parquet('{root}/**/reward-v1.parquet', filename = true, file_row_number = true) r
  on parse_dirpath(s.filename) = parse_dirpath(r.filename) and s.file_row_number = r.file_row_number
group by 1 order by 1
"""


# The one line, as README's "SQL over a dataset" gives it.
DUCKDB_ONE_LINE = "select episode_id, sum(reward) from '{root}/**/reward-v1.parquet' group by 1 order by 1"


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
def test_one_line_of_duckdb_or_polars_sums_rewards_by_episode(datasets, layout):
    root = datasets[layout]
    want = dataset_returns(root)
    check(duckdb.sql(DUCKDB_ONE_LINE.format(root=root)).fetchall(), want)
    rows = (
        pl.scan_parquet(f"{root}/**/reward-v1.parquet")
        .group_by("episode_id")
        .agg(pl.col("reward").sum())
        .sort("episode_id")
        .collect()
        .rows()
    )
    check(rows, want)
    # Each row names its episode, the final observation's row (null reward) included.
    lengths = {r["episode_id"]: r["length"] for r in hbl.Dataset(root).episodes().to_pylist()}
    counts = duckdb.sql(
        f"select episode_id, count(*), count(reward) from '{root}/**/reward-v1.parquet' group by 1"
    ).fetchall()
    assert {e: (n, k) for e, n, k in counts} == {e: (n + 1, n) for e, n in lengths.items()}


def old_layout(root, episode):
    """Rewrites a loose episode's reward-v1 table as hbl wrote it before format version 3 (no
    episode_id column), with its commit record's size and digest to match."""
    import hashlib
    import json

    import pyarrow.parquet as pq

    ep = root / "episodes" / f"ep-{episode:012}"
    table = pq.read_table(ep / "reward-v1.parquet")
    assert table.column_names == ["episode_id", "step_index", "reward"]
    pq.write_table(table.drop_columns(["episode_id"]), ep / "reward-v1.parquet", compression="zstd")
    data = (ep / "reward-v1.parquet").read_bytes()
    record = json.loads((ep / "commit.json").read_text())
    for f in record["files"]:
        if f["name"] == "reward-v1.parquet":
            f["size_bytes"], f["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    (ep / "commit.json").write_text(json.dumps(record, indent=2))


def test_reward_tables_of_both_layouts_read_alike(datasets, tmp_path):
    # A dataset with an episode whose reward table predates format version 3, beside ones
    # that have episode_id: hbl reads both, the join and Dataset.sql sum both.
    root = tmp_path / "mixed"
    shutil.copytree(datasets["loose"], root)
    old_layout(root, 1)
    verified = run_hbl("store", "verify", str(root))
    assert verified.startswith("ok: 3 of 3 episodes intact"), verified
    ds = hbl.Dataset(root)
    want = dataset_returns(root)
    assert ds.rewards(1).column_names == ["episode_id", "step_index", "reward"]
    check(duckdb.sql(DUCKDB_RETURNS.format(root=root)).fetchall(), want)
    check([tuple(r.values()) for r in ds.sql(SQL_RETURNS).to_pylist()], want)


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


SQL_RETURNS = "select episode_id, sum(reward) from rewards group by 1 order by 1"


@pytest.mark.parametrize("layout", ["loose", "compacted"])
def test_dataset_sql_views(datasets, layout):
    root = datasets[layout]
    ds = hbl.Dataset(root)
    out = ds.sql(SQL_RETURNS)
    assert isinstance(out, pa.Table)
    check([tuple(r.values()) for r in out.to_pylist()], dataset_returns(root))
    # Every stored step row, with the rewards aligned to it (the last of an episode null).
    steps = ds.sql("select episode_id, step_index, observation from steps order by 1, 2")
    want = pa.concat_tables([ds.steps(e).select(["episode_id", "step_index", "observation"]) for e in ds.episode_ids()])
    # DuckDB's types are its own (a list for a fixed-size list, nullable columns): values.
    assert steps.to_pylist() == want.to_pylist()
    joined = ds.sql(
        "select count(*) as rows, count(reward) as rewards, sum(e.length) filter (where s.step_index = 0) as lengths "
        "from steps s join rewards r using (episode_id, step_index) join episodes e using (episode_id)"
    ).to_pylist()[0]
    assert joined["rows"] == steps.num_rows and joined["rewards"] == joined["lengths"] == steps.num_rows - len(ds)


def test_dataset_sql_reads_a_replaced_reward_version_under_its_shard_name(datasets, tmp_path):
    root = tmp_path / "reshaped"
    shutil.copytree(datasets["compacted"], root)
    run_hbl("reshape", "--reward", "v2", str(root), "-q")
    params = tmp_path / "params.toml"
    params.write_text("pass_bonus = 5.0\n")
    run_hbl("reshape", "--reward", "v1", "--params", str(params), "--name", "v2", "--force", str(root), "-q")
    ds = hbl.Dataset(root)
    want = {}
    for e in ds.episode_ids():
        values = ds.rewards(e, "v2").column("reward").to_pylist()
        want[e] = sum(values[:-1])
    check([tuple(r.values()) for r in ds.sql(SQL_RETURNS, reward="v2").to_pylist()], want)
    # The replacement is a shard table of another name: a glob for reward-v2.parquet misses it.
    assert not list(root.glob("**/reward-v2.parquet"))


def test_dataset_sql_ignores_the_leftovers_of_an_interrupted_compaction(datasets, tmp_path):
    # A killed `hbl store compact` can leave an episode's loose tables beside the commit
    # record that already points at its shard: a glob counts that episode twice.
    root = tmp_path / "leftovers"
    shutil.copytree(datasets["compacted"], root)
    for name in ("steps.parquet", "reward-v1.parquet"):
        shutil.copy(datasets["loose"] / "episodes/ep-000000000000" / name, root / "episodes/ep-000000000000" / name)
    want = dataset_returns(root)
    globbed = dict(duckdb.sql(DUCKDB_RETURNS.format(root=root)).fetchall())
    assert globbed[0] == pytest.approx(2 * want[0]), (globbed, want)
    check([tuple(r.values()) for r in hbl.Dataset(root).sql(SQL_RETURNS).to_pylist()], want)


def test_dataset_sql_errors_name_their_argument(datasets):
    ds = hbl.Dataset(datasets["loose"])
    with pytest.raises(ValueError, match=r"Dataset.sql\(reward='v9'\): no such reward version \(this dataset has: v1\)"):
        ds.sql("select 1", reward="v9")
    with pytest.raises(duckdb.Error, match="nope"):
        ds.sql("select * from nope")
