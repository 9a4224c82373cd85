"""Parquet datasets: one file per chunk, written atomically, a manifest that records each chunk's
content, and provenance metadata.

Layout of ``results/<name>/``::

    manifest.json          experiment name, hash, run and chunk counts, provenance, complete flag,
                           and for each chunk its file, run range, row count, size and sha256
    experiment.toml        the experiment text the rows came from
    chunk-000000.parquet   rows of runs [0, chunk_size), ...

A chunk file is written under a hidden temporary name (``.chunk-*.tmp-<pid>``) with Parquet page
checksums, flushed to disk, hashed, recorded in the manifest and then renamed into place, so a
reader never sees a partial file under a chunk name.  The manifest is the dataset's root of trust:
readers (:func:`load`, ``query``, the figures and reports) read only the chunks it lists, each
checked against its recorded size and sha256 (:func:`dataset_chunks`), and a resume recomputes
any chunk the manifest does not vouch for.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

MANIFEST = "manifest.json"
META_PREFIX = "vbmsweep."
FORMAT = "vbmsweep-dataset/2"
"""``format`` of a manifest that records its chunks' content (earlier manifests have none)."""
MANIFEST_KEYS = ("experiment", "sha256", "n_runs", "chunk_size")
"""Keys every vbmsweep manifest has: a ``manifest.json`` without them is not vbmsweep's."""


class DatasetError(ValueError):
    """A dataset cannot be read as its manifest describes it; the one-line message names the file."""


RUNS_DIR = "runs"
"""The sub-folder of a dataset that holds its run chunks and nothing else, so that any Parquet
reader opens it as the dataset's rows (``pandas.read_parquet("DATASET/runs")``, DuckDB's
``read_parquet('DATASET/runs/*.parquet')``); figures, ``compare/`` and the counter-examples live
beside it."""


def chunk_name(index: int) -> str:
    return f"chunk-{index:06d}.parquet"


def chunk_relpath(index: int) -> str:
    """A chunk's path inside its dataset folder, as the manifest records it."""
    return f"{RUNS_DIR}/{chunk_name(index)}"


def chunk_path(path: str | Path, index: int) -> Path:
    """Where chunk ``index`` of the dataset at ``path`` is written."""
    return Path(path) / RUNS_DIR / chunk_name(index)


def chunk_index(name: str) -> int | None:
    """The index in a chunk file's name (``chunk-000012.parquet`` -> 12), or None."""
    stem = name[6:-8] if name.startswith("chunk-") and name.endswith(".parquet") else ""
    return int(stem) if len(stem) == 6 and stem.isdigit() else None


def chunk_files(path: str | Path) -> list[Path]:
    """Every file named like a chunk in the dataset's ``runs/`` (symbolic links included): what is
    on disk, not what the dataset holds (that is :func:`dataset_chunks`)."""
    return sorted(p for p in (Path(path) / RUNS_DIR).glob("chunk-*.parquet") if chunk_index(p.name) is not None)


def legacy_chunk_files(path: str | Path) -> list[Path]:
    """Chunk files beside the manifest, where datasets kept them before ``runs/``."""
    return sorted(p for p in Path(path).glob("chunk-*.parquet") if chunk_index(p.name) is not None)


def move_legacy_chunks(path: str | Path, man: dict | None) -> dict | None:
    """Move a dataset of the layout before ``runs/`` into it (under the writer lock): each chunk
    file renamed into ``runs/`` and its manifest record updated; returns the updated manifest (or
    ``man`` unchanged where there is nothing to move)."""
    old = legacy_chunk_files(path)
    if not old:
        return man
    (Path(path) / RUNS_DIR).mkdir(exist_ok=True)
    for p in old:
        os.replace(p, Path(path) / RUNS_DIR / p.name)
    if man is not None:
        for key, rec in (man.get("chunks") or {}).items():
            if isinstance(rec, dict) and str(key).isdigit() and rec.get("file") == chunk_name(int(key)):
                rec["file"] = chunk_relpath(int(key))
        write_manifest(path, man)
    return man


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

    from .. import __version__
    from ..engine.period import loop_kernels

    dev = jax.devices()[0]
    return {"version": __version__, "git_revision": git_revision(), "jax_version": jax.__version__,
            "jax_device": f"{dev.platform}:{getattr(dev, 'device_kind', '')} x{len(jax.devices())}",
            "xla_loop_kernels": "on" if loop_kernels() else "off"}


