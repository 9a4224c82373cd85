"""The ``vbmsweep`` command's entry point: it installs the Ctrl-C handling of
:mod:`vbmsweep.sweep.interrupts` before anything heavy is imported, then runs :func:`vbmsweep.cli.main`."""

from __future__ import annotations

from ..sweep import interrupts


def console() -> None:
    """SIGINT handled from the first instant, then the command, then an immediate exit with its
    code once its output is flushed: tearing down the interpreter under a computation XLA may still
    run can crash, and a Ctrl-C during the teardown (when Python has put back the default handler)
    would end the process by the signal instead of with 130.  Every file vbmsweep writes is closed
    and renamed into place before the command returns."""
    interrupts.install()
    from .app import main

    interrupts.flush_and_exit(main())
