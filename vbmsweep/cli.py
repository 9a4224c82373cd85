"""vbmsweep: stability and energy of a buoyancy vehicle's switching depth controller, by simulation
beside the paper's analytic bounds.  'vbmsweep COMMAND --help' shows each command's options."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Sequence


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def _parse_sets(items: Sequence[str]) -> dict[str, float]:
    from .params import validate_value

    values: dict[str, float] = {}
    for item in items:
        if "=" not in item:
            raise CliError(f"--set expects name=value, got {item!r}")
        name, raw = item.split("=", 1)
        name = name.strip()
        values[name] = validate_value(name, raw.strip())
    return values


def _jsonable(x):
    import numpy as np

    a = np.asarray(x)
    if a.ndim > 0:
        return [_jsonable(v) for v in a]
    v = a.item()
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def _emit(out: dict, as_json: bool) -> None:
    """Print ``out`` as one JSON object, or as aligned ``name value`` lines."""
    if as_json:
        print(json.dumps(out))
        return
    width = max(len(k) for k in out) + 2
    for k, v in out.items():
        print(f"{k:{width}s}{v}")


def _can_create_in(folder: Path) -> str | None:
    """Why no file can be created in ``folder`` (tried with a probe file, removed at once), or None.
    A permission check alone passes for root, and on a kernel filesystem such as /proc."""
    import os
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(prefix=".vbmsweep-probe-", dir=folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(probe)
    return None


def _writable_file(path: str | None, option: str) -> None:
    """Refuse before any work an output file whose folder does not exist or cannot be written."""
    if path is None:
        return
    if not str(path).strip():
        raise CliError(f"{option}: an empty path; give a file name")
    folder = Path(path).resolve().parent
    if not folder.is_dir():
        raise CliError(f"{option} {path}: the folder {folder} does not exist; create it first")
    if Path(path).is_dir():
        raise CliError(f"{option} {path}: is a folder; give a file name")
    why = _can_create_in(folder)
    if why:
        raise CliError(f"{option} {path}: cannot write in {folder} ({why})")


def _writable_dir(path: str | Path, option: str) -> None:
    """Refuse before any work an output folder that is a file, sits under a file, or cannot be written."""
    p = Path(path)
    if str(path).strip() in ("", "."):
        raise CliError(f"{option}: an empty path would write into the current folder; give a folder "
                       "(for example results/NAME)")
    if p.exists() and not p.is_dir():
        raise CliError(f"{option} {path}: is a file, not a folder; choose another path")
    parent = p
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise CliError(f"{option} {path}: {parent} is a file, so the folder cannot be created; choose another path")
    why = _can_create_in(parent)
    if why:
        raise CliError(f"{option} {path}: cannot write in {parent} ({why})")


def _dataset_folder(path: str, command: str) -> None:
    """Refuse, before anything is created, a path that is not a vbmsweep dataset folder."""
    from .store import MANIFEST

    if not Path(path).is_dir() or not (Path(path) / MANIFEST).is_file():
        raise CliError(f"{command}: {path!r} is not a dataset folder (no manifest.json); make one with 'vbmsweep run'")


def _devices(n: int | None, option: str = "--devices") -> int | None:
    import os

    if n is None:
        return None
    cores = os.cpu_count() or 1
    if not 1 <= n <= cores:
        raise CliError(f"{option} = {n} must be an integer in [1, {cores}] (this machine's cores)")
    return n


TRAJECTORY_MAX_PERIODS = 20_000_000
"""--plot/--csv keep every sample (11 float64 fields): at most this many periods (about 1.8 GB)."""
PROGRESS_MIN_PERIODS = 1_000_000
"""A per-period single run of this many periods or more shows a progress bar (about 6 s here)."""


def cmd_simulate(args) -> int:
    import numpy as np

    from . import use_cpu_devices
    from .params import PARAMETERS, make_params, n_periods

    _writable_file(args.plot, "--plot")
    _writable_file(args.csv, "--csv")
    use_cpu_devices(1)
    from .integrate import simulate_trajectory

    values = _parse_sets(args.set or [])
    params, static = make_params(values)
    merged = {**{k: s.default for k, s in PARAMETERS.items()}, **values}
    n = n_periods(merged["horizon_s"], merged["ts_s"])
    from .controllers import for_batch

    controller = for_batch([merged["controller_id"]])
    record = bool(args.plot or args.csv)
    if record and n > TRAJECTORY_MAX_PERIODS:
        raise CliError(f"--plot/--csv record every sample: horizon_s / ts_s = {n} periods, at most "
                       f"{TRAJECTORY_MAX_PERIODS} (about {TRAJECTORY_MAX_PERIODS * 88 / 1e9:.1f} GB); shorten "
                       "horizon_s, raise ts_s, or leave out --plot/--csv for the metrics alone")
    metrics = traj = None
    if record or args.no_leap:  # the per-period engine (a trajectory only when one is written)
        from tqdm.auto import tqdm

        bar = tqdm(total=n, unit="periods", desc="simulate", file=sys.stderr, dynamic_ncols=True,
                   disable=args.no_progress or n < PROGRESS_MIN_PERIODS)
        try:
            metrics, traj = simulate_trajectory(params, n_periods=n, substeps=static["substeps"],
                                                method=args.method, dtype=args.dtype, controller=controller,
                                                observer=bool(static["use_observer"]), record=record,
                                                progress=None if bar.disable else (lambda k: bar.update(k - bar.n)))
            bar.update(n - bar.n)
        finally:
            bar.close()
    if not args.no_leap:  # the metrics of the engine a sweep uses (the trajectory is per period)
        from .integrate import simulate
        from .params import RunParams

        batch = RunParams(*(np.asarray(x)[None] for x in params))
        out = simulate(batch, n_periods=n, substeps=static["substeps"], method=args.method, dtype=args.dtype,
                       controller=controller, observer=bool(static["use_observer"]), leap=True)
        metrics = {k: np.asarray(v)[0] for k, v in out.items()}
    if args.csv:
        import pandas as pd

        pd.DataFrame(traj._asdict()).to_csv(args.csv, index=False)
    if args.plot:
        from .plots import plot_run

        plot_run(traj, merged, metrics, args.plot)
    _emit({k: _jsonable(v) for k, v in metrics.items()}, args.json)
    if args.plot and not args.json:
        print(f"plot written to {args.plot}")
    return 0


def cmd_bench(args) -> int:
    from . import use_cpu_devices

    n_dev = use_cpu_devices(args.devices)
    import jax
    import numpy as np

    from .integrate import simulate
    from .params import make_params, n_periods, validate_value

    if args.runs < 1:
        raise CliError(f"--runs must be an integer >= 1, got {args.runs}")
    if args.chunk_size < 1:
        raise CliError(f"--chunk-size must be an integer >= 1, got {args.chunk_size}")
    if args.repeat < 1:
        raise CliError(f"--repeat must be an integer >= 1, got {args.repeat}")
    for name in ("horizon_s", "ts_s"):
        validate_value(name, getattr(args, name))
    rng = np.random.default_rng(args.seed)
    n = args.runs
    params, static = make_params(
        u_switch_v=rng.uniform(4.0, 14.8, n), a_m=rng.uniform(0.2, 1.0, n), b_n=rng.uniform(0.01, 0.07, n),
        z_ref_m=rng.uniform(5.0, 95.0, n), e0_m=rng.uniform(-3.0, 3.0, n),
        horizon_s=args.horizon_s, ts_s=args.ts_s,
    )
    steps = n_periods(args.horizon_s, args.ts_s)
    kw = dict(n_periods=steps, method=args.method, dtype=args.dtype, chunk_size=args.chunk_size,
              leap=not args.no_leap)
    # compile time: first call minus second call on one chunk-shaped batch (the program the run reuses)
    from .integrate import varying_leaves
    from .params import RunParams

    size = min(args.chunk_size, n)
    one_chunk = RunParams(*(np.asarray(x)[:size] for x in params))
    varying = varying_leaves(params)
    t0 = time.perf_counter()
    simulate(one_chunk, varying=varying, **kw)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    simulate(one_chunk, varying=varying, **kw)
    compile_s = max(0.0, first - (time.perf_counter() - t0))
    times = []
    for _ in range(max(1, args.repeat)):
        t0 = time.perf_counter()
        out = simulate(params, varying=varying, **kw)
        times.append(time.perf_counter() - t0)
    seconds = float(np.median(times))
    result = {
        "runs": n, "steps": n * steps, "seconds": seconds, "steps_per_s": n * steps / seconds,
        "periods_per_s": n * steps / seconds, "runs_per_s": n / seconds,
        "engine": "per-period" if args.no_leap else "leap",
        "compile_s": compile_s, "dtype": args.dtype, "method": args.method,
        "devices": n_dev, "backend": jax.default_backend(),
        "diverged_fraction": float(np.mean(out["diverged"])),
        "repeats": len(times), "steps_per_s_min": n * steps / max(times), "steps_per_s_max": n * steps / min(times),
    }
    _emit(result, args.json)
    return 0


_BOUNDS_RANGES = {
    "b_n": (0.0, 3.5, "N"), "e_alpha_m": (0.0, 1000.0, "m"), "eta": (0.0, 1000.0, "N/s"),
    "u_switch_v": (0.0, 14.8, "V"), "z_max_m": (0.0, 1.0e4, "m"), "a_m": (0.0, 100.0, "m"),
}


def _check_bounds_arg(name: str, value) -> float:
    lo, hi, unit = _BOUNDS_RANGES[name]
    flag = "--" + name.replace("_", "-")
    if value is None:
        raise CliError(f"{flag} is required: a number in ({lo:g}, {hi:g}] {unit}")
    if not (math.isfinite(value) and lo < value <= hi):
        raise CliError(f"{flag} = {value:g} is outside its allowed range ({lo:g}, {hi:g}] {unit}")
    return float(value)


def cmd_bounds(args) -> int:
    from . import bounds

    b = _check_bounds_arg("b_n", args.b_n)
    ea = _check_bounds_arg("e_alpha_m", args.e_alpha_m)
    zmax = _check_bounds_arg("z_max_m", args.z_max_m)
    a = _check_bounds_arg("a_m", args.a_m)
    if (args.eta is None) == (args.u_switch_v is None):
        raise CliError("give exactly one of --eta (N/s, prints the bounds) or --u-switch-v (V, prints admissibility)")
    if args.eta is not None:
        eta = _check_bounds_arg("eta", args.eta)
        out = {
            "lower_v": float(bounds.lower_113_v(eta, ea, b, a, zmax)),
            "upper_95_v": float(bounds.upper_95_v(eta, ea, b, a, variant=args.variant)),
            "upper_107_v": float(bounds.upper_107_v(eta, ea, b, a, zmax, variant=args.variant)),
        }
    else:
        u = _check_bounds_arg("u_switch_v", args.u_switch_v)
        adm = bounds.admissible(u, ea, b, a, zmax, variant=args.variant)
        out = {"admissible": bool(adm.admissible), "eta_min": _jsonable(adm.eta_min),
               "eta_max": _jsonable(adm.eta_max)}
    _emit(out, args.json)
    return 0


def cmd_figures(args) -> int:
    from .figures import paper_figures

    if args.which != "paper":
        raise CliError(f"unknown figure set {args.which!r}; known: paper")
    for path in paper_figures(args.out_dir):
        print(path)
    return 0


DEFAULT_EXPERIMENT = "experiments/quickstart.toml"


def _default_experiment_path() -> str:
    from pathlib import Path

    here = Path(DEFAULT_EXPERIMENT)
    if here.exists():
        return str(here)
    repo = Path(__file__).resolve().parents[1] / DEFAULT_EXPERIMENT
    return str(repo if repo.exists() else here)


def cmd_run(args) -> int:
    from pathlib import Path

    from . import use_cpu_devices
    from .config import ConfigError, load
    from .runner import RunError, run_experiment

    path = args.experiment or _default_experiment_path()
    if args.out is not None and not args.out.strip():
        raise CliError("--out: an empty path would write into the current folder; give a folder such as results/NAME")
    try:
        exp = load(path, output=args.out)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    _writable_dir(exp.output, "--out" if args.out is not None else "output")
    _devices(args.devices)
    executor = None
    if args.scheduler is not None or args.workers is not None:
        if args.workers is not None and args.workers < 1:
            raise CliError(f"--workers must be an integer >= 1, got {args.workers}")
        if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
            raise CliError(f"--scheduler expects an address like tcp://HOST:PORT, got {args.scheduler!r}")
        from .distributed import check_scheduler, dask_executor

        if args.scheduler:
            try:
                check_scheduler(args.scheduler)
            except OSError as exc:
                raise CliError(f"--scheduler {args.scheduler}: cannot reach a Dask scheduler there ({exc}); "
                               "start one with 'dask scheduler' or check the address") from None
        executor = dask_executor(scheduler=args.scheduler, n_workers=args.workers)
    else:
        use_cpu_devices(args.devices)
    t0 = time.perf_counter()
    wall0 = time.time()
    from . import interrupts

    interrupts.arm()  # the chunk being written still lands (runner.run_local)
    try:
        if args.no_leap:
            import dataclasses

            exp = dataclasses.replace(exp, leap=False)
        out = run_experiment(exp, force=args.force, progress=not args.no_progress, executor=executor)
    except RunError as exc:
        raise CliError(str(exc)) from None
    finally:
        interrupts.disarm()
    dt = time.perf_counter() - t0
    from . import store

    fresh = [p for p in store.chunk_files(out) if p.stat().st_mtime >= wall0 - 1e-3]
    computed = sum(min(exp.chunk_size, len(exp) - int(p.name[6:12]) * exp.chunk_size) for p in fresh)
    kept = "" if computed == len(exp) else f", {len(exp) - computed} already on disk"
    print(f"dataset: {out} ({len(exp)} runs: {computed} computed in {dt:.1f} s{kept})")
    if not args.no_figure:
        from .maps import overview_figure
        from .report import AUTO_REPORT_MAX_RUNS, write_report

        if len(exp) <= AUTO_REPORT_MAX_RUNS:  # the report draws the stability figure too
            rep = write_report(out)
            print(f"stability figure: {Path(out) / 'stability.png'}")
            print(f"report: {rep}")
        else:
            fig = overview_figure(out, Path(out) / "stability.png")
            if fig is not None:
                print(f"stability figure: {fig}")
            print(f"report: not written for {len(exp):,} runs (about 35 s per 10^6); write it with "
                  f"'vbmsweep report {out}'")
    return 0


def _confirm_limits(args, *names: str) -> None:
    """The re-simulation limits (``--max-confirm`` and the like) are counts: >= 0, or left out."""
    for name in names:
        v = getattr(args, name)
        if v is not None and v < 0:
            raise CliError(f"--{name.replace('_', '-')} = {v} must be >= 0 (or left out: every counter-example)")


def cmd_report(args) -> int:
    from .report import write_report
    from .store import dataset_chunks

    _confirm_limits(args, "max_confirm")
    _dataset_folder(args.dataset, "report")
    try:
        dataset_chunks(args.dataset, warn=False)
        print(f"report: {write_report(args.dataset, confirm=args.confirm, max_confirm=args.max_confirm)}")
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    return 0


def _csv_text(df) -> str:
    """CSV with list cells (alpha_errors_m, ...) as JSON arrays, one line per row."""
    import json

    import numpy as np

    def cell(x):
        if isinstance(x, (list, tuple, np.ndarray)):
            return json.dumps([None if v != v else v for v in np.asarray(x, dtype=float).tolist()])  # NaN: null
        return x

    out = df.copy()
    for c in out.columns:
        if out[c].dtype == object:
            out[c] = out[c].map(cell)
    return out.to_csv(index=False)


def cmd_query(args) -> int:
    from . import interrupts
    from .query import QueryFailed, parse_memory_limit, start

    if args.max_rows < 1:
        raise CliError(f"--max-rows = {args.max_rows} must be an integer >= 1")
    if not (math.isfinite(args.timeout_s) and 0 < args.timeout_s <= 86400):
        raise CliError(f"--timeout-s = {args.timeout_s:g} is outside its allowed range (0, 86400] s")
    try:
        memory = parse_memory_limit(args.memory_limit) if args.memory_limit is not None else None
        q = start(args.dataset, args.sql, memory)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    interrupts.arm("vbmsweep query: interrupted")
    try:
        df = q.wait(args.timeout_s)
    except ValueError as exc:  # a chunk that fails its page checksums while it is read
        raise CliError(str(exc)) from None
    except QueryFailed as exc:
        if exc.limit == "interrupt":
            raise KeyboardInterrupt from None
        if exc.limit is None:
            raise CliError(str(exc)) from None
        print(f"vbmsweep query: error: {exc}", file=sys.stderr)
        return 1
    finally:
        interrupts.disarm()
    if len(df) > args.max_rows and not (args.json or args.csv):
        print(f"vbmsweep query: showing {args.max_rows} of {len(df)} rows (--max-rows)", file=sys.stderr)
        df = df.head(args.max_rows)
    if args.json:
        print(df.to_json(orient="records"))
    elif args.csv:
        print(_csv_text(df), end="")
    else:
        import pandas as pd

        with pd.option_context("display.max_rows", args.max_rows, "display.width", 200):
            print(df.to_string(index=False))
    return 0


def _thresholds(args):
    from .classify import Thresholds

    try:
        return Thresholds(args.max_amplitude_m, args.band_factor, args.contract_tol_m)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _where(items) -> dict[str, float]:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise CliError(f"--where expects name=value, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise CliError(f"--where {k}: expected a number, got {v!r}") from None
    return out


def cmd_map(args) -> int:
    from .maps import map_figure

    _dataset_folder(args.dataset, "map")
    _writable_file(args.out, "--out")
    try:
        out = map_figure(args.dataset, x=args.x, y=args.y, out=args.out, facet=args.facet, metric=args.metric,
                         agg=args.agg, where=_where(args.where), th=_thresholds(args), z_max_m=args.z_max_m)
    except (ValueError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    print(out)
    return 0


def _tolerances(args):
    from .theorem import Tolerances

    try:
        return Tolerances(args.tol_3a_m, args.tol_3b_n, args.max_amplitude_m)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def cmd_compare(args) -> int:
    from . import use_cpu_devices
    from .compare import report

    _confirm_limits(args, "max_confirm", "max_confirm_fine")
    _dataset_folder(args.dataset, "compare")
    if args.out_dir is not None:
        _writable_dir(args.out_dir, "--out-dir")
    use_cpu_devices(args.devices)
    try:
        path, rep, cex = report(args.dataset, args.out_dir, _tolerances(args), confirm=not args.no_confirm,
                                max_confirm=args.max_confirm, max_confirm_fine=args.max_confirm_fine)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if args.json:
        keep = ["run_id", *[k for k in cex.columns if k in _input_names()], "e_alpha_m", "growth_3a_m",
                "growth_3b_n", "confirmed", "reproduce"]
        keep += [k for k in cex.columns if k.startswith(("counterexample_", "confirmed_"))]
        records = cex[[k for k in dict.fromkeys(keep) if k in cex]].to_dict("records")
        rep = {**rep, "report": str(path),
               "counterexamples": [{k: _jsonable(v) for k, v in r.items()} for r in records]}
        print(json.dumps(rep))
    else:
        for v in ("paper", "consistent"):
            r = rep[v]
            print(f"{v}: {r['covered']} covered, counter-examples 3(a) {r['counterexamples_3a']} "
                  f"(confirmed {r.get('confirmed_3a', '-')}), 3(b) {r['counterexamples_3b']} "
                  f"(confirmed {r.get('confirmed_3b', '-')}), unbounded {r['unbounded']}; "
                  f"rate < {r['rate_upper95']:.3g} (95 %)")
        print(path)
    return 0


def cmd_falsify(args) -> int:
    from . import use_cpu_devices
    from .config import ConfigError, load
    from .falsify import Search, falsify, search_from_experiment, write

    use_cpu_devices(args.devices)
    if args.budget < 48:
        raise CliError(f"--budget = {args.budget} must be at least 48 simulations (16 per conclusion)")
    _writable_dir(args.out or f"results/falsify-{args.variant}", "--out")
    try:
        exp = load(args.experiment) if args.experiment else None
        search = search_from_experiment(exp) if exp else Search()
        search = Search(search.box, search.base, _tolerances(args))
    except (ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None

    def progress(conclusion, gen, best):
        if not args.json:
            print(f"  {conclusion}: generation {gen}, worst violation in it {best:.4g}", file=sys.stderr)

    evaluated, worst = falsify(search, variant=args.variant, budget=args.budget, seed=args.seed,
                               progress=None if args.no_progress else progress)
    out = Path(args.out or f"results/falsify-{args.variant}")
    meta = {"variant": args.variant, "budget": str(args.budget), "seed": str(args.seed),
            "search_box": json.dumps(search.box), "search_base": json.dumps(search.base),
            "experiment": exp.text if exp else ""}
    write(evaluated, worst, out, meta)
    res = {"variant": args.variant, "evaluated": int(len(evaluated)),
           "covered": int(evaluated[f"covered_{args.variant}"].sum()), "box": search.box, "base": search.base,
           "worst": worst, "dataset": str(out)}
    if args.json:
        print(json.dumps(res, default=float))
    else:
        print(f"{res['evaluated']} runs evaluated ({res['covered']} covered, variant {args.variant}); "
              f"dataset {out}/evaluated.parquet")
        for c, w in worst.items():
            if w is None:
                print(f"  {c}: no covered run breaks it")
            else:
                print(f"  {c}: worst violation {w['violation']:.4g} at |E(alpha)| = {w['e_alpha_m']:.3g} m, "
                      f"{'confirmed at ts/10 and ts/100' if w['confirmed'] else 'NOT confirmed (sampled only)'}\n"
                      f"      {w['reproduce']}")
    return 0


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CliError(f"{name} expects comma-separated numbers, got {text!r}") from None


def cmd_audit(args) -> int:
    from .params import validate_value

    _writable_file(args.md, "--md")
    from .audit import MARGIN_COLUMNS, SUMMARY_COLUMNS, audit_table, markdown_table

    base = {"b_n": 0.035, "a_m": 0.5, "z_ref_m": 50.0, "ts_s": args.ts_s, "horizon_s": args.horizon_s,
            **_parse_sets(args.set or [])}
    runs = [{**base, "u_switch_v": u, "e0_m": e} for u in _floats(args.u_switch_v, "--u-switch-v")
            for e in _floats(args.e0_m, "--e0-m")]
    for r in runs:
        for k, v in r.items():
            validate_value(k, v)
    df = audit_table(runs)
    if args.json:
        print(df.to_json(orient="records"))
        return 0
    text = ("## Proof steps against the trajectory\n\n" + markdown_table(df, SUMMARY_COLUMNS) +
            "\n## Condition (i)/(ii) margins [m], split by proof step\n\n" + markdown_table(df, MARGIN_COLUMNS))
    if args.md:
        from .store import write_text_atomic

        write_text_atomic(args.md, text)
        print(args.md)
    else:
        print(text)
    return 0


def _input_names():
    from .theorem import INPUT_NAMES

    return set(INPUT_NAMES)


def cmd_refine(args) -> int:
    from . import use_cpu_devices
    from .config import ConfigError, load
    from .refine import refine_experiment

    use_cpu_devices(args.devices)
    try:
        exp = load(args.experiment)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    _writable_dir(args.out or f"{exp.output}-critical", "--out")
    try:
        out = refine_experiment(exp, out=args.out, tol_v=args.tol_v, th=_thresholds(args), criterion=args.criterion)
    except (ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None
    print(f"critical U_switch dataset: {out}")
    return 0


def cmd_energy_report(args) -> int:
    from . import use_cpu_devices
    from .energy import REFERENCE, report

    if args.budget < 16:
        raise CliError(f"--budget = {args.budget} must be at least 16 runs per tuning")
    _dataset_folder(args.dataset, "energy-report")
    if args.out_dir is not None:
        _writable_dir(args.out_dir, "--out-dir")
    use_cpu_devices(args.devices)
    ref = dict(REFERENCE)
    for k, v in _where(args.reference).items():
        if k not in ref:
            raise CliError(f"--reference {k}: one of {', '.join(ref)}")
        ref[k] = v
    try:
        print(report(args.dataset, args.out_dir, ref, tune=args.tune, budget=args.budget, seed=args.seed))
    except (ValueError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    return 0


def _add_thresholds(p) -> None:
    p.add_argument("--max-amplitude-m", type=float, default=5.0, help="bounded: cycle amplitude at most this [m]")
    p.add_argument("--band-factor", type=float, default=2.0, help="contracting is checked while |E(alpha)| > this * a")
    p.add_argument("--contract-tol-m", type=float, default=0.01, help="allowed growth between alpha points [m]")


class OneLineParser(argparse.ArgumentParser):
    """argparse, with a usage error as one line (what was wrong, and where the help is)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="vbmsweep", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True, title="commands", metavar="COMMAND")

    from .params import PARAMETERS

    sim = sub.add_parser("simulate", help="simulate one run of the plant + VSC",
                         description="Simulate one run. Parameters: " + ", ".join(
                             f"{k} {s.range_text()}" for k, s in PARAMETERS.items()))
    sim.add_argument("--set", action="append", metavar="NAME=VALUE",
                     help="set a parameter (repeatable); see the list above")
    sim.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    sim.add_argument("--plot", metavar="FILE.png", help="write the time series and phase-plane figure")
    sim.add_argument("--csv", metavar="FILE", help="write the trajectory as CSV")
    sim.add_argument("--method", choices=("exact", "rk4"), default="exact",
                     help="exact per-period step of each linear mode (default) or RK4 with 'substeps'")
    sim.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                     help="floating-point precision of the simulation (float64)")
    sim.add_argument("--no-leap", dest="no_leap", action="store_true",
                     help="metrics from the per-period engine instead of the exact period skipping")
    sim.add_argument("--no-progress", action="store_true",
                     help=f"no progress bar on stderr (shown for per-period runs of {PROGRESS_MIN_PERIODS:.0e} "
                          "periods or more)")
    sim.set_defaults(func=cmd_simulate)

    b = sub.add_parser("bench", help="throughput of the batched engine")
    b.add_argument("--runs", type=int, default=10_000, help="random runs in the batch (10000)")
    b.add_argument("--horizon-s", dest="horizon_s", type=float, default=3600.0, help="simulated time per run [s] (3600)")
    b.add_argument("--ts-s", dest="ts_s", type=float, default=0.1, help="control period [s] (0.1)")
    b.add_argument("--dtype", choices=("float64", "float32"), default="float64", help="precision (float64)")
    b.add_argument("--method", choices=("exact", "rk4"), default="exact", help="integration method (exact)")
    b.add_argument("--chunk-size", dest="chunk_size", type=int, default=16384,
                   help="runs per compiled batch (16384)")
    b.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    b.add_argument("--seed", type=int, default=0, help="seed of the random parameter sets (0)")
    b.add_argument("--repeat", type=int, default=3, help="timed repeats; seconds is their median")
    b.add_argument("--no-leap", dest="no_leap", action="store_true", help="force the per-period engine (the same verdicts up to rounding: benchmarks/GRID_VERDICTS.md; for checks and comparisons)")
    b.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    b.set_defaults(func=cmd_bench)

    bd = sub.add_parser("bounds", help="the paper's bounds on U_switch (eqs. 95, 107, 113)")
    req = bd.add_argument_group("required")
    req.add_argument("--b-n", dest="b_n", type=float, help="force band b [N], (0, 3.5] (required)")
    req.add_argument("--e-alpha-m", dest="e_alpha_m", type=float, help="|E| at point alpha [m], (0, 1000] (required)")
    bd.add_argument("--eta", type=float, help="F_net rate eta [N/s]: print the three bounds")
    bd.add_argument("--u-switch-v", dest="u_switch_v", type=float,
                    help="U_switch [V]: print whether some eta > 0 admits it, and the eta interval")
    bd.add_argument("--z-max-m", dest="z_max_m", type=float, default=100.0, help="mission depth Z_max [m] (100)")
    bd.add_argument("--a-m", dest="a_m", type=float, default=0.5, help="dead band a [m] (0.5)")
    bd.add_argument("--variant", choices=("paper", "consistent"), default="paper",
                    help="region-2 crossing time to F_net = 0 (paper) or to +-b (consistent)")
    bd.add_argument("--json", action="store_true", help="print the result as one JSON object")
    bd.set_defaults(func=cmd_bounds)

    fg = sub.add_parser("figures", help="write figure sets: 'paper' = Figs. 8-10 for both variants")
    fg.add_argument("which", choices=("paper",), help="figure set: paper = Figs. 8-10, both variants")
    fg.add_argument("--out-dir", dest="out_dir", default="results/figures", help="output folder (results/figures)")
    fg.set_defaults(func=cmd_figures)

    rn = sub.add_parser("run", help="run a sweep from an experiment file into a Parquet dataset")
    rn.add_argument("experiment", nargs="?", help=f"experiment TOML (default {DEFAULT_EXPERIMENT})")
    rn.add_argument("--out", help="dataset folder (default: the file's 'output', else results/<name>)")
    rn.add_argument("--force", action="store_true", help="replace a dataset of a different experiment")
    rn.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    rn.add_argument("--no-figure", action="store_true", help="do not write the stability figure (stability.png)")
    rn.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    rn.add_argument("--scheduler", help="Dask scheduler address tcp://HOST:PORT: chunks become tasks")
    rn.add_argument("--workers", type=int, help="run chunks on a local Dask cluster of N worker processes")
    rn.add_argument("--no-leap", dest="no_leap", action="store_true", help="force the per-period engine (the same verdicts up to rounding: benchmarks/GRID_VERDICTS.md; for checks and comparisons)")
    rn.set_defaults(func=cmd_run)

    q = sub.add_parser("query", help="one read-only SELECT over a dataset (DuckDB; the table is named runs)",
                       description="One SELECT (or WITH ... SELECT) over the table 'runs': the chunks the dataset's "
                                   "manifest lists, verified by their sha256. DuckDB sees no file system: nothing is "
                                   "read but the dataset and nothing is written anywhere. Ctrl-C stops the query (exit 130).")
    q.add_argument("dataset", help="dataset folder (a vbmsweep run's output)")
    q.add_argument("sql", help="the query; the table is named runs, e.g. 'SELECT count(*) FROM runs'")
    fmt = q.add_mutually_exclusive_group()
    fmt.add_argument("--csv", action="store_true", help="print CSV (list columns as JSON arrays)")
    fmt.add_argument("--json", action="store_true", help="print JSON records (typed)")
    q.add_argument("--max-rows", type=int, default=200,
                   help="print at most this many rows in the table view (200; --csv and --json print all)")
    q.add_argument("--timeout-s", type=float, default=60.0,
                   help="stop the query after this many seconds, exit 1 (default 60; at most 86400)")
    q.add_argument("--memory-limit", default=None,
                   help="DuckDB's memory limit, e.g. 2GB, 512MiB or 10%% (default 25%% of this machine's memory); "
                        "past it the query stops, exit 1. Nothing spills to disk")
    q.set_defaults(func=cmd_query)

    mp = sub.add_parser("map", help="heatmap of a metric over two inputs, with the analytic bounds")
    mp.add_argument("dataset", help="dataset folder")
    mp.add_argument("--x", required=True, help="input column on the x axis, e.g. u_switch_v (required)")
    mp.add_argument("--y", required=True, help="input column on the y axis, e.g. e0_m (required)")
    mp.add_argument("--facet", help="input column with one panel per value (default: one panel)")
    mp.add_argument("--metric", default="stable", help="stable, bounded, contracting, diverged or any metric column")
    mp.add_argument("--agg", choices=("mean", "max", "min", "median", "any", "all"),
                    help="how runs sharing an (x, y) cell combine (default mean: the stable fraction)")
    mp.add_argument("--where", action="append", metavar="NAME=VALUE", help="keep rows with this input value")
    mp.add_argument("--z-max-m", type=float, help="Z_max [m] for the bound overlay (default: each run's deepest point, z_deepest_m, as compare uses)")
    mp.add_argument("--out", required=True, help="output PNG (required)")
    _add_thresholds(mp)
    mp.set_defaults(func=cmd_map)

    cp = sub.add_parser("compare", help="the theorem against a dataset: coverage, counter-examples (confirmed at "
                                        "ts/10 and ts/100), Clopper-Pearson rates; Markdown report")
    cp.add_argument("dataset", help="dataset folder")
    cp.add_argument("--out-dir", help="default: DATASET/compare")
    cp.add_argument("--json", action="store_true", help="print the summary and the counter-examples as one JSON object")
    cp.add_argument("--tol-3a-m", type=float, default=0.01,
                    help="3(a) is broken when a same-side turning point grows by more than this [m] (0.01)")
    cp.add_argument("--tol-3b-n", type=float, default=1e-3,
                    help="3(b) is broken when |F_net| at same-side band exits grows by more than this [N] (0.001)")
    cp.add_argument("--max-amplitude-m", type=float, default=5.0, help="bounded: cycle amplitude at most this [m] (5)")
    cp.add_argument("--no-confirm", action="store_true", help="do not re-simulate counter-examples at ts/10, ts/100")
    cp.add_argument("--max-confirm", type=int, default=None,
                    help="re-simulate at most this many counter-examples at ts/10, a seeded random sample (default: all)")
    cp.add_argument("--max-confirm-fine", type=int, default=None,
                    help="... and at most this many of the survivors at ts/100, the costly stage (default: all); "
                         "a sample gives the confirmed fraction with its exact 95 %% interval")
    cp.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    cp.set_defaults(func=cmd_compare)

    fz = sub.add_parser("falsify", help="search the covered set for the worst violation of 3(a), 3(b), "
                                        "boundedness (differential evolution on the batched engine)")
    fz.add_argument("experiment", nargs="?",
                    help="optional TOML: its random/LHS/Sobol axes (low, high) are the search box and its [base] "
                         "the fixed inputs (default: the paper's ranges, U_switch 0.5-14.8 V, b 0.0175-0.07 N, "
                         "Z_ref 5-95 m, E0 -5..5 m; a = 0.5 m, ts = 0.1 s, 600 s)")
    fz.add_argument("--variant", choices=("paper", "consistent"), default="paper",
                    help="which reading of the bounds defines the covered set (paper)")
    fz.add_argument("--budget", type=int, default=3000, help="simulations in all, split over the 3 conclusions (3000)")
    fz.add_argument("--seed", type=int, default=0, help="optimiser seed (0)")
    fz.add_argument("--out", help="output folder (default results/falsify-VARIANT)")
    fz.add_argument("--json", action="store_true", help="print the result as one JSON object")
    fz.add_argument("--tol-3a-m", type=float, default=0.01, help="3(a) tolerance [m] (0.01)")
    fz.add_argument("--tol-3b-n", type=float, default=1e-3, help="3(b) tolerance [N] (0.001)")
    fz.add_argument("--max-amplitude-m", type=float, default=5.0, help="bounded: cycle amplitude at most this [m] (5)")
    fz.add_argument("--no-progress", action="store_true", help="no per-generation lines on stderr")
    fz.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    fz.set_defaults(func=cmd_falsify)

    au = sub.add_parser("audit", help="proof-step audit: each intermediate quantity of the paper's proof "
                                      "(eqs. 38, 50, 88/97, 92, 93/103, 95, 107, 113) beside the trajectory")
    au.add_argument("--u-switch-v", default="14", help="comma-separated U_switch values [V] (14)")
    au.add_argument("--e0-m", default="0.6,0.8,1,2,5", help="comma-separated start errors E0 [m] (0.6,0.8,1,2,5)")
    au.add_argument("--ts-s", type=float, default=0.01, help="sample period [s] (0.01)")
    au.add_argument("--horizon-s", type=float, default=600.0, help="simulated time [s] (600)")
    au.add_argument("--set", action="append", metavar="NAME=VALUE",
                    help="any other simulator parameter (defaults here: b_n=0.035, a_m=0.5, z_ref_m=50)")
    au.add_argument("--md", metavar="FILE", help="write the Markdown tables to FILE instead of printing them")
    au.add_argument("--json", action="store_true", help="print every audited quantity as JSON records")
    au.set_defaults(func=cmd_audit)

    rf = sub.add_parser("refine", help="locate the critical U_switch by vectorised bisection")
    rf.add_argument("experiment", help="experiment TOML; its design over everything but u_switch_v")
    rf.add_argument("--out", help="dataset folder (default results/<name>-critical)")
    rf.add_argument("--tol-v", type=float, default=0.01, help="bisection stops at this width [V] (0.01)")
    rf.add_argument("--criterion", choices=("stable", "bounded"), default="bounded",
                    help="bounded (default): the divergence boundary; stable: bounded and 3(a) on the sampled "
                         "turning points (fails on most runs at ts = 0.1 s, see README)")
    rf.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    _add_thresholds(rf)
    rf.set_defaults(func=cmd_refine)

    rp = sub.add_parser("report", help="write DATASET/report.md: what was swept, the theorem per variant, the worst "
                                       "counter-examples with reproduce lines, energy, and the maps")
    rp.add_argument("dataset", help="dataset folder")
    rp.add_argument("--confirm", action="store_true",
                    help="re-simulate counter-examples at ts/10 and ts/100 (default: report them as seen at ts)")
    rp.add_argument("--max-confirm", type=int, default=None,
                    help="with --confirm, re-simulate at most this many, a seeded random sample (default: all)")
    rp.set_defaults(func=cmd_report)

    er = sub.add_parser("energy-report", help="VSC against tuned PID baselines (needs both in one dataset)")
    er.add_argument("dataset", help="dataset folder with VSC and PID runs")
    er.add_argument("--out-dir", help="default: DATASET/energy")
    er.add_argument("--reference", action="append", metavar="NAME=VALUE",
                    help="reference VSC setting (u_switch_v, a_m, b_n; default 14, 0.5, 0.035)")
    er.add_argument("--tune", choices=("de", "grid"), default="de",
                    help="de (default): tune each PID by differential evolution on the engine; grid: pick from the "
                         "sweep's own PID runs")
    er.add_argument("--budget", type=int, default=400, help="simulations per PID tuning with --tune de (400)")
    er.add_argument("--seed", type=int, default=0, help="optimiser seed (0)")
    er.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    er.set_defaults(func=cmd_energy_report)
    return ap


