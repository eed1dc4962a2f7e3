"""MCAP schemas, writer and reader; the indexer (MCAP -> Parquet); the DuckDB catalog (to come)."""
