"""EM on a K = 8 one-dimensional Gaussian HMM: fabdsl's forward-backward paths vs hmmlearn.

The cases of issue 4: 400 sequences x 30 steps and 1 sequence x 1 000 000 steps (--quick:
1 x 100 000), simulated from one model; every path starts from the same preset parameters.
For each path, the median over repeats of the seconds per E-step and per EM iteration
(E-step + closed-form Gaussian, initial and transition M-step, hmmlearn's priors):

- hmmlearn scaling / log: ``GaussianHMM._do_estep`` + ``_do_mstep``, the body of its
  ``fit`` loop, timed per iteration;
- fabdsl numpy FB: numpy emission matrix + fabdsl.engine.forward_backward + numpy statistics;
- fabdsl numba indexed: numpy emission matrix + fb_compiled.forward_backward_indexed;
- fabdsl engine: what `fd.fit` runs, on the declaration of `models/gaussian_hmm.py` with
  K = 8 (criterion ml): `Engine.estep` for the E-step, and one `Engine.iterate` (E-step,
  the compiled families' M-steps and the exact criterion) for the iteration, with the
  compiled forward-backward kernel and the numpy emissions the compiler generated.
- fabdsl generated fused: the same declaration, with the fused kernel numba compiles from
  the family's sympy expressions (fabdsl.compiler.fused, engine.fb_fused): one pass that
  evaluates the generated log-density and reduces the posteriors to the closed-form
  M-step's statistics (centred at the current means) for the E-step; for the iteration,
  that plus the family's own M-step on those sums (``CompiledFamily.solve``) and the
  bound transition's and initial distribution's M-steps. Generation and compilation (or
  loading them from the kernel cache) are done before timing, and printed separately.
- fabdsl engine (fused): `Engine` with the fused kernel, what `fd.fit` runs on this model
  from 2^18 steps
  (or with ``kernel="fused"``): the generated fused pass as the E-step inside
  `Engine.iterate`, the M-step from its sums and the exact criterion from them (the
  M-step's objective plus a parameter-free statistic); the posterior is still written.

Every path's log-likelihood at the preset parameters is checked against hmmlearn's (scaling)
to 1e-8 relative, and the parameters after one iteration are compared. Then the peak memory
of the fused E-step on 10^6 and (unless --quick) 10^7 steps, each in a fresh process.

    python benchmarks/vs_hmmlearn.py [--quick] [--repeats 5] [--budget 40] [--blas-threads 1]

BLAS is limited to one thread by default (threadpoolctl): OpenBLAS's idle workers spin for
a while after each call, and on a 2-core machine they took a core from the numba threads of
the path timed next (fused E-step on 1 x 100 000: 16 ms instead of 7 ms). hmmlearn's own
times were the same either way.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

K = 8
STAY = 0.9  # simulated chain: stay with STAY, else jump to a uniformly chosen other state
TRUE_MEANS = np.linspace(-7.0, 7.0, K)
TRUE_SDS = np.linspace(0.6, 1.0, K)
COVARS_PRIOR = 1e-2  # hmmlearn's GaussianHMM defaults, so both M-steps agree
LOG_HALF_2PI = 0.5 * np.log(2 * np.pi)
_BLAS_LIMIT = None


def simulate(n: int, T: int, seed: int = 0) -> np.ndarray:
    """(n, T) observations of the sticky chain: runs of geometric length, vectorised."""
    rng = np.random.default_rng(seed)
    total = n * T
    runs = rng.geometric(1 - STAY, size=int(total * (1 - STAY) * 1.2) + 100)
    while runs.sum() < total:
        runs = np.concatenate([runs, rng.geometric(1 - STAY, size=len(runs))])
    jumps = rng.integers(1, K, size=len(runs))
    jumps[0] = rng.integers(K)
    states = np.repeat(np.cumsum(jumps) % K, runs)[:total]
    x = TRUE_MEANS[states] + TRUE_SDS[states] * rng.standard_normal(total)
    return x.reshape(n, T)


def preset() -> dict:
    """The parameters every path starts from: near, but not at, the truth."""
    A = np.full((K, K), 0.2 / (K - 1))
    np.fill_diagonal(A, 0.8)
    return {"p0": np.full(K, 1.0 / K), "A": A, "means": TRUE_MEANS + 0.3,
            "sds": np.full(K, 1.2)}


def mstep(first, counts, g0, g1, g2) -> dict:
    """hmmlearn's GaussianHMM M-step with its default priors (covars_prior = 1e-2)."""
    means = g1 / g0
    var = (COVARS_PRIOR + g2 - 2 * means * g1 + means**2 * g0) / np.maximum(g0, 1e-5)
    return {"p0": first / first.sum(), "A": counts / counts.sum(axis=1, keepdims=True),
            "means": means, "sds": np.sqrt(var)}


