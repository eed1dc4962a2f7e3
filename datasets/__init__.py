"""The platform's memory: MCAP rollout files, the Parquet index, and the DuckDB catalog.

    from datasets import connect
    con = connect("runs")                       # read-only, sandboxed, with the named views
    con.sql("SELECT * FROM lap_times ORDER BY lap_time_s LIMIT 5").show()
"""

from __future__ import annotations

from datasets.catalog import build_catalog, connect, run_query

__all__ = ["build_catalog", "connect", "run_query"]
