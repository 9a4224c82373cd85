"""SQL over a dataset with DuckDB: the chunk files are the view ``runs``."""

from __future__ import annotations

from pathlib import Path

from .store import chunk_files


def connect(dataset: str | Path):
    """A DuckDB connection with the view ``runs`` over the dataset's chunk files."""
    import duckdb

    files = chunk_files(dataset)
    if not files:
        raise FileNotFoundError(f"no chunk files under {str(dataset)!r}")
    con = duckdb.connect()
    listing = ", ".join("'" + str(f).replace("'", "''") + "'" for f in files)
    con.execute(f"CREATE VIEW runs AS SELECT * FROM read_parquet([{listing}])")
    return con


def query(dataset: str | Path, sql: str):
    """Run ``sql`` against the view ``runs``; returns a pandas DataFrame."""
    import duckdb

    con = connect(dataset)
    try:
        return con.execute(sql).df()
    except duckdb.Error as exc:
        raise ValueError(f"query failed: {exc}") from None
    finally:
        con.close()
