"""Dask distributed backend: each pending chunk is one task; the worker that runs it writes its
chunk file with the same atomic protocol as a local run, so the dataset is identical row for row
and resume works the same (``vbmsweep run EXP.toml --scheduler tcp://HOST:PORT`` or
``--workers N``).  The output folder must be on a filesystem every worker can write (NFS, a
cluster scratch space).

Costs, and what keeps them small (measured in ``benchmarks/bench_dask.py``):

* the experiment travels once: its TOML text is scattered to every worker, and each worker
  parses and validates it once (cached per process), not once per task;
* workers own their cores: a local cluster's worker *i* is pinned to its share of the machine's
  cores (unpinned workers on a small machine contend for the same cores;
  ``benchmarks/DASK.md``), with one JAX CPU device per worker thread;
* a local cluster compiles each program once, not once per worker: before the chunks, its
  workers split the chunks' programs between them, each compiles its share on its own core into
  a JAX compilation cache (``JAX_COMPILATION_CACHE_DIR``, which the CLI sets to its compile
  cache, :func:`vbmsweep.cli.app.use_compile_cache`; else a temporary folder), and
  then every worker loads all of them from there, which takes a small fraction of compiling them;
* a task is one chunk: size chunks so a task computes for a second or more (Dask's own cost is
  about a millisecond per task) and so there are several chunks per worker core (docs/cluster.md).

Every chunk file records the provenance of the worker that computed it (its JAX device, host and
worker name), and the manifest lists the workers' devices.
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Iterable


def _pin_process(cores: list[int]) -> None:
    """Restrict every thread of this process (and the threads they start) to ``cores`` (Linux)."""
    if not hasattr(os, "sched_setaffinity") or not cores:
        return
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:  # a thread that ended meanwhile
            pass


def worker_cores(index: int, n_workers: int, available: list[int]) -> list[int]:
    """The cores worker ``index`` of ``n_workers`` owns: an even, disjoint share of ``available``
    (shared round-robin when there are more workers than cores)."""
    if n_workers <= len(available):
        per = len(available) // n_workers
        return available[index * per:(index + 1) * per]
    return [available[index % len(available)]]


@functools.lru_cache(maxsize=4)
def _experiment(text: str, output: str, engine: str):
    """The parsed, validated experiment, once per worker process."""
    import dataclasses

    from .config import parse

    exp = parse(text, output=output)
    return dataclasses.replace(exp, leap=False) if engine == "per-period" else exp  # run --no-leap


_SETUP: dict = {}


def _import_engine() -> None:
    """Import JAX and the engine (not its backend: the devices are set up by the first task)."""
    from ..engine import integrate, leap  # noqa: F401
    from . import runner  # noqa: F401


def _use_compile_cache(folder: str) -> None:
    """Read and write compiled programs in ``folder``, every program whatever its compile time.
    Must run before this process compiles its first program."""
    from .. import use_compile_cache_dir

    use_compile_cache_dir(folder)


def _setup_worker(devices_per_worker: int, cores: dict | None, compile_cache: str | None = None) -> dict:
    """Once per worker process: pin it to its cores, use the shared compilation cache, expose its
    JAX devices, describe them."""
    if not _SETUP:
        import socket

        from .. import use_cpu_devices
        from . import store

        name = None
        try:
            from dask.distributed import get_worker

            name = get_worker().name
        except (ImportError, ValueError):
            pass
        if cores is not None and str(name) in cores:
            _pin_process(cores[str(name)])
        if compile_cache:
            _use_compile_cache(compile_cache)
        use_cpu_devices(devices_per_worker)  # one JAX device per worker thread: no oversubscription
        prov = store.provenance()
        _SETUP.update(prov, host=socket.gethostname(), worker=str(name),
                      cores=",".join(map(str, sorted(os.sched_getaffinity(0)))) if hasattr(os, "sched_getaffinity") else "")
    return dict(_SETUP)


def compile_task(text: str, output: str, meta: dict, devices_per_worker: int, cores: dict | None,
                 compile_cache: str, rank: int, count: int) -> int:
    """Worker side, before the chunks of a local cluster: compile share ``rank`` of ``count`` of the
    chunks' programs into ``compile_cache`` (:func:`vbmsweep.sweep.runner.compile_chunks`)."""
    from .runner import compile_chunks

    _setup_worker(devices_per_worker, cores, compile_cache)
    return compile_chunks(_experiment(text, output, meta.get("engine", "leap")), rank, count)


