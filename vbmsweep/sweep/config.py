"""Read and validate experiment TOML files into a frozen :class:`Experiment`.

Every error is a :class:`ConfigError` whose one-line message names the key and its allowed range;
validation runs over the whole design before any simulation starts.
"""

from __future__ import annotations

import hashlib
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..engine.controllers import CONTROLLER_IDS
from ..engine.params import (
    PARAMETERS,
    STATIC_NAMES,
    ParameterError,
    check_consistency,
    defaults,
)
from ..engine.period import STARTS
from .design import DESIGN_KINDS, Axis, Design, Scenario

TOP_KEYS = {"name", "description", "seed", "horizon_s", "ts_s", "method", "dtype", "substeps", "use_observer", "leap", "start",
            "chunk_size", "output", "controller", "base", "design", "monte_carlo", "scenarios"}
EXPERIMENT_KEYS = (
    # (key, type, default, allowed, meaning): docs/experiments.md is generated from this
    ("name", "string", "(required)", "1-100 letters, digits, '_', '-', '.'", "the sweep's name; the dataset folder is results/<name> by default"),
    ("description", "string", '""', "any", "what question the sweep answers (shown in the report)"),
    ("seed", "integer", "0", "[0, 2^63 - 1]", "seeds every random design, Monte Carlo draw and noise stream: same file and seed, same rows"),
    ("horizon_s", "number [s]", "3600.0", "the parameter's range (vbmsweep simulate --help)", "how long each run lasts; an axis or [base] value too"),
    ("ts_s", "number [s]", "0.1", "the parameter's range", "the controller's sample time; an axis or [base] value too"),
    ("method", "string", '"exact"', "exact, rk4", "exact: the exact discretisation of each linear mode; rk4: fixed RK4 substeps"),
    ("dtype", "string", '"float64"', "float64, float32", "the engine's precision"),
    ("substeps", "integer", "1", "[1, 1000]", "RK4 steps per control period (method = rk4)"),
    ("use_observer", "boolean", "false", "true, false", "every controller acts on the disturbance observer's estimate of F_net"),
    ("start", "string", '"trimmed"', "trimmed, neutral", "trimmed: every run starts at rest with F_net(0) = 0, the disturbance at t = 0 included (the paper's start), so a constant F_dist is absorbed; neutral: F(0) = psi rho g Z(0), so a constant F_dist acts from t = 0"),
    ("leap", "boolean", "true", "true, false", "exact period skipping where it applies; false: the per-period engine (run --no-leap)"),
    ("chunk_size", "integer", "4096", "[1, 4000000]", "runs per chunk file and per engine batch (memory is bounded by it)"),
    ("output", "string", '"results/<name>"', "a folder path", "where the dataset goes (run --out overrides it)"),
    ("controller", "string", '"vsc"', "vsc, pid", "the controller of every run, unless controller_id is an axis"),
    ("base", "table", "{}", "parameter names (vbmsweep simulate --help)", "values every run shares; the prototype's (Table 2) for the rest"),
    ("design", "table", 'kind = "grid"', "kind, n, axes, blocks", "the runs: an axis per swept parameter (design.axes) or a union of grids (design.blocks)"),
    ("monte_carlo", "table", "replicates = 1", "replicates, relative_std", "replicates of every design point with plant parameters drawn around their values"),
    ("scenarios", "array of tables", "none", "name and parameter values", "each design point run once per scenario (disturbance cases)"),
)
"""Every top-level key of an experiment file: (key, type, default, allowed, meaning)."""