COMPILE_CACHE_ENV = "VBMSWEEP_COMPILE_CACHE"
"""Environment variable: ``off`` keeps no compiled programs between runs (see :func:`use_compile_cache`)."""


def default_compile_cache_dir() -> Path:
    """Where compiled programs are kept: ``$XDG_CACHE_HOME/vbmsweep/xla`` (``~/.cache/vbmsweep/xla``)."""
    import os

    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "vbmsweep" / "xla"


def check_loop_kernels_switch() -> None:
    """Refuse a ``VBMSWEEP_LOOP_KERNELS`` other than on or off (vbmsweep's import, which reads it,
    only tells off from anything else: ``vbmsweep._request_loop_kernels``)."""
    import os

    from . import LOOP_KERNELS_ENV

    if os.environ.get(LOOP_KERNELS_ENV, "").strip().lower() not in ("", "on", "off"):
        raise CliError(f"{LOOP_KERNELS_ENV} = {os.environ[LOOP_KERNELS_ENV]!r} must be on or off")


def use_compile_cache() -> str | None:
    """Keep the compiled programs between runs of the command in JAX's persistent compilation cache,
    so that a second run of a layout loads its programs instead of compiling them (the quickstart's
    `vbmsweep run`: 20.9 s cold, 11.0 s warm; 2026-12-22, 2 cores).  The folder is
    ``$JAX_COMPILATION_CACHE_DIR`` where set, else :func:`default_compile_cache_dir`; every program is
    kept, whatever its compile time.  ``VBMSWEEP_COMPILE_CACHE=off`` keeps none (JAX's own
    ``JAX_COMPILATION_CACHE_DIR`` included); so does a default folder that cannot be written (a
    ``JAX_COMPILATION_CACHE_DIR`` you set is left to JAX as it is: a read-only one is still read).
    Returns the folder in use, or None; any other value of ``VBMSWEEP_COMPILE_CACHE`` than on or
    off (or unset) is a :class:`CliError`.

    Set through the environment, so that the processes this one starts (a local Dask cluster's
    workers) share the folder; also through ``jax.config`` where JAX is already imported.  A cached
    program is the compiled code itself, so rows do not depend on the cache (a test checks them
    bit for bit); its key covers the program, the compile options, the jaxlib version and the CPU
    and its instruction sets, so a node with another CPU compiles for itself."""
    import os

    switch = os.environ.get(COMPILE_CACHE_ENV, "").strip().lower()
    if switch not in ("", "on", "1", "true", "yes", "off", "0", "false", "no"):
        raise CliError(f"{COMPILE_CACHE_ENV} = {os.environ[COMPILE_CACHE_ENV]!r} must be on or off "
                       "(set JAX_COMPILATION_CACHE_DIR to choose the folder)")
    if switch in ("off", "0", "false", "no"):
        if os.environ.pop("JAX_COMPILATION_CACHE_DIR", None) and "jax" in sys.modules:
            import jax

            jax.config.update("jax_compilation_cache_dir", None)
        return None
    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if not folder:  # the default folder: created here, and skipped where it cannot be written
        folder = str(default_compile_cache_dir())
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError:
            return None
        if not os.access(folder, os.W_OK | os.X_OK):
            return None
        os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    if "jax" in sys.modules:  # JAX reads the variables when it is imported: tell one already imported
        from . import use_compile_cache_dir

        use_compile_cache_dir(folder, float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
                              int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))
    return folder