def run_chunk_task(text: str, output: str, index: int, meta: dict, devices_per_worker: int = 1,
                   cores: dict | None = None, compile_cache: str | None = None) -> dict:
    """Worker side: simulate chunk ``index`` and write it atomically, with this worker's provenance
    in the chunk's metadata.  Returns the index, the chunk's manifest record, the worker's description, the task's seconds and
    its start and end (``time.time()``, for the benchmark's figures)."""
    from . import store
    from .runner import simulate_chunk

    started, t0 = time.time(), time.perf_counter()
    here = _setup_worker(devices_per_worker, cores, compile_cache)
    exp = _experiment(text, output, meta.get("engine", "leap"))
    from .runner import expected_rows

    final = store.chunk_path(output, index)
    first = index * exp.chunk_size
    if final.exists():  # a retried task after its first attempt finished
        record = store.chunk_record(final, index, first, expected_rows(exp, index))
    else:
        chunk_meta = {**meta, **{k: here[k] for k in ("version", "git_revision", "jax_version", "jax_device", "xla_loop_kernels")},
                      "worker_host": here["host"], "worker_name": here["worker"]}
        record = store.write_chunk(output, index, simulate_chunk(exp, index), chunk_meta, first_run=first)
    worker = f"{here['host']}/{here['worker']}: {here['jax_device']} (cores {here['cores']})"
    return {"index": index, "record": record, "worker": worker, "seconds": time.perf_counter() - t0,
            "started": started, "ended": time.time()}


def check_scheduler(address: str, timeout_s: float = 10.0) -> None:
    """Raise OSError unless a Dask scheduler answers at ``address`` within ``timeout_s``."""
    try:
        from dask.distributed import Client
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        raise ImportError("Dask backend needs the 'dask' extra: pip install 'vbmsweep[dask]'") from exc
    try:
        Client(address, timeout=timeout_s).close()
    except (OSError, TimeoutError) as exc:
        raise OSError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None


def _results(client, futures) -> Iterable:
    """Each future's result as it completes.  On a failure (or Ctrl-C) the other futures are
    cancelled, so the error is re-raised once and the rest stop quietly."""
    from dask.distributed import as_completed

    try:
        for fut in as_completed(futures):
            yield fut.result()
    except BaseException:
        client.cancel(futures)
        raise


