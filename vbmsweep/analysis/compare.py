"""The theorem against simulation (``vbmsweep compare``): coverage and conclusions per variant,
every covered run re-checked in continuous time (confirmed, cleared, unresolved), exact binomial
intervals, conservatism of the lower bound, and the return map of the same-side turning points.
VSC rows only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from . import bounds, theorem
from .classify import Thresholds, classify, list_matrix

COUNTEREXAMPLES_FILE = "counterexamples.parquet"


def confusion(analytic: np.ndarray, empirical: np.ndarray) -> dict[str, float]:
    """Counts of an analytic verdict (covered / admissible) against an empirical one (holds)."""
    an = np.asarray(analytic, bool)
    em = np.asarray(empirical, bool)
    c = {"covered & holds": int(np.sum(an & em)), "covered & broken": int(np.sum(an & ~em)),
         "not covered & holds": int(np.sum(~an & em)), "not covered & broken": int(np.sum(~an & ~em))}
    c["n"] = len(an)
    c["violation rate"] = c["covered & broken"] / max(1, int(an.sum()))
    c["covered fraction of holding"] = c["covered & holds"] / max(1, int(em.sum()))
    return c


def run_table(df: pd.DataFrame, th: Thresholds | None = None, z_max_m: float | None = None) -> pd.DataFrame:
    """The per-run table the figures and reports read, computed once: ``df``'s rows (inputs and
    metrics) with the empirical classes of :func:`vbmsweep.analysis.classify.classify` (``th``),
    and per run ``in_scope`` (the proof's assumptions hold: constant F_dist, exact F_net; VSC),
    ``dead_band`` (|E0| <= a: the run never leaves the band and says nothing) and, per variant,
    ``admitted_<variant>``: 1.0 where eqs. 95, 107 and 113 admit its U_switch at E_alpha =
    |E(alpha)| and Z_max = its deepest point (or ``z_max_m``), 0.0 without a point alpha."""
    out = classify(df, th or Thresholds())
    dead = (np.abs(out["e0_m"].to_numpy(float)) <= theorem.column_or_default(out, "a_m")) if "e0_m" in out \
        else np.zeros(len(out), bool)
    at = out if z_max_m is None else out.assign(z_deepest_m=float(z_max_m))
    extra = {"in_scope": theorem.in_scope(out), "dead_band": dead}
    for v in bounds.VARIANTS:
        extra[f"admitted_{v}"] = np.asarray(theorem.coverage(at, v)["admissible"], float)
    return out.assign(**extra)


def evaluate(df: pd.DataFrame, tol: theorem.Tolerances = theorem.Tolerances(), z_max="deepest") -> pd.DataFrame:
    """The VSC rows' :func:`run_table` (with the tolerances' thresholds) joined with the theorem's
    verdicts (:func:`vbmsweep.analysis.theorem.verdicts`: coverage, broken conclusions,
    counter-examples); ``z_max`` as :data:`vbmsweep.analysis.theorem.Z_MAX_CHOICES`."""
    contract = tol.tol_3a_m if tol.tol_3a_m is not None else tol.tol_3a_frac_a * 0.5  # the maps' "stable" at a = 0.5 m
    out = run_table(theorem.vsc_only(df), Thresholds(max_amplitude_m=tol.max_amplitude_m, contract_tol_m=contract))
    return out.join(theorem.verdicts(out, tol, z_max))


def lowest_bounded(ev: pd.DataFrame) -> pd.DataFrame:
    """Per (E0, Z_ref, b, a, F_dist) with a point alpha: the lowest simulated U_switch at and above
    which every run stays bounded (NaN where the highest one does not), against the lowest simulated
    U_switch the bounds admit (each run at its own |E(alpha)| and deepest point; paper variant) and
    the pressure load (kz/ku) Z_ref.  ``lowest_bounded_censored``: the lowest bounded U_switch is the
    group's lowest simulated one, so the true boundary lies at or below it (an upper bound)."""
    keys = [k for k in ("e0_m", "z_ref_m", "b_n", "a_m", "f_dist_n") if k in ev and (k != "f_dist_n" or ev[k].nunique() > 1)]
    need = [*keys, "u_switch_v", "bounded", "admissible_paper", "admissible_repaired", "kz_ku", "z_ref_m"]
    has_alpha = ev["has_alpha"]
    has_alpha = has_alpha.fillna(False) if has_alpha.dtype == "boolean" else has_alpha  # NA: no point alpha
    g = ev.loc[has_alpha.to_numpy(bool), list(dict.fromkeys(c for c in need if c in ev))]  # not the list columns
    g = g.iloc[np.lexsort([g["u_switch_v"].to_numpy(float)] + [g[k].to_numpy() for k in reversed(keys)])]
    gid = g.groupby(keys, sort=True).ngroup().to_numpy() if keys else np.zeros(len(g), int)
    g, gid = g[gid >= 0], gid[gid >= 0]  # a run with a NaN key belongs to no group
    if not len(g):
        return pd.DataFrame()
    u = g["u_switch_v"].to_numpy(float)
    pos = np.arange(len(g))
    start = np.flatnonzero(np.r_[True, gid[1:] != gid[:-1]])
    end = np.r_[start[1:], len(g)]
    # the all-bounded top of each group: the runs above its highest unbounded U_switch (runs that
    # share a U_switch stand or fall together, whatever their order)
    worst = np.maximum.reduceat(np.where(g["bounded"].to_numpy(bool), -np.inf, u), start)
    top = np.minimum.reduceat(np.where(u > worst[np.repeat(np.arange(len(start)), end - start)], pos, len(g)), start)
    adm = np.minimum.reduceat(np.where(g["admissible_paper"].to_numpy() == 1.0, pos, len(g)), start)
    rep = np.minimum.reduceat(np.where(g["admissible_repaired"].to_numpy() == 1.0, pos, len(g)), start) \
        if "admissible_repaired" in g else np.full(len(start), len(g))
    first = g.iloc[start]
    out = {k: first[k].to_numpy() for k in keys}
    out["lowest_bounded_u_v"] = np.where(top < end, u[np.minimum(top, len(g) - 1)], np.nan)
    out["lowest_bounded_censored"] = top == start
    out["lowest_admissible_paper_v"] = np.where(adm < end, u[np.minimum(adm, len(g) - 1)], np.nan)
    out["lowest_admissible_repaired_v"] = np.where(rep < end, u[np.minimum(rep, len(g) - 1)], np.nan)
    out["pressure_load_v"] = (first["kz_ku"].to_numpy(float) * first["z_ref_m"].to_numpy(float)
                              if "kz_ku" in g else np.full(len(start), np.nan))
    return pd.DataFrame(out)