def log_emission(x: np.ndarray, params: dict) -> np.ndarray:
    """(n, T, K) Gaussian log-densities, in numpy: one allocation, then in place."""
    sds = params["sds"]
    out = x[..., None] - params["means"]
    out *= 1 / sds
    np.square(out, out=out)
    out *= -0.5
    out -= LOG_HALF_2PI + np.log(sds)
    return out


def stats_from_q(q: np.ndarray, x: np.ndarray) -> tuple:
    q2 = q.reshape(-1, K)
    xf = x.reshape(-1)
    return q[:, 0].sum(axis=0), q2.sum(axis=0), xf @ q2, (xf * xf) @ q2


# --- the paths: each maps parameters to (log-likelihood, statistics for mstep) -------------


def numpy_estep(x, lengths, params):
    from fabdsl.engine.forward_backward import forward_backward

    counts = np.zeros((K, K))

    def accumulate(t0, t1, xi):
        counts[...] += xi.sum(axis=(0, 1))

    A = params["A"][None, None]
    q, log_z = forward_backward(log_emission(x, params), np.log(params["p0"]),
                                lambda t0, t1: A, lengths, accumulate)
    first, g0, g1, g2 = stats_from_q(q, x)
    return log_z.sum(), (first, counts, g0, g1, g2)


def indexed_estep(x, lengths, params):
    from fabdsl.engine.fb_compiled import forward_backward_indexed

    q, log_z, counts = forward_backward_indexed(log_emission(x, params), np.log(params["p0"]),
                                                params["A"], None, lengths)
    first, g0, g1, g2 = stats_from_q(q, x)
    return log_z.sum(), (first, counts[0], g0, g1, g2)


class HmmlearnPath:
    """hmmlearn's E-step and M-step on the concatenated data, reset to `params` first."""

    def __init__(self, implementation: str, x: np.ndarray, lengths: np.ndarray):
        from hmmlearn import hmm

        self.model = hmm.GaussianHMM(K, covariance_type="diag", init_params="",
                                     params="stmc", implementation=implementation)
        self.model.n_features = 1  # normally set by fit's _init, which we bypass
        self.X = np.concatenate([x[i, :L] for i, L in enumerate(lengths)])[:, None]
        self.lengths = lengths

    def set(self, params):
        m = self.model
        m.startprob_ = params["p0"].copy()
        m.transmat_ = params["A"].copy()
        m.means_ = params["means"][:, None].copy()
        m.covars_ = (params["sds"] ** 2)[:, None]

    def estep(self, params):
        self.set(params)
        stats, ll = self.model._do_estep(self.X, self.lengths)
        return ll, stats

    def mstep(self, stats):
        self.model._do_mstep(stats)
        m = self.model
        return {"p0": m.startprob_, "A": m.transmat_, "means": m.means_[:, 0],
                "sds": np.sqrt(m.covars_[:, 0, 0])}


def measure(estep: Callable, mstep_fn: Callable, params: dict, repeats: int,
            budget: float) -> dict:
    """Median seconds of E-step and E + M over repeats (fewer if over the time budget)."""
    e_times, it_times = [], []
    spent = 0.0
    while len(e_times) < repeats and (not e_times or spent + e_times[-1] < budget):
        t0 = time.perf_counter()
        ll, stats = estep(params)
        t1 = time.perf_counter()
        new = mstep_fn(stats)
        t2 = time.perf_counter()
        e_times.append(t1 - t0)
        it_times.append(t2 - t0)
        spent += t2 - t0
    return {"estep": float(np.median(e_times)), "iter": float(np.median(it_times)),
            "runs": len(e_times), "ll": float(ll), "params": new}


