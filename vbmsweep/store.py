"""Parquet datasets: one file per chunk, written atomically, a manifest, and provenance metadata.

Layout of ``results/<name>/``::

    manifest.json          experiment name, hash, run and chunk counts, provenance, complete flag
    experiment.toml        the experiment text the rows came from
    chunk-000000.parquet   rows of runs [0, chunk_size), ...

A chunk file is written under a hidden temporary name (``.chunk-*.tmp-<pid>``), flushed to disk
and renamed into place, so a reader never sees a partial file under a chunk name and a chunk whose
file exists is complete.  Readers (``load``, DuckDB) look only at ``chunk-*.parquet``.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

MANIFEST = "manifest.json"
META_PREFIX = "vbmsweep."


def chunk_name(index: int) -> str:
    return f"chunk-{index:06d}.parquet"


def chunk_files(path: str | Path) -> list[Path]:
    return sorted(Path(path).glob("chunk-*.parquet"))


def done_chunks(path: str | Path) -> set[int]:
    return {int(p.name[6:12]) for p in chunk_files(path)}


def git_revision() -> str:
    """The package's git revision (with ``-dirty`` for uncommitted changes), or ``unknown``."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance() -> dict[str, str]:
    import jax

    from . import __version__

    from .integrate import loop_kernels

    dev = jax.devices()[0]
    return {"version": __version__, "git_revision": git_revision(), "jax_version": jax.__version__,
            "jax_device": f"{dev.platform}:{getattr(dev, 'device_kind', '')} x{len(jax.devices())}",
            "xla_loop_kernels": "on" if loop_kernels() else "off"}


def write_atomic(path: Path, write) -> Path:
    """Run ``write(tmp)`` on a hidden temporary beside ``path``, fsync it and rename it into place.
    On an OSError (a full disk, a read-only folder) the temporary is removed and the error names
    ``path``: a partial file never sits under a final name."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        code = exc.errno or _errno_in(str(exc))
        raise OSError(code, os.strerror(code) if code else str(exc).splitlines()[0], str(path)) from None
    os.replace(tmp, path)
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically (see :func:`write_atomic`)."""
    return write_atomic(Path(path), lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def write_parquet_atomic(data, path: str | Path) -> Path:
    """Write a pyarrow Table or a pandas DataFrame as Parquet, atomically (see :func:`write_atomic`)."""
    import pyarrow.parquet as pq

    if hasattr(data, "to_parquet"):
        return write_atomic(Path(path), lambda tmp: data.to_parquet(tmp, index=False))
    return write_atomic(Path(path), lambda tmp: pq.write_table(data, tmp))


def read_manifest(path: str | Path) -> dict | None:
    """The manifest, or None when it is missing or damaged (not JSON, not an object): the chunks'
    own metadata then say which experiment they belong to."""
    p = Path(path) / MANIFEST
    if not p.exists():
        return None
    try:
        man = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError):
        return None
    return man if isinstance(man, dict) else None


def chunk_sha256(path: Path) -> str | None:
    """The experiment sha256 a chunk file's metadata carries (None if unreadable)."""
    import pyarrow.parquet as pq

    try:
        kv = pq.read_metadata(path).metadata or {}
    except Exception:
        return None
    return kv.get((META_PREFIX + "experiment_sha256").encode(), b"").decode() or None


def write_manifest(path: str | Path, manifest: dict) -> None:
    write_text_atomic(Path(path) / MANIFEST, json.dumps(manifest, indent=2) + "\n")


LOCK = ".lock"


class DatasetLocked(RuntimeError):
    """Another process holds the dataset's writer lock; the message names its PID."""


class dataset_lock:
    """The one-writer lock of a dataset folder: an advisory ``fcntl`` lock on ``.lock`` holding the
    writer's PID, held for a whole run (released by the OS if the writer dies)."""

    def __init__(self, path: str | Path):
        self.path = Path(path) / LOCK
        self.fh = None

    def __enter__(self):
        import fcntl

        self.fh = open(self.path, "a+")
        try:
            fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.seek(0)
            holder = self.fh.read().strip() or "?"
            self.fh.close()
            raise DatasetLocked(f"{self.path.parent} is being written by another vbmsweep run (PID {holder}); "
                                "wait for it to finish, or choose another --out") from None
        self.fh.seek(0)
        self.fh.truncate()
        self.fh.write(str(os.getpid()))
        self.fh.flush()
        return self

    def __exit__(self, *exc):
        import fcntl

        fcntl.flock(self.fh.fileno(), fcntl.LOCK_UN)
        self.fh.close()
        return False


