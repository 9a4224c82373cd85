"""The VSC-versus-PID energy comparison (``vbmsweep energy-report``).

Per operating condition (scenario): the reference VSC is the run at the reference setting
(default U_switch = 14 V, a = 0.5 m, b = 0.035 N); its RMS depth error is the tracking tolerance.
A condition is a scenario under one drive assumption (``drive_efficiency``, ``brake_release_j``).
The PID is tuned per condition by a bounded optimiser (:mod:`vbmsweep.analysis.tune`, differential
evolution on the batched engine) or, with ``tune = "grid"``, by the sweep's own PID runs: the
lowest ``energy_j`` among the PIDs that do not diverge and track at least as well
(``rms_error_m`` <= the reference's).  The report gives energy per condition, the VSC/PID ratios
with their tracking cost, a verdict on the group's 22 % claim per drive assumption, and the
energy-tracking Pareto fronts of the families.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .tune import DEFAULT_BUDGET

REFERENCE = {"u_switch_v": 14.0, "a_m": 0.5, "b_n": 0.035}
CLAIMED_SAVING = 0.22  # Sensors 2024, 24(17), 5771: 22 % less energy than the next best PID


def pareto_front(rms: np.ndarray, energy: np.ndarray) -> np.ndarray:
    """Indices of the non-dominated points (lower RMS error and lower energy are better), sorted by RMS."""
    order = np.lexsort((energy, rms))
    front, best = [], np.inf
    for i in order:
        if energy[i] < best:
            front.append(i)
            best = energy[i]
    return np.array(front, dtype=int)


GROUP_KEYS = ("scenario", "drive_efficiency", "brake_release_j")
"""An operating condition: the scenario and the drive assumptions (efficiency, brake energy)."""

TUNED = ("pid_kp", "pid_ki", "pid_kd", "pid_kf", "pid_u_min_v")


def _condition_inputs(ref: pd.Series) -> dict[str, float]:
    """The simulator inputs of a condition, from its reference VSC row (controller settings dropped)."""
    from ..engine.params import PARAMETERS

    drop = {"controller_id", "u_switch_v", "b_n", *TUNED}
    return {k: float(ref[k]) for k in ref.index if k in PARAMETERS and not PARAMETERS[k].static and k not in drop}


def _grid_tuner(pid: pd.DataFrame):
    """The sweep's own PID grid as the tuner: the lowest-energy feasible grid run."""
    def tune(condition, rms_max_m, plain, group):
        g = pid.loc[pid.index.intersection(group.index)]
        ok = g[~g["diverged"] & (g["rms_error_m"] <= rms_max_m)]
        if plain:
            ok = ok[ok["pid_kf"] == 0]
        if not len(ok):
            return {"feasible": False, "evaluated": int(len(g))}, g.iloc[:0]
        best = ok.loc[ok["energy_j"].idxmin()]
        return {"feasible": True, "evaluated": int(len(g)), "at_edge": [],
                **{k: float(best[k]) for k in (*TUNED, "energy_j", "rms_error_m", "on_time_s", "brake_releases")}}, g
    return tune


def de_tuner(budget: int = DEFAULT_BUDGET, seed: int = 0, observer: bool = False, grid: pd.DataFrame | None = None):
    """Differential evolution on the batched engine (:func:`vbmsweep.analysis.tune.tune_pid`) as the tuner,
    started from the best feasible run of the sweep's own PID grid where there is one."""
    from .tune import tune_pid

    grid_tune = _grid_tuner(grid) if grid is not None and len(grid) else None

    def tune(condition, rms_max_m, plain, group):
        x0 = None
        if grid_tune is not None:
            g, _ = grid_tune(condition, rms_max_m, plain, group)
            x0 = {k: g[k] for k in TUNED} if g["feasible"] else None
        return tune_pid(condition, rms_max_m, plain=plain, budget=budget, seed=seed, observer=observer, x0=x0)
    return tune


def _gains(r: dict) -> str:
    if not r.get("feasible"):
        return "none feasible"
    edge = f" (at the box edge: {', '.join(r['at_edge'])})" if r.get("at_edge") else ""
    return (f"kp {r['pid_kp']:.3g}, ki {r['pid_ki']:.3g}, kd {r['pid_kd']:.3g}, kf {r['pid_kf']:.3g}, "
            f"brake < {r['pid_u_min_v']:.3g} V{edge}")


