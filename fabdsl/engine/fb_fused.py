"""A generic fused E-step: emissions evaluated, and posteriors reduced, inside the passes.

:func:`fused_forward_backward` runs the one driver of :mod:`fabdsl.engine.fb_driver`
(same phases, threading modes and numerics as the precomputed-emission kernel) with a
reader built on two jitted scalar functions instead of an (n, T, K) log-emission array:

- ``logpdf(xs, t, coef, k) -> float``, the log-density of row t of a sequence's data xs
  (T, width) for state k;
- ``stats(xs, t, stat_coef, k, g, out)``, which adds g times each sufficient statistic of
  row t to ``out[:, :, k]`` (out is (n_stats, width, K)).

The row is passed as (xs, t) and the state as an index into coefficient arrays with the
state last, (D, width, K), not as views xs[t] and coef[k]: with the call inlined, the loop
over states is then contiguous and vectorised (the view form measured 1.7x slower on the
emission loop).

The engine knows no family: the functions, and their per-state coefficient arrays, come
from the compiler (:func:`fabdsl.compiler.fused.fused_functions` generates them from a
family's sympy expressions). What is returned are reductions: the log normalisers, the
expected log emission, occupancies, first-step posteriors, transition counts and the
statistics; the posterior q only on request. Besides the inputs, memory is one
(max length, K) alpha/beta store per thread.

Compiled once per machine: when the functions come from a module that
:mod:`fabdsl.engine.fb_modules` loaded from a file (as the compiler's generated functions
are, given a cache directory), the driver's entries for them are generated into a module
beside it that imports them by name, and numba caches that module's compilation. Other
functions (written by hand, or generated without a cache directory) get in-memory
entries, compiled once per process and pair of functions.
"""

from __future__ import annotations

import inspect
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import fb_driver

# q log e is summed with log e floored here: 0 where q = 0, also at log e = -inf (e = 0
# exactly there, so a positive q never meets the floor)
LOG_FLOOR = -1.7976931348623157e308
PARALLEL_MIN_WORK = fb_driver.PARALLEL_MIN_WORK  # steps x K^2 below which threads cost more

# numba options of the reader's functions: those of the passes they are inlined in
_JIT = """{
    "source": {},
    "emit": {"fastmath": {"contract", "reassoc", "nsz", "arcp"}},
    "take": {"fastmath": {"contract", "reassoc", "nsz", "arcp"}},
    "_stats": {},
}"""
_logpdf = _stats = None  # bound in each generated module: the family's functions

_lock = threading.Lock()
_entries: dict = {}  # (logpdf, stats) -> fb_driver.Entries


# --- the reader: plain Python, jitted in the generated module (see fb_driver) ----------------
#
# Per sequence, src = (xs (T, width) data, obs (T,) observed steps, dense: every step
# observed and no depart term (the common case, without a branch per step), coef (D, w, K)
# the log-density's per-state coefficients, oterm (K,) added to the log-density of observed
# steps, dterm (K,) to every step t < L - 1, L the length, scoef (Ds, w, K) the statistics'
# coefficients). The accumulators: la (4, K) rows first-step posteriors, occupancy of
# observed steps, of the other steps (kept apart: one sum per state and step where all
# are observed), sum q log e per state; ls (n_stats, width, K) the statistics.


def no_stats(xs, t, cr, k, g, out):
    """The statistics function of a family without free parameters."""
    return


def source(data, i, L):
    """Sequence i's data and observed steps, with the coefficients and terms."""
    x, obs, dense, coef, oterm, dterm, scoef = data
    return x[i], obs[i], dense[i], coef, oterm, dterm, L, scoef


def emit(src, t0, nb, lz):
    """The family's log-density of the block's observed steps, plus the terms."""
    xs, obs, dense, coef, oterm, dterm, L, _ = src
    K = coef.shape[2]
    for j in range(nb):
        t = t0 + j
        base = j * K
        if dense:
            for k in range(K):
                lz[base + k] = _logpdf(xs, t, coef, k) + oterm[k]
        else:
            if obs[t]:
                for k in range(K):
                    lz[base + k] = _logpdf(xs, t, coef, k) + oterm[k]
            else:
                for k in range(K):
                    lz[base + k] = 0.0
            if t < L - 1:
                for k in range(K):
                    lz[base + k] += dterm[k]


def take(src, t, base, g, ig, lz, la, ls):
    """Occupancies, sum q log e, first-step posteriors and the family's statistics."""
    xs, obs, dense, _, _, _, _, scoef = src
    K = g.shape[0]
    if dense or obs[t]:
        for k in range(K):
            gk = g[k] * ig
            la[1, k] += gk
            la[3, k] += gk * max(lz[base + k], LOG_FLOOR)
            _stats(xs, t, scoef, k, gk, ls)
    else:
        for k in range(K):
            gk = g[k] * ig
            la[2, k] += gk
            la[3, k] += gk * max(lz[base + k], LOG_FLOOR)
    if t == 0:
        for k in range(K):
            la[0, k] += g[k] * ig


