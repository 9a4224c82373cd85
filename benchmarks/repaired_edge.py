"""The repaired statement at the edge of its condition, in continuous time: random missions over the
paper's ranges and far past them, each simulated at its own lowest admissible U_switch (found by
bisection on the a-priori condition, vbmsweep.analysis.repaired.admissible_repaired), just above
it and at a random admitted U_switch, by the continuous-time reference (vbmsweep.engine.continuous).
Each run is checked against the repaired conclusions (3(a)' and 3(b)' at the default tolerances,
0.02 a and 0.02 b, and boundedness).  It also checks that the condition admits an interval of
U_switch (refused below the lowest admitted value, admitted above it, on a 400-point scan).  Writes
REPAIRED_EDGE.md.

    python benchmarks/repaired_edge.py [--samples 400] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from provenance import written_by

REPO = Path(__file__).resolve().parents[1]
U_MAX_V = 14.8
RANGES = {
    "paper": "a = 0.5 m, b 0.0175–0.07 N, Z_ref 10–100 m, |E0| a–5 m",
    "wide": "a 0.1–5 m, b 0.005–0.5 N (log-uniform), Z_ref 5–95 m, |E0| a–45 m",
}


def missions(kind: str, n: int, rng) -> dict[str, np.ndarray]:
    if kind == "paper":
        a = np.full(n, 0.5)
        b = rng.uniform(0.0175, 0.07, n)
        z = rng.uniform(10.0, 100.0, n)
        e0 = rng.choice([-1.0, 1.0], n) * rng.uniform(0.5, 5.0, n)
    else:
        a = rng.uniform(0.1, 5.0, n)
        b = np.exp(rng.uniform(np.log(0.005), np.log(0.5), n))
        z = rng.uniform(5.0, 95.0, n)
        e0 = rng.choice([-1.0, 1.0], n) * rng.uniform(a, 45.0)
    return dict(a=a, b=b, z=z, e0=e0)


def lowest_admissible_v(m: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Bisection on U_switch for the lowest admitted value (NaN where even 14.8 V is refused), and
    whether the condition admits exactly the interval above it on a 400-point scan."""
    from vbmsweep.analysis.repaired import admissible_repaired

    adm = lambda u: admissible_repaired(u, m["e0"], m["a"], m["b"], m["z"])[0]  # noqa: E731
    n = len(m["a"])
    lo, hi = np.zeros(n), np.full(n, U_MAX_V)
    top = adm(hi)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        ok = adm(mid)
        lo, hi = np.where(ok, lo, mid), np.where(ok, mid, hi)
    u_low = np.where(top, hi, np.nan)
    scan = np.linspace(0.01, U_MAX_V, 400)
    grid = np.stack([adm(np.full(n, u)) for u in scan], axis=1)
    interval = np.all(grid == (scan[None, :] >= u_low[:, None]) | ~top[:, None], axis=1) | ~top
    # a scan point within the bisection's resolution of the edge may fall either way
    near = np.abs(scan[None, :] - u_low[:, None]) < 1e-9
    interval |= np.all((grid == (scan[None, :] >= u_low[:, None])) | near, axis=1)
    return u_low, interval