def compare_conditions(df: pd.DataFrame, reference: dict[str, float] = REFERENCE, tuner=None,
                       runs_out: list | None = None) -> pd.DataFrame:
    """One row per condition (scenario x drive efficiency x brake energy): the reference VSC, the
    VSC family's best setting at the same tolerance, and the tuned PID with and without F_net
    feedback (``tuner``: default the sweep's own PID grid; :func:`de_tuner` for a bounded optimiser).
    ``runs_out`` collects the PID runs each tuning evaluated (for the Pareto figure)."""
    keys = [k for k in GROUP_KEYS if k in df]
    tuner = tuner or _grid_tuner(df[df["controller_id"] == 1])
    rows = []
    for key, g in df.groupby(keys, sort=False):
        key = key if isinstance(key, tuple) else (key,)
        vsc = g[g["controller_id"] == 0]
        sel = np.ones(len(vsc), bool)
        for k, v in reference.items():
            sel &= np.isclose(vsc[k].to_numpy(float), v)
        if not sel.any():
            raise ValueError(f"condition {dict(zip(keys, key))}: no VSC run at the reference setting {reference}")
        ref = vsc[sel].iloc[0]
        rec = {"condition": key[0], **dict(zip(keys[1:], key[1:])), "vsc_energy_j": ref["energy_j"],
               **{f"input_{k}": v for k, v in _condition_inputs(ref).items()},
               "vsc_rms_error_m": ref["rms_error_m"], "vsc_on_time_s": ref["on_time_s"],
               "vsc_brake_releases": ref["brake_releases"]}
        vsc_ok = vsc[~vsc["diverged"] & (vsc["rms_error_m"] <= ref["rms_error_m"])]
        rec["vsc_best_energy_j"] = float(vsc_ok["energy_j"].min())
        cond = _condition_inputs(ref)
        for plain, tag in ((False, "pid"), (True, "plain_pid")):
            res, evaluated = tuner(cond, float(ref["rms_error_m"]), plain, g)
            if runs_out is not None and len(evaluated):
                runs_out.append(evaluated.assign(**dict(zip(keys, key)), pid_family=tag))
            rec[f"{tag}_feasible"] = res["feasible"]
            rec[f"{tag}_evaluated"] = res["evaluated"]
            rec[f"{tag}_energy_j"] = res.get("energy_j", np.nan)
            rec[f"{tag}_rms_error_m"] = res.get("rms_error_m", np.nan)
            rec[f"{tag}_brake_releases"] = res.get("brake_releases", np.nan)
            rec[f"{tag}_gains"] = _gains(res)
            for k in TUNED:
                rec[f"{tag}_{k}"] = res.get(k, np.nan)
            e = rec[f"{tag}_energy_j"]
            rec[f"ratio_vsc_over_{tag}"] = ref["energy_j"] / e if np.isfinite(e) and e > 0 else np.nan
        rows.append(rec)
    return pd.DataFrame(rows)


def verdict_22(ratio: float) -> str:
    """How a VSC/PID energy ratio stands against the group's "22 % less": reproduced when the saving
    is 12-32 %, exceeded above 32 %, contradicted below 12 % (or when the VSC uses more)."""
    if not np.isfinite(ratio):
        return "no feasible PID"
    saving = 1.0 - ratio
    if saving > CLAIMED_SAVING + 0.10:
        return "exceeded"
    if saving >= CLAIMED_SAVING - 0.10:
        return "reproduced"
    return "contradicted"