def main(argv: Sequence[str] | None = None) -> int:
    from . import interrupts
    from .params import ParameterError

    ap = build_parser()
    args = ap.parse_args(argv)
    interrupted = f"vbmsweep {args.command}: interrupted"
    if args.command == "run":
        interrupted += "; re-run to resume (finished chunks are kept)"
    interrupts.set_message(interrupted)
    try:
        check_loop_kernels_switch()
        use_compile_cache()
    except CliError as exc:
        print(f"vbmsweep {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if getattr(args, "devices", None) is not None:
        try:
            _devices(args.devices)
        except CliError as exc:
            print(f"vbmsweep {args.command}: error: {exc}", file=sys.stderr)
            return 2
    try:
        import numpy as np

        with np.errstate(all="ignore"):  # an overflow in a user's input is reported as its own error
            rc = args.func(args)
        interrupts.check()  # an interrupt recorded after the command's last safe point
        return rc
    except (CliError, ParameterError) as exc:
        print(f"vbmsweep {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        interrupts.acknowledge()
        print(interrupted, file=sys.stderr)
        return 130
    except OSError as exc:  # the environment: a full disk, a read-only filesystem, a vanished folder
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        what = exc.strerror or str(exc).splitlines()[0]
        hint = _os_hint(exc.errno) if args.command == "run" else ""
        print(f"vbmsweep {args.command}: error: {where}{what}{hint}", file=sys.stderr)
        return 1


def _os_hint(code: int | None) -> str:
    """What to do about an environment error, by errno."""
    import errno

    if code in (errno.ENOSPC, errno.EDQUOT):
        return "; free space there (or choose another --out) and re-run: finished chunks are kept"
    if code in (errno.EROFS, errno.EACCES, errno.EPERM):
        return "; choose a writable --out (or fix the permissions) and re-run"
    return ""


if __name__ == "__main__":
    sys.exit(main())