def check(m, u, horizon_s):
    """The repaired margins of the continuous-time runs at ``u`` (per mission; NaN u: skipped)."""
    from vbmsweep.analysis.repaired import repaired_growths
    from vbmsweep.engine import continuous as ct
    from vbmsweep.engine.params import make_params

    sel = np.flatnonzero(np.isfinite(u))
    k = len(sel)
    p, _ = make_params(u_switch_v=u[sel], a_m=m["a"][sel], b_n=m["b"][sel], z_ref_m=m["z"][sel],
                       e0_m=m["e0"][sel], horizon_s=np.full(k, horizon_s))
    out = ct.simulate(p)
    width = max([len(x) for x in out["peak_errors_m"]] + [1])
    peaks = np.array([list(x) + [np.nan] * (width - len(x)) for x in out["peak_errors_m"]])
    g3a, g3b = repaired_growths(peaks, out["exit_f_net_n"], out["alpha_e_m"], u[sel], m["a"][sel],
                                m["b"][sel], m["z"][sel], e0_m=m["e0"][sel])
    return dict(runs=k, diverged=np.asarray(out["diverged"], bool), g3a=g3a / (0.02 * m["a"][sel]),
                g3b=g3b / (0.02 * m["b"][sel]), u=u[sel], sel=sel)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--horizon-s", type=float, default=7200.0)
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "REPAIRED_EDGE.md"))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    lines = ["# The repaired statement at the edge of its condition", "",
             written_by(f"python benchmarks/repaired_edge.py --samples {args.samples} --seed {args.seed}") + ".", "",
             f"{args.samples} random missions per range; each simulated in continuous time for {args.horizon_s:.0f} s "
             "at its lowest admissible U_switch (bisection on the a-priori condition, to 1e-14 V) times (1 + 1e-4), "
             "times 1.01, and at a U_switch drawn uniformly between it and 14.8 V. A conclusion is broken when its "
             "margin exceeds the default tolerance (3(a)′: 0.02 a; 3(b)′: 0.02 b); the margins are given in units "
             "of that tolerance (≤ 1: holds). *Interval*: the condition refuses every U_switch below the lowest "
             "admitted one and admits every one above it (400-point scan).", "",
             "| range | missions | admitted at 14.8 V | admitted set an interval | U_switch | runs | unbounded | "
             "3(a)′ broken | largest 3(a)′ margin / tol | 3(b)′ broken | largest 3(b)′ margin / tol |",
             "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    worst = []
    for kind in RANGES:
        m = missions(kind, args.samples, rng)
        u_low, interval = lowest_admissible_v(m)
        top = np.isfinite(u_low)
        levels = {"lowest × (1 + 1e-4)": u_low * (1 + 1e-4), "lowest × 1.01": u_low * 1.01,
                  "random above it": u_low + rng.uniform(0, 1, len(u_low)) * (U_MAX_V - u_low)}
        for name, u in levels.items():
            u = np.where(u <= U_MAX_V, u, np.nan)
            r = check(m, u, args.horizon_s)
            fin_a, fin_b = r["g3a"][np.isfinite(r["g3a"])], r["g3b"][np.isfinite(r["g3b"])]
            lines.append(f"| {kind} | {args.samples} | {int(top.sum())} | {int(interval[top].sum())} | {name} | "
                         f"{r['runs']} | {int(r['diverged'].sum())} | {int((fin_a > 1).sum())} | "
                         f"{fin_a.max() if len(fin_a) else float('nan'):.3g} | {int((fin_b > 1).sum())} | "
                         f"{fin_b.max() if len(fin_b) else float('nan'):.3g} |")
            for i in np.flatnonzero(r["diverged"] | (np.nan_to_num(r["g3a"]) > 1) | (np.nan_to_num(r["g3b"]) > 1)):
                j = r["sel"][i]
                worst.append(f"| {kind} | {name} | {r['u'][i]:.6f} | {m['a'][j]:.3f} | {m['b'][j]:.4f} | "
                             f"{m['z'][j]:.2f} | {m['e0'][j]:.3f} | {bool(r['diverged'][i])} | {r['g3a'][i]:.3g} | "
                             f"{r['g3b'][i]:.3g} |")
    lines += ["", "Ranges: " + "; ".join(f"*{k}*: {v}" for k, v in RANGES.items()) + "."]
    if worst:
        lines += ["", "Runs that break a conclusion:", "",
                  "| range | U_switch | value [V] | a [m] | b [N] | Z_ref [m] | E0 [m] | unbounded | 3(a)′ / tol | 3(b)′ / tol |",
                  "|---|---|---:|---:|---:|---:|---:|---|---:|---:|", *worst]
    lines += ["", f"Wall time {time.perf_counter() - t0:.0f} s."]
    Path(args.md).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