def _file_module(fn):
    """The module `fn` was generated in, if fb_modules loaded it from a file."""
    py_func = getattr(fn, "py_func", None)
    module = sys.modules.get(getattr(py_func, "__module__", None) or "")
    if module is None or not getattr(module, "_CACHE", False):
        return None
    return module


def _entries_for(logpdf, stats) -> fb_driver.Entries:
    """The passes instantiated for this pair of functions (once per process; once per
    machine when they come from a cached generated module)."""
    key = (logpdf, stats)
    found = _entries.get(key)
    if found is not None:
        return found
    with _lock:
        if key in _entries:
            return _entries[key]
        lines = [f"LOG_FLOOR = {LOG_FLOOR!r}"]
        if stats is None:
            lines.append(inspect.getsource(no_stats).replace("def no_stats(", "def _stats("))
        module = _file_module(logpdf)
        names = {"logpdf": logpdf} if stats is None else {"logpdf": logpdf, "stats": stats}
        if module is not None and all(getattr(module, n, None) is f for n, f in names.items()):
            # a cached module: import its functions by name, keep ours beside it
            lines += [f"from {module.__name__} import {n} as _{n}" for n in names]
            directory, namespace = Path(module.__file__).parent, None
        else:
            directory, namespace = None, {f"_{n}": f for n, f in names.items()}
        jit = _JIT if stats is None else _JIT.replace('    "_stats": {},\n', "")
        reader = fb_driver.reader_text(source, emit, take, jit=jit, extra="\n".join(lines))
        found = _entries[key] = fb_driver.entries(reader, directory, namespace)
        return found


# --- public API ------------------------------------------------------------------------------


class FusedResult(NamedTuple):
    """What one fused pass returns (sums run over sequences i and steps t < length_i).

    Attributes
    ----------
    log_z : (n,) float
        Log normaliser of each sequence (its log-likelihood under the tilted emission).
    expected : float
        ``sum_{i,t,k} q log e``, log e the tilted log emission the pass used (log-density
        plus the additive terms); terms with q = 0 count 0. Then the posterior's entropy is
        ``sum(log_z) - expected - sum_k first_k log p0_k - sum counts log A``.
    occupancy : (K,) float
        ``sum_{i,t} q[i, t, k]``.
    observed_occupancy : (K,) float
        The same over observed steps only (N_k of an observation family's penalty).
    first : (K,) float
        ``sum_i q[i, 0, k]``.
    counts : (M, K, K) float or None
        Expected transition counts by matrix, as ``forward_backward_indexed`` returns them.
    stats : (n_stats, K, width) float
        ``stats[m, k, w] = sum over observed steps of q[i, t, k] h_m``, as accumulated by the
        statistics function.
    q : (n, T, K) float or None
        The posterior marginals (zero beyond each length), if requested.
    """

    log_z: np.ndarray
    expected: float
    occupancy: np.ndarray
    observed_occupancy: np.ndarray
    first: np.ndarray
    counts: np.ndarray | None
    stats: np.ndarray
    q: np.ndarray | None


def _vector(value, K: int, name: str) -> np.ndarray:
    if value is None:
        return np.zeros(K)
    out = np.ascontiguousarray(value, dtype=np.float64)
    if out.shape != (K,):
        raise ValueError(f"{name} needs shape ({K},), got {out.shape}")
    return out


@dataclass
class FusedPass:
    """What a fused pass leaves for the M-step and the criterion: the kernel's sums (a
    `fabdsl.engine.fb_fused.FusedResult`) and the centres its statistics were taken at.

    The sums of the parts of sharded data add up (`+`), the parts' passes having been
    given the same centres."""

    result: object
    centres: np.ndarray | None

    def without_posterior(self) -> FusedPass:
        """The sums alone, small enough to travel: no posterior, log Z summed."""
        r = self.result
        return FusedPass(r._replace(q=None, log_z=np.array([np.sum(r.log_z)])), self.centres)

    def __add__(self, other: FusedPass) -> FusedPass:
        a, b = self.result, other.result
        added = type(a)(*[None if x is None else x + y for x, y in zip(a, b, strict=True)])
        return FusedPass(added, self.centres)



