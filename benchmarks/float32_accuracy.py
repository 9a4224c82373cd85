"""Accuracy cost of float32 against float64 on the same sweep: stability verdicts and metrics.

    python benchmarks/float32_accuracy.py [EXPERIMENT.toml] [--out FILE]   # default experiments/quickstart.toml

Runs the experiment in both precisions (temporary outputs), classifies every run, and writes
benchmarks/FLOAT32.md: verdict agreement and the size of the metric differences.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment", nargs="?", default=str(HERE.parent / "experiments" / "quickstart.toml"))
    ap.add_argument("--out", default=str(HERE / "FLOAT32.md"))
    args = ap.parse_args()
    import vbmsweep

    vbmsweep.use_cpu_devices()
    from bench_engine import command, machine

    from vbmsweep.analysis.classify import classify
    from vbmsweep.sweep.runner import run_experiment

    path = args.experiment
    frames, times = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for dtype in ("float64", "float32"):
            text = Path(path).read_text()
            text = text.replace('method = "exact"', f'method = "exact"\ndtype = "{dtype}"', 1)
            from vbmsweep.sweep.config import parse

            exp = parse(text, path, output=Path(tmp) / dtype)
            t0 = time.perf_counter()
            out = run_experiment(exp, progress=False)
            times[dtype] = time.perf_counter() - t0
            frames[dtype] = classify(vbmsweep.load(out))
    a, b = frames["float64"], frames["float32"]
    n = len(a)
    lines = ["# float32 against float64", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `{command()}`: experiment `{Path(path).name}` ({n} runs). "
             f"Sweep wall time: float64 {times['float64']:.1f} s, float32 {times['float32']:.1f} s (compile included).", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in machine().items()), "",
             "| verdict | runs that differ | share |", "|---|---:|---:|"]
    for k in ("diverged", "bounded", "contracting", "stable"):
        d = int(np.sum(a[k].to_numpy() != b[k].to_numpy()))
        lines.append(f"| {k} | {d} | {100 * d / n:.2f} % |")
    lines += ["", "| metric (runs not diverged in either) | median abs. difference | 99th percentile | max |", "|---|---:|---:|---:|"]
    ok = ~(a["diverged"].to_numpy() | b["diverged"].to_numpy())
    for k in ("final_error_m", "cycle_amplitude_m", "rms_error_m", "on_time_s", "energy_j", "switch_count"):
        d = np.abs(a[k].to_numpy(float)[ok] - b[k].to_numpy(float)[ok])
        lines.append(f"| {k} | {np.median(d):.3g} | {np.quantile(d, 0.99):.3g} | {d.max():.3g} |")
    lines += ["", "Reading: the closed loop amplifies rounding (MODEL.md), so individual switching instants move and "
              "per-run metrics differ by sampling-scale amounts; the verdict columns say whether that matters for a "
              "stability map."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