def mechanism(inputs: dict[str, float]) -> dict[str, float]:
    """How a controller spends its energy, from its per-period trajectory (the same run the sweep
    made): brake releases per hour, motor starts per hour (U becomes non-zero from 0, or reverses
    sign without braking), the median length of a release (U != 0) [s], the share of the
    time with |E| > a, the piston's stroke (total |dF| / (rho g), in cm^3 per hour), the hydraulic
    work [J] and the energy [J]."""
    from ..engine.controllers import for_batch
    from ..engine.integrate import simulate_trajectory
    from ..engine.params import make_params, n_periods

    p, static = make_params(inputs)
    h, ts = float(p.horizon_s), float(p.ts_s)
    m, tr = simulate_trajectory(p, n_periods=n_periods(h, ts), controller=for_batch([float(p.controller_id)]),
                                observer=bool(static["use_observer"]))
    u = np.asarray(tr.u_v[:-1])
    on = u != 0
    starts = np.flatnonzero(on & ~np.r_[False, on[:-1]])
    # a motor start: U becomes non-zero from 0 (a brake release) or reverses without braking
    motor_starts = int(np.sum(on & (np.sign(u) != np.sign(np.r_[0.0, u[:-1]]))))
    ends = np.flatnonzero(on & ~np.r_[on[1:], False])
    pulses = (ends - starts + 1) * ts
    stroke = np.sum(np.abs(np.diff(np.asarray(tr.f_vbm_n)))) / (float(p.rho) * float(p.g)) * 1e6
    return {"releases_per_h": len(starts) * 3600.0 / h, "motor_starts_per_h": motor_starts * 3600.0 / h,
            "pulse_median_s": float(np.median(pulses)) if len(pulses) else 0.0,
            "share_outside_band": float(np.mean(np.abs(np.asarray(tr.e_m)) > float(p.a_m))),
            "stroke_cm3_per_h": stroke * 3600.0 / h,
            "hydraulic_work_j": float(m["hydraulic_work_j"]), "energy_j": float(m["energy_j"])}


FAIR_SENSOR = {"depth_noise_m": 0.002, "depth_quant_m": 0.002}
"""The depth sensor of the fairness variant in which only the PID is measured: 2 mm noise (1 sigma)
and 2 mm resolution, as in ``experiments/energy-vs-pid-observer.toml`` (a Bar30-class sensor)."""

OFF_TRIM_N = 0.1
"""The fairness variant's start off trim: a constant 0.1 N (10 g) of unbalanced buoyancy acting from
t = 0 (``start = "neutral"``), so no controller starts in an equilibrium."""

FAIRNESS_VARIANTS = ("as tuned", "PID measured, VSC exact", "VSC tuned the same way", "start off trim")


def condition_inputs_of(row: pd.Series) -> dict[str, float]:
    """A condition's simulator inputs from its row of :func:`compare_conditions` (``input_*``)."""
    return {k[len("input_"):]: float(row[k]) for k in row.index if k.startswith("input_") and np.isfinite(row[k])}


