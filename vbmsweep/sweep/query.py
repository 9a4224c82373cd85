"""SQL over a dataset with DuckDB, read-only by construction: DuckDB sees no file system at all.

The dataset's chunks, as its manifest lists and verifies them (:func:`vbmsweep.sweep.store.dataset_chunks`),
are opened here, in Python, as one ``pyarrow.dataset`` (with projection and filter pushdown and
Parquet page checksums verified), and registered in an in-memory DuckDB database under the name
``runs``.  The connection is made with

* ``enable_external_access = false``: no file, no network, no extension (``COPY``, ``read_csv``,
  ``glob``, ``ATTACH`` of a file and ``INSTALL`` fail inside DuckDB itself);
* ``temp_directory = ''``: nothing spills to disk, so nothing is written anywhere;
* ``memory_limit`` and ``threads``, then ``lock_configuration = true``, so no statement can change
  any of these.

On top of that exactly one statement is accepted, and only of DuckDB's own type ``SELECT`` (which
covers ``WITH … SELECT``, ``FROM runs``, ``VALUES``, ``DESCRIBE``, ``SUMMARIZE`` and ``SHOW``);
``EXPLAIN`` is refused, since ``EXPLAIN ANALYZE`` executes the statement inside it.  The statement
DuckDB parsed is the one executed, in a worker thread that the caller interrupts
(:meth:`duckdb.DuckDBPyConnection.interrupt`) on a timeout or on Ctrl-C.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

READ_STATEMENTS = ("SELECT",)
DEFAULT_TIMEOUT_S = 60.0
STOP_WAIT_S = 1.0
"""After a timeout or Ctrl-C, how long :meth:`Query.wait` waits for DuckDB to stop the query before
it returns anyway.  Some expressions (a huge regexp_replace) do not check for interrupts: the
command then exits with its one line while the query's thread is still running, and the process's
exit ends it; in Python the thread runs on in the background until the expression finishes."""
DEFAULT_MEMORY_FRACTION = 0.25
"""``--memory-limit``'s default: this fraction of the machine's memory."""


class QueryRefused(ValueError):
    """The SQL is not a single SELECT statement; the message says why."""


class QueryFailed(RuntimeError):
    """A query stopped: a timeout, its memory limit, an interrupt or DuckDB's own error; ``limit``
    names the limit it hit (``timeout``, ``memory`` or ``interrupt``), None for an error in the SQL."""

    def __init__(self, message: str, limit: str | None = None):
        super().__init__(message)
        self.limit = limit


def machine_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def default_memory_limit() -> str:
    """A quarter of the machine's memory, as DuckDB reads it (``6.0GiB``)."""
    return f"{machine_memory_bytes() * DEFAULT_MEMORY_FRACTION / 2 ** 30:.1f}GiB"


def parse_memory_limit(text: str) -> str:
    """``--memory-limit``: a size such as ``2GB``, ``512MiB`` or ``25%`` (of the machine's memory),
    returned in DuckDB's form; raises ValueError naming the flag and the allowed range."""
    import re

    t = str(text).strip()
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(%|B|KB|MB|GB|TB|KiB|MiB|GiB|TiB)", t, flags=re.IGNORECASE)
    total = machine_memory_bytes()
    if not m:
        raise ValueError(f"--memory-limit {text!r}: expected a size such as 2GB, 512MiB or 25% (of this machine's "
                         f"{total / 2 ** 30:.1f} GiB)")
    value, unit = float(m.group(1)), m.group(2).lower()
    scale = {"%": total / 100, "b": 1, "kb": 1e3, "mb": 1e6, "gb": 1e9, "tb": 1e12,
             "kib": 2 ** 10, "mib": 2 ** 20, "gib": 2 ** 30, "tib": 2 ** 40}[unit]
    n = value * scale
    if not 16 * 2 ** 20 <= n <= total:
        raise ValueError(f"--memory-limit {text}: outside its allowed range [16MiB, 100%] (this machine has "
                         f"{total / 2 ** 30:.1f} GiB)")
    return f"{int(n) // 2 ** 20}MiB"


def one_line(exc: BaseException) -> str:
    """DuckDB's whole message, its hints ('Candidate bindings: …') included, on one line."""
    return " ".join(str(exc).split())


def _connect(files, memory_limit: str | None):
    import duckdb

    from .store import parquet_dataset

    runs = parquet_dataset(files)
    con = duckdb.connect(":memory:", config={
        "enable_external_access": False, "autoinstall_known_extensions": False,
        "autoload_known_extensions": False, "temp_directory": "",
        "memory_limit": memory_limit or default_memory_limit(), "threads": max(1, os.cpu_count() or 1)})
    con.register("runs", runs)
    con.execute("SET lock_configuration = true")
    return con


