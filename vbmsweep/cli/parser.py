"""The argument parser of every command (one line on a usage error)."""

from __future__ import annotations

import argparse

from ..analysis.tune import DEFAULT_BUDGET
from .analysis_commands import cmd_audit, cmd_compare, cmd_energy_report, cmd_falsify, cmd_map, cmd_refine
from .commands import (
    DEFAULT_EXPERIMENT,
    PROGRESS_MIN_PERIODS,
    cmd_bench,
    cmd_bounds,
    cmd_figures,
    cmd_query,
    cmd_report,
    cmd_run,
    cmd_simulate,
)

DESCRIPTION = """vbmsweep: stability and energy of a buoyancy vehicle's switching depth controller, by simulation
beside the paper's analytic bounds.  'vbmsweep COMMAND --help' shows each command's options."""


def add_threshold_options(p) -> None:
    p.add_argument("--max-amplitude-m", type=float, default=5.0, help="bounded: cycle amplitude at most this [m]")
    p.add_argument("--band-factor", type=float, default=2.0, help="contracting is checked while |E(alpha)| > this * a")
    p.add_argument("--contract-tol-m", type=float, default=0.01, help="allowed growth between alpha points [m]")


class OneLineParser(argparse.ArgumentParser):
    """argparse, with a usage error as one line (what was wrong, and where the help is)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see '{self.prog} --help')\n")


def add_tolerance_options(p) -> None:
    """The tolerances of conclusions 3(a), 3(b) and boundedness (theorem.Tolerances)."""
    p.add_argument("--tol-3a-frac", type=float, default=0.02,
                   help="3(a) is broken when a same-side turning point grows by more than this fraction of a (0.02)")
    p.add_argument("--tol-3a-m", type=float, default=None,
                   help="... or by more than this [m] instead (an absolute tolerance)")
    p.add_argument("--tol-3b-frac", type=float, default=0.02,
                   help="3(b) is broken when |F_net| at same-side band exits grows by more than this fraction of b (0.02)")
    p.add_argument("--tol-3b-n", type=float, default=None, help="... or by more than this [N] instead")
    p.add_argument("--max-amplitude-m", type=float, default=5.0, help="bounded: cycle amplitude at most this [m] (5)")


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="vbmsweep", description=DESCRIPTION)
    sub = ap.add_subparsers(dest="command", required=True, title="commands", metavar="COMMAND")

    from ..engine.params import PARAMETERS

    sim = sub.add_parser("simulate", help="simulate one run of the plant + VSC",
                         description="Simulate one run. Parameters (NAME = default, range; every one with its "
                                     "meaning: docs/experiments.md): " + ", ".join(
                             f"{k} = {s.default:g}, {s.range_text()}" for k, s in PARAMETERS.items())
                         + "; start = trimmed (F_net(0) = 0, the disturbance at t = 0 absorbed) or neutral "
                           "(F(0) = psi rho g Z(0), a constant f_dist_n acts from t = 0)")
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
    mp.add_argument("--metric", default="bounded",
                    help="default bounded: not diverged and cycle amplitude <= --max-amplitude-m; contracting: "
                         "no same-side turning point farther than the one before (eq. 3(a), on the sampled "
                         "trajectory); stable: bounded and contracting; diverged; or any metric column")
    mp.add_argument("--agg", choices=("mean", "max", "min", "median", "any", "all"),
                    help="how runs sharing an (x, y) cell combine (default mean: for a verdict, the fraction of runs)")
    mp.add_argument("--where", action="append", metavar="NAME=VALUE", help="keep rows with this input value")
    mp.add_argument("--z-max-m", type=float, help="Z_max [m] for the bound overlay (default: each run's deepest point, z_deepest_m, as compare uses)")
    mp.add_argument("--out", required=True, help="output PNG (required)")
    add_threshold_options(mp)
    mp.set_defaults(func=cmd_map)

    cp = sub.add_parser("compare", help="the theorem against a dataset: coverage, every covered run re-checked in "
                                        "continuous time (confirmed, cleared, unresolved), Clopper-Pearson rates; "
                                        "Markdown report and compare/verdicts.parquet")
    cp.add_argument("dataset", help="dataset folder")
    cp.add_argument("--out-dir", help="default: DATASET/compare")
    cp.add_argument("--json", action="store_true", help="print the summary and the counter-examples as one JSON object")
    add_tolerance_options(cp)
    cp.add_argument("--z-max", default="deepest", metavar="deepest|rated|VALUE",
                    help="Z_max of eqs. 107 and 113 in coverage: deepest (default: each run's deepest point), rated "
                         "(the rated depth, 100 m) or a depth in metres (docs/theorem.md)")
    cp.add_argument("--no-confirm", action="store_true", help="do not re-check the covered runs in continuous time")
    cp.add_argument("--max-confirm", type=int, default=None,
                    help="re-check at most this many covered runs, a seeded random sample (default: all); a sample "
                         "gives the confirmed fraction with its exact 95 %% interval")
    cp.add_argument("--max-confirm-fine", type=int, default=None,
                    help="accepted and ignored (the continuous-time re-check has one stage)")
    cp.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    cp.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    cp.set_defaults(func=cmd_compare)

    fz = sub.add_parser("falsify", help="search the covered set for the worst violation of 3(a), 3(b), "
                                        "boundedness (differential evolution on the batched engine)")
    fz.add_argument("experiment", nargs="?",
                    help="optional TOML: its random/LHS/Sobol axes (low, high) are the search box and its [base] "
                         "the fixed inputs (default: the paper's ranges, U_switch 0.5-14.8 V, b 0.0175-0.07 N, "
                         "Z_ref 5-95 m, E0 -5..5 m; a = 0.5 m, ts = 0.1 s, 600 s)")
    fz.add_argument("--variant", choices=("paper", "consistent", "repaired"), default="paper",
                    help="which reading of the bounds defines the covered set (paper)")
    fz.add_argument("--budget", type=int, default=3000, help="simulations in all, split over the 3 conclusions (3000)")
    fz.add_argument("--seed", type=int, default=0, help="optimiser seed (0)")
    fz.add_argument("--out", help="output folder (default results/falsify-VARIANT)")
    fz.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_tolerance_options(fz)
    fz.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    fz.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    fz.set_defaults(func=cmd_falsify)

    au = sub.add_parser("audit", help="proof-step audit: each intermediate quantity of the paper's proof "
                                      "(eqs. 38, 50, 88/97, 92, 93/103, 95, 107, 113) beside the trajectory")
    au.add_argument("--u-switch-v", default="14", help="comma-separated U_switch values [V] (14)")
    au.add_argument("--e0-m", default="0.6,0.8,1,2,5", help="comma-separated start errors E0 [m] (0.6,0.8,1,2,5)")
    au.add_argument("--ts-s", type=float, default=None,
                    help="audit the run sampled at this period [s] instead of in continuous time (default: the "
                         "continuous-time trajectory, with the run sampled at 0.01 s beside it as *_sampled)")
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
                         "turning points (fails on most runs at ts = 0.1 s, see docs/theorem.md)")
    rf.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    add_threshold_options(rf)
    rf.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    rf.set_defaults(func=cmd_refine)

    rp = sub.add_parser("report", help="write DATASET/report.md: what was swept, the theorem per variant, the worst "
                                       "counter-examples with reproduce lines, energy, and the maps")
    rp.add_argument("dataset", help="dataset folder")
    rp.add_argument("--confirm", action="store_true",
                    help="re-simulate counter-examples at ts/10 and ts/100 (default: report them as seen at ts)")
    rp.add_argument("--max-confirm", type=int, default=None,
                    help="with --confirm, re-simulate at most this many, a seeded random sample (default: all)")
    rp.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    rp.set_defaults(func=cmd_report)

    er = sub.add_parser("energy-report", help="VSC against tuned PID baselines (needs both in one dataset)")
    er.add_argument("dataset", help="dataset folder with VSC and PID runs")
    er.add_argument("--out-dir", help="default: DATASET/energy")
    er.add_argument("--reference", action="append", metavar="NAME=VALUE",
                    help="reference VSC setting (u_switch_v, a_m, b_n; default 14, 0.5, 0.035)")
    er.add_argument("--tune", choices=("de", "grid"), default="de",
                    help="de (default): tune each PID by differential evolution on the engine; grid: pick from the "
                         "sweep's own PID runs")
    er.add_argument("--budget", type=int, default=DEFAULT_BUDGET,
                    help=f"simulations per tuning with --tune de ({DEFAULT_BUDGET}: within 5 %% of a 10x Sobol search)")
    er.add_argument("--no-fairness", action="store_true",
                    help="skip the fairness variants (PID measured, VSC tuned the same way, start off trim)")
    er.add_argument("--seed", type=int, default=0, help="optimiser seed (0)")
    er.add_argument("--devices", type=int, default=None, help="CPU devices to shard over (default: all cores)")
    er.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    er.set_defaults(func=cmd_energy_report)
    return ap