def fairness(table: pd.DataFrame, reference: dict[str, float] = REFERENCE, budget: int = DEFAULT_BUDGET, seed: int = 0,
             observer: bool = False, progress=None) -> pd.DataFrame:
    """The comparison under the fairness variants, per condition of ``table`` (rows of
    :func:`compare_conditions`; pass one drive assumption), each a row with the VSC's and the
    tuned PIDs' energies and their ratios:

    - *as tuned*: the main table's row;
    - *PID measured, VSC exact*: the PIDs tuned again while they see only the disturbance
      observer's estimates of V and F_net and a noisy, quantised depth (:data:`FAIR_SENSOR`),
      at the exact VSC's tolerance (skipped where ``observer``: every controller is measured);
    - *VSC tuned the same way*: the VSC's own (U_switch, a, b) tuned by the same optimiser, budget
      and tolerance (:func:`vbmsweep.analysis.tune.tune_vsc`, started from the reference), against
      the main table's tuned PIDs;
    - *start off trim*: a constant :data:`OFF_TRIM_N` acting from t = 0 (neutral start), the
      reference VSC re-run and both PIDs tuned again at its tolerance.

    The tuned VSC's settings are in ``vsc_<setting>`` (NaN on the other rows).  ``progress``:
    called once per tuning."""
    from ..sweep.runner import simulate_table
    from .tune import tune_pid, tune_vsc

    tick = progress or (lambda: None)
    rows = []

    def pids(cond, rms, **kw):
        out = {}
        for plain, tag in ((False, "pid"), (True, "plain_pid")):
            res, _ = tune_pid(cond, rms, plain=plain, budget=budget, seed=seed, **kw)
            tick()
            out[f"{tag}_feasible"] = res["feasible"]
            out[f"{tag}_energy_j"] = res.get("energy_j", np.nan)
            out[f"{tag}_rms_error_m"] = res.get("rms_error_m", np.nan)
        return out

    for _, r in table.iterrows():
        cond = condition_inputs_of(r)
        rms = float(r["vsc_rms_error_m"])
        base = {"condition": r["condition"], "vsc_energy_j": float(r["vsc_energy_j"]), "vsc_rms_error_m": rms,
                "vsc_setting": "reference"}
        main = {f"{t}_{k}": r[f"{t}_{k}"] for t in ("pid", "plain_pid") for k in ("feasible", "energy_j", "rms_error_m")}
        rows.append({**base, "variant": FAIRNESS_VARIANTS[0], **main})
        if not observer:
            rows.append({**base, "variant": FAIRNESS_VARIANTS[1],
                         **pids({**cond, **FAIR_SENSOR}, rms, observer=True)})
        vsc, _ = tune_vsc(cond, rms, budget=budget, seed=seed, observer=observer, x0=reference)
        tick()
        setting = (", ".join(f"{k} {vsc[k]:.3g}" + (" (box edge)" if k in vsc["at_edge"] + vsc["at_lower_edge"] else "")
                             for k in reference) if vsc["feasible"] else "none feasible")
        rows.append({**base, "variant": FAIRNESS_VARIANTS[2], "vsc_energy_j": vsc.get("energy_j", np.nan),
                     "vsc_rms_error_m": vsc.get("rms_error_m", np.nan), "vsc_setting": setting, **main,
                     **{f"vsc_{k}": vsc.get(k, np.nan) for k in reference}})
        off = {**cond, "f_dist_n": cond.get("f_dist_n", 0.0) + OFF_TRIM_N}
        ref = simulate_table(pd.DataFrame([{**off, **reference, "controller_id": 0.0, "start": "neutral"}]),
                             observer=observer).iloc[0]
        rows.append({"condition": r["condition"], "variant": FAIRNESS_VARIANTS[3], "vsc_energy_j": float(ref["energy_j"]),
                     "vsc_rms_error_m": float(ref["rms_error_m"]), "vsc_setting": "reference",
                     **pids(off, float(ref["rms_error_m"]), observer=observer, start="neutral")})
    out = pd.DataFrame(rows)
    for tag in ("pid", "plain_pid"):
        e = out[f"{tag}_energy_j"].astype(float)
        out[f"ratio_vsc_over_{tag}"] = np.where(e > 0, out["vsc_energy_j"] / e, np.nan)
    return out


def start_energy_sensitivity(mech: pd.DataFrame, per_start_j=(0.0, 1.0, 5.0, 20.0)) -> pd.DataFrame:
    """VSC / tuned PID energy per condition when each motor start costs x J, at the gains tuned
    for the mechanism's drive assumption: E(x) = E(0) + x * starts (the trajectory does not depend on
    x, so this is exact for those gains; the main table re-tunes per brake-release energy instead).
    Also the limit as x grows (the ratio of the starts) and the break-even x at which the ratio is
    1 (NaN where no x reaches it).  ``mech``: rows of :func:`mechanism` with ``condition`` and
    ``controller`` ("VSC", "tuned PID"), one-hour runs."""
    rows = []
    for cond, g in mech.groupby("condition", sort=False):
        by = {c: r for c, r in zip(g["controller"], g.to_dict("records"))}
        if not {"VSC", "tuned PID"} <= set(by):
            continue
        v, p = by["VSC"], by["tuned PID"]
        ev, ep, nv, np_ = v["energy_j"], p["energy_j"], v["motor_starts_per_h"], p["motor_starts_per_h"]
        rec = {"condition": cond, "vsc_motor_starts_per_h": nv, "pid_motor_starts_per_h": np_}
        for x in per_start_j:
            rec[f"ratio_at_{x:g}_j"] = (ev + x * nv) / (ep + x * np_) if ep + x * np_ > 0 else np.nan
        rec["ratio_limit"] = nv / np_ if np_ > 0 else np.inf
        # (ev + x nv) = (ep + x np)  ->  x = (ev - ep) / (np - nv), where it is positive
        x_even = (ev - ep) / (np_ - nv) if np_ != nv else np.nan
        rec["break_even_j"] = x_even if np.isfinite(x_even) and x_even > 0 else np.nan
        rows.append(rec)
    return pd.DataFrame(rows)