def _fail(exc: OSError, path: Path, tmp: Path):
    tmp.unlink(missing_ok=True)
    code = exc.errno or _errno_in(str(exc))
    raise OSError(code, os.strerror(code) if code else str(exc).splitlines()[0], str(path)) from None


def write_atomic(path: Path, write, before_rename=None) -> Path:
    """Run ``write(tmp)`` on a hidden temporary beside ``path``, fsync it and rename it into place
    (after ``before_rename(tmp)``, if given).  On an OSError (a full disk, a read-only folder) the
    temporary is removed and the error names ``path``: a partial file never sits under a final name."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    try:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        if before_rename is not None:
            before_rename(tmp)
    except OSError as exc:
        _fail(exc, path, tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically (see :func:`write_atomic`)."""
    return write_atomic(Path(path), lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def write_parquet_atomic(data, path: str | Path, before_rename=None) -> Path:
    """Write a pyarrow Table or a pandas DataFrame as Parquet with page checksums, atomically (see
    :func:`write_atomic`)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if hasattr(data, "to_parquet"):
        return write_atomic(Path(path), lambda tmp: data.to_parquet(tmp, index=False, write_page_checksum=True),
                            before_rename)
    # dictionary pages only for text: on the float metrics they save nothing and cost more than half
    # of a chunk's write (0.14 s against 0.06 s for 65 536 rows), time a sweep's writer takes from
    # the engine's cores
    text = [f.name for f in data.schema if f.type in (pa.string(), pa.large_string())]
    return write_atomic(Path(path), lambda tmp: pq.write_table(data, tmp, write_page_checksum=True, use_dictionary=text),
                        before_rename)


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's bytes (hashlib releases the GIL, so threads hash in parallel)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def is_vbmsweep_manifest(man: Any) -> bool:
    return isinstance(man, dict) and all(k in man for k in MANIFEST_KEYS)


def manifest_state(path: str | Path) -> tuple[str, dict | None]:
    """(``missing`` | ``foreign`` | ``ok``, the manifest): ``foreign`` is a ``manifest.json`` that is not
    a JSON object with a vbmsweep manifest's keys (damaged, or another program's)."""
    p = Path(path) / MANIFEST
    if not p.exists():
        return "missing", None
    try:
        if not p.is_file() or p.is_symlink() or p.stat().st_size > 64 << 20:
            return "foreign", None
        man = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):
        return "foreign", None
    return ("ok", man) if is_vbmsweep_manifest(man) else ("foreign", None)


def read_manifest(path: str | Path) -> dict | None:
    """The vbmsweep manifest, or None when it is missing, damaged or not vbmsweep's."""
    return manifest_state(path)[1]


def write_manifest(path: str | Path, manifest: dict) -> None:
    write_text_atomic(Path(path) / MANIFEST, json.dumps(manifest, indent=2) + "\n")


def chunk_sha256(path: Path) -> str | None:
    """The experiment sha256 a chunk file's footer carries (None if unreadable)."""
    import pyarrow.parquet as pq

    try:
        kv = pq.read_metadata(path).metadata or {}
    except Exception:
        return None
    return kv.get((META_PREFIX + "experiment_sha256").encode(), b"").decode() or None


def chunk_record(path: Path, index: int, first_run: int, n_rows: int) -> dict:
    """What the manifest records of a chunk file: its name, run range, row count, size and sha256."""
    return {"file": chunk_relpath(index), "first_run": int(first_run), "n_rows": int(n_rows),
            "bytes": os.stat(path).st_size, "sha256": file_sha256(path)}


