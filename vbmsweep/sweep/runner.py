"""Run an experiment: design chunks -> batched engine -> Parquet chunk files, resumable."""

from __future__ import annotations

import sys
import threading
from pathlib import Path
from typing import Iterable

import numpy as np

from ..engine.controllers import SWITCH, for_batch
from ..engine.disturbances import DisturbanceTerms
from ..engine.metrics import METRIC_NAMES
from ..engine.params import N_STEPS_MAX, RunParams, make_params, params_to_columns
from . import interrupts, store
from .config import Experiment


class RunError(RuntimeError):
    """The run cannot proceed (e.g. the output holds another experiment); message says why."""


def _varying_mask(exp: Experiment) -> RunParams:
    names = exp.design.varying_names() | ({"noise_seed"} if sensor_of(exp)[0] else set())
    fields = []
    for f in RunParams._fields:
        if f == "step_times_s":
            fields.append(any(f"step{i}_time_s" in names for i in range(N_STEPS_MAX)))
        elif f == "step_n":
            fields.append(any(f"step{i}_n" in names for i in range(N_STEPS_MAX)))
        else:
            fields.append(f in names)
    return RunParams(*fields)


def _any_nonzero(exp: Experiment, *names: str) -> bool:
    """Whether any of ``names`` is non-zero anywhere in the design (base, scenarios, points)."""
    d = exp.design
    for k in names:
        vals = [d.base.get(k, 0.0)] + [s.values.get(k, 0.0) for s in d.scenarios] + list(d.axis_values(k))
        if any(float(v) != 0 for v in vals):
            return True
    return False


def absorbed_disturbance(exp: Experiment) -> str | None:
    """One line saying which disturbance a trimmed start absorbs, or None: with F_net(0) = 0 the
    initial VBM force cancels F_dist(0), so a constant ``f_dist_n`` and a load step at t = 0 do not
    move the vehicle (the rows differ only through the volume stops)."""
    if exp.start != "trimmed":
        return None
    d = exp.design
    what = []
    if _any_nonzero(exp, "f_dist_n"):
        what.append("f_dist_n")
    for i in range(N_STEPS_MAX):
        t, a = f"step{i}_time_s", f"step{i}_n"
        cases = [d.base] + [{**d.base, **s.values} for s in d.scenarios]
        at_zero = any(float(c.get(t, 0.0)) == 0 and float(c.get(a, 0.0)) != 0 for c in cases) or (
            d.axis_values(a).any() and (0.0 in d.axis_values(t) or float(d.base.get(t, 0.0)) == 0))
        if at_zero:
            what.append(f"{a} at {t} = 0")
    if not what:
        return None
    return (f"warning: {', '.join(what)}: absorbed by the trimmed start (F_net(0) = 0 includes the disturbance "
            "at t = 0, so a constant one does not move the vehicle); set start = \"neutral\" in the experiment "
            "to have it act from t = 0 (docs/experiments.md)")


def disturbance_terms_of(exp: Experiment) -> DisturbanceTerms:
    """The disturbance terms of the whole design (one compiled program for every chunk)."""
    return DisturbanceTerms(steps=_any_nonzero(exp, *(f"step{i}_n" for i in range(N_STEPS_MAX))),
                            sine=_any_nonzero(exp, "sine_amp_n"), ramp=_any_nonzero(exp, "ramp_delta_n"))


def controller_of(exp: Experiment):
    """One controller for the whole design (the same compiled program for every chunk)."""
    if "controller_id" in exp.design.varying_names():
        return SWITCH
    return for_batch([exp.design.base["controller_id"]])  # config puts the named controller there


def sensor_of(exp: Experiment) -> tuple[bool, bool]:
    """(noise, quantisation) anywhere in the design (both are >= 0 by validation)."""
    return _any_nonzero(exp, "depth_noise_m"), _any_nonzero(exp, "depth_quant_m")


