"""What every command shares: the one-line user error, argument checks that run before any
work, and output formatting."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def parse_sets(items: Sequence[str]) -> tuple[dict[str, float], str]:
    """``--set`` items as (parameter values, start): ``start`` is the one non-numeric name."""
    from ..engine.params import validate_value
    from ..engine.period import STARTS

    values: dict[str, float] = {}
    start = "trimmed"
    for item in items:
        if "=" not in item:
            raise CliError(f"--set expects name=value, got {item!r}")
        name, raw = item.split("=", 1)
        name = name.strip()
        if name == "start":
            if raw.strip() not in STARTS:
                raise CliError(f"--set start={raw.strip()!r}: start is one of {', '.join(STARTS)}")
            start = raw.strip()
            continue
        values[name] = validate_value(name, raw.strip())
    return values, start


def jsonable(x):
    import numpy as np

    a = np.asarray(x)
    if a.ndim > 0:
        return [jsonable(v) for v in a]
    v = a.item()
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def emit(out: dict, as_json: bool) -> None:
    """Print ``out`` as one JSON object, or as aligned ``name value`` lines."""
    if as_json:
        print(json.dumps(out))
        return
    width = max(len(k) for k in out) + 2
    for k, v in out.items():
        print(f"{k:{width}s}{v}")


def can_create_in(folder: Path) -> str | None:
    """Why no file can be created in ``folder`` (tried with a probe file, removed at once), or None.
    A permission check alone passes for root, and on a kernel filesystem such as /proc."""
    import os
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(prefix=".vbmsweep-probe-", dir=folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(probe)
    return None


def check_writable_file(path: str | None, option: str) -> None:
    """Refuse before any work an output file whose folder does not exist or cannot be written."""
    if path is None:
        return
    if not str(path).strip():
        raise CliError(f"{option}: an empty path; give a file name")
    folder = Path(path).resolve().parent
    if not folder.is_dir():
        raise CliError(f"{option} {path}: the folder {folder} does not exist; create it first")
    if Path(path).is_dir():
        raise CliError(f"{option} {path}: is a folder; give a file name")
    why = can_create_in(folder)
    if why:
        raise CliError(f"{option} {path}: cannot write in {folder} ({why})")


def check_writable_dir(path: str | Path, option: str) -> None:
    """Refuse before any work an output folder that is a file, sits under a file, or cannot be written."""
    p = Path(path)
    if str(path).strip() in ("", "."):
        raise CliError(f"{option}: an empty path would write into the current folder; give a folder "
                       "(for example results/NAME)")
    if p.exists() and not p.is_dir():
        raise CliError(f"{option} {path}: is a file, not a folder; choose another path")
    parent = p
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise CliError(f"{option} {path}: {parent} is a file, so the folder cannot be created; choose another path")
    why = can_create_in(parent)
    if why:
        raise CliError(f"{option} {path}: cannot write in {parent} ({why})")


def check_dataset_folder(path: str, command: str) -> None:
    """Refuse, before anything is created, a path that is not a vbmsweep dataset folder."""
    from ..sweep.store import MANIFEST

    if not Path(path).is_dir() or not (Path(path) / MANIFEST).is_file():
        raise CliError(f"{command}: {path!r} is not a dataset folder (no manifest.json); make one with 'vbmsweep run'")


def parse_devices(n: int | None, option: str = "--devices") -> int | None:
    import os

    if n is None:
        return None
    cores = os.cpu_count() or 1
    if not 1 <= n <= cores:
        raise CliError(f"{option} = {n} must be an integer in [1, {cores}] (this machine's cores)")
    return n


def check_confirm_limits(args, *names: str) -> None:
    """The re-simulation limits (``--max-confirm`` and the like) are counts: >= 0, or left out."""
    for name in names:
        v = getattr(args, name)
        if v is not None and v < 0:
            raise CliError(f"--{name.replace('_', '-')} = {v} must be >= 0 (or left out: every counter-example)")


def csv_text(df) -> str:
    """CSV with list cells (alpha_errors_m, ...) as JSON arrays, one line per row."""
    import json

    import numpy as np

    def cell(x):
        if isinstance(x, (list, tuple, np.ndarray)):
            values = np.asarray(x).tolist()
            return json.dumps([None if isinstance(v, float) and v != v else v for v in values],  # NaN: null
                              default=str)
        return x

    out = df.copy()
    for c in out.columns:
        if out[c].dtype == object:
            out[c] = out[c].map(cell)
    return out.to_csv(index=False)


def thresholds_from_args(args):
    from ..analysis.classify import Thresholds

    try:
        return Thresholds(args.max_amplitude_m, args.band_factor, args.contract_tol_m)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def parse_where(items) -> dict[str, float]:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise CliError(f"--where expects name=value, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise CliError(f"--where {k}: expected a number, got {v!r}") from None
    return out


def tolerances_from_args(args):
    from ..analysis.theorem import Tolerances

    try:
        return Tolerances(args.tol_3a_m, args.tol_3b_n, args.max_amplitude_m, args.tol_3a_frac, args.tol_3b_frac)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def z_max_from_args(args):
    """``--z-max``: ``deepest``, ``rated`` or a positive depth in metres."""
    v = args.z_max
    if v in ("deepest", "rated"):
        return v
    try:
        x = float(v)
    except ValueError:
        raise CliError(f"--z-max: deepest, rated or a depth in metres, got {v!r}") from None
    if not (math.isfinite(x) and 0 < x <= 1e4):
        raise CliError(f"--z-max = {v}: a depth in (0, 10000] m, or deepest, or rated")
    return x


def parse_floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CliError(f"{name} expects comma-separated numbers, got {text!r}") from None


def input_names():
    from ..analysis.theorem import INPUT_NAMES

    return set(INPUT_NAMES)


def os_hint(code: int | None) -> str:
    """What to do about an environment error, by errno."""
    import errno

    if code in (errno.ENOSPC, errno.EDQUOT):
        return "; free space there (or choose another --out) and re-run: finished chunks are kept"
    if code in (errno.EROFS, errno.EACCES, errno.EPERM):
        return "; choose a writable --out (or fix the permissions) and re-run"
    return ""