def record_problem(path: Path, record: dict) -> str | None:
    """Why the file at ``path`` is not the chunk ``record`` describes (missing, a symbolic link, not a
    regular file, another size, other bytes), or None when its size and sha256 match."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return "missing"
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if stat.S_ISLNK(st.st_mode):
        return "a symbolic link (a chunk is a regular file in the dataset folder)"
    if not stat.S_ISREG(st.st_mode):
        return "not a regular file"
    if st.st_size != record.get("bytes"):
        return f"{st.st_size} bytes where the manifest records {record.get('bytes')} (damaged or replaced)"
    try:
        digest = file_sha256(path)
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if digest != record.get("sha256"):
        return "its bytes differ from the manifest's sha256 (damaged or replaced)"
    return None


def chunk_columns(path: str | Path) -> list[str]:
    """The column names of one chunk file (its Parquet schema; no data is read)."""
    import pyarrow.parquet as pq

    return list(pq.read_schema(path).names)


def recorded_chunks(man: dict | None) -> dict[int, dict]:
    """The chunk records of a manifest by index ({} for a manifest that records none)."""
    out = {}
    for key, rec in ((man or {}).get("chunks") or {}).items():
        if isinstance(rec, dict) and str(key).isdigit() and rec.get("file") in (chunk_relpath(int(key)),
                                                                                 chunk_name(int(key))):
            out[int(key)] = rec  # chunk_name alone: a dataset of the layout before runs/, read where it is
    return out


LOCK = ".lock"


class DatasetLocked(RuntimeError):
    """Another process holds the dataset's writer lock; the message names its PID."""


class dataset_lock:
    """The one-writer lock of a dataset folder: an advisory ``flock`` on the folder itself (so that
    deleting a file cannot bypass it), held for a whole run and released by the OS if the writer
    dies.  The writer's PID is kept in ``.lock`` for the message a second writer gets."""

    def __init__(self, path: str | Path):
        self.folder = Path(path)
        self.path = self.folder / LOCK
        self.fd = None

    def __enter__(self):
        import fcntl

        self.fd = os.open(self.folder, os.O_RDONLY | os.O_DIRECTORY)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            try:
                holder = self.path.read_text().strip()[:20] or "?"
            except OSError:
                holder = "?"
            raise DatasetLocked(f"{self.folder} is being written by another vbmsweep run (PID {holder}); "
                                "wait for it to finish, or choose another --out") from None
        try:
            self.path.write_text(str(os.getpid()))
        except OSError:
            pass
        return self

    def __exit__(self, *exc):
        import fcntl

        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        return False


def remove_stale_temporaries(path: str | Path) -> None:
    for p in [*Path(path).glob(".chunk-*.tmp-*"), *(Path(path) / RUNS_DIR).glob(".chunk-*.tmp-*")]:
        p.unlink(missing_ok=True)
    for p in Path(path).glob(f".{MANIFEST}.tmp-*"):
        p.unlink(missing_ok=True)


def clear(path: str | Path) -> None:
    """Remove a dataset's chunk files and manifest (``--force``)."""
    for p in chunk_files(path) + legacy_chunk_files(path):
        p.unlink()
    remove_stale_temporaries(path)
    for name in (MANIFEST, "experiment.toml"):
        (Path(path) / name).unlink(missing_ok=True)


def to_table(columns: dict[str, Any], metadata: dict[str, str]):
    """A pyarrow Table from columns: an (N, W) float array becomes a fixed-size list column of W
    values per row (the per-cycle lists, NaN-padded), so a reader gets it back by a reshape."""
    import pyarrow as pa

    arrays, names = [], []
    for k, v in columns.items():
        a = np.asarray(v)
        if a.ndim == 2:
            flat = _arrow_array(np.ascontiguousarray(a, dtype=np.float64).ravel())
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, a.shape[1]))
        else:
            arrays.append(_arrow_array(a))
        names.append(k)
    meta = {(META_PREFIX + k).encode(): str(v).encode() for k, v in metadata.items()}
    return pa.Table.from_arrays(arrays, names=names).replace_schema_metadata(meta)


def _arrow_array(a: np.ndarray):
    """``pa.array(a)`` for a 1-D column, built from its buffers where it can be: ``pa.array``
    imports pandas (0.3-0.5 s) the first time it sees a numpy array or a list, and a sweep's
    writer needs nothing of it.  Numbers and booleans keep their values (NaN stays a value, as
    ``pa.array`` keeps it); an object column becomes strings."""
    import pyarrow as pa

    native = {np.dtype(np.float64): pa.float64(), np.dtype(np.float32): pa.float32(),
              np.dtype(np.int64): pa.int64(), np.dtype(np.int32): pa.int32()}
    if a.dtype in native:
        a = np.ascontiguousarray(a)
        return pa.Array.from_buffers(native[a.dtype], len(a), [None, pa.py_buffer(a)])
    if a.dtype == np.bool_:
        return pa.Array.from_buffers(pa.bool_(), len(a), [None, pa.py_buffer(np.packbits(a, bitorder="little"))])
    if a.dtype == object:
        data = [str(x).encode() for x in a]
        offsets = np.zeros(len(data) + 1, np.int32)
        np.cumsum([len(x) for x in data], out=offsets[1:])
        return pa.Array.from_buffers(pa.string(), len(data), [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))])
    return pa.array(a)