def chunk_problem(path: Path, expected_rows: int, sha256: str) -> str | None:
    """Why a chunk file cannot be trusted (unreadable footer, wrong row count, another experiment's
    rows), or None when it is sound.  Reads the Parquet footer only."""
    import pyarrow.parquet as pq

    try:
        md = pq.read_metadata(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... for a damaged file
        return f"unreadable ({type(exc).__name__}: {str(exc).splitlines()[0][:80]})"
    if md.num_rows != expected_rows:
        return f"{md.num_rows} rows where {expected_rows} are expected"
    kv = md.metadata or {}
    got = kv.get((META_PREFIX + "experiment_sha256").encode(), b"").decode()
    if got != sha256:
        return f"written by another experiment (sha256 {got[:12] or 'missing'})"
    return None


def _unreadable(path: Path) -> bool:
    import pyarrow.parquet as pq

    try:
        pq.read_metadata(path)
        return False
    except Exception:
        return True


def remove_stale_temporaries(path: str | Path) -> None:
    for p in Path(path).glob(".chunk-*.tmp-*"):
        p.unlink(missing_ok=True)


def clear(path: str | Path) -> None:
    """Remove a dataset's chunk files and manifest (``--force``)."""
    for p in chunk_files(path):
        p.unlink()
    remove_stale_temporaries(path)
    for name in (MANIFEST, "experiment.toml"):
        (Path(path) / name).unlink(missing_ok=True)


def to_table(columns: dict[str, Any], metadata: dict[str, str]):
    """A pyarrow Table from columns (2-D float arrays become list columns)."""
    import pyarrow as pa

    arrays, names = [], []
    for k, v in columns.items():
        a = np.asarray(v)
        if a.ndim == 2:
            flat = pa.array(a.ravel(), type=pa.float64())
            offsets = pa.array(np.arange(0, a.size + 1, a.shape[1], dtype=np.int32))
            arrays.append(pa.ListArray.from_arrays(offsets, flat))
        elif a.dtype == object:
            arrays.append(pa.array(a.tolist(), type=pa.string()))
        else:
            arrays.append(pa.array(a))
        names.append(k)
    meta = {(META_PREFIX + k).encode(): str(v).encode() for k, v in metadata.items()}
    return pa.Table.from_arrays(arrays, names=names).replace_schema_metadata(meta)


def write_chunk(path: str | Path, index: int, columns: dict[str, Any], metadata: dict[str, str]) -> Path:
    """Write one chunk atomically (temporary name, fsync, rename)."""
    return write_parquet_atomic(to_table(columns, {**metadata, "chunk": str(index)}), Path(path) / chunk_name(index))


def _errno_in(message: str) -> int | None:
    """The errno pyarrow quotes in an IO error's text ('... [errno 28] No space left ...')."""
    import re

    m = re.search(r"\[errno (\d+)\]", message)
    return int(m.group(1)) if m else None


def read_metadata(path: str | Path) -> dict[str, str]:
    """The vbmsweep key-value metadata of a dataset (from its first chunk file) or of one file."""
    import pyarrow.parquet as pq

    p = Path(path)
    f = p if p.is_file() else chunk_files(p)[0]
    meta = pq.read_schema(f).metadata or {}
    return {k.decode()[len(META_PREFIX):]: v.decode() for k, v in meta.items() if k.decode().startswith(META_PREFIX)}


def column_names(path: str | Path) -> list[str]:
    """The columns of a dataset (from its first chunk file's schema)."""
    import pyarrow.parquet as pq

    return list(pq.read_schema(chunk_files(path)[0]).names)


def load(path: str | Path, filters=None, columns: Sequence[str] | str | None = None):
    """The rows of a dataset as a pandas DataFrame, sorted by ``run_id``; ``columns`` is one
    column name or a sequence of them.

    Reads through ``pyarrow.dataset`` so that only the needed columns are read and ``filters``
    (a pyarrow expression or DNF list such as ``[("u_switch_v", ">", 10)]``) prune row groups."""
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    files = [str(p) for p in chunk_files(path)]
    if not files:
        raise FileNotFoundError(f"no chunk files under {str(path)!r}")
    warn_if_incomplete(path)
    expr = pq.filters_to_expression(filters) if isinstance(filters, list) else filters
    if isinstance(columns, str):
        columns = [columns]
    cols = None if columns is None else list(dict.fromkeys(["run_id", *columns]))
    try:
        table = ds.dataset(files, format="parquet").to_table(columns=cols, filter=expr)
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        bad = next((f for f in files if _unreadable(Path(f))), None)
        if bad is None:
            raise
        raise ValueError(f"{bad}: this chunk file is damaged ({str(exc).splitlines()[0][:100]}); re-run the "
                         "experiment on this output to recompute it") from None
    df = table.to_pandas()
    df = df.sort_values("run_id", kind="stable").reset_index(drop=True)
    if columns is not None and "run_id" not in columns:
        df = df.drop(columns="run_id")
    return df


def warn_if_incomplete(path: str | Path) -> None:
    """One line on stderr when the manifest says the dataset is not complete."""
    import sys

    man = read_manifest(path)
    if man is not None and not man.get("complete", False):
        have = len(chunk_files(path))
        print(f"vbmsweep: warning: {path} is incomplete ({have} of {man.get('n_chunks', '?')} chunks); "
              "re-run its experiment to finish it", file=sys.stderr)


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