class DynamaxPath:
    """dynamax's `DiagonalGaussianHMM` (JAX on the CPU, one XLA thread, as hmmlearn has one
    core): the jitted E-step alone, and the body of `fit_em`'s loop (E-step over the batch,
    then `m_step`), jitted once and timed per call.

    dynamax's M-step is a MAP step under its default priors (not hmmlearn's), so its
    parameters are not compared; its log-likelihood at the preset is."""

    def __init__(self, x: np.ndarray, lengths: np.ndarray):
        import jax
        import jax.numpy as jnp
        from dynamax.hidden_markov_model import DiagonalGaussianHMM

        if len(set(lengths.tolist())) != 1:
            raise ValueError("dynamax takes sequences of one length")
        jax.config.update("jax_enable_x64", True)
        self.jax, self.jnp = jax, jnp
        hmm = self.hmm = DiagonalGaussianHMM(K, 1)
        y = jnp.asarray(x[..., None])  # (batch, T, 1), as fit_em makes it
        _, props = hmm.initialize(jax.random.PRNGKey(0))

        def estep(params):
            return jax.vmap(lambda seq: hmm.e_step(params, seq))(y)

        def em_step(params, m_state):  # fit_em's em_step
            stats, lls = estep(params)
            params, m_state = hmm.m_step(params, props, stats, m_state)
            return params, m_state, lls.sum()

        self._estep = jax.jit(estep)
        self._em = jax.jit(em_step)
        self._m_state = lambda params: hmm.initialize_m_step_state(params, props)

    def params(self, p: dict):
        jnp = self.jnp
        params, _ = self.hmm.initialize(
            self.jax.random.PRNGKey(0), initial_probs=jnp.asarray(p["p0"]),
            transition_matrix=jnp.asarray(p["A"]),
            emission_means=jnp.asarray(p["means"][:, None]),
            emission_scale_diags=jnp.asarray(p["sds"][:, None]))
        return params

    def _timed(self, fn, repeats: int):
        out = fn()  # compiles
        self.jax.block_until_ready(out)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = fn()
            self.jax.block_until_ready(out)
            times.append(time.perf_counter() - t0)
        return float(np.median(times)), out

    def estep_seconds(self, p: dict, repeats: int) -> tuple[float, float]:
        """(median seconds of the jitted E-step, the log-likelihood at `p`)."""
        params = self.params(p)
        seconds, (_, lls) = self._timed(lambda: self._estep(params), repeats)
        return seconds, float(np.sum(np.asarray(lls)))

    def iteration_seconds(self, p: dict, repeats: int) -> float:
        params = self.params(p)
        m_state = self._m_state(params)
        seconds, _ = self._timed(lambda: self._em(params, m_state), repeats)
        return seconds


def dynamax_row(x: np.ndarray, lengths: np.ndarray, params: dict, repeats: int) -> dict | None:
    """The dynamax row, or None (with a note) when dynamax is not installed: it is an
    optional benchmark dependency (the `bench` extra)."""
    try:
        path = DynamaxPath(x, lengths)
    except ImportError:
        print("dynamax not installed (pip install -e '.[bench]'): no dynamax row")
        return None
    estep, ll = path.estep_seconds(params, repeats)
    it = path.iteration_seconds(params, repeats)
    return {"path": "dynamax (jit, 1 thread)", "estep": estep, "iter": it, "runs": repeats,
            "ll": ll, "params": None}


def warm_up() -> float:
    """Compile (or load from numba's cache) the indexed kernel; seconds taken."""
    t0 = time.perf_counter()
    x = simulate(3, 20, seed=1)
    lengths = np.array([20, 5, 1])
    indexed_estep(x, lengths, preset())
    indexed_estep(x[:1], lengths[:1], preset())  # the one-chunk (serial) entry points
    return time.perf_counter() - t0


