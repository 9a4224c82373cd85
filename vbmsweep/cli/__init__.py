"""The ``vbmsweep`` command: argparse, one function per command, one line on failure.

Importing this package stays light (no JAX): :mod:`vbmsweep.cli.console` installs the interrupt
handler before anything heavy is imported."""

from .main import CliError, build_parser, main

__all__ = ["CliError", "build_parser", "main"]
