"""The paper-scale FABPS fit: seconds per fit by kernel, restarts and jobs.

`models/paper_synthetic.py`, 400 sequences x 30 steps (n·T = 12 000, the paper's largest)
simulated from `examples/paper_synthetic.truth.json` with seed 1, K from 8, delete moves,
criterion wfic: what `fabdsl fit` does by default, timed end to end (after one warm-up
fit that compiles the numba kernel). Every configuration must select the same K and
criterion; the table says so.

    python benchmarks/paper_scale.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = [("numpy", 1, 1), ("compiled", 1, 1), ("compiled", 1, 2), ("compiled", 3, 1),
           ("compiled", 3, 2)]


def paper_data():
    """The compiled model and its simulated data set, n·T = 12 000."""
    import fabdsl as fd

    model = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    arrays = fd.simulate(model, ROOT / "examples" / "paper_synthetic.truth.json", 400, 30,
                         seed=1)
    data = fd.load_data(arrays, model)
    fd.fit(model, data, restarts=1, max_iter=3, kernel="compiled")  # compile the kernel
    return model, data


def time_fits(model, data, kernel: str, restarts: int, jobs: int, repeats: int):
    """(sorted seconds of `repeats` fits, the last fit's result)."""
    import fabdsl as fd

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fd.fit(model, data, restarts=restarts, seed=0, kernel=kernel, jobs=jobs)
        times.append(time.perf_counter() - t0)
    return sorted(times), res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    model, data = paper_data()
    print("paper_synthetic, n·T = 12 000, K from 8, delete moves, wfic; "
          f"median of {args.repeats} fits\n")
    print("| kernel | restarts | jobs | seconds | iterations (kept path) | K | criterion |")
    print("|---|---|---|---|---|---|---|")
    for kernel, restarts, jobs in CONFIGS:
        times, res = time_fits(model, data, kernel, restarts, jobs, args.repeats)
        iters = sum(1 for h in res.history if "iteration" in h)
        print(f"| {kernel} | {restarts} | {jobs} | {times[len(times) // 2]:.2f} | {iters} | "
              f"{res.n_states} | {res.wfic:.2f} |")


if __name__ == "__main__":
    main()