def run_case(n: int, T: int, repeats: int, budget: float) -> list[dict]:
    x = simulate(n, T, seed=n + T)
    lengths = np.full(n, T)
    params = preset()
    rows = []
    for impl in ("scaling", "log"):
        path = HmmlearnPath(impl, x, lengths)
        r = measure(path.estep, path.mstep, params, repeats, budget)
        rows.append({"path": f"hmmlearn {impl}", **r})
    ours = [("fabdsl numpy FB", numpy_estep), ("fabdsl numba indexed", indexed_estep)]
    for name, fn in ours:
        r = measure(lambda p, fn=fn: fn(x, lengths, p), lambda s: mstep(*s), params,
                    repeats, budget)
        rows.append({"path": name, **r})
    rows.append(engine_row(x, lengths, params, repeats, budget))
    rows.append(generated_row(x, lengths, params, repeats, budget))
    rows.append(engine_row(x, lengths, params, repeats, budget, fused=True))
    dyn = dynamax_row(x, lengths, params, repeats)
    if dyn is not None:
        rows.append(dyn)
    return rows


def gaussian_model():
    """`models/gaussian_hmm.py` with K states, compiled."""
    import fabdsl as fd

    m = fd.Model("gaussian-hmm-8", states=fd.States(max=K))
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    return fd.load_model(m)


def engine_runner(x: np.ndarray, lengths: np.ndarray, params: dict,
                  fused: bool | None = False) -> Callable[[], dict]:
    """One timed engine iteration at a time, on the Gaussian HMM declaration from the
    preset parameters; with `fused`, the engine `fd.fit` picks on long data
    (``kernel="fused"``); with None, the engine `fd.fit` picks for these data
    (``kernel="auto"``). The engine is built, and a fused kernel compiled, once."""
    import fabdsl as fd
    from fabdsl.engine.fabps import Engine, FitOptions, PathState

    model = gaussian_model()
    kernel = "auto" if fused is None else "fused" if fused else "compiled"
    engine = Engine(model.bind(fd.load_data({"observations": x, "lengths": lengths}, model)),
                    FitOptions(criterion="ml", kernel=kernel))
    fused = engine.kernel == "fused"
    states = np.arange(K)
    start = {"emissions": [{"loc": params["means"][:, None], "scale": params["sds"][:, None]}],
             "transition": {"probs": params["A"][None]}, "initial": {"probs": params["p0"]}}
    q0 = engine.posterior(np.zeros(x.shape + (K,)))  # uniform: an ML E-step does not read it
    w = engine.weights(states, q0)
    t0 = time.perf_counter()
    engine.iterate(PathState(states, start, q0), 1)  # warm: caches, a fused kernel's compile
    took = time.perf_counter() - t0
    if took > 1.0:
        print(f"fabdsl engine ({'fused' if fused else 'compiled'}), {x.shape[0]} x "
              f"{x.shape[1]}: first iteration (compiling) {took:.1f} s (not timed)")

    def one() -> dict:
        t0 = time.perf_counter()
        logs = engine.estep_logs(states, start)
        log_z = engine.estep(states, start, logs, w, q0, penalise=False).log_z
        t1 = time.perf_counter()
        # as in a fit, the iteration starts from the log-densities the previous one left
        # (each iteration evaluates them once, at its new parameters, for the next E-step)
        after = engine.iterate(PathState(states, start, q0, logs), 1)
        t2 = time.perf_counter()
        p = after.params
        new = {"p0": p["initial"]["probs"], "A": p["transition"]["probs"][0],
               "means": p["emissions"][0]["loc"][:, 0], "sds": p["emissions"][0]["scale"][:, 0]}
        return {"estep": t1 - t0, "iter": t2 - t1, "ll": float(log_z), "params": new,
                "fused": fused}

    return one


def engine_row(x: np.ndarray, lengths: np.ndarray, params: dict, repeats: int,
               budget: float, fused: bool | None = False) -> dict:
    """Median E-step and iteration of `engine_runner` over repeats (fewer if over the
    time budget)."""
    one = engine_runner(x, lengths, params, fused)
    runs, spent = [], 0.0
    while len(runs) < repeats and (not runs or spent + runs[-1]["iter"] < budget):
        runs.append(one())
        spent += runs[-1]["estep"] + runs[-1]["iter"]
    last = runs[-1]
    return {"path": "fabdsl engine (fused)" if last["fused"] else "fabdsl engine",
            "fused": last["fused"], "estep": float(np.median([r["estep"] for r in runs])),
            "iter": float(np.median([r["iter"] for r in runs])), "runs": len(runs),
            "ll": last["ll"], "params": last["params"]}


