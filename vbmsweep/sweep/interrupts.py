"""Ctrl-C for the ``vbmsweep`` command, safe from its first instant.

Python turns SIGINT into a KeyboardInterrupt at the next bytecode of the main thread.  During the
import of JAX and the first compile that goes wrong in three ways: it waits for a long C call to
return, it can be raised inside a garbage-collection callback (where Python prints and swallows
it, and the command runs on to completion), and it can leave a half-initialised extension module
behind (a crash at interpreter exit).  So :func:`install`, called before anything heavy is
imported, routes SIGINT two ways at once:

* the C-level handler writes to a wakeup pipe, which a small thread reads at once, even while the
  main thread sits in XLA;
* until the command :func:`arm` s a safe point, that thread prints the command's one-line message
  and ends the process with ``os._exit(130)``.  Nothing is lost: every file vbmsweep writes is
  written under a temporary name and renamed into place, so a stop at any instant leaves no
  partial file (the sweep's SIGKILL tests check this).
* once armed (a sweep, whose in-flight chunk should still land; a query, which interrupts DuckDB),
  the Python handler only records the interrupt: the command raises KeyboardInterrupt at its own
  safe points (:func:`check`, between chunks), never inside a callback that would swallow it, and
  the thread ends the process after :data:`GRACE_S` unless the command has :func:`acknowledge` d
  it by then (the main thread may be inside a long XLA call).
"""

from __future__ import annotations

import os
import signal
import sys
import threading

GRACE_S = 3.0
"""An armed interrupt that the command has not acknowledged within this many seconds (swallowed,
or the main thread is inside a long C call) ends the process."""

_state = {"installed": False, "armed": False, "pending": False, "acknowledged": False,
          "message": "vbmsweep: interrupted"}
_done = threading.Event()
_exiting = threading.Lock()


def _exit_now() -> None:
    """Print the message once and end the process (whichever of the handler and the thread comes first)."""
    if _exiting.acquire(blocking=False):
        try:
            os.write(2, (_state["message"] + "\n").encode())
        finally:
            os._exit(130)
    threading.Event().wait(30)  # the other one is exiting
    os._exit(130)


def _handler(signum, frame):
    if not _state["armed"]:
        _exit_now()
    _state["pending"] = True


def _watch(read_fd: int) -> None:
    while True:
        try:
            data = os.read(read_fd, 64)
        except InterruptedError:
            continue
        except OSError:
            return
        if not data:
            return
        if signal.SIGINT not in data:
            continue
        if not _state["armed"]:
            _exit_now()
        if not _done.wait(GRACE_S) and not _state["acknowledged"]:
            _exit_now()


def install(message: str = "vbmsweep: interrupted") -> None:
    """Route SIGINT as the module docstring says (main thread only, once per process).  A process
    started with SIGINT ignored (``nohup``, a background job of a non-interactive shell) keeps it
    ignored, as Unix commands do."""
    _state["message"] = message
    if _state["installed"] or threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return
    try:
        r, w = os.pipe()
        os.set_blocking(w, False)
        signal.signal(signal.SIGINT, _handler)
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except (OSError, ValueError):  # no pipes or signals here: Python's default behaviour
        return
    threading.Thread(target=_watch, args=(r,), name="vbmsweep-sigint", daemon=True).start()
    _state["installed"] = True


def set_message(message: str) -> None:
    """The one line printed when an interrupt ends the process before the command handles it."""
    _state["message"] = message


def arm(message: str | None = None) -> None:
    """From here on an interrupt is recorded for the command's :func:`check` (within GRACE_S)."""
    if message is not None:
        _state["message"] = message
    _state["armed"] = True


def disarm() -> None:
    _state["armed"] = False


def pending() -> bool:
    """Whether an armed interrupt is waiting for the command."""
    return _state["pending"]


def check() -> None:
    """A safe point: raise KeyboardInterrupt if an armed interrupt is waiting."""
    if _state["pending"]:
        raise KeyboardInterrupt


def acknowledge() -> None:
    """The command received the KeyboardInterrupt and is handling it: no forced exit."""
    _state["acknowledged"] = True
    _done.set()


def installed() -> bool:
    return _state["installed"]


def flush_and_exit(code: int) -> None:
    """Exit with ``code`` at once (after flushing), without tearing down the interpreter under a
    computation XLA may still be running."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