def n_chunks(exp: Experiment) -> int:
    return -(-len(exp) // exp.chunk_size)


def chunk_rows(exp: Experiment, index: int) -> dict[str, np.ndarray]:
    start = index * exp.chunk_size
    return exp.design.rows(start, min(len(exp), start + exp.chunk_size))


def _n_periods(horizon_s, ts_s) -> int:
    """Control periods a chunk's program runs: its longest run's (a static size of the program)."""
    from ..engine.integrate import periods_needed

    return periods_needed(horizon_s, ts_s)


def chunk_layout(exp: Experiment, index: int) -> tuple[int, int]:
    """(runs, control periods) of chunk ``index``: with the experiment, what decides the programs
    the chunk compiles."""
    rows = chunk_rows(exp, index)
    base = exp.design.base
    return len(rows["run_id"]), _n_periods(rows.get("horizon_s", base["horizon_s"]), rows.get("ts_s", base["ts_s"]))


def _chunk_batch(exp: Experiment, index: int, varying: RunParams | None, terms: DisturbanceTerms | None):
    """The chunk's rows, its parameter batch and the engine options :func:`simulate_chunk` and
    :func:`lower_chunk` share."""
    rows = chunk_rows(exp, index)
    n = len(rows["run_id"])
    values = {k: rows.get(k, v) for k, v in exp.design.base.items()}
    noise, quant = sensor_of(exp)
    if noise:  # one noise stream per run, from (seed, run_id) alone
        from .design import run_key

        base_seed = np.asarray(values["noise_seed"], dtype=np.uint64)
        values["noise_seed"] = ((run_key(exp.seed, rows["run_id"], "noise") + base_seed) % np.uint64(1 << 24)).astype(float)
    params, _ = make_params({k: np.broadcast_to(np.asarray(v, float), (n,)) for k, v in values.items()})
    options = dict(n_periods=_n_periods(params.horizon_s, params.ts_s), substeps=exp.substeps, method=exp.method,
                   controller=controller_of(exp), dtype=exp.dtype, chunk_size=exp.chunk_size,
                   terms=terms or disturbance_terms_of(exp), varying=varying or _varying_mask(exp),
                   observer=exp.use_observer, sensor=(noise, quant), engine="auto" if exp.leap else "per-period",
                   start=exp.start,
                   pad_to=exp.chunk_size if n_chunks(exp) > 1 else None)  # one program for every chunk
    return rows, params, options


def lower_chunk(exp: Experiment, index: int, varying: RunParams | None = None,
                terms: DisturbanceTerms | None = None) -> list:
    """The programs chunk ``index`` runs, lowered and not run (for a shared compile)."""
    from ..engine.integrate import lower_programs

    _, params, options = _chunk_batch(exp, index, varying, terms)
    return lower_programs(params, **options)


def simulate_chunk(exp: Experiment, index: int, varying: RunParams | None = None,
                   terms: DisturbanceTerms | None = None) -> dict[str, np.ndarray]:
    """Input and metric columns of one chunk (pure function of the experiment and the index)."""
    from ..engine.integrate import simulate

    rows, params, options = _chunk_batch(exp, index, varying, terms)
    n = len(rows["run_id"])
    out = simulate(params, **options)
    cols: dict[str, np.ndarray] = {k: rows[k] for k in ("run_id", "point", "scenario", "replicate")}
    cols.update(params_to_columns(params))
    cols["substeps"] = np.full(n, exp.substeps, dtype=np.int32)
    if exp.start != "trimmed":  # (a trimmed dataset keeps the columns it has always had)
        cols["start"] = np.full(n, exp.start, dtype=object)
    for k in METRIC_NAMES:
        cols[k] = out[k]
    return cols


def table_inputs(rows) -> dict[str, np.ndarray]:
    """The simulator inputs a table of runs holds: one float array per traced parameter that is a
    column of ``rows`` (the others take their defaults when the runs are simulated)."""
    from ..engine.params import PARAMETERS

    return {k: rows[k].to_numpy(float) for k in rows.columns if k in PARAMETERS and not PARAMETERS[k].static}


def simulate_table(rows, ts_factor: int = 1, controller=None, chunk_size: int = 4096, observer: bool = False,
                   pad_to: int | None = None, vary: tuple[str, ...] = ()):
    """Simulate the runs a table describes: :func:`_simulate_table` per value of its ``start``
    column (a neutral-start dataset's rows carry one; a table without it starts trimmed)."""
    import pandas as pd

    args = (ts_factor, controller, chunk_size, observer, pad_to, vary)
    if "start" not in rows.columns or rows.empty:
        return _simulate_table(rows, *args, "trimmed")
    parts = [_simulate_table(g.drop(columns="start"), *args, str(start)).assign(start=start)
             for start, g in rows.groupby("start", sort=False)]
    return pd.concat(parts).loc[rows.index]


def _simulate_table(rows, ts_factor, controller, chunk_size, observer, pad_to, vary, start):
    """Simulate the runs a table describes (one row per run, columns named as the simulator's
    inputs; missing inputs take their defaults) with ts divided by ``ts_factor`` (exact stepping,
    float64): a DataFrame of the given inputs and every metric, on the table's index.  The
    controller follows ``controller_id`` unless given; ``observer``: it sees the disturbance
    observer's estimates (the depth sensor's noise and quantisation follow the table).

    ``pad_to`` and ``vary`` let many small tables share one compiled program (an optimiser's
    successive populations): a table shorter than ``pad_to`` rows is simulated with copies of its
    last row appended (their results dropped), and the inputs named in ``vary`` are passed per run
    even where the table holds one value (a program is compiled per batch size and per set of
    inputs that vary).  The programs round alike only to the last bit: the sampled closed loop can
    amplify that over an hour into a different late decision, so a run's metrics can differ
    between batch layouts (an independent review found 7 of 72 tuned plain PIDs re-simulated
    alone move by up to 236 J; the PIDs with F_net feedback did not move)."""

    import pandas as pd

    from ..engine.integrate import simulate, varying_leaves
    from ..engine.params import PARAMETERS

    n = len(rows)
    if pad_to and n < pad_to:
        rows = pd.concat([rows, rows.iloc[[n - 1] * (int(pad_to) - n)]])
    values = table_inputs(rows)
    names = list(values)
    values["ts_s"] = np.asarray(values.get("ts_s", np.full(len(rows), PARAMETERS["ts_s"].default))) / ts_factor
    params, _ = make_params(values)
    if controller is None:
        controller = for_batch(np.unique(np.asarray(params.controller_id)).tolist())
    varying = varying_leaves(params)
    varying = varying._replace(**{k: True for k in vary if len(rows) > 1})
    steps = int(np.max(np.round(np.asarray(params.horizon_s) / np.asarray(params.ts_s))))
    m = simulate(params, n_periods=max(1, steps), method="exact", dtype="float64", chunk_size=chunk_size,
                 controller=controller, observer=observer, varying=varying, start=start)
    out = rows[names].iloc[:n].copy()
    out["ts_s"] = values["ts_s"][:n]
    for k in METRIC_NAMES:
        v = np.asarray(m[k])[:n]
        out[k] = list(v) if np.ndim(v) > 1 else v
    return out


def _manifest(exp: Experiment, complete: bool, prov: dict, records: dict[int, dict]) -> dict:
    return {"format": store.FORMAT, "experiment": exp.name, "sha256": exp.sha256, "n_runs": len(exp),
            "chunk_size": exp.chunk_size, "n_chunks": n_chunks(exp), "complete": complete, "updated": store.now_iso(),
            **prov, "chunks": {str(i): records[i] for i in sorted(records)}}


def prepare_output(exp: Experiment, force: bool = False) -> dict[int, dict]:
    """Create or check the output folder; refuse another experiment's dataset unless ``force``, and
    a ``manifest.json`` that is not vbmsweep's always.  Returns the chunk records of the manifest
    (none where there is no manifest of this experiment, so every chunk on disk is recomputed)."""
    out = Path(exp.output)
    out.mkdir(parents=True, exist_ok=True)
    state, man = store.manifest_state(out)
    if state == "foreign":
        raise RunError(f"{out / store.MANIFEST} is not a vbmsweep manifest (damaged, or another program's); "
                       "vbmsweep replaces only its own datasets: choose another --out, or remove that file yourself")
    records: dict[int, dict] = {}
    if man is not None and man.get("sha256") != exp.sha256:
        if not force:
            raise RunError(f"{out} holds a dataset of a different experiment (sha256 {str(man.get('sha256', '?'))[:12]}); "
                           "rerun with --force to replace it, or choose another --out")
        store.clear(out)
    elif man is None and (store.chunk_files(out) or store.legacy_chunk_files(out)):
        owners = {store.chunk_sha256(p) for p in store.chunk_files(out) + store.legacy_chunk_files(out)} - {None}
        if owners != {exp.sha256}:
            if not force:
                raise RunError(f"{out} holds chunk files of another experiment and no manifest; rerun "
                               "with --force to replace them, or choose another --out")
            store.clear(out)
        else:
            store.move_legacy_chunks(out, None)
            print(f"vbmsweep: {out}: no manifest vouches for the chunk files here; recomputing them", file=sys.stderr)
    elif man is not None:
        man = store.move_legacy_chunks(out, man)  # a dataset of the layout before runs/: its chunks move in
        records = store.recorded_chunks(man)
        if not records and store.chunk_files(out):
            print(f"vbmsweep: {out}: the manifest records no chunk contents (an older vbmsweep's); recomputing "
                  "the chunks", file=sys.stderr)
    store.remove_stale_temporaries(out)
    return records


def compile_chunks(exp: Experiment, rank: int = 0, count: int = 1) -> int:
    """Compile share ``rank`` of ``count`` of the programs the experiment's chunks run (those of one
    chunk per distinct :func:`chunk_layout`), for processes that share a compilation cache
    (:func:`vbmsweep.engine.integrate.compile_share`).  Returns how many programs this share compiled."""
    from ..engine.integrate import compile_share

    layouts: dict[tuple[int, int], int] = {}
    for i in range(n_chunks(exp)):
        layouts.setdefault(chunk_layout(exp, i), i)
    programs = [prog for i in layouts.values() for prog in lower_chunk(exp, i)]
    return compile_share(programs, rank, count)


def expected_rows(exp: Experiment, index: int) -> int:
    return min(exp.chunk_size, len(exp) - index * exp.chunk_size)


def run_experiment(exp: Experiment, *, force: bool = False, progress: bool = True,
                   executor=None) -> Path:
    """Run every chunk the manifest does not vouch for; return the dataset folder.

    ``executor``, if given, is a callable ``(exp, chunk_indices, metadata) -> iterable of
    (index, manifest record)`` for finished chunks (the Dask backend); by default chunks run here,
    in order.  The whole run holds the dataset's writer lock: a second writer is refused with the
    holder's PID."""
    out = Path(exp.output)
    out.mkdir(parents=True, exist_ok=True)
    try:
        with store.dataset_lock(out):
            return _run_locked(exp, force, progress, executor)
    except store.DatasetLocked as exc:
        raise RunError(str(exc)) from None


def expected_columns(exp: Experiment) -> list[str]:
    """The columns :func:`simulate_chunk` writes for ``exp`` (in its order)."""
    names = ["run_id", "point", "scenario", "replicate", *params_to_columns(make_params({})[0]), "substeps"]
    return names + (["start"] if exp.start != "trimmed" else []) + list(METRIC_NAMES)


def verify_chunks(exp: Experiment, records: dict[int, dict]) -> list[tuple[int | str, str]]:
    """Check every chunk file on disk against the manifest's record of it (size and sha256 of the
    whole file, run range and row count); remove what the manifest does not vouch for, so it is
    recomputed, and drop its record.  Returns ``(index or file name, why)`` for each."""
    bad: list[tuple[int | str, str]] = []
    out = Path(exp.output)
    for i in list(records):
        rec = records[i]
        if (i >= n_chunks(exp) or rec.get("n_rows") != expected_rows(exp, i)
                or rec.get("first_run") != i * exp.chunk_size):
            del records[i]
    on_disk = {store.chunk_index(p.name): p for p in store.chunk_files(out)}
    want = set(expected_columns(exp))
    for i, p in sorted(on_disk.items()):
        if i >= n_chunks(exp):
            why = "beyond the experiment's last chunk"
        elif i not in records:
            why = "not recorded in the manifest"
        else:
            why = store.record_problem(p, records[i])
            if why is None and set(store.chunk_columns(p)) != want:  # rows of a mixed schema never
                why = "written by another version of vbmsweep (its columns differ from this version's)"
        if why:
            if p.is_dir() and not p.is_symlink():  # not vbmsweep's to delete
                raise RunError(f"{p} is a folder where a chunk file belongs; move it away and re-run")
            p.unlink()
            records.pop(i, None)
            bad.append((i, why))
    for i in [i for i in records if i not in on_disk]:
        del records[i]  # listed, never landed (a writer stopped between the manifest and the rename)
    return bad


def _run_locked(exp: Experiment, force: bool, progress: bool, executor) -> Path:
    out = Path(exp.output)
    records = prepare_output(exp, force)
    for i, why in verify_chunks(exp, records):
        print(f"vbmsweep: recomputing {store.chunk_name(i)}: {why}", file=sys.stderr)
    prov = store.provenance()
    earlier_workers = (store.read_manifest(out) or {}).get("workers") or []  # a resumed Dask run keeps them
    meta = {"experiment_sha256": exp.sha256, "experiment_name": exp.name,
            "engine": "leap" if exp.leap else "per-period", **prov}
    store.write_text_atomic(out / "experiment.toml", exp.text)
    lock = threading.Lock()

    def record(i: int, rec: dict) -> None:
        with lock:
            records[i] = rec
            store.write_manifest(out, _manifest(exp, False, prov, records))

    store.write_manifest(out, _manifest(exp, False, prov, records))
    todo = [i for i in range(n_chunks(exp)) if i not in records]
    total = len(exp)
    done_runs = total - sum(expected_rows(exp, i) for i in todo)
    bar = _progress(total, done_runs, exp.name, enabled=progress)
    if executor is None:
        finished: Iterable = run_local(exp, todo, meta, record)
    else:
        finished = executor(exp, todo, meta)
    for i, rec in finished:
        if executor is not None:
            record(i, rec)
        bar.update(expected_rows(exp, i))
        interrupts.check()
    bar.close()
    complete = all(i in records for i in range(n_chunks(exp)))
    workers = sorted(set(earlier_workers) | set(getattr(executor, "workers", None) or []))  # who computed chunks
    with lock:
        store.write_manifest(out, _manifest(exp, complete, {**prov, "workers": workers} if workers else prov, records))
    return out


def run_local(exp: Experiment, todo: list[int], meta: dict, on_record=None) -> Iterable[tuple[int, dict]]:
    """Simulate the chunks in order; each chunk's Parquet file is written by a second thread while
    the next chunk computes (pyarrow releases the GIL), and a chunk counts as finished once its
    file is in place; ``on_record(index, record)`` runs before each rename (the manifest update).
    Writes are atomic, and an interruption waits for the write in flight."""
    from concurrent.futures import ThreadPoolExecutor

    varying, terms = _varying_mask(exp), disturbance_terms_of(exp)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="vbmsweep-write") as writer:
        if todo:  # the writer's imports load while the first chunk computes, not after it
            writer.submit(store.load_writer)
        pending = None  # (index, future) of the chunk being written

        def landed():
            nonlocal pending
            i_done, fut = pending
            pending = None
            return i_done, fut.result()

        try:
            for i in todo:
                interrupts.check()  # Ctrl-C under the vbmsweep command lands here (vbmsweep.sweep.interrupts)
                cols = simulate_chunk(exp, i, varying, terms)
                interrupts.check()
                if pending is not None:
                    yield landed()
                pending = (i, writer.submit(store.write_chunk, exp.output, i, cols, meta, i * exp.chunk_size,
                                            on_record))
            if pending is not None:
                yield landed()
        finally:
            if pending is not None:  # interrupted: the chunk already computed still lands
                landed()


def _progress(total: int, initial: int, name: str, enabled: bool):
    from .progress import bar

    b = bar(total, name, enabled, initial=initial)
    b.leave = True  # a sweep's bar stays: it says how many runs it did
    return b