def generated_pass(x: np.ndarray, lengths: np.ndarray, params: dict) -> tuple:
    """(estep, mstep, start): the fused kernel generated from the Gaussian HMM
    declaration, its M-step from the pass's sums, and the preset as the start."""
    import fabdsl as fd
    from fabdsl.compiler import fused
    from fabdsl.engine import fb_fused

    model = gaussian_model()
    bound = model.bind(fd.load_data({"observations": x, "lengths": lengths}, model))
    emission = bound.emissions[0]
    fam = emission.fam
    data = bound.data.observations
    values = bound.values[:K]
    start = {"emissions": [{"loc": params["means"][:, None],
                            "scale": params["sds"][:, None]}],
             "transition": {"probs": params["A"][None]}, "initial": {"probs": params["p0"]}}

    def estep(p):
        pe = p["emissions"][0]
        centres = pe["loc"]  # any centre is exact; near the means, well conditioned
        r = fb_fused.fused_forward_backward(
            data, lengths, log_p0=bound.initial.log_probs(p["initial"]),
            A=p["transition"]["probs"], **fused.fused_kernel(fam, values, pe, centres))
        return float(r.log_z.sum()), (r, centres, p)

    def mstep_fn(out):
        r, centres, p = out
        em = fused.closed_form_params(fam, r, values, centres, p["emissions"][0],
                                      emission.floor)
        trans = bound.transition.mstep(r.counts, values)
        init = bound.initial.mstep(r.first[None], p["initial"])
        return {"p0": init["probs"], "A": trans["probs"][0], "means": em["loc"][:, 0],
                "sds": em["scale"][:, 0]}

    return estep, mstep_fn, start


def generated_row(x: np.ndarray, lengths: np.ndarray, params: dict, repeats: int,
                  budget: float) -> dict:
    """The generated fused pass and its M-step, timed from the preset."""
    estep, mstep_fn, start = generated_pass(x, lengths, params)
    t0 = time.perf_counter()
    mstep_fn(estep(start)[1])  # generation, and numba compiling this case's mode
    print(f"fabdsl generated fused, {x.shape[0]} x {x.shape[1]}: code generation and "
          f"compilation {time.perf_counter() - t0:.1f} s (not timed below)")
    r = measure(estep, mstep_fn, start, repeats, budget)
    return {"path": "fabdsl generated fused", **r}


def params_gap(a: dict, b: dict) -> float:
    return max(float(np.max(np.abs(a[k] - b[k]))) for k in ("p0", "A", "means", "sds"))


def print_case(n: int, T: int, rows: list[dict]) -> bool:
    ref = rows[0]
    print(f"\n{n} x {T} (K = {K}, 1-D, {n * T} steps)")
    head = (f"{'path':<22} {'E-step s':>9} {'EM iter s':>10} {'E / hl-sc':>9} "
            f"{'iter / hl-sc':>12} {'ns/step':>8} {'runs':>4} {'loglik rel diff':>15} "
            f"{'params diff':>11}")
    print(head)
    print("-" * len(head))
    ok = True
    for r in rows:
        rel = abs(r["ll"] - ref["ll"]) / abs(ref["ll"])
        pdiff = "n/a" if r["params"] is None else f"{params_gap(r['params'], ref['params']):.1e}"
        ok &= rel <= 1e-8
        print(f"{r['path']:<22} {r['estep']:9.4f} {r['iter']:10.4f} "
              f"{r['estep'] / ref['estep']:9.3f} {r['iter'] / ref['iter']:12.3f} "
              f"{1e9 * r['iter'] / (n * T):8.0f} {r['runs']:4d} {rel:15.1e} {pdiff:>11}")
    print(f"log-likelihood {ref['ll']:.10g}; all paths within 1e-8 relative: "
          f"{'yes' if ok else 'NO'}")
    return ok


