"""Progress bars on stderr for the long steps of every command (tqdm, which draws, throttles and
cleans up a bar in a terminal and in Jupyter alike); a disabled bar costs nothing."""

from __future__ import annotations

import sys


class _Off:
    """A bar that is off: every method a caller uses does nothing, and tqdm is not imported
    (its import is a tenth of a second of a small sweep)."""

    leave = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        pass


def bar(total: int, desc: str, enabled: bool = True, unit: str = "runs", initial: int = 0):
    """A tqdm bar of ``total`` ``unit`` on stderr, off when ``enabled`` is false."""
    if not enabled:
        return _Off()
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit=unit, desc=desc, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, smoothing=0.1, leave=False)