class DaskExecutor:
    """An executor for :func:`vbmsweep.sweep.runner.run_experiment` that runs chunks as Dask tasks, on
    the cluster at ``scheduler`` or on a local cluster of ``n_workers`` pinned processes.

    After a run, ``workers`` holds one description per worker that computed a chunk, and
    ``task_seconds`` / ``wall_seconds`` the time spent inside tasks and the time from the first
    submission to the last result, ``tasks`` what each chunk's task returned, and
    ``compile_seconds`` how long the shared compile kept the chunks waiting (for the benchmark)."""

    def __init__(self, scheduler: str | None = None, n_workers: int | None = None, devices_per_worker: int = 1):
        try:
            import dask.distributed  # noqa: F401
        except ImportError as exc:  # pragma: no cover - depends on the optional extra
            raise ImportError("Dask backend needs the 'dask' extra: pip install 'vbmsweep[dask]'") from exc
        self.scheduler, self.n_workers, self.devices_per_worker = scheduler, n_workers, devices_per_worker
        self.workers: list[str] = []
        self.task_seconds = 0.0
        self.wall_seconds = 0.0
        self.compile_seconds = 0.0
        self.tasks: list[dict] = []

    def _client(self):
        from dask.distributed import Client, LocalCluster

        if self.scheduler:
            client = Client(self.scheduler)
            client.run(_import_engine)
            return client, None, None
        n = int(self.n_workers or 1)
        available = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        cores = {str(i): worker_cores(i, n, available) for i in range(n)} if available else None
        cluster = LocalCluster(n_workers=n, threads_per_worker=self.devices_per_worker, processes=True,
                               dashboard_address=None, silence_logs=logging.CRITICAL)  # errors reach the CLI as one line
        client = Client(cluster)
        client.run(_import_engine)  # workers import in parallel, before the clock of the first task
        return client, cluster, cores

    def _compile(self, client, text, output: str, meta: dict, cores, cache: str, key: str) -> None:
        """Every worker compiles its share of the chunks' programs, all at once, into ``cache``."""
        workers = sorted(client.scheduler_info()["workers"].items(), key=lambda kv: str(kv[1].get("name")))
        futures = [client.submit(compile_task, text, output, meta, self.devices_per_worker, cores, cache,
                                 rank, len(workers), key=f"{key}-compile-{rank}", workers=[address],
                                 allow_other_workers=True, pure=False)  # a lost worker's share runs elsewhere
                   for rank, (address, _) in enumerate(workers)]
        for _ in _results(client, futures):
            pass

    def __call__(self, exp, todo: list[int], meta: dict) -> Iterable[int]:
        # a local cluster shares its compile (module docstring); a remote one compiles per worker,
        # unless its workers share a JAX_COMPILATION_CACHE_DIR of their own
        shared = (self.scheduler is None and len(todo) > 1 and int(self.n_workers or 1) > 1
                  and self.devices_per_worker == 1)  # the lowering is for one device
        user_cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
        cache = None
        if shared:
            try:
                cache = user_cache or tempfile.mkdtemp(prefix="vbmsweep-xla-")
            except OSError:  # no temporary space: every worker compiles for itself
                shared = False
        t0 = time.perf_counter()
        # the client compiles the chunks' programs into the store while the cluster starts
        ahead = _CompileAhead(exp, cache) if shared else None
        client, cluster, cores = self._client()
        key = f"vbmsweep-{exp.sha256[:12]}"
        self.workers, self.tasks = [], []
        try:
            text = client.scatter(exp.text, broadcast=True)  # the design travels once per worker
            output = str(Path(exp.output).resolve())
            if shared:
                if not ahead.done():  # else the workers share the compile
                    self._compile(client, text, output, meta, cores, cache, key)
                self.compile_seconds = time.perf_counter() - t0
            futures = [client.submit(run_chunk_task, text, output, i, meta, self.devices_per_worker, cores, cache,
                                     key=f"{key}-chunk-{i}", pure=False)
                       for i in todo]
            for done in _results(client, futures):
                self.task_seconds += done["seconds"]
                self.tasks.append(done)
                if done["worker"] not in self.workers:
                    self.workers = sorted([*self.workers, done["worker"]])
                yield done["index"], done["record"]
            self.wall_seconds = time.perf_counter() - t0
        finally:
            try:
                client.close()  # waits for busy workers: a second Ctrl-C may land here
                if cluster is not None:
                    cluster.close()
            finally:
                if cache is not None and not user_cache:
                    shutil.rmtree(cache, ignore_errors=True)


class _CompileAhead:
    """The chunks' programs compiled into the store of executables (:mod:`vbmsweep.engine.stored`)
    by the client, in a thread, while a local cluster starts: its workers then load them at their
    first chunk instead of compiling.  ``done()`` waits for it and says whether every program is
    in the store (else the workers compile as before)."""

    def __init__(self, exp, cache: str):
        import threading

        self.ok = False
        self._thread = threading.Thread(target=self._run, args=(exp, cache), daemon=True,
                                        name="vbmsweep-compile-ahead")
        self._thread.start()

    def _run(self, exp, cache):
        try:
            import jax

            from ..engine.stored import store_dir
            from .runner import compile_chunks

            if jax.config.jax_compilation_cache_dir != cache:
                _use_compile_cache(cache)
            if store_dir() is None or len(jax.devices()) != 1:  # the workers' programs are for one device
                return
            compile_chunks(exp)  # `exp` is the run's own (`--no-leap` already applied)
            self.ok = True
        except Exception:  # the workers compile instead; their errors are the ones users see
            self.ok = False

    def done(self) -> bool:
        self._thread.join()
        return self.ok


def dask_executor(scheduler: str | None = None, n_workers: int | None = None, devices_per_worker: int = 1):
    """See :class:`DaskExecutor`."""
    return DaskExecutor(scheduler, n_workers, devices_per_worker)
