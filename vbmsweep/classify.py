"""Per-run stability verdicts from stored metrics, and the analytic verdict at each run's point.

- ``diverged``: the run left the envelope (metric of the same name);
- ``bounded``: not diverged and ``cycle_amplitude_m <= max_amplitude_m``;
- ``contracting``: the paper's condition 3(a) read off the alpha-point sequence: every
  |E(alpha_k+1)| <= |E(alpha_k)| + ``contract_tol_m`` for as long as |E(alpha_k)| is above the limit
  band ``band_factor * a`` (once inside the band, the cycle has reached its limit and small
  fluctuations do not count);
- ``stable`` = bounded and contracting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import bounds


@dataclass(frozen=True)
class Thresholds:
    """Classification options (SI)."""

    max_amplitude_m: float = 5.0
    band_factor: float = 2.0
    contract_tol_m: float = 0.01

    def __post_init__(self):
        for name, lo in (("max_amplitude_m", 0.0), ("band_factor", 1.0), ("contract_tol_m", 0.0)):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= lo):
                raise ValueError(f"{name} = {v!r} must be a finite number >= {lo:g}")


def alpha_matrix(alpha_column) -> np.ndarray:
    """(N, 8) array from a list column (NaN-padded)."""
    rows = [np.asarray(a, dtype=float) for a in alpha_column]
    if not rows:
        return np.zeros((0, 8))
    width = max(len(r) for r in rows)
    out = np.full((len(rows), width), np.nan)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def contracting(alpha: np.ndarray, a_m, band_factor: float = 2.0, tol_m: float = 0.01) -> np.ndarray:
    """Condition 3(a) on each row of the alpha matrix (see module docstring)."""
    alpha = np.asarray(alpha, dtype=float)
    prev, nxt = alpha[:, :-1], alpha[:, 1:]
    band = band_factor * np.asarray(a_m, dtype=float).reshape(-1, 1)
    pair = np.isfinite(prev) & np.isfinite(nxt) & (prev > band)
    violated = pair & (nxt > prev + tol_m)
    return ~np.any(violated, axis=1)


def classify(df, th: Thresholds = Thresholds()):
    """A copy of ``df`` with boolean columns ``bounded``, ``contracting``, ``stable``."""
    out = df.copy()
    div = out["diverged"].to_numpy(bool)
    out["bounded"] = ~div & (out["cycle_amplitude_m"].to_numpy(float) <= th.max_amplitude_m)
    alpha = alpha_matrix(out["alpha_errors_m"]) if "alpha_errors_m" in out else np.full((len(out), 1), np.nan)
    out["contracting"] = contracting(alpha, out["a_m"].to_numpy(float), th.band_factor, th.contract_tol_m)
    out["stable"] = out["bounded"] & out["contracting"]
    return out


PLANT_NAMES = ("A_m2", "K1", "K2", "kz_ku", "T2_s", "psi", "rho", "g")


def plant_of(df):
    """The plant parameters of each row, as the attribute object the bounds read."""
    from types import SimpleNamespace

    from .params import PARAMETERS

    return SimpleNamespace(**{k: (df[k].to_numpy(float) if k in df else PARAMETERS[k].default) for k in PLANT_NAMES},
                           a_m=df["a_m"].to_numpy(float) if "a_m" in df else PARAMETERS["a_m"].default)


def mission_depth_m(df) -> np.ndarray:
    """Z_max used for a run's analytic verdict: the deepest of the start and the reference, plus a."""
    z0 = df["z_ref_m"].to_numpy(float) - df["e0_m"].to_numpy(float)
    return np.maximum(df["z_ref_m"].to_numpy(float), z0) + df["a_m"].to_numpy(float)


def analytic_verdicts(df) -> dict[str, np.ndarray]:
    """Admissible per variant at each run's own E_alpha = |E0|, b, a and mission depth (runs with
    |E0| <= a never leave region 1c at the start: NaN there, excluded from comparisons)."""
    e_alpha = np.abs(df["e0_m"].to_numpy(float))
    a = df["a_m"].to_numpy(float)
    has = e_alpha > a
    ea = np.where(has, e_alpha, 1.0)
    out = {}
    plant = plant_of(df)
    for v in bounds.VARIANTS:
        adm = bounds.admissible(df["u_switch_v"].to_numpy(float), ea, df["b_n"].to_numpy(float), a,
                                mission_depth_m(df), p=plant, variant=v).admissible
        out[f"admissible_{v}"] = np.where(has, adm.astype(float), np.nan)
    out["has_alpha"] = has
    return out
