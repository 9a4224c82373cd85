"""``python -m vbmsweep.cli``: the ``vbmsweep`` command."""

from .console import console

console()
