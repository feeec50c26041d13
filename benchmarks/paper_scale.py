"""The paper-scale FABPS fit: seconds per fit by kernel, restarts and jobs.

`models/paper_synthetic.py`, 400 sequences x 30 steps (n·T = 12 000, the paper's largest)
simulated from `examples/paper_synthetic.truth.json` with seed 1, K from 8, delete moves,
criterion wfic: what `fabdsl fit` does by default, timed end to end (after one warm-up
fit that compiles the numba kernel). Every configuration must select the same K and
criterion; the table says so.

    python benchmarks/paper_scale.py [--repeats 3] [--mixture [--jobs 2]]

With ``--mixture``, the paper's full setting instead: the mixture policy (J <= 5 per
state) on three simulated data sets (`mixture_fits`), with EM iterations per fit and
milliseconds per iteration.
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


MIXTURE_SEEDS = (1, 2, 3)


def mixture_fits(seeds=MIXTURE_SEEDS, jobs: int = 1) -> list[dict]:
    """The paper's full synthetic setting (section 5.1, Table 3): per seed, 400 x 30 steps
    simulated from `models/paper_synthetic.py` with that seed (as
    `examples/reproduce_paper.py` does), fitted with `models/paper_synthetic_mixture.py`
    (J <= 5 per state) from K = 8, wFIC, one restart, seed = the data's seed, `jobs`
    processes for the move candidates.

    Returns one dict per seed: seconds, K, J per state, criterion, and with ``jobs=1`` the
    EM iterations of the whole fit (every path, move candidates included: a progress
    callback counts them; forked workers' iterations are not seen, so None otherwise) and
    milliseconds per iteration. A small warm-up fit first compiles the kernel."""
    import fabdsl as fd

    mixture = fd.load_model(ROOT / "models" / "paper_synthetic_mixture.py")
    single = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    truth = ROOT / "examples" / "paper_synthetic.truth.json"
    fd.fit(mixture, fd.simulate(single, truth, 40, 30, seed=99), restarts=1, max_iter=3)
    rows = []
    for seed in seeds:
        data = fd.load_data(fd.simulate(single, truth, 400, 30, seed=seed), mixture)
        count = [0]

        def tick(_state, count=count):
            count[0] += 1

        t0 = time.perf_counter()
        res = fd.fit(mixture, data, criterion="wfic", restarts=1, seed=seed, jobs=jobs,
                     progress=tick)
        seconds = time.perf_counter() - t0
        J = [row["complexity"]["policy"]["components"]
             for row in res.parameters()["states"]]
        iterations = count[0] if jobs == 1 else None
        rows.append({"seed": seed, "seconds": seconds, "K": res.n_states, "J": J,
                     "wfic": res.wfic, "jobs": jobs, "iterations": iterations,
                     "ms_per_iteration": 1000 * seconds / iterations if iterations else None})
    return rows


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
    ap.add_argument("--mixture", action="store_true",
                    help="the mixture-policy setting, seeds 1-3 (see mixture_fits)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="with --mixture: processes for the move candidates (default 1)")
    args = ap.parse_args()
    if args.mixture:
        print("paper_synthetic_mixture, n·T = 12 000, K from 8, J <= 5, wfic, one restart, "
              f"jobs={args.jobs}\n")
        print("| seed | seconds | EM iterations | ms per iteration | K | J per state | "
              "criterion |\n|---|---|---|---|---|---|---|")
        for r in mixture_fits(jobs=args.jobs):
            its = "-" if r["iterations"] is None else r["iterations"]
            per = "-" if r["ms_per_iteration"] is None else f"{r['ms_per_iteration']:.2f}"
            print(f"| {r['seed']} | {r['seconds']:.2f} | {its} | {per} | {r['K']} | "
                  f"{r['J']} | {r['wfic']!r} |")
        return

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
