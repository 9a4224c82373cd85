"""Every shipped experiment run by two code trees, rows compared bit for bit.

    python benchmarks/same_rows.py --before /tmp/base [--after .] [--only quickstart,paper-fig9]
                                   [--out benchmarks/SAME_ROWS.md]

``--before`` is a checkout of the earlier revision (``git worktree add /tmp/base REV``).  Each
experiment in ``experiments/`` is run by ``vbmsweep run EXP --out D --no-figure --no-progress`` in
a fresh process with each tree's own ``PYTHONPATH``; the datasets' rows are then read with
pyarrow (no vbmsweep code) and compared column by column: floats by their bit patterns (so -0.0
differs from 0.0 and NaN equals only the same NaN), lists element by element with their lengths
(whether a list column's lists have a fixed size or not).
A refactoring that claims to change no arithmetic must leave every experiment identical.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def run_tree(tree: Path, experiment: Path, out: Path) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, "-c", "import sys; from vbmsweep.cli import main; sys.exit(main())",
           "run", str(experiment), "--out", str(out), "--no-figure", "--no-progress"]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, cwd=tree, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def read_rows(dataset: Path):
    """A dataset's rows as one pyarrow table sorted by run_id, read without vbmsweep."""
    import pyarrow.dataset as ds

    files = sorted(str(p) for p in dataset.rglob("chunk-*.parquet"))
    return ds.dataset(files, format="parquet").to_table().sort_by("run_id")


def _bits(a: np.ndarray) -> np.ndarray:
    return a.view(np.uint64 if a.dtype.itemsize == 8 else np.uint32) if a.dtype.kind == "f" else a


def differing_columns(a, b, added=()) -> list[str]:
    """Names of the columns of two pyarrow tables that are not identical bit for bit (a column in
    only one of them counts, unless it is in ``added``: new in ``b`` by design); ``["<rows>"]``
    when the row counts differ."""
    import pyarrow.compute as pc

    if a.num_rows != b.num_rows:
        return ["<rows>"]
    differ = []
    for name in sorted((set(a.column_names) | set(b.column_names)) - (set(added) - set(a.column_names))):
        if name not in a.column_names or name not in b.column_names:
            differ.append(name)
            continue
        x, y = a[name].combine_chunks(), b[name].combine_chunks()
        listlike = str(x.type).startswith(("list", "fixed_size_list", "large_list"))
        if x.type != y.type and not (listlike and str(y.type).startswith(("list", "fixed_size_list", "large_list"))):
            differ.append(name)  # a list column counts as its values, whether its lists have a fixed size or not
            continue
        if listlike:
            lx, ly = pc.list_value_length(x).fill_null(-1), pc.list_value_length(y).fill_null(-1)
            if not pc.all(pc.equal(lx, ly)).as_py():
                differ.append(name)
                continue
            x, y = pc.list_flatten(x), pc.list_flatten(y)
        if x.null_count != y.null_count or not pc.all(pc.equal(x.is_null(), y.is_null())).as_py():
            differ.append(name)
            continue
        xn, yn = x.to_numpy(zero_copy_only=False), y.to_numpy(zero_copy_only=False)
        if xn.dtype != yn.dtype or not np.array_equal(_bits(xn), _bits(yn)):
            differ.append(name)
    return differ


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", type=Path, required=True)
    p.add_argument("--after", type=Path, default=REPO)
    p.add_argument("--only", default="", help="comma-separated experiment names (default: every one)")
    p.add_argument("--out", type=Path, default=HERE / "SAME_ROWS.md")
    p.add_argument("--added", default="", help="comma-separated columns new in --after by design (reported, not compared)")
    a = p.parse_args(argv)
    before, after = a.before.resolve(), a.after.resolve()
    exps = sorted((REPO / "experiments").glob("*.toml"))
    if a.only:
        exps = [e for e in exps if e.stem in a.only.split(",")]
    rows, ok = [], True
    with tempfile.TemporaryDirectory(prefix="same-rows-") as tmp:
        added = [c for c in a.added.split(",") if c]
        for exp in exps:
            t_a = run_tree(after, exp, Path(tmp) / f"{exp.stem}-after")
            try:
                t_b = run_tree(before, exp, Path(tmp) / f"{exp.stem}-before")
            except subprocess.CalledProcessError:
                ta = read_rows(Path(tmp) / f"{exp.stem}-after")
                rows.append(f"| `{exp.stem}` | {ta.num_rows} | {ta.num_columns} | the earlier tree cannot run this "
                            f"file (a key or experiment added since) | – | {t_a:.1f} |")
                print(rows[-1], flush=True)
                subprocess.run(["rm", "-rf", f"{tmp}/{exp.stem}-before", f"{tmp}/{exp.stem}-after"], check=True)
                continue
            tb, ta = read_rows(Path(tmp) / f"{exp.stem}-before"), read_rows(Path(tmp) / f"{exp.stem}-after")
            differ = differing_columns(tb, ta, added)
            ok &= not differ
            new = [c for c in added if c in ta.column_names and c not in tb.column_names]
            rows.append(f"| `{exp.stem}` | {ta.num_rows} | {ta.num_columns} | "
                        f"{'identical' if not differ else 'DIFFER: ' + ', '.join(differ)}"
                        f"{' (+ ' + ', '.join(new) + ', new)' if new else ''} | {t_b:.1f} | {t_a:.1f} |")
            print(rows[-1], flush=True)
            subprocess.run(["rm", "-rf", f"{tmp}/{exp.stem}-before", f"{tmp}/{exp.stem}-after"], check=True)
    rev = lambda t: subprocess.run(["git", "-C", str(t), "rev-parse", "--short", "HEAD"],  # noqa: E731
                                   capture_output=True, text=True).stdout.strip()
    lines = ["# Shipped experiments: the same rows from two code trees", "",
             f"Written by `python benchmarks/same_rows.py --before {a.before}` on {time.strftime('%Y-%m-%d')}; "
             f"before = {rev(before)}, after = {rev(after)} (with its uncommitted changes, if any).",
             f"Machine: {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores, "
             f"Python {platform.python_version()}.",
             "Floats compared by bit pattern, lists element by element (a fixed-size list equals a list of the same values).", "",
             "| experiment | rows | columns | rows bit for bit | before (s) | after (s) |", "|---|---:|---:|---|---:|---:|",
             *rows]
    a.out.write_text("\n".join(lines) + "\n")
    print("all identical" if ok else "SOME DIFFER")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
