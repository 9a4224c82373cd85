"""An independent reading of the paper's cycle points on a recorded trajectory (numpy, segment by
segment), written from MODEL.md's "Empirical notions" and not from the engine's incremental code."""

import numpy as np

N = 16


def _groups(sig):
    """(start, stop, sign) of each maximal run of one non-zero value of ``sig``."""
    out, j = [], 0
    while j < len(sig):
        if sig[j] == 0:
            j += 1
            continue
        s = j
        while j < len(sig) and sig[j] == sig[s]:
            j += 1
        out.append((s, j, sig[s]))
    return out


def _pad(xs):
    out = np.full(N, np.nan)
    xs = list(xs)[:N]
    out[: len(xs)] = xs
    return out


def _max_growth(seq):
    seq = np.asarray(seq, float)
    return float(np.max(seq[1:] - seq[:-1])) if len(seq) >= 2 else np.nan


def cycle_metrics(e, u, f_net, z, a, ts, last_sample):
    """Metrics from samples 0..``last_sample`` (E, U decided there, true F_net) and Z up to the
    following sample."""
    e, u, f_net, z = (np.asarray(x, float) for x in (e, u, f_net, z))
    J = last_sample
    E, U = e[: J + 1], u[: J + 1]
    sig = np.where(np.abs(E) > a, np.sign(E), 0.0)
    groups = _groups(sig)
    done = [g for g in groups if g[1] <= J]  # a later processed sample left it
    peak = {g: E[g[0] + int(np.argmax(np.abs(E[g[0]:g[1]])))] for g in groups}
    alphas = [j for j in range(1, J + 1) if U[j - 1] != 0 and U[j] == 0 and abs(E[j]) > a]
    out = {"peak_errors_m": _pad(peak[g] for g in done), "z_deepest_m": float(np.max(z[: J + 2]))}
    out["limit_cycle_m"] = float(np.mean([abs(peak[g]) for g in done[-4:]])) if len(done) >= 4 else np.nan
    on = np.nonzero(U != 0)[0]
    rates = np.sign(U[on]) * (f_net[on + 1] - f_net[on]) / ts
    out["eta_measured_n_per_s"] = float(np.min(rates)) if len(on) else np.nan
    if not alphas:
        out.update(alpha_e_m=np.nan, alpha_f_net_n=np.nan, growth_3a_m=np.nan, exit_f_net_n=_pad([]),
                   growth_3b_n=np.nan)
        return out
    ja = alphas[0]
    side = np.sign(E[ja])
    after = [g for g in groups if g[0] > ja]
    same = [abs(E[ja])] + [abs(peak[g]) for g in after if g[2] == side]
    exits = [(g[2], abs(f_net[g[0]])) for g in after]
    g3b = [_max_growth([f for s, f in exits if s == sgn]) for sgn in (1.0, -1.0)]
    g3b = [g for g in g3b if np.isfinite(g)]
    out.update(alpha_e_m=E[ja], alpha_f_net_n=f_net[ja], growth_3a_m=_max_growth(same),
               exit_f_net_n=_pad(f for _, f in exits), growth_3b_n=max(g3b) if g3b else np.nan)
    return out


def from_trajectory(metrics, tr, a, ts):
    """:func:`cycle_metrics` of a recorded run (frozen after divergence)."""
    n = len(tr.t_s) - 1
    last = n - 1
    if metrics["diverged"]:
        last = int(round(metrics["diverged_at_s"] / ts)) - 1
    return cycle_metrics(tr.e_m, tr.u_v, tr.f_net_n, tr.z_m, a, ts, last)
