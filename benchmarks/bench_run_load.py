"""``run`` and ``load`` of one experiment, two code trees side by side (issue 41's "unchanged
within noise"): the cost of content-verified chunks (sha256 per chunk, page checksums).

    python benchmarks/bench_run_load.py --before /tmp/base [--after .] [--experiment
        experiments/grid-1e6.toml] [--repeat 3] [--out benchmarks/RUN_LOAD.md]

``--before`` is a checkout of the earlier revision (``git worktree add /tmp/base REV``).  Each
tree is run with its own ``PYTHONPATH`` in fresh processes, alternating, after one untimed warm-up
each (so both meet a warm JAX compile cache).  Three measurements per repetition:

- ``run``: ``vbmsweep run EXP --out D --no-figure --no-progress`` into a fresh folder (import,
  compile, simulate, write Parquet), wall time of the process;
- ``resume``: the same command again on the finished dataset (every chunk verified, none
  computed), wall time of the process;
- ``load``: ``vbmsweep.load(D)`` (all columns, all rows) inside a process, import excluded:
  the first call, and the best of three more.

The rows both trees write are compared (identical, column by column).  The table gives medians
and the ratio after / before.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

LOAD_SNIPPET = """
import sys, time
from vbmsweep import load
times = []
for _ in range(4):
    t = time.perf_counter()
    df = load(sys.argv[1])
    times.append(time.perf_counter() - t)
print(times[0], min(times[1:]))
df.to_parquet(sys.argv[2])
"""


def run_cli(tree: Path, args: list[str]) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, "-c", "import sys; from vbmsweep.cli import main; sys.exit(main())", *args]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, cwd=tree, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def load_times(tree: Path, dataset: Path, rows_out: Path) -> tuple[float, float]:
    """The first ``load`` in a fresh process (import excluded) and the best of three after it."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c", LOAD_SNIPPET, str(dataset), str(rows_out)], env=env,
                         check=True, capture_output=True, text=True, cwd=tree).stdout.split()
    return float(out[0]), float(out[1])


def same_rows(a_path: Path, b_path: Path) -> tuple[bool, int, int, list[str]]:
    """Whether two row files hold the same values bit for bit (:func:`same_rows.differing_columns`),
    with both row counts and the columns that differ."""
    import pyarrow.parquet as pq
    from same_rows import differing_columns

    a, b = pq.read_table(a_path), pq.read_table(b_path)
    differ = differing_columns(a, b)
    return not differ, a.num_rows, b.num_rows, differ


def git_rev(tree: Path) -> str:
    return subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip() + ("+changes" if subprocess.run(
                              ["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
                              capture_output=True, text=True).stdout.strip() else "")


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {len(os.sched_getaffinity(0))} cores, Python {platform.python_version()}, {platform.system()}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", type=Path, required=True)
    p.add_argument("--after", type=Path, default=REPO)
    p.add_argument("--experiment", type=Path, default=REPO / "experiments" / "grid-1e6.toml")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--out", type=Path, default=HERE / "RUN_LOAD.md")
    a = p.parse_args(argv)
    trees = {"before": a.before.resolve(), "after": a.after.resolve()}
    exp = str(a.experiment.resolve())
    times = {k: {"run": [], "resume": [], "load": [], "load_warm": []} for k in trees}
    with tempfile.TemporaryDirectory(prefix="bench-run-load-") as tmp:
        tmp = Path(tmp)
        for rep in range(a.repeat + 1):
            for name, tree in trees.items():
                ds = tmp / f"{name}-{rep}"
                args = ["run", exp, "--out", str(ds), "--no-figure", "--no-progress"]
                t_run = run_cli(tree, args)
                t_resume = run_cli(tree, args)
                t_load, t_warm = load_times(tree, ds, tmp / f"{name}-rows.parquet")
                print(f"{name} rep {rep}{' (warm-up)' if rep == 0 else ''}: run {t_run:.2f} s, "
                      f"resume {t_resume:.2f} s, load {t_load:.2f} s (then {t_warm:.2f} s)", flush=True)
                if rep:
                    for k, v in (("run", t_run), ("resume", t_resume), ("load", t_load), ("load_warm", t_warm)):
                        times[name][k].append(v)
                shutil.rmtree(ds)
        same, n_before, n_after, differ = same_rows(tmp / "before-rows.parquet", tmp / "after-rows.parquet")
    lines = [
        "# `run` and `load` before and after content-verified chunks (issue 41)",
        "",
        f"Written by `python benchmarks/bench_run_load.py --before {a.before} --repeat {a.repeat}` on "
        f"{time.strftime('%Y-%m-%d')}.",
        f"Machine: {machine()}.",
        f"Experiment: `{a.experiment.relative_to(REPO) if a.experiment.resolve().is_relative_to(REPO) else a.experiment}`; "
        f"before = {git_rev(trees['before'])}, after = {git_rev(trees['after'])}.",
        f"Medians of {a.repeat} alternating repetitions after one untimed warm-up each (warm compile cache).",
        "",
        "| measurement | before (s) | after (s) | after / before | spread before | spread after |",
        "|---|---|---|---|---|---|",
    ]
    for k, label in (("run", "`run` (fresh folder, process wall time)"),
                     ("resume", "`run` again (finished dataset: verify only)"),
                     ("load", "`store.load`, first call in a process (all rows and columns)"),
                     ("load_warm", "`store.load`, best of the next three calls")):
        b, f = np.median(times["before"][k]), np.median(times["after"][k])
        sb = f"{min(times['before'][k]):.2f}–{max(times['before'][k]):.2f}"
        sf = f"{min(times['after'][k]):.2f}–{max(times['after'][k]):.2f}"
        lines.append(f"| {label} | {b:.2f} | {f:.2f} | {f / b:.3f} | {sb} | {sf} |")
    lines += ["", f"Rows: {n_after} after, {n_before} before; "
              + ("every column identical bit for bit." if same
                 else f"columns that DIFFER: {', '.join(differ)}.")]
    a.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
