"""Issue 4's speed and scale targets, measured in one run: one table, each target met or not.

    python benchmarks/targets.py [--quick] [--repeats 5]        # or: make bench

1. An EM iteration in at most a third of hmmlearn ``scaling``'s time (GaussianHMM, K = 8,
   1-D, parameters preset), on 400 x 30 and on 1 x 10^6 steps: the engine `fd.fit` picks
   for those data (the compiled kernel on 400 x 30, the fused E-step from 2^18 steps),
   same data, same start, alternating, the fastest iterations compared (medians shown);
   the log-likelihoods must agree.
2. The paper-scale fit in under 2 s: `models/paper_synthetic.py`, n·T = 12 000, K from 8,
   delete moves, wfic, one restart (the paper's "a fit"), median of 3 after a warm-up.
   Three restarts (`fd.fit`'s default) are timed and shown too.
   The paper's full setting, the mixture policy (`models/paper_synthetic_mixture.py`,
   J <= 5 per state) on the data of seeds 1-3: under 3 s per fit (the slowest shown).
3. Time linear in n·T: the slope of log seconds on log n·T, 10^4 to 10^7 steps, of the
   engine `fd.fit` picks at each size (each size in a fresh process), at most 1.1.
4. Memory bounded: peak resident memory at 10^7 steps, K = 8, under 4 GiB (same series).
5. ``jobs=2`` gives the serial paper-scale fit bit for bit.
6. The paper's POMDP (an observation and a policy) costs at most 1.5 times the Gaussian
   HMM per iteration on one sequence of 10^6 steps, K = 8 (`policy_vs_hmm`).
7. The paper's mixture setting (J <= 5) in under 3 s per fit, on 3 seeds.
8. Issue 11's: the EM iteration at most 1/7 of hmmlearn's and ahead of dynamax (JAX on the
   CPU, one XLA thread, jitted: the `bench` extra), same data and start, alternating.

The Dask target (a fit on a LocalCluster equals the local fit to 1e-10) is a test:
``tests/test_sharded.py`` in ``make test``; ``benchmarks/dask_shards.py`` times it.
With ``--quick`` the series stops at 10^6 (the memory target is then not measured).
About 4 minutes in full, 2 with ``--quick``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import paper_scale  # noqa: E402
import scaling  # noqa: E402
import vs_hmmlearn as vb  # noqa: E402

GIB = 1024.0  # MiB


def iteration_ratio(n: int, T: int, repeats: int) -> dict:
    """hmmlearn scaling and the engine `fd.fit` picks, on the same data and start.

    The two alternate, one iteration each, so that both see the same machine, and the
    ratio is of the fastest iterations (as `timeit` reports): on a shared machine an
    iteration's time varied by 60 % between minutes, which is other load, not the code.
    The medians are reported too."""
    x = vb.simulate(n, T, seed=n + T)
    lengths = np.full(n, T)
    params = vb.preset()
    path = vb.HmmlearnPath("scaling", x, lengths)
    one = vb.engine_runner(x, lengths, params, fused=None)
    try:  # the optional peer (the `bench` extra)
        dyn = vb.DynamaxPath(x, lengths)
        dyn.iteration_seconds(params, 1)  # compiles
    except ImportError:
        dyn = None
    theirs, ours, jax_times = [], [], []
    for _ in range(repeats):
        theirs.append(vb.measure(path.estep, path.mstep, params, 1, budget=60.0))
        ours.append(one())
        if dyn is not None:
            jax_times.append(dyn.iteration_seconds(params, 1))
    ref = [r["iter"] for r in theirs]
    mine = [r["iter"] for r in ours]
    agree = abs(ours[0]["ll"] - theirs[0]["ll"]) <= 1e-8 * abs(theirs[0]["ll"])
    return {"hmmlearn": min(ref), "fabdsl": min(mine), "fused": ours[0]["fused"],
            "ratio": min(mine) / min(ref), "median_ratio": np.median(mine) / np.median(ref),
            "dynamax": min(jax_times) if jax_times else None, "agree": agree}


def policy_vs_hmm(T: int, repeats: int) -> dict:
    """One iteration of the paper's POMDP (`models/paper_synthetic.py`: an observation,
    a policy, reward weights refreshed from the posterior, nearest-rank transitions)
    against the Gaussian HMM (`vs_hmmlearn.gaussian_model`) on the same observations, one
    sequence of T steps, K = 8 (no shrinkage), the engine `fd.fit` picks for each;
    alternating, fastest of `repeats`."""
    import fabdsl as fd
    from fabdsl.engine.fabps import Engine, FitOptions

    root = HERE.parent
    paper = fd.load_model(root / "models" / "paper_synthetic.py")
    gauss = vb.gaussian_model()  # models/gaussian_hmm.py's declaration with K = 8
    arrays = fd.simulate(paper, root / "examples" / "paper_synthetic.truth.json", 1, T, seed=1)
    runs = []
    for model, arr in ((paper, arrays), (gauss, {"observations": arrays["observations"]})):
        engine = Engine(model.bind(fd.load_data(arr, model)),
                        FitOptions(criterion="wfic", max_states=8, shrink_threshold=0.0))
        state = engine.iterate(engine.start(np.random.default_rng(0)), 1, tol=0.0)  # warm
        runs.append((engine, state, []))
    for _ in range(repeats):
        for engine, state, times in runs:
            t0 = time.perf_counter()
            engine.iterate(state, 1, tol=0.0)
            times.append(time.perf_counter() - t0)
    (pe, _, pt), (ge, _, gt) = runs
    return {"paper": min(pt), "hmm": min(gt), "ratio": min(pt) / min(gt),
            "kernels": (pe.kernel, ge.kernel)}


def same_fit(a, b) -> bool:
    """Bit for bit: criterion, history, posterior and every emission parameter."""
    if a.wfic != b.wfic or [h.get("wfic") for h in a.history] != \
            [h.get("wfic") for h in b.history]:
        return False
    if not (np.array_equal(a.states, b.states) and np.array_equal(a.q, b.q)):
        return False
    return all(np.array_equal(pa[key], pb[key])
               for pa, pb in zip(a.params["emissions"], b.params["emissions"], strict=True)
               for key in pa)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="the series to 10^6 only (no memory target)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    blas = vb.limit_blas(1)
    vb.one_xla_thread()
    from fabdsl.engine import fb_compiled

    if not fb_compiled.available():
        sys.exit("the targets need numba: pip install 'fabdsl[fast]' (make bench does)")
    print(vb.machine() + f", BLAS threads: {blas}")
    vb.warm_up()
    rows = []

    for n, T in ((400, 30), (1, 1_000_000)):
        # The short case takes 5 times the rounds (about 0.5 s): its fastest of 5 timed the
        # kernel's mode probes (fb_driver.ModeChooser: its first dozen E-steps alternate
        # threads and the calling thread), and a round costs about 20 ms of all three peers
        rounds = args.repeats * (5 if n * T < 10**5 else 1)
        r = iteration_ratio(n, T, rounds)
        engine = "fused E-step" if r["fused"] else "compiled kernel"
        rows.append((f"EM iteration <= 1/3 of hmmlearn scaling, {n} x {T}",
                     f"{r['fabdsl']:.4f} s vs {r['hmmlearn']:.4f} s ({engine}, fastest of "
                     f"{rounds}): {r['ratio']:.3f} (medians: {r['median_ratio']:.3f})"
                     + ("" if r["agree"] else "; log-likelihoods DISAGREE"),
                     r["ratio"] <= 1 / 3 and r["agree"]))
        if r["dynamax"] is None:
            rows.append((f"EM iteration <= 1/7 of hmmlearn scaling and ahead of dynamax, {n} x "
                         f"{T}", "dynamax not installed (pip install -e '.[bench]')", False))
        else:
            rows.append((f"EM iteration <= 1/7 of hmmlearn scaling and ahead of dynamax, {n} x "
                         f"{T}", f"{r['fabdsl']:.4f} s vs dynamax {r['dynamax']:.4f} s "
                         f"(jit, 1 XLA thread): {r['fabdsl'] / r['dynamax']:.3f}; vs hmmlearn "
                         f"{r['ratio']:.3f}",
                         r["ratio"] <= 1 / 7 and r["fabdsl"] < r["dynamax"] and r["agree"]))

    r = policy_vs_hmm(1_000_000, args.repeats)
    rows.append(("paper_synthetic iteration <= 1.5 x the Gaussian HMM's, 1 x 10^6, K = 8",
                 f"{r['paper']:.3f} s vs {r['hmm']:.3f} s ({r['kernels'][0]} vs "
                 f"{r['kernels'][1]} kernel, fastest of {args.repeats}): {r['ratio']:.2f}",
                 r["ratio"] <= 1.5))

    model, data = paper_scale.paper_data()
    times, one = paper_scale.time_fits(model, data, "auto", 1, 1, 3)
    median = times[1]
    rows.append(("paper-scale fit < 2 s (n·T = 12 000, K from 8, one restart)",
                 f"{median:.2f} s median of 3 ({times[0]:.2f}-{times[-1]:.2f}); K = "
                 f"{one.n_states}, wfic {one.wfic:.2f}", median < 2.0))
    times3, _ = paper_scale.time_fits(model, data, "auto", 3, 1, 1)
    rows.append(("  the same with 3 restarts (fd.fit's default), for reference",
                 f"{times3[0]:.2f} s", None))
    mixture = paper_scale.mixture_fits()
    worst = max(r["seconds"] for r in mixture)
    rows.append(("the paper's mixture setting < 3 s per fit (J <= 5, K from 8, wfic, one "
                 "restart, 3 seeds)",
                 "; ".join(f"seed {r['seed']}: {r['seconds']:.2f} s, K = {r['K']}, J = "
                           f"{tuple(r['J'])}, wfic {r['wfic']:.2f}" for r in mixture),
                 worst < 3.0))
    _, two = paper_scale.time_fits(model, data, "auto", 1, 2, 1)
    rows.append(("jobs=2 gives the serial fit bit for bit", "criterion, history, q, "
                 "parameters compared", same_fit(one, two)))

    top = 6 if args.quick else 7
    series = [scaling.run_size(10**e, 3, "auto") for e in range(4, top + 1)]
    steps = np.array([r["steps"] for r in series], dtype=float)
    secs = np.array([r["iteration_s"] for r in series])
    slope = float(np.polyfit(np.log(steps), np.log(secs), 1)[0])
    per_step = ", ".join(f"10^{e}: {1e9 * r['iteration_s'] / r['steps']:.0f}"
                         for e, r in zip(range(4, top + 1), series, strict=True))
    rows.append(("time linear in n·T (slope of log time on log n·T <= 1.1)",
                 f"slope {slope:.2f}; ns per step {per_step}", slope <= 1.1))
    if not args.quick:
        peak = series[-1]["peak_rss_mib"]
        rows.append(("10^7 steps at K = 8 under 4 GiB peak memory",
                     f"{peak:.0f} MiB ({'fused E-step' if series[-1]['fused'] else 'compiled'})",
                     peak < 4 * GIB))

    import decode  # issue 12: decoding a new log against hmmlearn (benchmarks/decode.py)

    rows.append(decode.target_row(decode.run(1_000_000, args.repeats), 1_000_000,
                                  args.repeats))

    print("\n| target | measured | met |\n|---|---|---|")
    for target, measured, met in rows:
        print(f"| {target} | {measured} | {'' if met is None else 'yes' if met else 'NO'} |")
    if not all(met for _, _, met in rows if met is not None):
        sys.exit("not every target is met")


if __name__ == "__main__":
    main()