def load_writer() -> None:
    """Import what :func:`write_chunk` uses (pyarrow's Parquet writer), so that a runner can load it
    beside its first chunk's compute."""
    import pyarrow as pa  # noqa: F401
    import pyarrow.parquet as pq  # noqa: F401

    to_table({"x": np.zeros(1)}, {})


def write_chunk(path: str | Path, index: int, columns: dict[str, Any], metadata: dict[str, str],
                first_run: int | None = None, on_record=None) -> dict:
    """Write one chunk atomically (temporary name, page checksums, fsync, rename) and return its
    manifest record (:func:`chunk_record`).  ``on_record(index, record)`` runs before the rename,
    so a manifest that lists the chunk is on disk before the chunk is (a writer killed between the
    two leaves a listed chunk missing, which a resume computes; never an unlisted one in place)."""
    table = to_table(columns, {**metadata, "chunk": str(index)})
    rid = columns.get("run_id")
    first = int(first_run if first_run is not None else (np.asarray(rid)[0] if rid is not None and len(rid) else 0))
    record: dict = {}

    def seal(tmp):
        record.update(chunk_record(tmp, index, first, table.num_rows))
        if on_record is not None:
            on_record(index, dict(record))

    chunk_path(path, index).parent.mkdir(parents=True, exist_ok=True)
    write_parquet_atomic(table, chunk_path(path, index), before_rename=seal)
    return record


def write_dataset(path: str | Path, columns: dict[str, Any], metadata: dict[str, str], name: str) -> Path:
    """A one-chunk dataset (``refine``'s critical values, a table made by hand): the chunk and a
    complete manifest that records it, so every reader opens it as it opens a sweep."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    n = len(next(iter(columns.values()))) if columns else 0
    rec = write_chunk(path, 0, columns, metadata, first_run=0)
    write_manifest(path, {"format": FORMAT, "experiment": name, "sha256": metadata.get("experiment_sha256", ""),
                          "n_runs": n, "chunk_size": max(n, 1), "n_chunks": 1, "complete": True,
                          "updated": now_iso(), "chunks": {"0": rec}})
    return path


def _errno_in(message: str) -> int | None:
    """The errno pyarrow quotes in an IO error's text ('... [errno 28] No space left ...')."""
    import re

    m = re.search(r"\[errno (\d+)\]", message)
    return int(m.group(1)) if m else None


def dataset_chunks(path: str | Path, warn: bool = True) -> list[Path]:
    """The chunk files of the dataset at ``path``, as its manifest lists them, each verified
    against its recorded size and sha256; raises :class:`DatasetError` (one line naming the file)
    for a folder that is not a dataset, a manifest without chunk records, or a listed chunk that
    is a symbolic link, damaged or replaced.  A chunk file the manifest does not list (a copy, a
    chunk of another run) is left out with a warning on stderr; a listed chunk not yet on disk is
    left out of an incomplete dataset (with the warning that it is incomplete), and is an error
    in a complete one."""
    from concurrent.futures import ThreadPoolExecutor

    folder = Path(path)
    if not folder.is_dir():
        raise DatasetError(f"{str(path)!r} is not a dataset folder (no such folder); make one with 'vbmsweep run'")
    state, man = manifest_state(folder)
    if state == "missing":
        raise DatasetError(f"{str(path)!r} is not a dataset folder (no manifest.json); make one with 'vbmsweep run'")
    if state == "foreign":
        raise DatasetError(f"{folder / MANIFEST}: not a vbmsweep manifest (damaged, or another program's); "
                           "re-run the experiment into a fresh folder")
    records = recorded_chunks(man)
    if not records:
        raise DatasetError(f"{folder / MANIFEST}: records no chunk contents (written by vbmsweep before 0.2, or "
                           "nothing finished yet); re-run its experiment on this folder to compute and record them")
    listed = {folder / r["file"] for r in records.values()}
    if warn:
        for p in chunk_files(folder) + legacy_chunk_files(folder):
            if p not in listed:
                print(f"vbmsweep: warning: {p}: not a chunk of this dataset (the manifest does not list it); ignored",
                      file=sys.stderr)
    complete = bool(man.get("complete"))
    paths = [folder / records[i]["file"] for i in sorted(records)]
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1, len(paths))) as pool:
        problems = list(pool.map(record_problem, paths, [records[i] for i in sorted(records)]))
    present = []
    for p, why in zip(paths, problems):
        if why == "missing" and not complete:
            continue
        if why:
            raise DatasetError(f"{p}: {why}; re-run the experiment on this output to recompute it")
        present.append(p)
    if not present:
        raise DatasetError(f"{str(path)!r}: no finished chunk yet; re-run its experiment to compute them")
    if warn and not complete:
        print(f"vbmsweep: warning: {path} is incomplete ({len(present)} of {man.get('n_chunks', '?')} chunks); "
              "re-run its experiment to finish it", file=sys.stderr)
    return present


