"""Expand an experiment's design into an indexable table of runs.

Runs are ordered point-major: run ``i`` is design point ``i // (S*R)``, scenario ``(i // R) % S``,
Monte Carlo replicate ``i % R`` (S scenarios, R replicates).  Like scikit-learn's
``ParameterGrid`` the design has a length and lookup by index range, so chunks, sharding and resume
are index ranges.  Random designs (uniform/normal/log-uniform, Latin hypercube, Sobol via
``scipy.stats.qmc``) are drawn once from the experiment seed; Monte Carlo draws use a key derived
from ``(seed, run_id)`` alone, so no value depends on the chunk size.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

DESIGN_KINDS = ("grid", "random", "lhs", "sobol")


@dataclass(frozen=True)
class Axis:
    """One swept parameter: ``values`` (grid) or a distribution (random/LHS/Sobol)."""

    name: str
    values: tuple[float, ...] | None = None
    dist: str = "uniform"  # uniform | normal | loguniform
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None


@dataclass(frozen=True)
class Scenario:
    name: str
    values: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Design:
    """The runs of an experiment: base values, design points, scenarios, Monte Carlo replicates."""

    base: dict[str, float]
    kind: str
    axes: tuple[Axis, ...]
    n_points_requested: int
    scenarios: tuple[Scenario, ...]
    replicates: int
    mc_relative_std: dict[str, float]
    seed: int
    blocks: tuple[tuple[Axis, ...], ...] = ()  # a union of grids (each block's product, stacked)

    def __post_init__(self):
        # grids (and unions of grids) are indexed by arithmetic and never materialised; only the
        # sampled designs (random, LHS, Sobol: n points asked for) hold their points
        lazy = self.kind == "grid" or bool(self.blocks)
        object.__setattr__(self, "_points", None if lazy else _points(self))

    @property
    def _grids(self) -> tuple[tuple[Axis, ...], ...]:
        return self.blocks if self.blocks else ((self.axes,) if self.axes else ())

    @property
    def points(self) -> dict[str, np.ndarray]:
        """Every design point (materialised: for small designs and tests; use :meth:`point_values`)."""
        return self.point_values(np.arange(self.n_points, dtype=np.int64)) if self._points is None else self._points

    @property
    def n_points(self) -> int:
        if self._points is not None:
            return len(next(iter(self._points.values()))) if self._points else 1
        sizes = [int(np.prod([len(a.values) for a in g], dtype=object)) for g in self._grids]
        return sum(sizes) if sizes else 1

    def point_values(self, point) -> dict[str, np.ndarray]:
        """Parameter values of the design points ``point`` (an index array): a grid point is decoded
        from its index (first axis slowest, as ``itertools.product``); a union of grids is offset
        by block."""
        point = np.asarray(point, dtype=np.int64)
        if self._points is not None:
            return {k: v[point] for k, v in self._points.items()}
        grids = self._grids
        if not grids:
            return {}
        sizes = np.array([int(np.prod([len(a.values) for a in g])) for g in grids], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        block = np.searchsorted(np.cumsum(sizes), point, side="right")
        names = sorted({a.name for g in grids for a in g})
        out = {k: np.full(len(point), float(self.base.get(k, np.nan))) for k in names}
        for b, g in enumerate(grids):
            sel = block == b
            if not np.any(sel):
                continue
            rem = point[sel] - starts[b]
            for a in reversed(g):
                vals = np.asarray(a.values, dtype=float)
                out[a.name][sel] = vals[rem % len(vals)]
                rem = rem // len(vals)
        return out

    def axis_values(self, name: str) -> np.ndarray:
        """The distinct values ``name`` takes over the design points (empty if no axis sets it)."""
        if self._points is not None:
            return np.unique(self._points[name]) if name in self._points else np.zeros(0)
        vals = []
        for g in self._grids:
            hit = [a for a in g if a.name == name]
            vals += list(hit[0].values) if hit else ([float(self.base[name])] if any(
                a.name == name for gg in self._grids for a in gg) and name in self.base else [])
        return np.unique(np.asarray(vals, dtype=float))

    def __len__(self) -> int:
        return self.n_points * len(self.scenarios) * self.replicates

    def varying_names(self) -> set[str]:
        """Parameters that take more than one value over the whole design."""
        names = {a.name for a in self.axes} | set(self.mc_relative_std)
        point_names = {a.name for g in self._grids for a in g} if self._points is None else set(self._points)
        names |= {k for k in point_names if self.axis_values(k).size > 1}
        keys = set().union(*(s.values for s in self.scenarios))
        for k in keys:
            vals = {s.values.get(k, self.base.get(k)) for s in self.scenarios}
            if len(vals) > 1:
                names.add(k)
        return names

    def rows(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Columns for runs ``start <= run_id < stop``: ``run_id``, ``point``, ``scenario``,
        ``replicate`` and one column per parameter that the design, a scenario or Monte Carlo sets."""
        n = len(self)
        if not 0 <= start <= stop <= n:
            raise IndexError(f"run range [{start}, {stop}) outside [0, {n})")
        ids = np.arange(start, stop, dtype=np.int64)
        s_count, r_count = len(self.scenarios), self.replicates
        point = ids // (s_count * r_count)
        scen = (ids // r_count) % s_count
        rep = ids % r_count
        cols: dict[str, Any] = {"run_id": ids, "point": point, "replicate": rep,
                                "scenario": np.array([self.scenarios[j].name for j in scen], dtype=object)}
        cols.update(self.point_values(point))
        keys = sorted(set().union(*(s.values for s in self.scenarios)))
        for k in keys:
            per = np.array([s.values.get(k, self.base.get(k, np.nan)) for s in self.scenarios], dtype=float)
            cols[k] = per[scen]
        for k, rel in sorted(self.mc_relative_std.items()):
            nominal = cols[k] if k in cols else np.full(len(ids), float(self.base[k]))
            z = run_normal(self.seed, ids, k)
            # replicate 0 is the nominal plant; the others are perturbed
            cols[k] = np.where(rep == 0, nominal, nominal * (1.0 + rel * z))
        return cols


def _splitmix64(x: np.ndarray) -> np.ndarray:
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def run_key(seed: int, run_ids, stream: str) -> np.ndarray:
    """A 64-bit key per run from (seed, run_id, stream name) alone (counter-based, vectorised)."""
    tag = np.uint64(int.from_bytes(stream.encode()[:8].ljust(8, b"\0"), "little"))
    ids = np.asarray(run_ids, dtype=np.uint64)
    with np.errstate(over="ignore"):
        return _splitmix64(_splitmix64(_splitmix64(np.uint64(seed) + np.zeros_like(ids)) ^ tag) ^ ids)


def run_normal(seed: int, run_ids, stream: str) -> np.ndarray:
    """Standard normal draws, one per run, keyed by (seed, run_id, stream) (Box-Muller)."""
    k1 = run_key(seed, run_ids, stream)
    with np.errstate(over="ignore"):
        k2 = _splitmix64(k1)
    u1 = ((k1 >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0 ** -53
    u2 = (k2 >> np.uint64(11)).astype(np.float64) * 2.0 ** -53
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def _grid(axes: tuple[Axis, ...]) -> dict[str, np.ndarray]:
    grid = list(itertools.product(*(a.values for a in axes)))
    arr = np.array(grid, dtype=float).reshape(len(grid), len(axes))
    return {a.name: arr[:, j].copy() for j, a in enumerate(axes)}


def _points(d: Design) -> dict[str, np.ndarray]:
    if d.blocks:
        parts = [_grid(b) for b in d.blocks]
        names = sorted({k for part in parts for k in part})
        out = {}
        for k in names:
            out[k] = np.concatenate([part[k] if k in part else np.full(len(next(iter(part.values()))),
                                                                        float(d.base[k])) for part in parts])
        return out
    if not d.axes:
        return {}
    if d.kind == "grid":
        return _grid(d.axes)
    n = d.n_points_requested
    dim = len(d.axes)
    rng = np.random.default_rng(np.random.SeedSequence([d.seed, 0]))
    if d.kind == "random":
        u = rng.random((n, dim))
    else:
        from scipy.stats import qmc

        engine = qmc.LatinHypercube(d=dim, seed=rng) if d.kind == "lhs" else qmc.Sobol(d=dim, scramble=True, seed=rng)
        u = engine.random(n)
    out = {}
    for j, a in enumerate(d.axes):
        out[a.name] = _transform(a, u[:, j])
    return out


def _transform(a: Axis, u: np.ndarray) -> np.ndarray:
    if a.dist == "uniform":
        return a.low + (a.high - a.low) * u
    if a.dist == "loguniform":
        return np.exp(np.log(a.low) + (np.log(a.high) - np.log(a.low)) * u)
    if a.dist == "normal":
        from scipy.special import ndtri

        return a.mean + a.std * ndtri(np.clip(u, 1e-12, 1 - 1e-12))
    raise ValueError(f"unknown distribution {a.dist!r}")
