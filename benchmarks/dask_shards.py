"""FABPS iterations on a Dask cluster against the same iterations in one process.

`models/gaussian_hmm.py` (K = 6, criterion fic, so FAB factors and the exact criterion are
on), data simulated from `examples/gaussian_hmm.truth.json` and written as S shards of
.npz files. From the same seeded start, N iterations run

- locally: `Engine.iterate` on the data in one piece;
- on Dask: `Engine.iterate` on a backend whose shards a `LocalCluster` of W worker
  processes (one thread each), every posterior kept on its worker;

and the table gives seconds per iteration, their ratio, the criterion's relative
difference after N iterations, and the round trips to the cluster per iteration.

    python benchmarks/dask_shards.py [--steps 1000000] [--shards 4] [--workers 2] [--iters 10]

On a single machine the cluster can only lose: its workers share the cores the local fit
has to itself, and every round trip costs a few milliseconds. What it shows is the
overhead of keeping the data where they are, and that the iterations are the same.
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--length", type=int, default=250, help="steps per sequence")
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--iters", type=int, default=10)
    args = ap.parse_args()

    import distributed
    from threadpoolctl import threadpool_limits

    import fabdsl as fd
    from fabdsl.engine import dask_shards
    from fabdsl.engine.fabps import Engine, FitOptions

    model = fd.load_model(ROOT / "models" / "gaussian_hmm.py")
    n = args.steps // args.length
    arrays = fd.simulate(model, ROOT / "examples" / "gaussian_hmm.truth.json", n, args.length,
                         seed=0)
    opts = FitOptions(criterion="fic", max_states=6, shrink_threshold=0.0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1, user_api="blas"):
        paths = []
        for s, cut in enumerate(np.array_split(np.arange(n), args.shards)):
            paths.append(str(Path(tmp) / f"shard-{s}.npz"))
            np.savez(paths[-1], **{k: v[cut] for k, v in arrays.items() if np.ndim(v)})
        data = fd.load_data(arrays, model)
        del arrays

        local = Engine(model.bind(data), opts)
        start = local.start(np.random.default_rng(0))
        local.iterate(start, 1, tol=0.0)  # compile and warm up
        t0 = time.perf_counter()
        done = local.iterate(start, args.iters, tol=0.0)
        local_s = (time.perf_counter() - t0) / args.iters
        rows.append(("local, one process", local_s, 1.0, 0.0, 0))
        del local, start

        with distributed.LocalCluster(n_workers=args.workers, threads_per_worker=1,
                                      dashboard_address=None) as cluster, \
                distributed.Client(cluster) as client:
            backend, _ = dask_shards.open_shards(client, model, paths, opts.kernel)
            shards = backend.parts
            engine = Engine(backend.p, opts, backend=backend)
            trips = collections.Counter()
            gather = shards.gather

            def counted(handles):
                trips["n"] += 1
                return gather(handles)

            shards.gather = counted
            state = engine.start(np.random.default_rng(0))
            engine.iterate(state, 1, tol=0.0)
            trips.clear()
            t0 = time.perf_counter()
            remote = engine.iterate(state, args.iters, tol=0.0)
            dask_s = (time.perf_counter() - t0) / args.iters
            rel = abs(remote.wfic - done.wfic) / abs(done.wfic)
            rows.append((f"Dask, {args.shards} shards on {args.workers} workers", dask_s,
                         dask_s / local_s, rel, trips["n"] / args.iters))
            shards.close()

    print(f"gaussian_hmm, K = 6, fic, {n} sequences x {args.length} steps "
          f"({n * args.length} steps), {args.iters} iterations from one start\n")
    print("| path | s per iteration | vs local | criterion rel. diff | round trips/iter |")
    print("|---|---|---|---|---|")
    for name, sec, ratio, rel, trips_ in rows:
        print(f"| {name} | {sec:.3f} | {ratio:.2f} | {rel:.1e} | {trips_:g} |")


if __name__ == "__main__":
    main()
