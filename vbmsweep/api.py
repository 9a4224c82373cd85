"""The Python face of vbmsweep: run a sweep, open a dataset, and ask it what the command line asks.

    import vbmsweep
    ds = vbmsweep.run("experiments/quickstart.toml", horizon_s=600.0)   # or vbmsweep.open(path)
    df = ds.to_pandas(columns=["u_switch_v", "diverged"])
    ds.sql("SELECT z_ref_m, min(u_switch_v) FROM runs WHERE NOT diverged GROUP BY 1")
    fig = ds.map("u_switch_v", "e0_m", facet="z_ref_m")                # a matplotlib Figure
    result = ds.compare()                                                # the theorem's verdicts
    ds.report()                                                          # DATASET/report.md

Each method is the command of the same name (``vbmsweep query``, ``map``, ``compare``, ``report``):
the same rules, the same numbers.  Figures are :class:`matplotlib.figure.Figure` objects built
without pyplot, so no backend is set: a notebook shows them, :meth:`Figure.savefig` writes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .sweep import config as _config_module


def _toml_value(x: Any) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, (int, float)):
        return repr(x) if not (isinstance(x, float) and x != x) else "nan"
    if isinstance(x, str):
        return '"' + x.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in x) + "]"
    if isinstance(x, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in x.items()) + " }"
    raise TypeError(f"an experiment value must be a number, string, boolean, list or table, got {type(x).__name__}")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(str(k))


def to_toml(doc: dict) -> str:
    """An experiment given as a dict, written as TOML text (what the dataset stores as
    ``experiment.toml``): top-level scalars first, then one ``[table]`` per nested dict."""
    lines, tables = [], []
    for k, v in doc.items():
        (tables if isinstance(v, dict) else lines).append((k, v))
    out = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in lines]

    def table(prefix: str, t: dict) -> None:
        scalars = [(k, v) for k, v in t.items() if not isinstance(v, dict) or not _is_table(v)]
        out.extend(["", f"[{prefix}]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars])
        for k, v in t.items():
            if isinstance(v, dict) and _is_table(v):
                table(f"{prefix}.{_toml_key(k)}", v)

    for k, v in tables:
        table(_toml_key(k), v)
    return "\n".join(out) + "\n"


def _is_table(d: dict) -> bool:
    """A nested dict is written as its own table unless it is a leaf spec such as
    ``{ linspace = [...] }`` or ``{ low = ..., high = ... }`` (no dict among its values)."""
    return any(isinstance(v, dict) for v in d.values())


def experiment_of(experiment: str | Path | dict, out: str | Path | None = None, **overrides):
    """The validated :class:`vbmsweep.sweep.config.Experiment` of a path, a TOML string or a dict,
    with ``overrides``: a top-level key (``horizon_s``, ``seed``, ``chunk_size``, ...) replaces that
    key; a parameter name (``b_n``, ``a_m``, ...) sets its ``[base]`` value.  Every error is a
    :class:`vbmsweep.sweep.config.ConfigError` naming the key and its allowed range."""
    import tomllib

    from .engine.params import PARAMETERS

    if isinstance(experiment, dict):
        doc, source = dict(experiment), "<dict>"
    else:
        text = str(experiment)
        looks_like_path = isinstance(experiment, Path) or ("\n" not in text and text.endswith(".toml"))
        if looks_like_path:
            source = text
            text = _config_module.read_experiment_file(text)
        else:
            source = "<string>"
        if not overrides:
            return _config_module.parse(text, source=source, output=out)
        doc = tomllib.loads(text)
    for key, value in overrides.items():
        if key in _config_module.TOP_KEYS:
            doc[key] = value
        elif key in PARAMETERS:
            doc["base"] = {**doc.get("base", {}), key: value}
        else:
            raise _config_module.ConfigError(f"{key}: not an experiment key ({', '.join(sorted(_config_module.TOP_KEYS))}) "
                                             "nor a parameter name (vbmsweep simulate --help)")
    text = to_toml(doc)
    if tomllib.loads(text) != doc:  # a value this writer cannot express
        raise _config_module.ConfigError(f"{source}: the experiment could not be written back as TOML")
    return _config_module.parse(text, source=source, output=out)


@dataclass(frozen=True)
class CompareResult:
    """The theorem against a dataset's runs (what ``vbmsweep compare`` reports): ``summary`` per
    variant (covered runs, counter-examples per conclusion at ts, the continuous-time verdicts where
    re-checked, rates and their one-sided 95 % upper bounds), ``table`` the same as one row per variant,
    ``verdicts`` one row per VSC run (coverage, broken conclusions, counter-examples), and
    ``counterexamples`` the covered runs that break a conclusion, each with its reproduce line."""

    summary: dict
    table: Any
    verdicts: Any
    counterexamples: Any


class Dataset:
    """A dataset folder written by ``vbmsweep run`` (or :func:`run`), read through its manifest:
    only the chunks it lists, each verified by size and content hash."""

    def __init__(self, path: str | Path):
        from .sweep import store

        self.path = Path(path)
        manifest = store.read_manifest(self.path)
        if manifest is None:
            raise store.DatasetError(f"{self.path}: not a dataset folder (no manifest.json)")
        self.manifest = manifest

    def __repr__(self) -> str:
        return f"vbmsweep.Dataset({str(self.path)!r}: {len(self)} runs of {self.name!r})"

    @property
    def name(self) -> str:
        """The experiment's name."""
        return self.manifest.get("experiment", self.path.name)

    @property
    def complete(self) -> bool:
        """Whether every chunk has been written (an interrupted run resumes with :func:`run`)."""
        return bool(self.manifest.get("complete"))

    def __len__(self) -> int:
        return int(self.manifest.get("n_runs", sum(int(r["n_rows"]) for r in self.manifest.get("chunks", {}).values())))

    def to_pandas(self, columns=None, filters=None):
        """The rows as a DataFrame sorted by ``run_id`` (:func:`vbmsweep.sweep.store.load`):
        ``columns`` one name or a list, ``filters`` a pyarrow expression or a DNF list such as
        ``[("u_switch_v", ">", 10)]``."""
        from .sweep.store import load

        return load(self.path, filters=filters, columns=columns)

    def sql(self, query: str, timeout_s: float = 60.0, memory_limit: str | None = None):
        """One read-only SELECT over the table ``runs`` (the rules and limits of ``vbmsweep
        query``); a DataFrame."""
        from .sweep.query import query as run_query

        return run_query(self.path, query, timeout_s=timeout_s, memory_limit=memory_limit)

    def table(self, th=None, z_max_m: float | None = None):
        """The per-run table every figure reads (:func:`vbmsweep.analysis.compare.run_table`)."""
        from .analysis.compare import run_table

        return run_table(self.to_pandas(), th, z_max_m=z_max_m)

    def map(self, x: str = "u_switch_v", y: str = "e0_m", facet: str | None = None, metric: str = "bounded",
            agg: str | None = None, where: dict[str, float] | None = None, th=None, z_max_m: float | None = None):
        """A heatmap of ``metric`` over ``x`` and ``y`` with the bound of each variant
        (:func:`vbmsweep.viz.maps.map_figure`; ``vbmsweep map``): a matplotlib Figure."""
        from .viz.maps import check_map_request, map_figure

        check_map_request(metric, agg)
        return map_figure(self.table(th, z_max_m), x=x, y=y, facet=facet, metric=metric, agg=agg, where=where)

    def stability_figure(self):
        """The overview figure ``vbmsweep run`` writes as ``stability.png``, or None when the
        dataset does not vary both U_switch and E0."""
        from .viz.maps import overview_figure

        return overview_figure(self.table())

    def compare(self, tol=None, confirm: bool = False, max_confirm: int | None = None,
                progress: bool = True, z_max="deepest") -> CompareResult:
        """The theorem against the runs (``vbmsweep compare``): with ``confirm`` every covered run is
        re-checked in continuous time (``max_confirm`` caps how many, by a seeded sample), and
        without it a re-check ``compare`` stored for the same tolerances is used; ``tol`` a
        :class:`vbmsweep.analysis.theorem.Tolerances`; ``z_max`` ``"deepest"``, ``"rated"`` or metres."""
        import pandas as pd

        from .analysis import theorem
        from .analysis.compare import analyse

        tol = tol or theorem.Tolerances()
        ev, rep, cex = analyse(self.path, tol, confirm=confirm, max_confirm=max_confirm,
                               df=self.to_pandas(), progress=progress, z_max=z_max)
        rows = [{"variant": v, **{k: val for k, val in rep[v].items() if not isinstance(val, (list, tuple, dict))}}
                for v in theorem.VARIANTS]
        return CompareResult(summary=rep, table=pd.DataFrame(rows).set_index("variant"), verdicts=ev,
                             counterexamples=cex)

    def report(self, confirm: bool = False, max_confirm: int | None = None, progress: bool = True) -> Path:
        """Write ``DATASET/report.md`` with its figures (``vbmsweep report``); its path."""
        from .viz.report import write_report

        return write_report(self.path, confirm=confirm, max_confirm=max_confirm, progress=progress)


def open(path: str | Path) -> Dataset:  # noqa: A001 (vbmsweep.open, as the users asked)
    """The dataset at ``path`` (a folder ``vbmsweep run`` wrote)."""
    return Dataset(path)


def run(experiment: str | Path | dict = "experiments/quickstart.toml", out: str | Path | None = None,
        progress: bool = True, force: bool = False, **overrides) -> Dataset:
    """Run (or resume) a sweep and return its :class:`Dataset`.  ``experiment``: a path to a TOML
    file, TOML text, or a dict of the same keys; ``out``: the dataset folder (default: the
    experiment's ``output``, else ``results/<name>``); ``overrides``: experiment keys or parameter
    names (see :func:`experiment_of`).  Finished chunks are verified and kept, as with ``vbmsweep
    run``; ``force`` replaces a dataset of a different experiment."""
    import warnings

    from . import use_cpu_devices
    from .sweep.runner import absorbed_disturbance, run_experiment

    exp = experiment_of(experiment, out, **overrides)
    absorbed = absorbed_disturbance(exp)
    if absorbed:
        warnings.warn(absorbed.removeprefix("warning: "), stacklevel=2)
    use_cpu_devices()
    return Dataset(run_experiment(exp, force=force, progress=progress))
