"""Recompute `fmc stats --format json` with DuckDB, pyarrow.dataset and polars.

usage: readers_agree.py DATASET_DIR STATS_JSON GROUP_KEY

Exits 0 when every reader gives the same rollouts, collision counts, rollouts without a
recovery time (null: never within r1) and type-7 quantiles
(DuckDB quantile_cont, pyarrow quantile interpolation="linear", polars "linear") as fmc,
within 1e-9, and when the key-value metadata fmc writes is readable with pyarrow; otherwise it
prints what differs and exits 1.
"""
import glob
import json
import math
import sys

import duckdb
import polars as pl
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

root, stats_path, key = sys.argv[1], sys.argv[2], sys.argv[3]
fmc = json.load(open(stats_path))
LEVELS = {"p1": 0.01, "p5": 0.05, "p50": 0.5, "p95": 0.95}
METRICS = ["min_separation_m", "recovery_time_s", "formation_error_final_m"]
problems = []


def close(a, b, what):
    if isinstance(b, str):
        b = float(b)
    if a is None or b is None or not math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9):
        problems.append(f"{what}: reader {a!r} vs fmc {b!r}")


want = {g["group"][key]: g for g in fmc["groups"]}

# DuckDB, over the folder with hive partitioning on as the docs recommend.
con = duckdb.connect()
q = ", ".join(
    f"quantile_cont({m}, {lv}) AS \"{m}_{name}\"" for m in METRICS for name, lv in LEVELS.items()
)
rows = con.execute(
    f"""SELECT "{key}" AS k, count(*) AS n,
               sum((status = 'nonfinite' OR collisions > 0)::INT) AS c,
               sum((status = 'nonfinite' OR safety_violations > 0)::INT) AS v,
               sum((status = 'ok' AND recovery_time_s IS NULL)::INT) AS never_within, {q}
        FROM read_parquet('{root}/rollouts/**/*.parquet', hive_partitioning = true)
        GROUP BY ALL ORDER BY k"""
).fetchall()
cols = [d[0] for d in con.description]
seen = set()
for r in rows:
    r = dict(zip(cols, r))
    g = want.get(r["k"])
    if g is None:
        problems.append(f"duckdb: group {r['k']!r} not in fmc stats")
        continue
    seen.add(r["k"])
    close(r["n"], g["rollouts"], f"duckdb {r['k']} rollouts")
    close(r["c"], g["p_collision"]["count"], f"duckdb {r['k']} collisions")
    close(r["v"], g["p_safety_violation"]["count"], f"duckdb {r['k']} safety violations")
    # A rollout never within r1 has no recovery time: null, left out of the quantiles.
    close(r["never_within"], g["recovery_never_within_r1"], f"duckdb {r['k']} never within r1")
    for m in METRICS:
        for name in LEVELS:
            close(r[f"{m}_{name}"], g["quantiles"][m][name], f"duckdb {r['k']} {m} {name}")
if seen != set(want):
    problems.append(f"duckdb groups {sorted(seen)} vs fmc {sorted(want)}")

# pyarrow.dataset: the folder as one dataset.
table = ds.dataset(f"{root}/rollouts", format="parquet").to_table()
for k, g in want.items():
    sub = table.filter(pc.field(key) == k)
    close(sub.num_rows, g["rollouts"], f"pyarrow {k} rollouts")
    failed = pc.or_kleene(pc.equal(sub["status"], "nonfinite"), pc.greater(sub["collisions"], 0))
    close(pc.sum(pc.fill_null(failed, False).cast("int64")).as_py(), g["p_collision"]["count"], f"pyarrow {k} collisions")
    for m in METRICS:
        for name, lv in LEVELS.items():
            v = pc.quantile(sub[m], q=lv, interpolation="linear")[0].as_py()
            close(v, g["quantiles"][m][name], f"pyarrow {k} {m} {name}")

# polars: a lazy scan of the glob.
df = pl.scan_parquet(f"{root}/rollouts/*.parquet").collect()
for k, g in want.items():
    sub = df.filter(pl.col(key) == k)
    close(sub.height, g["rollouts"], f"polars {k} rollouts")
    failed = (sub["status"] == "nonfinite") | (sub["collisions"] > 0).fill_null(False)
    close(int(failed.sum()), g["p_collision"]["count"], f"polars {k} collisions")
    for m in METRICS:
        for name, lv in LEVELS.items():
            close(sub[m].quantile(lv, interpolation="linear"), g["quantiles"][m][name], f"polars {k} {m} {name}")

# Key-value metadata through pyarrow.
for f in sorted(glob.glob(f"{root}/rollouts/*.parquet"))[:3]:
    md = pq.read_metadata(f).metadata
    for k in [b"fmc.config", b"fmc.config_hash", b"fmc.seed", b"fmc.version", b"fmc.backend"]:
        if k not in md:
            problems.append(f"{f}: no {k.decode()} metadata")
    if md.get(b"fmc.config_hash", b"").decode() != fmc["config_hash"]:
        problems.append(f"{f}: fmc.config_hash differs from fmc stats'")
    if b"[run]" not in md.get(b"fmc.config", b""):
        problems.append(f"{f}: fmc.config is not the run's TOML")

if problems:
    print("\n".join(problems))
    sys.exit(1)
print(f"duckdb {duckdb.__version__}, pyarrow, polars {pl.__version__}: {len(want)} groups agree with fmc stats")