def parquet_dataset(files: Sequence[Path]):
    """A ``pyarrow.dataset`` over ``files`` that verifies Parquet page checksums as it reads."""
    import pyarrow.dataset as ds

    fmt = ds.ParquetFileFormat(default_fragment_scan_options=ds.ParquetFragmentScanOptions(
        page_checksum_verification=True))
    return ds.dataset([str(f) for f in files], format=fmt)


def unreadable_chunk_error(path: str | Path, files: Sequence[Path], exc: BaseException) -> DatasetError:
    """The one-line error for a dataset whose chunks passed their size and sha256 checks but fail
    to read (a failed page checksum under a re-recorded hash, or a file changed since): it names
    the first chunk that fails a full read on its own."""
    import pyarrow as pa

    for f in files:
        try:
            parquet_dataset([f]).to_table()
        except (OSError, pa.ArrowInvalid) as own:
            return DatasetError(f"{f}: cannot be read ({' '.join(str(own).split())[:160]}); re-run the "
                                "experiment on this output to recompute it")
    return DatasetError(f"{path}: a chunk cannot be read ({' '.join(str(exc).split())[:160]}); re-run the "
                        "experiment on this output to recompute it")


def read_metadata(path: str | Path) -> dict[str, str]:
    """The vbmsweep key-value metadata of a dataset (from its first chunk) or of one file."""
    import pyarrow.parquet as pq

    p = Path(path)
    f = p if p.is_file() else dataset_chunks(p, warn=False)[0]
    meta = pq.read_schema(f).metadata or {}
    return {k.decode()[len(META_PREFIX):]: v.decode() for k, v in meta.items() if k.decode().startswith(META_PREFIX)}


def column_names(path: str | Path) -> list[str]:
    """The columns of a dataset (from its first chunk's schema)."""
    import pyarrow.parquet as pq

    return list(pq.read_schema(dataset_chunks(path, warn=False)[0]).names)


def load(path: str | Path, filters=None, columns: Sequence[str] | str | None = None):
    """The rows of a dataset as a pandas DataFrame, sorted by ``run_id``; ``columns`` is one
    column name or a sequence of them.

    Reads the chunks the manifest lists, verified (:func:`dataset_chunks`), through
    ``pyarrow.dataset`` so that only the needed columns are read, page checksums are checked, and
    ``filters`` (a pyarrow expression or DNF list such as ``[("u_switch_v", ">", 10)]``) prune
    row groups."""
    import pyarrow.parquet as pq

    files = dataset_chunks(path)
    expr = pq.filters_to_expression(filters) if isinstance(filters, list) else filters
    if isinstance(columns, str):
        columns = [columns]
    cols = None if columns is None else list(dict.fromkeys(["run_id", *columns]))
    import pyarrow as pa

    try:
        table = parquet_dataset(files).to_table(columns=cols, filter=expr)
    except (OSError, pa.ArrowInvalid) as exc:  # a failed page checksum, or a file changed since it was verified
        raise unreadable_chunk_error(path, files, exc) from None
    df = table.to_pandas()
    df = df.sort_values("run_id", kind="stable").reset_index(drop=True)
    if columns is not None and "run_id" not in columns:
        df = df.drop(columns="run_id")
    return df


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
