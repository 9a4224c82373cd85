"""Per-run empirical classes from stored metrics (VSC and PID rows alike; the theorem itself is
checked in :mod:`vbmsweep.analysis.theorem`).

- ``diverged``: the run left the envelope (metric of the same name);
- ``bounded``: not diverged and ``cycle_amplitude_m <= max_amplitude_m``;
- ``contracting``: the paper's condition 3(a) on the same-side turning points,
  ``growth_3a_m <= contract_tol_m`` (|E(eps2)| <= |E(alpha)| for every same-side pair; no pair:
  vacuously true).  At ts = 0.1 s the sampled limit cycle wanders by ~0.2 m from cycle to cycle,
  so this sampled criterion fails on most runs that reach their limit cycle (docs/theorem.md);
- ``stable`` = bounded and contracting;
- ``contracting_band``: a *secondary* criterion, not the paper's, offered for comparison: |E| at
  successive exits from region 2 (``alpha_errors_m``, which alternate between the two sides of the
  cycle) does not grow by more than ``contract_tol_m`` while above ``band_factor * a``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def list_matrix(column) -> np.ndarray:
    """(N, W) float array from a list column (one sequence per row), each row NaN-padded to the
    longest.  Rows of 1-D sequences are packed without a Python loop over rows (a few times faster
    on a 10^6-row dataset); any other row shape is flattened row by row."""
    import pyarrow as pa

    if isinstance(column, (pa.Array, pa.ChunkedArray)) and pa.types.is_fixed_size_list(column.type):
        width = column.type.list_size  # a fixed-size list column: the values are one block
        column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
        if column.null_count == 0:
            values = column.flatten().to_numpy(zero_copy_only=False).astype(float)
            return values.reshape(len(column), width)
    if hasattr(column, "to_numpy") and not hasattr(column, "to_pylist"):  # pandas, not pyarrow
        rows = column.to_numpy()
    else:
        rows = column if hasattr(column, "__len__") else list(column)  # a generator
    n = len(rows)
    try:
        lengths = np.fromiter(map(len, rows), dtype=np.int64, count=n)
        flat = np.concatenate(list(rows)) if n else np.zeros(0)
        # complex or non-numeric rows take the row-by-row path, which refuses them
        fast = flat.ndim == 1 and len(flat) == int(lengths.sum()) and flat.dtype.kind in "biuf"
        flat = flat.astype(float) if fast else flat
    except (TypeError, ValueError):  # a row that is a scalar, or not 1-D
        fast = False
    if not fast:
        packed = [np.asarray(r, dtype=float).reshape(-1) for r in rows]
        lengths = np.fromiter(map(len, packed), dtype=np.int64, count=n)
        flat = np.concatenate(packed) if n else np.zeros(0)
    width = int(lengths.max(initial=0))
    out = np.full((n, width), np.nan)
    out[np.arange(width) < lengths[:, None]] = flat  # row-major: each row's values in order
    return out


def alpha_matrix(alpha_column) -> np.ndarray:
    """(N, W) array from a list column (NaN-padded; (0, 8) for no rows)."""
    out = list_matrix(alpha_column)
    return out if len(out) else np.zeros((0, 8))


def contracting_band(alpha: np.ndarray, a_m, band_factor: float = 2.0, tol_m: float = 0.01) -> np.ndarray:
    """The secondary 2a-band criterion on each row of the region-2 exit matrix (module docstring)."""
    alpha = np.asarray(alpha, dtype=float)
    prev, nxt = alpha[:, :-1], alpha[:, 1:]
    band = band_factor * np.asarray(a_m, dtype=float).reshape(-1, 1)
    pair = np.isfinite(prev) & np.isfinite(nxt) & (prev > band)
    violated = pair & (nxt > prev + tol_m)
    return ~np.any(violated, axis=1)


def contracting(growth_3a_m, tol_m: float = 0.01) -> np.ndarray:
    """Condition 3(a) on the same-side turning points: ``growth_3a_m <= tol_m`` (NaN: no pair, true)."""
    g = np.asarray(growth_3a_m, dtype=float)
    return ~(g > tol_m)


def classify(df, th: Thresholds = Thresholds()):
    """A copy of ``df`` with boolean columns ``bounded``, ``contracting``, ``stable`` and the
    secondary ``contracting_band`` (where ``alpha_errors_m`` is present)."""
    out = df.copy()
    div = out["diverged"].to_numpy(bool)
    out["bounded"] = ~div & (out["cycle_amplitude_m"].to_numpy(float) <= th.max_amplitude_m)
    if "alpha_errors_m" in out:
        out["contracting_band"] = contracting_band(alpha_matrix(out["alpha_errors_m"]), out["a_m"].to_numpy(float),
                                                   th.band_factor, th.contract_tol_m)
    if "growth_3a_m" in out:
        out["contracting"] = contracting(out["growth_3a_m"], th.contract_tol_m)
    else:
        raise ValueError("the dataset has no growth_3a_m column (written before the per-cycle metrics): "
                         "re-run it with --force to classify it")
    out["stable"] = out["bounded"] & out["contracting"]
    return out


PLANT_NAMES = ("A_m2", "K1", "K2", "kz_ku", "T2_s", "psi", "rho", "g")


def plant_of(df):
    """The plant parameters of each row, as the attribute object the bounds read."""
    from types import SimpleNamespace

    from ..engine.params import PARAMETERS

    return SimpleNamespace(**{k: (df[k].to_numpy(float) if k in df else PARAMETERS[k].default) for k in PLANT_NAMES},
                           a_m=df["a_m"].to_numpy(float) if "a_m" in df else PARAMETERS["a_m"].default)
