"""The 1e6 grid run for run with the leap and with the per-period engine (``vbmsweep run ...
--no-leap``): the same counts, the same verdicts, the same stability map?  Written to
benchmarks/GRID_VERDICTS.md.

    python benchmarks/grid_verdicts.py [--experiment experiments/grid-1e6.toml] [--work DIR]

Both datasets are written by the command line, as a user would (``--no-figure --no-progress``); a
complete dataset already in ``--work`` is reused (``vbmsweep run`` resumes).  The per-period engine
takes about 11 minutes for the 1e6 grid on 2 cores, the leap about 35 s.  Compared, run for run
(``run_id``): the counts (diverged, switch_count, brake_releases), the verdicts of
``vbmsweep.analysis.classify.classify`` (bounded, contracting, stable), the continuous metrics where the
counts agree, and the stability map: for each (E0, Z_ref) cell, the lowest U_switch at and above
which every run of the cell is stable (bounded).  Over one hour the closed loop amplifies rounding,
so a late decision can move by a sample (issue 12; docs/engine.md, "Where the engines' decisions
differ over an hour", explains such flips); this script counts how often that changes what a user reads.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
COUNTS = ("diverged", "switch_count", "brake_releases")
VERDICTS = ("bounded", "contracting", "stable")
CONTINUOUS = ("rms_error_m", "max_abs_error_m", "cycle_amplitude_m", "final_error_m", "on_time_s", "energy_j",
              "hydraulic_work_j", "growth_3a_m", "z_deepest_m")
COLUMNS = ("run_id", "u_switch_v", "e0_m", "z_ref_m", "a_m", *COUNTS, *CONTINUOUS, "diverged_at_s")


def run(experiment: Path, out: Path, leap: bool) -> float:
    """``vbmsweep run`` into ``out``; wall seconds (0 where the dataset was already complete)."""
    cmd = [str(Path(sys.executable).parent / "vbmsweep"), "run", str(experiment), "--out", str(out), "--no-figure",
           "--no-progress"] + ([] if leap else ["--no-leap"])
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    print(res.stdout.strip(), flush=True)
    computed = re.search(r"runs: (\d+) computed", res.stdout)
    return wall if computed is None or int(computed.group(1)) > 0 else 0.0


def lowest_all(df, flag: str) -> np.ndarray:
    """Per (E0, Z_ref) cell, sorted by (e0_m, z_ref_m): the lowest U_switch at and above which every
    run has ``flag`` (NaN where the highest does not)."""
    d = df.sort_values(["e0_m", "z_ref_m", "u_switch_v"], kind="stable")
    ok = d[flag].to_numpy(bool)
    u = d["u_switch_v"].to_numpy(float)
    cell = d.groupby(["e0_m", "z_ref_m"], sort=True).ngroup().to_numpy()
    start = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    end = np.r_[start[1:], len(d)]
    out = np.full(len(start), np.nan)
    for i, (s, e) in enumerate(zip(start, end)):
        bad = np.flatnonzero(~ok[s:e])
        top = s + (bad[-1] + 1 if len(bad) else 0)
        out[i] = u[top] if top < e else np.nan
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--experiment", default=str(REPO / "experiments" / "grid-1e6.toml"))
    ap.add_argument("--work", default="/tmp/vbmsweep-grid-verdicts", help="folder of the two datasets")
    ap.add_argument("--out", default=str(HERE / "GRID_VERDICTS.md"))
    args = ap.parse_args()
    from bench_engine import command, machine

    from vbmsweep import __version__, load
    from vbmsweep.analysis.classify import classify
    from vbmsweep.sweep.store import git_revision

    work = Path(args.work)
    wall = {"per-period": run(Path(args.experiment), work / "per-period", leap=False),
            "leap": run(Path(args.experiment), work / "leap", leap=True)}
    a, b = (classify(load(work / name, columns=list(COLUMNS))) for name in ("per-period", "leap"))
    assert len(a) == len(b) and np.array_equal(a["run_id"], b["run_id"]), "the datasets hold different runs"
    n = len(a)
    lines = [f"# The {n:,} runs of `{Path(args.experiment).name}`: leap against `--no-leap`", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `{command()}` at "
             f"{git_revision()[:7]} (vbmsweep {__version__}).", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in machine().items()) + ".", "",
             "Wall time through `vbmsweep run --no-figure --no-progress` (0: an earlier complete dataset reused): "
             + ", ".join(f"{k} {v:.1f} s" for k, v in wall.items()) + ".", ""]
    same_counts = np.ones(n, bool)
    lines += ["| runs whose ... differ | count | share |", "|---|---:|---:|"]
    for k in COUNTS:
        d = a[k].to_numpy() != b[k].to_numpy()
        same_counts &= ~d
        lines.append(f"| {k} | {int(d.sum()):,} | {d.mean():.2e} |")
    lines.append(f"| any of these counts | {int((~same_counts).sum()):,} | {(~same_counts).mean():.2e} |")
    for k in VERDICTS:
        d = a[k].to_numpy(bool) != b[k].to_numpy(bool)
        lines.append(f"| verdict `{k}` | {int(d.sum()):,} | {d.mean():.2e} |")
    lines += ["", f"Where the counts agree ({int(same_counts.sum()):,} runs), relative difference "
              "|x - y| / max(1, |x|):", "", "| metric | runs > 1e-9 | runs > 1e-6 | worst |", "|---|---:|---:|---:|"]
    for k in CONTINUOUS:
        x, y = a[k].to_numpy(float)[same_counts], b[k].to_numpy(float)[same_counts]
        both_nan = np.isnan(x) & np.isnan(y)
        rel = np.where(both_nan, 0.0, np.abs(x - y) / np.maximum(1.0, np.abs(x)))
        rel = np.where(np.isnan(rel), np.inf, rel)  # NaN on one side only
        lines.append(f"| {k} | {int((rel > 1e-9).sum()):,} | {int((rel > 1e-6).sum()):,} | {rel.max():.1e} |")
    lines += ["", "The stability map, per (E0, Z_ref) cell: the lowest U_switch at and above which every run of the "
              "cell has the verdict (NaN: the highest U_switch does not):", "",
              "| verdict | cells | cells whose lowest U_switch differs | largest difference (V) |", "|---|---:|---:|---:|"]
    for k in ("bounded", "stable"):
        la, lb = lowest_all(a, k), lowest_all(b, k)
        diff = ~((la == lb) | (np.isnan(la) & np.isnan(lb)))
        gap = np.abs(la - lb)[diff]
        gap = gap[np.isfinite(gap)]
        lines.append(f"| {k} | {len(la):,} | {int(diff.sum()):,} | {gap.max() if len(gap) else 0.0:.3g} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
