"""The command line's interrupt policy: a Ctrl-C at any point writes nothing, prints one line
and ends the process with exit code 130.

Raising `KeyboardInterrupt` is not enough. Python raises it where the main thread happens
to be, and some of those places swallow it: numba loads its cached kernels through ctypes
callbacks, and an exception raised inside a callback is printed as "Exception ignored on
calling ctypes callback" while the fit carries on and writes its result. So the handler
installed by `install` does not raise: it removes the temporary files of writes in
progress (`fabdsl.io.atomic` registers them), ends the ``--jobs`` worker processes, prints
one line and leaves with ``os._exit(130)``, which no ``except`` clause can catch.

A write commits by renaming its temporary file. The rename runs with the handler held
back (`deferred`), so an interrupt comes either before it (nothing was written) or after it
(the file was complete before the interrupt, and the line says so).

Only the command line installs the handler (`fabdsl.cli.main`); the Python API keeps
Python's default behaviour.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys

EXIT_CODE = 130  # 128 + SIGINT, as a shell reports a process ended by Ctrl-C

_pending: set[str] = set()  # temporary files being written, removed on an interrupt
_written: list[str] = []  # outputs committed by this process (for the one line)
_owner: int | None = None  # the process that installed the handler (not a forked worker)
_held = {"depth": 0, "hit": False}  # inside `deferred`: an interrupt waits for its end


def install() -> object:
    """Install the handler; returns what `restore` needs to undo this call (None when the
    handler was already installed: ``import fabdsl`` installs it for the command line)."""
    global _owner
    _written.clear()
    if signal.getsignal(signal.SIGINT) is _on_interrupt and _owner == os.getpid():
        return None
    _owner = os.getpid()
    return signal.signal(signal.SIGINT, _on_interrupt)


def restore(previous) -> None:
    """Undo `install`: put back the handler it replaced."""
    global _owner
    if previous is None:
        return
    signal.signal(signal.SIGINT, previous)
    _owner = None


def installed() -> bool:
    return _owner is not None


def _on_interrupt(signum, frame) -> None:
    if os.getpid() != _owner:  # a forked --jobs worker: the parent reports and cleans up
        os._exit(EXIT_CODE)
    if _held["depth"]:
        _held["hit"] = True
        return
    for path in list(_pending):
        with contextlib.suppress(OSError):
            os.unlink(path)
    _end_workers()
    if _written:
        line = f"fabdsl: interrupted after writing {', '.join(_written)}; nothing else written"
    else:
        line = "fabdsl: interrupted; nothing was written"
    with contextlib.suppress(Exception):
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    os._exit(EXIT_CODE)


def _end_workers() -> None:
    """Kill the worker processes of ``--jobs`` (multiprocessing children of this process)."""
    mp = sys.modules.get("multiprocessing")
    if mp is None:
        return
    with contextlib.suppress(Exception):
        for child in mp.active_children():
            child.kill()


@contextlib.contextmanager
def deferred():
    """An interrupt inside the block takes effect at its end: for the steps of a write that
    must happen together (create a temporary file and register it; rename and record it).

    Python runs signal handlers in the main thread between bytecodes, and writes happen in
    the main thread, so a flag is enough (a signal mask would not be: the signal can arrive
    on another thread and its Python handler still run here)."""
    _held["depth"] += 1
    try:
        yield
    finally:
        _held["depth"] -= 1
        if not _held["depth"] and _held["hit"]:
            _held["hit"] = False
            _on_interrupt(signal.SIGINT, None)


def register(path: str) -> None:
    """`path` is a temporary file being written: removed if an interrupt comes."""
    _pending.add(str(path))


def committed(tmp: str, path: str) -> None:
    """`tmp` was renamed to `path`."""
    _pending.discard(str(tmp))
    _written.append(str(path))


def discard(tmp: str) -> None:
    _pending.discard(str(tmp))