def same_side_pairs(peaks) -> tuple[np.ndarray, np.ndarray]:
    """(|P_j|, |P_j+1|) for successive turning points on the same side, from ``peak_errors_m``
    (one sequence per run, NaN-padded; the pairs in no particular order)."""
    a = list_matrix(peaks)
    width = a.shape[1]
    if width < 2:
        return np.zeros(0), np.zeros(0)
    xs, ys = [], []
    for side in (a, -a):
        on = np.isfinite(side) & (side > 0)
        # each run's turning points on this side, moved to the front in their order
        packed = np.take_along_axis(np.where(on, side, np.nan), np.argsort(~on, axis=1, kind="stable"), axis=1)
        pair = np.arange(width - 1) < (on.sum(axis=1) - 1)[:, None]
        xs.append(packed[:, :-1][pair])
        ys.append(packed[:, 1:][pair])
    return np.concatenate(xs), np.concatenate(ys)


VERDICT_CLASSES = (
    ("no point α (dead-band start, or region 2 never left)", "#bdbdbd"),
    ("not covered, bounded", "#9ecae1"),
    ("not covered, diverged", "#252525"),
    ("covered, conclusions hold", "#31a354"),
    ("covered, broken at ts only (sampled)", "#fed976"),
    ("covered, confirmed counter-example", "#de2d26"),
    ("covered, broken, not re-simulated", "#fd8d3c"),
)


def verdict_classes(ev: pd.DataFrame, cex: pd.DataFrame, variant: str = "paper") -> np.ndarray:
    """Index into :data:`VERDICT_CLASSES` per row of ``ev``.  A covered run that breaks a conclusion
    is "not re-simulated" unless ``cex`` has its confirmation (``confirmed`` 1: confirmed, 0: broken at
    ts only); without a confirmation run (``vbmsweep report`` without ``--confirm``) every such run is."""
    cls = np.where(~ev["has_alpha"].to_numpy(bool), 0,
                   np.where(ev["broken_bounded"].to_numpy(bool), 2, 1))
    cov = ev[f"covered_{variant}"].to_numpy(bool)
    anyc = np.zeros(len(ev), bool)
    for c in theorem.CONCLUSIONS:
        anyc |= ev[f"counterexample_{c}_{variant}"].to_numpy(bool)
    cls = np.where(cov, np.where(anyc, 6, 3), cls)
    if len(cex) and "confirmed" in cex:
        conf = pd.Series(np.nan, index=ev["run_id"].to_numpy())
        keys = [f"confirmed_{c}_{variant}" for c in theorem.CONCLUSIONS if f"confirmed_{c}_{variant}" in cex]
        if keys:
            val = cex[keys].max(axis=1, skipna=True).where(cex[keys].notna().any(axis=1))
            conf.loc[cex["run_id"].to_numpy()] = val.to_numpy()
        conf = conf.to_numpy()
        cls = np.where(cov & anyc & (conf == 1.0), 5, np.where(cov & anyc & (conf == 0.0), 4, cls))
    return cls


CONFIRMATION_FILE = "confirmation.parquet"
VERDICTS_FILE = "verdicts.parquet"


