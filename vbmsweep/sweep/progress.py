"""Progress bars on stderr for the long steps of every command (tqdm, which draws, throttles and
cleans up a bar in a terminal and in Jupyter alike); a disabled bar costs nothing."""

from __future__ import annotations

import sys


def bar(total: int, desc: str, enabled: bool = True, unit: str = "runs", initial: int = 0):
    """A tqdm bar of ``total`` ``unit`` on stderr, off when ``enabled`` is false."""
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit=unit, desc=desc, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, smoothing=0.1, leave=False)
