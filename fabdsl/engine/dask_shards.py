"""Shards on a Dask cluster (dask.distributed, the `dask` extra).

Each shard is a `.npz` file that a worker reads itself: the data never pass through the
coordinator. The worker rebuilds the model from the model file's text, loads its shard
and keeps a `fabdsl.engine.parts.DataPart` in memory; every posterior, weight or
log-density array stays on that worker as a future, and only the sums of
`fabdsl.engine.backend` travel.
"""

from __future__ import annotations

import operator

import numpy as np

from .backend import Backend, InProcess, choose_kernel
from .parts import DataPart

_MODELS: dict = {}  # compiled models a worker process has built, by model text


def available() -> bool:
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def connect(address):
    """A `distributed.Client` for a scheduler address (or the client itself)."""
    if not available():
        raise ImportError("a Dask cluster needs dask.distributed: pip install 'fabdsl[dask]'")
    from distributed import Client

    return address if isinstance(address, Client) else Client(address)


def _model(spec):
    kind, payload, where = spec
    if kind == "object":
        return payload
    if payload not in _MODELS:
        from ..io.modelfile import load_model_source

        _MODELS[payload] = load_model_source(payload, where)
    return _MODELS[payload]


def _count(spec, path) -> int:
    from ..io.data import load_data

    return load_data(path, _model(spec)).n_sequences


class RemoteDataPart(DataPart):
    """A shard a worker loaded from its file; pickled as that recipe, so that a move to
    another worker reloads the file rather than shipping the arrays."""

    def __init__(self, spec, path: str, kernel_option: str, first_sequence: int):
        from ..io.data import load_data

        model = _model(spec)
        problem = model.bind(load_data(path, model))
        try:  # the coordinator makes the same choice on its template, and reports a refusal
            kernel = choose_kernel(problem, kernel_option, 0)
        except ValueError:
            kernel = "numpy"
        super().__init__(problem, kernel, first_sequence)
        self.recipe = (spec, path, kernel_option, first_sequence)

    def __reduce__(self):
        return RemoteDataPart, self.recipe


def _call(worker, name: str, *args):
    return getattr(worker, name)(*args)


class DaskShards(InProcess):
    """Shards held by Dask workers; a handle is a future of an array on the worker."""

    def __init__(self, client, workers: list):
        self.client = client
        self.workers = workers
        # each shard's tasks run where its data are: the scheduler would otherwise weigh
        # the (n, T, K) arrays against a shard object it cannot size, and move either
        held = client.who_has(workers)
        self.homes = [list(held[w.key])[:1] for w in workers]

    def _submit(self, s: int, fn, *args):
        return self.client.submit(fn, *args, pure=False, workers=self.homes[s],
                                  allow_other_workers=False)

    def run(self, name: str, per_shard: list | None = None, *common) -> list:
        per_shard = per_shard or [()] * len(self.workers)
        return [self._submit(s, _call, w, name, *args, *common)
                for s, (w, args) in enumerate(zip(self.workers, per_shard, strict=True))]

    def gather(self, handles: list) -> list:
        return self.client.gather(handles)

    def run_split(self, name: str, per_shard: list | None = None, *common):
        both = self.run(name, per_shard, *common)
        arrays = [self._submit(s, operator.getitem, f, 0) for s, f in enumerate(both)]
        sums = self.gather([self._submit(s, operator.getitem, f, 1)
                            for s, f in enumerate(both)])
        return arrays, sums

    def call_one(self, s: int, name: str, *args):
        return self._submit(s, _call, self.workers[s], name, *args).result()

    def close(self) -> None:
        self.workers = []  # the futures go, and the cluster forgets the shards


def distributed_wait(futures) -> None:
    from distributed import wait

    wait(futures)
    failed = [f for f in futures if f.status == "error"]
    if failed:
        failed[0].result()  # raises the worker's error (a DataError naming the file)


def open_shards(client, model, paths: list[str], kernel_option: str) -> tuple[Backend, list]:
    """Load each shard file on the cluster; returns the backend over them (its template
    the model bound to the first sequence) and each shard's number of sequences.

    The kernel is chosen once for every shard: ``auto`` is the compiled kernel, and the
    fused one is used where asked for (`choose_kernel` on the template)."""
    spec = (("source", model.source, model.where) if model.source is not None
            else ("object", model, model.where))
    paths = [str(p) for p in paths]
    counts = client.gather([client.submit(_count, spec, p, pure=False) for p in paths])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
    workers = [client.submit(RemoteDataPart, spec, p, kernel_option, int(s), pure=False)
               for p, s in zip(paths, starts, strict=True)]
    distributed_wait(workers)
    shards = DaskShards(client, workers)
    template = model.bind(shards.call_one(0, "head"))
    try:
        return Backend(shards, template, choose_kernel(template, kernel_option, 0)), counts
    except ValueError:
        shards.close()
        raise