def read_statement(con, sql: str):
    """The one SELECT statement ``sql`` holds, as DuckDB parsed it; QueryRefused otherwise."""
    import duckdb

    if not sql.strip():
        raise QueryRefused("the SQL is empty: give one SELECT over the table 'runs'")
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryRefused(f"the SQL does not parse: {one_line(exc)}") from None
    if len(statements) != 1:
        raise QueryRefused(f"one statement only (got {len(statements)}): give one SELECT over the table 'runs'")
    try:
        kind = statements[0].type.name
    except ValueError:  # a statement type this duckdb's Python enum does not name (UPDATE EXTENSIONS)
        raise QueryRefused("a statement of a kind this DuckDB cannot name is refused: queries are read-only "
                           "(one SELECT over the table 'runs')") from None
    if kind == "MULTI":  # PIVOT runs as several statements (it creates an enum type first)
        raise QueryRefused("PIVOT without an IN list is refused (DuckDB runs it as several statements, not one "
                           "SELECT); name the values, PIVOT runs ON scenario IN ('calm', 'waves') USING count(*), "
                           "or write a SELECT with GROUP BY and FILTER")
    if kind == "EXPLAIN":
        raise QueryRefused("EXPLAIN is refused (EXPLAIN ANALYZE executes the statement it explains); "
                           "queries are one SELECT over the table 'runs'")
    if kind not in READ_STATEMENTS:
        raise QueryRefused(f"{kind} statements are refused: queries are read-only (one SELECT over the table 'runs')")
    return statements[0]


@dataclass
class Query:
    """One read-only query in flight: :meth:`wait` returns its DataFrame, :meth:`interrupt` stops it."""

    con: object
    thread: threading.Thread
    result: dict
    started: float

    def interrupt(self) -> None:
        self.con.interrupt()

    def done(self) -> bool:
        return not self.thread.is_alive()

    def wait(self, timeout_s: float = DEFAULT_TIMEOUT_S, poll_s: float = 0.05):
        """The result, waiting at most ``timeout_s`` (the query is interrupted then).  A
        KeyboardInterrupt while waiting interrupts the query and is re-raised."""
        from . import interrupts

        try:
            while self.thread.is_alive():
                interrupts.check()
                left = self.started + timeout_s - time.monotonic()
                if left <= 0:
                    self.interrupt()
                    self.thread.join(STOP_WAIT_S)
                    raise QueryFailed(f"stopped after its time limit of {timeout_s:g} s (--timeout-s)", "timeout")
                self.thread.join(min(poll_s, left))
        except KeyboardInterrupt:
            self.interrupt()
            self.thread.join(STOP_WAIT_S)
            raise
        finally:
            if not self.thread.is_alive():
                self.con.close()
        if "error" in self.result:
            raise self.result["error"]
        return self.result["df"]


def start(dataset: str | Path, sql: str, memory_limit: str | None = None) -> Query:
    """Check ``sql`` and start it in a worker thread (see :class:`Query`)."""
    import duckdb

    from .store import dataset_chunks, unreadable_chunk_error

    files = dataset_chunks(dataset)
    con = _connect(files, memory_limit)
    limit = memory_limit or default_memory_limit()
    try:
        statement = read_statement(con, sql)
    except QueryRefused:
        con.close()
        raise
    result: dict = {}

    def work():
        try:
            result["df"] = con.execute(statement).df()
        except duckdb.InterruptException:
            result["error"] = QueryFailed("interrupted", "interrupt")
        except duckdb.OutOfMemoryException:
            result["error"] = QueryFailed(f"stopped at its memory limit of {limit} (--memory-limit)", "memory")
        except duckdb.Error as exc:
            text = str(exc)
            if any(k in text for k in ("checksum", "CRC", "deserialize", "Parquet")):  # from the Arrow scan
                result["error"] = unreadable_chunk_error(dataset, files, exc)
            else:
                result["error"] = QueryFailed(f"query failed: {one_line(exc)}")
        except MemoryError:
            result["error"] = QueryFailed(f"ran out of memory (limit {limit}, --memory-limit)", "memory")

    thread = threading.Thread(target=work, name="vbmsweep-query", daemon=True)
    q = Query(con, thread, result, time.monotonic())
    thread.start()
    return q


def query(dataset: str | Path, sql: str, timeout_s: float = DEFAULT_TIMEOUT_S, memory_limit: str | None = None):
    """Run one read-only SELECT against the table ``runs``; returns a pandas DataFrame.  Raises
    :class:`QueryRefused` for anything but one SELECT, :class:`QueryFailed` for a failed, timed-out
    or out-of-memory query, :class:`vbmsweep.sweep.store.DatasetError` for a damaged dataset."""
    return start(dataset, sql, memory_limit).wait(timeout_s)
