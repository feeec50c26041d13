"""Independent pieces of the model search on several cores (the ``jobs`` option).

Restarts are independent, and so are the move candidates of one search round: each is a
deterministic function of the engine and its starting point, so running them in forked
worker processes gives exactly the serial results, in the same order. Workers inherit the
engine (model, data and compiled functions) through ``fork``; only path states travel.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

from . import fb_compiled

_ENGINE = None  # the engine a forked worker inherited


def _quiet_worker() -> None:
    _ENGINE.progress = None  # the parent reports progress; workers would interleave
    fb_compiled.serial_only()


def _call(task):
    fn, args = task
    return fn(_ENGINE, *args)


class Runner:
    """Maps ``fn(engine, *args)`` over tasks, serially or on `jobs` forked processes."""

    def __init__(self, engine, jobs: int = 1):
        self.engine = engine
        self.jobs = jobs
        self._pool = None

    @property
    def parallel(self) -> bool:
        return self.jobs > 1

    def map(self, fn, tasks: list[tuple]) -> list:
        if not self.parallel or len(tasks) < 2:
            return [fn(self.engine, *args) for args in tasks]
        if self._pool is None:
            global _ENGINE
            _ENGINE = self.engine
            self._pool = ProcessPoolExecutor(self.jobs, multiprocessing.get_context("fork"),
                                             initializer=_quiet_worker)
        return list(self._pool.map(_call, [(fn, args) for args in tasks]))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


