"""Dask distributed backend: each pending chunk is one task; the worker that runs it writes its
chunk file with the same atomic protocol as a local run, so the dataset is identical row for row
and resume works the same (``vbmsweep run EXP.toml --scheduler tcp://HOST:PORT`` or
``--workers N``).  The output folder must be on a filesystem every worker can write (NFS, a
cluster scratch space); the experiment travels as its TOML text.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable


def run_chunk_task(text: str, output: str, index: int, meta: dict, devices_per_worker: int = 1) -> int:
    """Worker side: parse the experiment, simulate chunk ``index``, write it atomically."""
    from . import store, use_cpu_devices
    from .config import parse
    from .runner import simulate_chunk

    use_cpu_devices(devices_per_worker)  # one JAX device per worker thread: no oversubscription
    exp = parse(text, output=output)
    if meta.get("engine") == "per-period":  # run --no-leap
        import dataclasses

        exp = dataclasses.replace(exp, leap=False)
    final = Path(output) / store.chunk_name(index)
    if not final.exists():  # a retried task after its first attempt finished
        store.write_chunk(output, index, simulate_chunk(exp, index), meta)
    return index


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


def dask_executor(scheduler: str | None = None, n_workers: int | None = None, devices_per_worker: int = 1):
    """An executor for :func:`vbmsweep.runner.run_experiment` that runs chunks as Dask tasks, on
    the cluster at ``scheduler`` or on a local cluster of ``n_workers`` processes."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        raise ImportError("Dask backend needs the 'dask' extra: pip install 'vbmsweep[dask]'") from exc

    def execute(exp, todo: list[int], meta: dict) -> Iterable[int]:
        cluster = None
        if scheduler:
            client = Client(scheduler)
        else:
            cluster = LocalCluster(n_workers=int(n_workers or 1), threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        try:
            futures = [client.submit(run_chunk_task, exp.text, str(Path(exp.output).resolve()), i, meta,
                                     devices_per_worker, key=f"vbmsweep-{exp.sha256[:12]}-chunk-{i}", pure=False)
                       for i in todo]
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

    return execute
