"""The ``vbmsweep`` command: argparse, one function per command, one line on failure.

Importing this package imports nothing else (no JAX, not even the parser):
:mod:`vbmsweep.cli.console`, the entry point, installs the interrupt handler first."""

__all__ = ["CliError", "build_parser", "main"]


def __getattr__(name: str):
    if name in __all__:
        from . import app

        return getattr(app, name)
    raise AttributeError(f"module 'vbmsweep.cli' has no attribute {name!r}")
