"""The theorem on the paper's own points (Figs. 8-10), re-checked in continuous time, with the
counts at half and twice each tolerance and under both readings of Z_max.  Writes THEOREM_CT.md.

    python benchmarks/theorem_ct.py [--out-dir results] [--figs paper-fig8,paper-fig9,paper-fig10]

Each figure's experiment is run (or resumed) into OUT_DIR/<name>, then ``vbmsweep compare`` re-checks
every covered run in continuous time (its confirmation is stored and reused).  The tolerance and
Z_max variants re-use the continuous-time values: only the verdicts' thresholds and the coverage
change, except for runs covered under a variant but not under the default, which are simulated
then.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from provenance import written_by

REPO = Path(__file__).resolve().parents[1]


def counts(ev, conf, tol, z_max, variant):
    from vbmsweep.analysis import theorem, verdicts

    ver = theorem.verdicts(ev, tol, z_max)
    cov_ts = ver[f"covered_{variant}"].to_numpy(bool)
    idx = ev.index[cov_ts]
    missing = idx.difference(conf.index)
    if len(missing):  # covered only under this variant: simulate them now
        extra = theorem.confirm(ev.loc[missing], ver.loc[missing], tol, z_max=z_max)
        conf = conf.combine_first(extra) if len(conf) else extra
    c = conf.loc[idx]
    rows = ev.loc[idx]
    as_ct = rows.copy()
    for k in ("alpha_e_m", "z_deepest_m", "eta_measured_n_per_s"):
        as_ct[k] = c[f"{k}_ct"].to_numpy(float)
    cov_ct = theorem.coverage(as_ct, variant, z_max)["covered"]
    out = {"covered": int(cov_ts.sum()), "covered_ct": int(cov_ct.sum())}
    tag = "_rep" if variant == "repaired" else ""  # the repaired variant's own conclusions
    for name, value, tolv, unc in (("3a", c[f"growth_3a{tag}_m_ct"], tol.tol_3a(rows), c[f"growth_3a{tag}_ct_unc_m"]),
                                   ("3b", c[f"growth_3b{tag}_n_ct"], tol.tol_3b(rows), c[f"growth_3b{tag}_ct_unc_n"])):
        v = np.where(cov_ct, verdicts.three_way(value, tolv, unc), "cleared")
        out[name] = {k: int((v == k).sum()) for k in verdicts.VERDICTS}
    amp = np.where(c["diverged_ct"].to_numpy(bool), "confirmed",
                   verdicts.three_way(c["cycle_amplitude_m_ct"], tol.max_amplitude_m, c["cycle_amplitude_ct_unc_m"]))
    v = np.where(cov_ct, amp, "cleared")
    out["bounded"] = {k: int((v == k).sum()) for k in verdicts.VERDICTS}
    return out, conf


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="results")
    ap.add_argument("--figs", default="paper-fig8,paper-fig9,paper-fig10")
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "THEOREM_CT.md"))
    args = ap.parse_args(argv)
    from vbmsweep.analysis import theorem
    from vbmsweep.analysis.compare import analyse, dataset_fingerprint, stored_confirmation
    from vbmsweep.analysis.verdicts import cache_key

    lines = ["# The theorem in continuous time on the paper's points", "",
             written_by("python benchmarks/theorem_ct.py") + ".", "",
             "Every run covered at ts = 0.1 s is re-simulated in continuous time (vbmsweep.engine.continuous); "
             "each conclusion is confirmed, cleared or unresolved against its tolerance and the value's numerical "
             "uncertainty. Default tolerances: 3(a) 0.02 a, 3(b) 0.02 b; Z_max = each run's deepest point.", ""]
    timing = []
    for name in args.figs.split(","):
        out = Path(args.out_dir) / name
        t0 = time.perf_counter()
        subprocess.run([str(Path(sys.executable).with_name("vbmsweep")), "run", str(REPO / "experiments" / f"{name}.toml"),
                        "--out", str(out), "--no-progress", "--no-figure"], check=True)
        t1 = time.perf_counter()
        tol = theorem.Tolerances()
        ev, rep, _ = analyse(out, tol, confirm=True, progress=True)
        t2 = time.perf_counter()
        timing.append((name, len(ev), t1 - t0, t2 - t1))
        conf = stored_confirmation(out, cache_key(dataset_fingerprint(out), tol, "deepest"), ev)
        lines += [f"## `{name}`", "", f"{len(ev):,} runs; re-check {t2 - t1:.0f} s.", "",
                  "| variant | tolerances | Z_max | covered at ts | covered in CT | 3(a) confirmed / cleared / unresolved "
                  "| 3(b) confirmed / cleared / unresolved | unbounded confirmed / cleared / unresolved |",
                  "|---|---|---|---:|---:|---|---|---|"]
        cases = [("default", theorem.Tolerances(), "deepest"),
                 ("3(a) ½×", theorem.Tolerances(tol_3a_frac_a=0.01), "deepest"),
                 ("3(a) 2×", theorem.Tolerances(tol_3a_frac_a=0.04), "deepest"),
                 ("3(b) ½×", theorem.Tolerances(tol_3b_frac_b=0.01), "deepest"),
                 ("3(b) 2×", theorem.Tolerances(tol_3b_frac_b=0.04), "deepest"),
                 ("default", theorem.Tolerances(), "rated")]
        for v in theorem.VARIANTS:
            for label, t, zm in (cases if v != "repaired" else cases[:5]):
                c, conf = counts(ev, conf, t, zm, v)
                f = lambda d: f"{d['confirmed']} / {d['cleared']} / {d['unresolved']}"  # noqa: E731
                lines.append(f"| {v} | {label} | {zm} | {c['covered']} | {c['covered_ct']} | {f(c['3a'])} | "
                             f"{f(c['3b'])} | {f(c['bounded'])} |")
        lines.append("")
        from vbmsweep.analysis.compare import lowest_bounded

        low = lowest_bounded(ev)
        per = low.groupby("z_ref_m")[["lowest_bounded_u_v", "lowest_admissible_paper_v",
                                      "lowest_admissible_repaired_v", "pressure_load_v"]].median()
        lines += ["Lowest U_switch per depth (medians over E0; lowest bounded: from which every higher one stays "
                  "bounded, at ts):", "", "| Z_ref [m] | bounded [V] | paper admits [V] | repaired admits [V] | "
                  "pressure load [V] |", "|---:|---:|---:|---:|---:|"]
        lines += [f"| {z:g} | {r.lowest_bounded_u_v:.2f} | {r.lowest_admissible_paper_v:.2f} | "
                  f"{r.lowest_admissible_repaired_v:.2f} | {r.pressure_load_v:.3f} |" for z, r in per.iterrows()]
        ratio = (per["lowest_admissible_repaired_v"] / per["lowest_bounded_u_v"]).median()
        ratio_p = (per["lowest_admissible_paper_v"] / per["lowest_bounded_u_v"]).median()
        lines += ["", f"Median over depths of lowest admissible / lowest bounded: paper {ratio_p:.2f}, repaired {ratio:.2f}.", ""]
    lines += ["## Time", "", "| experiment | runs | run (s) | compare with the continuous-time re-check (s) |",
              "|---|---:|---:|---:|"]
    lines += [f"| `{n}` | {r:,} | {a:.1f} | {b:.1f} |" for n, r, a, b in timing]
    Path(args.md).write_text("\n".join(lines) + "\n")
    print(args.md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