DESIGN_KEYS = (
    ("design.kind", "string", '"grid"', "grid, random, lhs, sobol", "grid: every combination of the axes; random, lhs, sobol: design.n points"),
    ("design.n", "integer", "(required but for grid)", "[1, 100000000]; a power of 2 for sobol", "the number of points of a random, lhs or sobol design"),
    ("design.axes.NAME", "array, or table", "none", "[v1, v2, ...]; { linspace = [lo, hi, n] }; { low, high, dist = \"uniform\" | \"loguniform\" }; { dist = \"normal\", mean, std }", "one swept parameter (grid: values; random, lhs, sobol: a range or a distribution)"),
    ("design.blocks", "array of tables", "none", "[[design.blocks]] with name and axes", "a union of grids (kind = grid, no design.axes)"),
    ("monte_carlo.replicates", "integer", "1", "[1, 1000000]", "draws per design point"),
    ("monte_carlo.relative_std", "table", "{}", "plant parameter names", "replicate 0 at the nominal value, the others at value x (1 + relative_std x N(0, 1))"),
)
"""The keys inside the design and Monte Carlo tables."""

METHODS = ("exact", "rk4")
DTYPES = ("float64", "float32")
MAX_RUNS = 100_000_000
BYTES_PER_RUN_IN_FLIGHT = 4096  # parameters, carry and outputs of one run, measured with margin
MAX_MAX_PERIODS = 1 << 31
MAX_EXPERIMENT_BYTES = 1 << 20
"""An experiment file is at most 1 MiB (the shipped ones are under 4 kB)."""


class ConfigError(ValueError):
    """An experiment file is invalid; the message names the key and the allowed range."""


@dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    text: str
    sha256: str
    seed: int
    method: str
    dtype: str
    substeps: int
    use_observer: bool
    chunk_size: int
    output: Path
    controller: str
    design: Design
    leap: bool = True  # exact period skipping where it applies (vbmsweep.engine.leap); false: per-period engine
    start: str = "trimmed"  # vbmsweep.engine.period.STARTS: the initial VBM force of every run

    def __len__(self) -> int:
        return len(self.design)


def _type_name(x: Any) -> str:
    return type(x).__name__


def _number(key: str, x: Any) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ConfigError(f"{key}: expected a number, got {_type_name(x)} {x!r}")
    return float(x)


def _param_value(key: str, name: str, x: Any) -> float:
    spec = PARAMETERS.get(name)
    if spec is None:
        raise ConfigError(f"{key}: unknown parameter '{name}'; known: {', '.join(sorted(PARAMETERS))}")
    v = _number(key, x)
    if not spec.contains(v):
        raise ConfigError(f"{key} = {x!r} is outside the allowed range of '{name}': {spec.range_text()}")
    return v


def _int(key: str, x: Any, lo: int, hi: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int):
        raise ConfigError(f"{key}: expected an integer in [{lo}, {hi}], got {_type_name(x)} {x!r}")
    if not lo <= x <= hi:
        raise ConfigError(f"{key} = {x} is outside its allowed range [{lo}, {hi}]")
    return int(x)


def _choice(key: str, x: Any, choices: tuple[str, ...]) -> str:
    if x not in choices:
        raise ConfigError(f"{key} = {x!r} is not one of {', '.join(choices)}")
    return x


def _table(key: str, x: Any) -> dict:
    if not isinstance(x, dict):
        raise ConfigError(f"{key}: expected a table, got {_type_name(x)}")
    return x


def _unknown(key: str, table: dict, allowed: set[str]) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        where = f"[{key}]" if key else "top level"
        raise ConfigError(f"unknown key '{extra[0]}' at {where}; allowed: {', '.join(sorted(allowed))}")


