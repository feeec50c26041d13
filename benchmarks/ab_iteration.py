"""One EM iteration of fabdsl versions side by side, in one process.

On a shared machine an iteration's time moves with the other core's load, process time
too (the cores share caches), so versions timed in separate processes minutes apart
differ by more than the changes between them. Here each version (a git revision, or
``WORKTREE`` for the working tree) is exported as a copy of the package under another
name (``fabdsl_v0``, ``fabdsl_v1``, ...; the package imports itself only relatively),
each builds the engine `vs_hmmlearn.engine_runner` builds (Gaussian HMM, K = 8, the preset
start, from the previous log-densities), and the versions alternate in rounds of
`--per-round` iterations. Printed per version: the median and fastest round, in ms per
`Engine.iterate`, and the criterion after one iteration (equal to the bit, or nearly).

    python benchmarks/ab_iteration.py 787dd5a WORKTREE [--n 400 --T 30] [--rounds 40]
        [--threads 1] [--criterion ml] [--clock process] [--kernel compiled]

``--threads 1`` (the default) times the kernel on the calling thread: process time is
then the iteration's CPU time. Each version compiles its kernel once (into its copy), if
its passes differ from one already loaded.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def export(revision: str, target: Path) -> None:
    """The package at `revision` (``WORKTREE``: the working tree) as `target`/."""
    target.mkdir(parents=True)
    if revision == "WORKTREE":
        for path in (ROOT / "fabdsl").rglob("*.py"):
            if "__pycache__" in path.parts:
                continue
            out = target / path.relative_to(ROOT / "fabdsl")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(path.read_bytes())
        return
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", revision, "fabdsl"],
                             capture_output=True, check=True).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        for member in tar.getmembers():
            if member.isfile():
                out = target / Path(member.name).relative_to("fabdsl")
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_bytes(tar.extractfile(member).read())


def runner(package: str, x, lengths, params, criterion: str, kernel: str = "compiled"):
    """One `Engine.iterate` of version `package` (engine_runner's), and its criterion."""
    import numpy as np

    fd = importlib.import_module(package)
    fabps = importlib.import_module(f"{package}.engine.fabps")
    K = len(params["means"])
    m = fd.Model("gaussian-hmm-8", states=fd.States(max=K))
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    model = fd.load_model(m)
    engine = fabps.Engine(model.bind(fd.load_data({"observations": x, "lengths": lengths},
                                                  model)),
                          fabps.FitOptions(criterion=criterion, kernel=kernel,
                                           shrink_threshold=0.0))
    states = np.arange(K)
    start = {"emissions": [{"loc": params["means"][:, None], "scale": params["sds"][:, None]}],
             "transition": {"probs": params["A"][None]}, "initial": {"probs": params["p0"]}}
    q0 = engine.posterior(np.full(x.shape + (K,), 1.0 / K))
    previous = engine.iterate(fabps.PathState(states, start, q0), 1)
    logs = engine.estep_logs(states, start)

    def one():
        return engine.iterate(fabps.PathState(states, start, previous.q, logs), 1)

    return one


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("revisions", nargs="+", help="git revisions, or WORKTREE")
    parser.add_argument("--n", type=int, default=400)
    parser.add_argument("--T", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--per-round", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1, help="numba threads")
    parser.add_argument("--criterion", default="ml")
    parser.add_argument("--clock", choices=("process", "wall"), default="process")
    parser.add_argument("--kernel", choices=("compiled", "fused"), default="compiled")
    args = parser.parse_args()
    os.environ["NUMBA_NUM_THREADS"] = str(args.threads)  # before numba is imported
    sys.path.insert(0, str(HERE))
    import numpy as np
    import vs_hmmlearn as vb

    vb.limit_blas(1)
    x = vb.simulate(args.n, args.T, seed=args.n + args.T)
    lengths = np.full(args.n, args.T)
    params = vb.preset()
    clock = time.process_time_ns if args.clock == "process" else time.perf_counter_ns
    with tempfile.TemporaryDirectory() as tmp:
        sys.path.insert(0, tmp)
        runs = []
        for i, revision in enumerate(args.revisions):
            export(revision, Path(tmp) / f"fabdsl_v{i}")
            one = runner(f"fabdsl_v{i}", x, lengths, params, args.criterion, args.kernel)
            for _ in range(50):  # warm: caches, allocator
                one()
            runs.append((revision, one, []))
        for r in range(args.rounds):
            for _revision, one, times in (runs if r % 2 == 0 else runs[::-1]):
                t0 = clock()
                for _ in range(args.per_round):
                    one()
                times.append((clock() - t0) / args.per_round / 1e6)
        print(f"{args.n} x {args.T}, K = {len(params['means'])}, criterion {args.criterion}, "
              f"{args.kernel} kernel, "
              f"{args.threads} numba thread(s), {args.clock} time, {args.rounds} rounds of "
              f"{args.per_round}: ms per iteration")
        for revision, one, times in runs:
            print(f"{revision:>12}  median {np.median(times):.3f}  fastest {min(times):.3f}"
                  f"  criterion {one().wfic!r}")


if __name__ == "__main__":
    main()