def fused_forward_backward(
    x: np.ndarray,
    lengths: np.ndarray,
    logpdf: Callable,
    coef: np.ndarray,
    log_p0: np.ndarray,
    A: np.ndarray,
    index: np.ndarray | None = None,
    *,
    stats: Callable | None = None,
    stat_coef: np.ndarray | None = None,
    n_stats: int = 0,
    log_term: np.ndarray | None = None,
    depart_term: np.ndarray | None = None,
    observed: np.ndarray | None = None,
    pair_counts: bool = True,
    return_q: bool = False,
) -> FusedResult:
    """Scaled forward-backward with the emission and the statistics evaluated in the passes.

    Parameters
    ----------
    x : (n, T, width) or (n, T) float
        Data; rows with a NaN entry are missing (no log-density, no statistics), and rows
        beyond each length are never read.
    lengths : (n,) int
        Steps of each sequence, in [0, T]; a sequence of length 0 has log_z = 0.
    logpdf : numba dispatcher
        ``logpdf(xs, t, coef, k) -> float``: the log-density of row t of xs (T, width) for
        state k (-inf marks an impossible state, but not every state of a step).
    coef : (D, width, K) float
        Per-state coefficients of `logpdf`; D must be what `logpdf` reads.
    log_p0 : (K,) float
        Log initial distribution.
    A : (M, K, K) or (K, K) float
        Transition matrices, ``A[m, k', k] = p(s_t = k | s_{t-1} = k')``.
    index : (n, T) int or None
        Matrix of each step (column 0 unused), as for ``forward_backward_indexed``;
        ignored, and may be None, if M = 1.
    stats : numba dispatcher, optional
        ``stats(xs, t, stat_coef, k, g, out)`` adding g h_m(xs[t]) to out[m, :, k] (out
        is (n_stats, width, K)); required with n_stats > 0.
    stat_coef : (Ds, width, K) float, optional
        Per-state coefficients of `stats`; Ds must be what `stats` reads.
    n_stats : int
        Rows of `out` that `stats` writes.
    log_term : (K,) float, optional
        Added to the log emission of every observed step (a FAB factor
        ``-D_k / (2 N_k)``).
    depart_term : (K,) float, optional
        Added to the log emission of every step t < length - 1, observed or not (the
        transition's FAB factor).
    observed : (n, T) bool, optional
        Steps the family explains (default all); rows with NaN are excluded in any case.
    pair_counts : bool
        Whether to accumulate the transition counts.
    return_q : bool
        Also return the posterior marginals (n, T, K); they then double as the alpha/beta
        store.

    Returns
    -------
    FusedResult

    Notes
    -----
    The functions are trusted to read only ``coef[:D, :width, k]``,
    ``stat_coef[:Ds, :width, k]`` and to write only ``out[:n_stats, :width, k]``: numba does
    not check bounds. The generated functions of
    :func:`fabdsl.compiler.fused.fused_functions`, described by its ``fused_kernel``,
    match them.
    """
    if not fb_driver.available():
        raise ImportError("fabdsl's fused forward-backward needs numba (pip install numba)")
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 2:
        x = x[..., None]
    if x.ndim != 3:
        raise ValueError(f"x needs shape (n, T, width), got {x.shape}")
    x = np.ascontiguousarray(x)
    n, T, width = x.shape
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    if log_p0.ndim != 1:
        raise ValueError(f"log_p0 needs shape (K,), got {log_p0.shape}")
    K = len(log_p0)
    coef = np.ascontiguousarray(coef, dtype=np.float64)
    if coef.ndim != 3 or coef.shape[1:] != (width, K):
        raise ValueError(f"coef needs shape (D, {width}, {K}), got {coef.shape}")
    lengths = fb_driver.checked_lengths(lengths, n, T)
    A, index = fb_driver.checked_transitions(A, index, lengths, K, n, T)
    n_stats = int(n_stats)
    if n_stats < 0:
        raise ValueError(f"n_stats must be >= 0, got {n_stats}")
    if n_stats > 0:
        if stats is None or stat_coef is None:
            raise ValueError("n_stats > 0 needs the stats function and stat_coef")
        stat_coef = np.ascontiguousarray(stat_coef, dtype=np.float64)
        if stat_coef.ndim != 3 or stat_coef.shape[1:] != (width, K):
            raise ValueError(f"stat_coef needs shape (Ds, {width}, {K}), got "
                             f"{stat_coef.shape}")
    else:
        stats = None
        stat_coef = np.zeros((0, width, K))
    oterm = _vector(log_term, K, "log_term")
    dterm = _vector(depart_term, K, "depart_term")
    present = ~np.isnan(x).any(axis=-1)
    if observed is not None:
        observed = np.asarray(observed, dtype=bool)
        if observed.shape != (n, T):
            raise ValueError(f"observed needs shape ({n}, {T}), got {observed.shape}")
        present &= observed
    obs = np.ascontiguousarray(present)
    within = np.arange(T)[None, :] < lengths[:, None]
    dense_seq = ~(within & ~obs).any(axis=1) & (not dterm.any())

    entry = _entries_for(logpdf, stats)
    q = np.zeros((n, T, K)) if return_q else None
    data = (x, obs, dense_seq, coef, oterm, dterm, stat_coef)
    log_z, outer, la, st = fb_driver.run(entry, data, np.exp(log_p0), A, index, lengths,
                                         bool(pair_counts), q,
                                         ((4, K), (n_stats, width, K)))
    return FusedResult(
        log_z=log_z,
        expected=float(la[3].sum()),
        occupancy=la[1] + la[2],
        observed_occupancy=la[1],
        first=la[0],
        counts=A * outer if pair_counts else None,
        stats=np.ascontiguousarray(st.transpose(0, 2, 1)),
        q=q if return_q else None,
    )
