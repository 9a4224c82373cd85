"""The commands that simulate, write or read a dataset: ``simulate``, ``bench``, ``bounds``,
``figures``, ``run``, ``report``, ``query``."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from .common import (
    CliError,
    check_confirm_limits,
    check_dataset_folder,
    check_writable_dir,
    check_writable_file,
    csv_text,
    emit,
    jsonable,
    parse_devices,
    parse_sets,
)

TRAJECTORY_MAX_PERIODS = 20_000_000
"""--plot/--csv keep every sample (11 float64 fields): at most this many periods (about 1.8 GB)."""
PROGRESS_MIN_PERIODS = 1_000_000
"""A per-period single run of this many periods or more shows a progress bar (about 6 s here)."""


def cmd_simulate(args) -> int:
    import numpy as np

    from .. import use_cpu_devices
    from ..engine.params import PARAMETERS, make_params, n_periods

    check_writable_file(args.plot, "--plot")
    check_writable_file(args.csv, "--csv")
    use_cpu_devices(1)
    from ..engine.integrate import simulate_trajectory

    values, start = parse_sets(args.set or [])
    params, static = make_params(values)
    if start == "trimmed" and values.get("f_dist_n", 0.0) != 0:
        print("warning: f_dist_n: absorbed by the trimmed start (F_net(0) = 0 includes it, so a constant "
              "disturbance does not move the vehicle); add --set start=neutral to have it act from t = 0",
              file=sys.stderr)
    merged = {**{k: s.default for k, s in PARAMETERS.items()}, **values}
    n = n_periods(merged["horizon_s"], merged["ts_s"])
    from ..engine.controllers import for_batch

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
                                                observer=bool(static["use_observer"]), record=record, start=start,
                                                progress=None if bar.disable else (lambda k: bar.update(k - bar.n)))
            bar.update(n - bar.n)
        finally:
            bar.close()
    if not args.no_leap:  # the metrics of the engine a sweep uses (the trajectory is per period)
        from ..engine.integrate import simulate
        from ..engine.params import RunParams

        batch = RunParams(*(np.asarray(x)[None] for x in params))
        out = simulate(batch, n_periods=n, substeps=static["substeps"], method=args.method, dtype=args.dtype,
                       controller=controller, observer=bool(static["use_observer"]), engine="auto", start=start)
        metrics = {k: np.asarray(v)[0] for k, v in out.items()}
    if args.csv:
        import pandas as pd

        pd.DataFrame(traj._asdict()).to_csv(args.csv, index=False)
    if args.plot:
        from ..viz.plots import plot_run, save_figure

        save_figure(plot_run(traj, merged, metrics), args.plot, dpi=110)
    emit({k: jsonable(v) for k, v in metrics.items()}, args.json)
    if args.plot and not args.json:
        print(f"plot written to {args.plot}")
    return 0


def cmd_bench(args) -> int:
    from .. import use_cpu_devices

    n_dev = use_cpu_devices(args.devices)
    import jax
    import numpy as np

    from ..engine.integrate import simulate
    from ..engine.params import make_params, n_periods, validate_value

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
              engine="per-period" if args.no_leap else "auto")
    # compile time: first call minus second call on one chunk-shaped batch (the program the run reuses)
    from ..engine.integrate import varying_leaves
    from ..engine.params import RunParams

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
    emit(result, args.json)
    return 0


BOUNDS_RANGES = {
    "b_n": (0.0, 3.5, "N"), "e_alpha_m": (0.0, 1000.0, "m"), "eta": (0.0, 1000.0, "N/s"),
    "u_switch_v": (0.0, 14.8, "V"), "z_max_m": (0.0, 1.0e4, "m"), "a_m": (0.0, 100.0, "m"),
}


def check_bounds_arg(name: str, value) -> float:
    lo, hi, unit = BOUNDS_RANGES[name]
    flag = "--" + name.replace("_", "-")
    if value is None:
        raise CliError(f"{flag} is required: a number in ({lo:g}, {hi:g}] {unit}")
    if not (math.isfinite(value) and lo < value <= hi):
        raise CliError(f"{flag} = {value:g} is outside its allowed range ({lo:g}, {hi:g}] {unit}")
    return float(value)


def cmd_bounds(args) -> int:
    from ..analysis import bounds

    b = check_bounds_arg("b_n", args.b_n)
    ea = check_bounds_arg("e_alpha_m", args.e_alpha_m)
    zmax = check_bounds_arg("z_max_m", args.z_max_m)
    a = check_bounds_arg("a_m", args.a_m)
    if (args.eta is None) == (args.u_switch_v is None):
        raise CliError("give exactly one of --eta (N/s, prints the bounds) or --u-switch-v (V, prints admissibility)")
    if args.eta is not None:
        eta = check_bounds_arg("eta", args.eta)
        out = {
            "lower_v": float(bounds.lower_113_v(eta, ea, b, a, zmax)),
            "upper_95_v": float(bounds.upper_95_v(eta, ea, b, a, variant=args.variant)),
            "upper_107_v": float(bounds.upper_107_v(eta, ea, b, a, zmax, variant=args.variant)),
        }
    else:
        u = check_bounds_arg("u_switch_v", args.u_switch_v)
        adm = bounds.admissible(u, ea, b, a, zmax, variant=args.variant)
        out = {"admissible": bool(adm.admissible), "eta_min": jsonable(adm.eta_min),
               "eta_max": jsonable(adm.eta_max)}
    emit(out, args.json)
    return 0


def cmd_figures(args) -> int:
    from ..viz.figures import paper_figures

    if args.which != "paper":
        raise CliError(f"unknown figure set {args.which!r}; known: paper")
    for path in paper_figures(args.out_dir):
        print(path)
    return 0


DEFAULT_EXPERIMENT = "experiments/quickstart.toml"


def default_experiment_path() -> str:

    here = Path(DEFAULT_EXPERIMENT)
    if here.exists():
        return str(here)
    repo = Path(__file__).resolve().parents[1] / DEFAULT_EXPERIMENT
    return str(repo if repo.exists() else here)


def cmd_run(args) -> int:

    from .. import use_cpu_devices
    from ..sweep.config import ConfigError, load
    from ..sweep.runner import RunError, run_experiment

    path = args.experiment or default_experiment_path()
    if args.out is not None and not args.out.strip():
        raise CliError("--out: an empty path would write into the current folder; give a folder such as results/NAME")
    try:
        exp = load(path, output=args.out)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    check_writable_dir(exp.output, "--out" if args.out is not None else "output")
    parse_devices(args.devices)
    from ..sweep.runner import absorbed_disturbance

    absorbed = absorbed_disturbance(exp)
    if absorbed:
        print(absorbed, file=sys.stderr)
    executor = None
    if args.scheduler is not None or args.workers is not None:
        if args.workers is not None and args.workers < 1:
            raise CliError(f"--workers must be an integer >= 1, got {args.workers}")
        if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
            raise CliError(f"--scheduler expects an address like tcp://HOST:PORT, got {args.scheduler!r}")
        from ..sweep.distributed import check_scheduler, dask_executor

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
    from ..sweep import interrupts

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
    from ..sweep import store

    fresh = [p for p in store.chunk_files(out) if p.stat().st_mtime >= wall0 - 1e-3]
    computed = sum(min(exp.chunk_size, len(exp) - int(p.name[6:12]) * exp.chunk_size) for p in fresh)
    kept = "" if computed == len(exp) else f", {len(exp) - computed} already on disk"
    print(f"dataset: {out} ({len(exp)} runs: {computed} computed in {dt:.1f} s{kept})")
    if not args.no_figure:
        from ..analysis.compare import run_table
        from ..sweep.store import column_names, load
        from ..viz.maps import OVERVIEW_COLUMNS, overview_figure
        from ..viz.plots import save_figure
        from ..viz.report import AUTO_REPORT_MAX_RUNS, write_report

        figure, report = Path(out) / "stability.png", Path(out) / "report.md"
        if computed == 0 and figure.exists() and (report.exists() or len(exp) > AUTO_REPORT_MAX_RUNS):
            # nothing new: the figure and the report (and a richer compare/ a 'vbmsweep compare' left) stay
            print(f"stability figure: {figure} (unchanged: nothing was computed)")
            print(f"report: {report if report.exists() else 'not written'} (unchanged; "
                  f"'vbmsweep report {out}' redraws it)")
        elif len(exp) <= AUTO_REPORT_MAX_RUNS:  # the report draws the stability figure too
            rep = write_report(out)
            print(f"stability figure: {Path(out) / 'stability.png'}")
            print(f"report: {rep}")
        else:
            names = set(column_names(out))
            table = run_table(load(out, columns=[c for c in OVERVIEW_COLUMNS if c in names]))
            fig = overview_figure(table)
            if fig is not None:
                save_figure(fig, Path(out) / "stability.png")
                print(f"stability figure: {Path(out) / 'stability.png'}")
            print(f"report: not written for {len(exp):,} runs (about 35 s per 10^6); write it with "
                  f"'vbmsweep report {out}'")
    return 0


def cmd_report(args) -> int:
    from ..sweep.store import dataset_chunks
    from ..viz.report import write_report

    check_confirm_limits(args, "max_confirm")
    check_dataset_folder(args.dataset, "report")
    try:
        dataset_chunks(args.dataset, warn=False)
        path = write_report(args.dataset, confirm=args.confirm, max_confirm=args.max_confirm,
                            progress=not args.no_progress)
        print(f"report: {path}")
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    return 0


def cmd_query(args) -> int:
    from ..sweep import interrupts
    from ..sweep.query import QueryFailed, parse_memory_limit, start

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
        print(csv_text(df), end="")
    else:
        import pandas as pd

        with pd.option_context("display.max_rows", args.max_rows, "display.width", 200):
            print(df.to_string(index=False))
    return 0