# --- peak memory, in a fresh process ------------------------------------------------------


def _rss_mib(field: str) -> float:
    """VmRSS / VmHWM from /proc (Linux), else the peak from getrusage."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _reset_peak() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0), so the peak is the E-step's alone."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def memory_child(steps: int) -> None:
    x = simulate(1, steps, seed=steps)
    lengths = np.array([steps])
    estep, _, start = generated_pass(x, lengths, preset())
    estep(start)  # generation and compilation (or the kernel cache)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        estep(start)
        times.append(time.perf_counter() - t0)
    seconds = float(np.median(times))
    reset = _reset_peak()
    before = _rss_mib("VmRSS")
    tracemalloc.start()
    estep(start)
    _, traced = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    peak = _rss_mib("VmHWM")
    print(json.dumps({"steps": steps, "seconds": seconds, "rss_before_mib": before,
                      "peak_rss_mib": peak, "peak_reset": reset,
                      "traced_peak_mib": traced / 2**20, "x_mib": x.nbytes / 2**20}))


def run_memory(steps: int) -> None:
    out = subprocess.run([sys.executable, __file__, "--memory-child", str(steps)],
                         capture_output=True, text=True, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"{r['steps']:>10} {r['seconds']:9.3f} {1e9 * r['seconds'] / r['steps']:8.0f} "
          f"{r['x_mib']:8.0f} {r['traced_peak_mib']:16.0f} {r['rss_before_mib']:11.0f} "
          f"{r['peak_rss_mib']:9.0f}" + ("" if r["peak_reset"] else "  (peak since start)"))


def one_xla_thread() -> None:
    """dynamax on one core, like hmmlearn: XLA's CPU threads off (before jax is imported)."""
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false "
                                       "intra_op_parallelism_threads=1")


def limit_blas(threads: int) -> str:
    """Limit BLAS to `threads` threads for the rest of the process; what was done."""
    if threads <= 0:
        return "library default"
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return "library default (threadpoolctl not installed)"
    global _BLAS_LIMIT
    _BLAS_LIMIT = threadpool_limits(threads, user_api="blas")  # kept: the limit lasts
    return str(threads)


def machine() -> str:
    import hmmlearn
    import numba

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    return (f"{datetime.date.today()}, {cpu}, {os.cpu_count()} cores, numba threads "
            f"{numba.get_num_threads()}, Python {platform.python_version()}, numpy "
            f"{np.__version__}, numba {numba.__version__}, hmmlearn {hmmlearn.__version__}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="long case 1 x 100 000 and no 10^7 memory run")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--budget", type=float, default=40.0,
                        help="stop repeating a path once it has taken this many seconds")
    parser.add_argument("--blas-threads", type=int, default=1,
                        help="BLAS threads for every path (0: leave the library default)")
    parser.add_argument("--memory-child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    blas = limit_blas(args.blas_threads)
    one_xla_thread()
    if args.memory_child is not None:
        memory_child(args.memory_child)
        return
    from fabdsl.engine import fb_compiled

    if not fb_compiled.available():
        sys.exit("numba is not installed: pip install numba")
    print(machine() + f", BLAS threads: {blas}")
    print(f"numba warm-up (compile or cache load): {warm_up():.2f} s")
    long_T = 100_000 if args.quick else 1_000_000
    ok = True
    for n, T in ((400, 30), (1, long_T)):
        ok &= print_case(n, T, run_case(n, T, args.repeats, args.budget))
    print("\nfused E-step, one sequence, fresh process: seconds, ns per step, data x, numpy "
          "allocations during the E-step (tracemalloc), RSS before and peak RSS during it (MiB)")
    print(f"{'steps':>10} {'E-step s':>9} {'ns/step':>8} {'x MiB':>8} {'tracemalloc MiB':>16} "
          f"{'RSS before':>11} {'peak RSS':>9}")
    for steps in (10**6,) if args.quick else (10**6, 10**7):
        run_memory(steps)
    if not ok:
        sys.exit("log-likelihoods disagree")


if __name__ == "__main__":
    main()