def _axis(name: str, spec: Any, kind: str) -> Axis:
    key = f"design.axes.{name}"
    if name in STATIC_NAMES:
        raise ConfigError(f"{key}: '{name}' changes the compiled program and cannot be swept; set it at top level")
    if name not in PARAMETERS:
        raise ConfigError(f"{key}: unknown parameter '{name}'; known: {', '.join(sorted(PARAMETERS))}")
    if kind == "grid":
        if isinstance(spec, list):
            spec = {"values": spec}
        t = _table(key, spec)
        _unknown(key, t, {"values", "linspace", "logspace"})
        if sum(k in t for k in ("values", "linspace", "logspace")) != 1:
            raise ConfigError(f"{key}: give exactly one of values = [...], linspace = [start, stop, count], "
                              "logspace = [start, stop, count]")
        if "values" in t:
            if not isinstance(t["values"], list) or not t["values"]:
                raise ConfigError(f"{key}.values: expected a non-empty list of numbers (the design would be empty)")
            vals = [_param_value(f"{key}.values", name, v) for v in t["values"]]
        else:
            which = "linspace" if "linspace" in t else "logspace"
            seq = t[which]
            if not (isinstance(seq, list) and len(seq) == 3):
                raise ConfigError(f"{key}.{which}: expected [start, stop, count]")
            lo = _param_value(f"{key}.{which}[0]", name, seq[0])
            hi = _param_value(f"{key}.{which}[1]", name, seq[1])
            cnt = _int(f"{key}.{which}[2]", seq[2], 1, 1_000_000)
            if which == "logspace" and (lo <= 0 or hi <= 0):
                raise ConfigError(f"{key}.logspace: start and stop must be > 0")
            vals = list(np.linspace(lo, hi, cnt) if which == "linspace" else np.geomspace(lo, hi, cnt))
        return Axis(name, values=tuple(float(v) for v in vals))
    t = _table(key, spec)
    dist = t.get("dist", "uniform")
    if kind != "random" and dist == "normal":
        raise ConfigError(f"{key}.dist: {kind} designs take 'uniform' or 'loguniform'")
    _choice(f"{key}.dist", dist, ("uniform", "normal", "loguniform"))
    if dist == "normal":
        _unknown(key, t, {"dist", "mean", "std"})
        if "mean" not in t or "std" not in t:
            raise ConfigError(f"{key}: a normal axis needs mean and std")
        mean = _param_value(f"{key}.mean", name, t["mean"])
        std = _number(f"{key}.std", t["std"])
        if not std > 0:
            raise ConfigError(f"{key}.std = {std!r} must be > 0")
        return Axis(name, dist="normal", mean=mean, std=std)
    _unknown(key, t, {"dist", "low", "high"})
    if "low" not in t or "high" not in t:
        raise ConfigError(f"{key}: needs low and high (within {PARAMETERS[name].range_text()})")
    lo = _param_value(f"{key}.low", name, t["low"])
    hi = _param_value(f"{key}.high", name, t["high"])
    if not hi > lo:
        raise ConfigError(f"{key}: high ({hi:g}) must be > low ({lo:g})")
    if dist == "loguniform" and lo <= 0:
        raise ConfigError(f"{key}.low must be > 0 for a log-uniform axis")
    return Axis(name, dist=dist, low=lo, high=hi)


def canonical(x: Any) -> Any:
    """The parsed experiment with every number by value: a float that is a whole number becomes
    that integer (``600.0`` and ``600`` are one experiment), booleans and other values as they are."""
    if isinstance(x, dict):
        return {k: canonical(v) for k, v in x.items()}
    if isinstance(x, list):
        return [canonical(v) for v in x]
    if isinstance(x, float) and math.isfinite(x) and x.is_integer():
        return int(x)
    return x


