"""SQL over a dataset with DuckDB: the chunk files are the view ``runs``, read-only by construction.

The connection may read the dataset's chunk files and nothing else: ``allowed_paths`` lists them,
``enable_external_access`` is then switched off (no other file, no network, no extension install)
and ``lock_configuration`` keeps it so.  On top of that only one read statement (``SELECT``,
including ``WITH``, ``DESCRIBE``, ``SUMMARIZE``, or ``EXPLAIN``) is accepted, decided by DuckDB's
own parser, so ``COPY``, ``ATTACH``, ``INSTALL``, ``CREATE``, ``SET`` … are refused before they run.
"""

from __future__ import annotations

from pathlib import Path

from .store import chunk_files, warn_if_incomplete

READ_STATEMENTS = ("SELECT", "EXPLAIN")


class QueryRefused(ValueError):
    """The SQL is not a single read statement; the message says why."""


def _quote(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


def connect(dataset: str | Path):
    """A locked-down DuckDB connection with the view ``runs`` over the dataset's chunk files."""
    import duckdb

    files = [str(f.resolve()) for f in chunk_files(dataset)]
    if not files:
        raise FileNotFoundError(f"no chunk files under {str(dataset)!r}")
    warn_if_incomplete(dataset)
    listing = ", ".join(_quote(f) for f in files)
    con = duckdb.connect(config={"autoinstall_known_extensions": False, "autoload_known_extensions": False})
    con.execute(f"SET allowed_paths = [{listing}]")
    con.execute("SET enable_external_access = false")
    con.execute(f"CREATE VIEW runs AS SELECT * FROM read_parquet([{listing}])")
    con.execute("SET lock_configuration = true")
    return con


def check_read_only(con, sql: str) -> None:
    """Refuse anything but one read statement (DuckDB's parser decides)."""
    import duckdb

    if not sql.strip():
        raise QueryRefused("the SQL is empty: give one SELECT over the view 'runs'")
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryRefused(f"the SQL does not parse: {str(exc).splitlines()[0]}") from None
    if len(statements) != 1:
        raise QueryRefused(f"one statement only (got {len(statements)}): give one SELECT over the view 'runs'")
    kind = statements[0].type.name
    if kind not in READ_STATEMENTS:
        raise QueryRefused(f"{kind} statements are refused: queries are read-only (SELECT over the view 'runs')")


def query(dataset: str | Path, sql: str):
    """Run one read-only ``sql`` statement against the view ``runs``; returns a pandas DataFrame."""
    import duckdb

    con = connect(dataset)
    try:
        check_read_only(con, sql)
        return con.execute(sql).df()
    except duckdb.Error as exc:
        raise ValueError(f"query failed: {str(exc).splitlines()[0]}") from None
    finally:
        con.close()