def dataset_fingerprint(dataset: str | Path) -> str:
    """sha256 of the dataset's chunk records (each chunk's own sha256): what a stored confirmation
    was computed from."""
    import hashlib
    import json

    from ..sweep.store import read_manifest

    chunks = (read_manifest(dataset) or {}).get("chunks") or {}
    return hashlib.sha256(json.dumps({k: v.get("sha256") for k, v in sorted(chunks.items())}).encode()).hexdigest()


def stored_confirmation(dataset: str | Path, key: dict, ev: pd.DataFrame) -> pd.DataFrame | None:
    """The confirmation ``compare`` stored for this dataset under the same ``key`` (tolerances,
    Z_max, chunks, version), on ``ev``'s index; None where there is none or it was made otherwise."""
    import json

    import pyarrow.parquet as pq

    path = Path(dataset) / "compare" / CONFIRMATION_FILE
    if not path.is_file():
        return None
    try:
        table = pq.read_table(path)
        meta = json.loads((table.schema.metadata or {}).get(b"vbmsweep_confirmation", b"{}"))
    except (OSError, ValueError):
        return None
    if meta.get("key") != key:
        return None
    conf = table.to_pandas()
    pos = pd.Series(ev.index, index=ev["run_id"].to_numpy())
    conf = conf[conf["run_id"].isin(pos.index)]
    conf.index = pos.loc[conf["run_id"].to_numpy()].to_numpy()
    conf.attrs["sampled"] = meta.get("sampled", [len(conf), len(conf)])
    return conf.drop(columns="run_id")


def store_confirmation(dataset: str | Path, key: dict, ev: pd.DataFrame, conf: pd.DataFrame, out_dir: Path) -> None:
    """Write the confirmation (for :func:`stored_confirmation`) and ``verdicts.parquet``, the
    per-run, per-variant verdict table, into ``out_dir``."""
    import json

    import pyarrow as pa

    from ..sweep.store import write_parquet_atomic

    out_dir.mkdir(parents=True, exist_ok=True)
    table = pa.Table.from_pandas(conf.assign(run_id=ev.loc[conf.index, "run_id"].to_numpy()), preserve_index=False)
    meta = {"key": key, "sampled": conf.attrs.get("sampled")}
    write_parquet_atomic(table.replace_schema_metadata({"vbmsweep_confirmation": json.dumps(meta)}),
                         out_dir / CONFIRMATION_FILE)
    ver = ev[[c for c in ev.columns if c.startswith("covered_")]]
    write_parquet_atomic(theorem.verdict_table(ev, ver, conf), out_dir / VERDICTS_FILE)


def analyse(dataset: str | Path, tol: theorem.Tolerances = theorem.Tolerances(), confirm: bool = True,
            max_confirm: int | None = None, df: pd.DataFrame | None = None, ev: pd.DataFrame | None = None,
            progress: bool = False, z_max="deepest", out_dir: str | Path | None = None):
    """``(ev, report, counterexamples)`` for a dataset (see :func:`vbmsweep.analysis.theorem.summary`);
    ``df``: its rows if already loaded (every column); ``ev``: their :func:`evaluate` with ``tol``
    if already computed; ``progress``: bars on stderr for the confirmation.

    A confirmation is stored in ``compare/`` (or ``out_dir``) keyed by the dataset's chunks, the
    tolerances and Z_max, and reused whenever the same key asks for it: ``confirm=False`` (what
    ``report`` does) uses a stored one where there is one, so a report never says less than the
    ``compare`` before it; ``confirm=True`` computes one only where none is stored (or the stored
    one is a sample and ``max_confirm`` asks for more)."""
    from ..sweep.store import load

    if ev is None:
        ev = evaluate(load(dataset) if df is None else df, tol, z_max)
    key = None
    conf = None
    out_dir = Path(out_dir) if out_dir is not None else Path(dataset) / "compare"
    if Path(dataset, "manifest.json").is_file():
        from .verdicts import cache_key

        key = cache_key(dataset_fingerprint(dataset), tol, z_max)
        conf = stored_confirmation(dataset, key, ev)
        if conf is not None and confirm:
            done, total = conf.attrs.get("sampled", [0, 0])
            if done < total and (max_confirm is None or max_confirm > done):
                conf = None  # a sample; more is asked for
    # ev is evaluate()'s table: VSC rows only, the verdicts (for tol and z_max) among its columns
    if conf is None and confirm:
        conf = theorem.confirm(ev, ev, tol, max_runs=max_confirm, progress=progress, z_max=z_max)
        if key is not None:
            store_confirmation(dataset, key, ev, conf, out_dir)
    rep, cex = theorem.summary(ev, tol, confirm_runs=False, z_max=z_max, conf=conf, ver=ev)
    rep["ts_s"] = sorted(float(t) for t in ev["ts_s"].unique()) if "ts_s" in ev else []
    return ev, rep, cex