def canonical_sha256(doc: dict) -> str:
    """An experiment's identity: the sha256 of its parsed content in canonical JSON (sorted keys,
    numbers by value: :func:`canonical`), so comments, key order, formatting and ``600`` against
    ``600.0`` do not change it, while any value does."""
    import json

    text = json.dumps(canonical(doc), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def parse(text: str, source: str = "<string>", output: str | Path | None = None) -> Experiment:
    """Validate an experiment's TOML text; raises :class:`ConfigError`."""
    if len(text.encode("utf-8", errors="replace")) > MAX_EXPERIMENT_BYTES:
        raise ConfigError(f"{source}: larger than {MAX_EXPERIMENT_BYTES:,} bytes, the limit of an experiment")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {' '.join(str(exc).split())}") from None
    except RecursionError:
        raise ConfigError(f"{source}: not valid TOML here: arrays or tables nested too deep") from None
    except (ValueError, OverflowError) as exc:  # e.g. an integer of thousands of digits
        raise ConfigError(f"{source}: not valid TOML here: {' '.join(str(exc).split())[:200]}") from None
    try:
        return _parse_doc(doc, text, source, output)
    except RecursionError:
        raise ConfigError(f"{source}: arrays or tables nested too deep") from None


def _parse_doc(doc: dict, text: str, source: str, output: str | Path | None) -> Experiment:
    _unknown("", doc, TOP_KEYS)
    name = doc.get("name")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}", name):
        raise ConfigError("name: required, 1-100 characters of letters, digits, '_', '-', '.'")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise ConfigError("description: expected a string")
    seed = _int("seed", doc.get("seed", 0), 0, 2 ** 63 - 1)
    method = _choice("method", doc.get("method", "exact"), METHODS)
    dtype = _choice("dtype", doc.get("dtype", "float64"), DTYPES)
    substeps = _int("substeps", doc.get("substeps", 1), 1, 1000)
    uo = doc.get("use_observer", False)
    if not isinstance(uo, bool):
        raise ConfigError(f"use_observer: expected true or false, got {uo!r}")
    leap = doc.get("leap", True)
    if not isinstance(leap, bool):
        raise ConfigError(f"leap: expected true or false, got {leap!r}")
    chunk_size = _int("chunk_size", doc.get("chunk_size", 4096), 1, 4_000_000)
    start = _choice("start", doc.get("start", "trimmed"), STARTS)
    controller = _choice("controller", doc.get("controller", "vsc"), tuple(CONTROLLER_IDS))

    base: dict[str, float] = {}
    for k in ("horizon_s", "ts_s"):
        if k in doc:
            base[k] = _param_value(k, k, doc[k])
    for k, v in _table("base", doc.get("base", {})).items():
        if k in STATIC_NAMES:
            raise ConfigError(f"base.{k}: set '{k}' at top level (it changes the compiled program)")
        base[k] = _param_value(f"base.{k}", k, v)

    dsg = _table("design", doc.get("design", {}))
    _unknown("design", dsg, {"kind", "n", "axes", "blocks"})
    kind = _choice("design.kind", dsg.get("kind", "grid"), DESIGN_KINDS)
    axes_t = _table("design.axes", dsg.get("axes", {}))
    axes = tuple(_axis(k, v, kind) for k, v in axes_t.items())
    blocks = ()
    if "blocks" in dsg:
        if kind != "grid" or axes:
            raise ConfigError("design.blocks: a union of grids; use it with kind = \"grid\" and no design.axes")
        bl = dsg["blocks"]
        if not isinstance(bl, list) or not bl:
            raise ConfigError("design.blocks: expected a non-empty array of tables [[design.blocks]]")
        parsed = []
        for i, b in enumerate(bl):
            t = _table(f"design.blocks[{i}]", b)
            _unknown(f"design.blocks[{i}]", t, {"name", "axes"})
            at = _table(f"design.blocks[{i}].axes", t.get("axes", {}))
            if not at:
                raise ConfigError(f"design.blocks[{i}].axes: at least one axis (the design would be empty)")
            parsed.append(tuple(_axis(k, v, "grid") for k, v in at.items()))
        blocks = tuple(parsed)
        axes = tuple({a.name: a for blk in blocks for a in blk}.values())
    n_req = 1
    if kind != "grid":
        if "n" not in dsg:
            raise ConfigError(f"design.n: required for a {kind} design, an integer in [1, {MAX_RUNS}]")
        n_req = _int("design.n", dsg["n"], 1, MAX_RUNS)
        if not axes:
            raise ConfigError(f"design.axes: a {kind} design needs at least one axis")
    elif "n" in dsg:
        raise ConfigError("design.n: only for random, lhs and sobol designs (a grid's size is its axes')")
    if kind == "sobol" and n_req & (n_req - 1):
        raise ConfigError(f"design.n = {n_req}: a Sobol design needs a power of 2 (balance of the sequence)")

    mc = _table("monte_carlo", doc.get("monte_carlo", {}))
    _unknown("monte_carlo", mc, {"replicates", "relative_std"})
    replicates = _int("monte_carlo.replicates", mc.get("replicates", 1), 1, 1_000_000)
    rel = {}
    for k, v in _table("monte_carlo.relative_std", mc.get("relative_std", {})).items():
        if k not in PARAMETERS or k in STATIC_NAMES:
            raise ConfigError(f"monte_carlo.relative_std: unknown or static parameter '{k}'")
        x = _number(f"monte_carlo.relative_std.{k}", v)
        if not 0 < x <= 0.5:
            raise ConfigError(f"monte_carlo.relative_std.{k} = {x:g} is outside its allowed range (0, 0.5]")
        rel[k] = x
    if rel and replicates < 2:
        raise ConfigError("monte_carlo.replicates: must be >= 2 when relative_std is given (replicate 0 is nominal)")

    scen_list = doc.get("scenarios", [{"name": "nominal"}])
    if not isinstance(scen_list, list) or not scen_list:
        raise ConfigError("scenarios: expected a non-empty array of tables [[scenarios]]")
    scenarios = []
    seen = set()
    for i, s in enumerate(scen_list):
        t = _table(f"scenarios[{i}]", s)
        sname = t.get("name")
        if not isinstance(sname, str) or not sname or sname in seen:
            raise ConfigError(f"scenarios[{i}].name: required, a unique non-empty string")
        seen.add(sname)
        vals = {}
        for k, v in t.items():
            if k == "name":
                continue
            if k in STATIC_NAMES:
                raise ConfigError(f"scenarios[{i}].{k}: '{k}' cannot vary by scenario")
            vals[k] = _param_value(f"scenarios[{i}].{k}", k, v)
        scenarios.append(Scenario(sname, vals))

    base_table = set(_table("base", doc.get("base", {})))
    shadowed = set() if blocks else {a.name for a in axes} & base_table
    if shadowed:  # (a union of grids uses [base] for the blocks that lack an axis: no clash there)
        k = sorted(shadowed)[0]
        raise ConfigError(f"design.axes.{k}: also set in [base], where the axis would silently override it; "
                          "set it in one place")
    overlap = {a.name for a in axes} & (set().union(*(s.values for s in scenarios)) | set(rel))
    if overlap:
        raise ConfigError(f"design.axes.{sorted(overlap)[0]}: also set by a scenario or monte_carlo; set it in one place")

    if "controller" in doc:
        if "controller_id" in base and base["controller_id"] != CONTROLLER_IDS[controller]:
            raise ConfigError("controller and base.controller_id disagree; set one of them")
        base["controller_id"] = float(CONTROLLER_IDS[controller])
    full_base = {**defaults(), **base}
    full_base.pop("substeps")
    full_base.pop("use_observer")
    design = Design(base=full_base, kind=kind, axes=axes, n_points_requested=n_req, scenarios=tuple(scenarios),
                    replicates=replicates, mc_relative_std=rel, seed=seed, blocks=blocks)
    n_runs = len(design)
    if n_runs > MAX_RUNS:
        raise ConfigError(f"the design has {n_runs} runs; at most {MAX_RUNS} per experiment")
    _check_memory(chunk_size)
    _check_rows(design, chunk_size)
    if "output" in doc and not isinstance(doc["output"], str):
        raise ConfigError("output: expected a path string")
    if "output" in doc and not doc["output"].strip():
        raise ConfigError('output: an empty path would write into the current folder; give a folder such as '
                          f'"results/{name}", or leave the key out')
    out = Path(output) if output is not None else Path(doc.get("output", f"results/{name}"))
    return Experiment(name=name, description=description, text=text, sha256=canonical_sha256(doc),
                      seed=seed, method=method, dtype=dtype, substeps=substeps, use_observer=uo,
                      chunk_size=chunk_size, output=out,
                      controller=controller, design=design, leap=leap, start=start)


