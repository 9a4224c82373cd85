"""The falsifier on the repaired statement: ``vbmsweep falsify --variant repaired --budget 3000``
(differential evolution over the paper's ranges, each conclusion's worst cases re-checked in
continuous time), written to FALSIFY_REPAIRED.md beside the paper variant's run for comparison.

    python benchmarks/falsify_repaired.py [--budget 3000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from provenance import written_by

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=int, default=3000)
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "FALSIFY_REPAIRED.md"))
    args = ap.parse_args(argv)
    cli = str(Path(sys.executable).with_name("vbmsweep"))
    lines = ["# The falsifier against the paper's and the repaired statement", "",
             written_by(f"python benchmarks/falsify_repaired.py --budget {args.budget}") + ".", "",
             "Differential evolution over U_switch 0.5–14.8 V, b 0.0175–0.07 N, Z_ref 5–95 m, E0 −5..5 m (a = 0.5 m, "
             "ts = 0.1 s, 600 s), the budget split over the three conclusions; each conclusion's ten worst covered "
             "cases at ts are re-checked in continuous time.", "",
             "| variant | runs | covered | conclusion | worst at ts | verdict in continuous time | continuous-time value | "
             "U_switch [V] | E0 [m] | Z_ref [m] | b [N] |", "|---|---:|---:|---|---:|---|---:|---:|---:|---:|---:|"]
    with tempfile.TemporaryDirectory() as tmp:
        for variant in ("paper", "repaired"):
            t0 = time.perf_counter()
            out = subprocess.run([cli, "falsify", "--variant", variant, "--budget", str(args.budget), "--out",
                                  str(Path(tmp) / variant), "--json", "--no-progress"], capture_output=True, text=True,
                                 check=True)
            dt = time.perf_counter() - t0
            res = json.loads(out.stdout)
            for c, w in res["worst"].items():
                if w is None:
                    lines.append(f"| {variant} | {res['evaluated']} | {res['covered']} | {c} | none broken | – | – | | | | |")
                    continue
                val = w["growth_3a_m_ct"] if c == "3a" else w["growth_3b_n_ct"] if c == "3b" else w["cycle_amplitude_m_ct"]
                lines.append(f"| {variant} | {res['evaluated']} | {res['covered']} | {c} | {w['violation']:.4g} | "
                             f"{w['verdict']} | {val:.4g} | {w['u_switch_v']:.3f} | {w['e0_m']:.3f} | {w['z_ref_m']:.2f} | "
                             f"{w['b_n']:.4f} |")
            lines.append(f"| {variant} | | | (wall time {dt:.0f} s) | | | | | | | |")
    Path(args.md).write_text("\n".join(lines) + "\n")
    print(args.md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