def _check_memory(chunk_size: int) -> None:
    try:
        import os

        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 8 << 30
    need = chunk_size * BYTES_PER_RUN_IN_FLIGHT
    limit = total // 4
    if need > limit:
        raise ConfigError(f"chunk_size = {chunk_size} needs ~{need >> 20} MiB in flight; allowed range "
                          f"[1, {limit // BYTES_PER_RUN_IN_FLIGHT}] on this machine (a quarter of its memory)")


def _check_grid_corners(design: Design) -> bool:
    """The cross-parameter checks of a grid (or union of grids) without Monte Carlo, in O(2^axes):
    every constraint of :func:`check_consistency` is multilinear in each parameter, so it holds on
    a box of axis values iff it holds at the box's corners, which are grid points themselves.
    Returns False where this does not apply (sampled designs, Monte Carlo, too many axes)."""
    import itertools

    if design.mc_relative_std or design._points is not None:
        return False
    grids = design._grids or ((),)
    if any(len(g) > 16 for g in grids):
        return False
    for bi, g in enumerate(grids):
        ends = [(min(a.values), max(a.values)) for a in g]
        corners = np.array(list(itertools.product(*ends)), dtype=float).reshape(-1, len(g)) if g else np.zeros((1, 0))
        for sc in design.scenarios:
            vals = {**design.base, **sc.values}
            vals.update({a.name: corners[:, j] for j, a in enumerate(g)})
            try:
                check_consistency(vals)
            except ParameterError as exc:
                where = f"design.blocks[{bi}]" if design.blocks else "design"
                raise ConfigError(f"{where} (scenario {sc.name!r}, a corner of the grid): {exc}") from None
    return True


def _check_rows(design: Design, chunk_size: int) -> None:
    """Cross-parameter checks (battery, start depth, stops, ts <= horizon) on every run: at the
    corners of a grid, else run by run in chunks."""
    if _check_grid_corners(design):
        return
    n = len(design)
    step = max(chunk_size, 65536)
    for start in range(0, n, step):
        rows = design.rows(start, min(n, start + step))
        vals = {k: rows.get(k, v) for k, v in design.base.items()}
        try:
            check_consistency(vals)
        except ParameterError as exc:
            raise ConfigError(f"design (runs {start}..{min(n, start + step) - 1}): {exc}") from None
        for k in design.mc_relative_std:
            spec = PARAMETERS[k]
            bad = [x for x in np.asarray(rows[k]) if not spec.contains(float(x))]
            if bad:
                raise ConfigError(f"monte_carlo.relative_std.{k}: a draw ({bad[0]:g}) leaves {k}'s range "
                                  f"{spec.range_text()}; use a smaller spread")
        n_steps = np.round(np.asarray(vals["horizon_s"]) / np.asarray(vals["ts_s"]))
        if np.any(n_steps > MAX_MAX_PERIODS):
            raise ConfigError("horizon_s / ts_s: at most 2^31 control periods per run")


def read_experiment_file(path: str | Path) -> str:
    """The text of an experiment file: a regular file (not a FIFO or a device, which could hang or
    never end) of at most :data:`MAX_EXPERIMENT_BYTES` bytes of UTF-8."""
    import os
    import stat

    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO opens without waiting for a writer
    except OSError as exc:
        raise ConfigError(f"cannot read experiment file {str(p)!r}: {exc.strerror}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{str(p)!r} is not a regular file: an experiment is a TOML file")
        data = b""
        while len(data) <= MAX_EXPERIMENT_BYTES and (block := os.read(fd, 1 << 16)):
            data += block
    except OSError as exc:
        raise ConfigError(f"cannot read experiment file {str(p)!r}: {exc.strerror}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_EXPERIMENT_BYTES:
        raise ConfigError(f"{str(p)!r} is larger than {MAX_EXPERIMENT_BYTES:,} bytes, the limit of an experiment file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{str(p)!r} is not a UTF-8 text file: an experiment is a TOML file") from None


def load(path: str | Path, output: str | Path | None = None) -> Experiment:
    """Read and validate an experiment file (:func:`read_experiment_file`, :func:`parse`)."""
    return parse(read_experiment_file(path), str(path), output)

