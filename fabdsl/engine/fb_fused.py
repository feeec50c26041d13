"""A generic fused E-step: emissions evaluated, and posteriors reduced, inside the passes.

:func:`fused_passes` runs the one driver of :mod:`fabdsl.engine.fb_driver` (same phases,
threading modes and numerics as the precomputed-emission kernel) with a reader built on
two jitted scalar functions per emission instead of an (n, T, K) log-emission array:

- ``logpdf(xs, t, coef, k) -> float``, the log-density of row t of a sequence's data xs
  (T, width) for state k;
- ``stats(xs, t0, nb, stat_coef, k, g, K, out)``, which adds to ``out[:, :, k]`` (out is
  (n_stats, width, K)) each sufficient statistic of the rows t0 .. t0 + nb - 1 weighted
  by ``g[j K + k]``, a block's weights (a step of weight 0 is skipped: its row may be
  missing).

A model's emissions (`FusedEmission`: an observation, a policy, several streams) all run
in one pass: the step's log emission is the sum of theirs, a weighted emission (a policy)
entering as w_t log f with its sums weighted by w_t. The reader is generated for the
emissions' layout (how many, which weighted, which with statistics);
:func:`fused_forward_backward` is the pass of one unweighted emission.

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
entries, compiled once per process and set of functions.
"""

from __future__ import annotations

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

_lock = threading.Lock()
_entries: dict = {}  # (functions, reader layout) -> fb_driver.Entries


# --- the reader: generated per layout, jitted in the generated module (see fb_driver) --------
#
# The layout is, per emission, whether the reward weight is its exponent and whether it
# has statistics. Per sequence, src holds for each emission e: xs (T, width_e) its data,
# obs (T,) its observed steps, coef (D, w, K) the log-density's per-state coefficients,
# oterm (K,) added to its log-density of observed steps (a FAB factor), scoef (Ds, w, K)
# the statistics' coefficients; then the weights w (T,), dense (every step observed by
# every emission and no depart term: the common case, without a branch per step), dterm
# (K,) added to every step t < L - 1, and L the length. A weighted emission enters as
# w_t (log f + oterm), and its sums (occupancy and statistics) carry w_t, as the M-step's
# w q does. The accumulators: la (3 + E, K) rows first-step posteriors, occupancy, sum
# q log e, then each emission's (weighted) occupancy of its observed steps; ls (S, W, K)
# every emission's statistics, emission e's in rows [offset_e, offset_e + n_stats_e).

# numba options of the reader's functions: those of the passes they are inlined in
_FAST = '{"fastmath": {"contract", "reassoc", "nsz", "arcp"}}'
_JIT = f"""{{
    "source": {{}},
    "emit": {_FAST},
    "take": {_FAST},
}}"""


class Layout(NamedTuple):
    """What the generated reader depends on besides the functions: per emission, whether
    it is weighted, and its statistics' rows (0: none)."""

    weighted: tuple[bool, ...]
    n_stats: tuple[int, ...]

    @property
    def offsets(self) -> tuple[int, ...]:
        return tuple(int(v) for v in np.cumsum((0, *self.n_stats))[:-1])


def _names(E: int) -> str:
    return ", ".join(f"x{e}, o{e}, c{e}, u{e}, s{e}" for e in range(E))


def _reader_source(layout: Layout) -> str:
    """``source``, ``emit`` and ``take`` for `layout` (see the comment above)."""
    E = len(layout.weighted)
    names = _names(E)
    lines = ["def source(data, i, L):", f"    {names}, w, dense, dterm = data",
             "    return (" + ", ".join(f"x{e}[i], o{e}[i], c{e}, u{e}, s{e}" for e in range(E))
             + ", w[i], dense[i], dterm, L)", ""]

    def term(e: int) -> str:  # emission e's tilted log-density of step t, state k
        core = f"_logpdf{e}(x{e}, t, c{e}, k) + u{e}[k]"
        return f"wt * ({core})" if layout.weighted[e] else core

    weighted = any(layout.weighted)
    lines += ["def emit(src, t0, nb, lz):", f"    {names}, w, dense, dterm, L = src",
              "    K = c0.shape[2]", "    for j in range(nb):", "        t = t0 + j",
              "        base = j * K"]
    lines += ["        wt = w[t]"] if weighted else []
    lines += ["        if dense:", "            for k in range(K):",
              "                lz[base + k] = " + " + ".join(term(e) for e in range(E)),
              "        else:"]
    if E == 1:  # the one emission sets the entry: no zeroing first
        lines += ["            if o0[t]:", "                for k in range(K):",
                  f"                    lz[base + k] = {term(0)}",
                  "            else:", "                for k in range(K):",
                  "                    lz[base + k] = 0.0"]
    else:
        lines += ["            for k in range(K):", "                lz[base + k] = 0.0"]
        for e in range(E):
            lines += [f"            if o{e}[t]:", "                for k in range(K):",
                      f"                    lz[base + k] += {term(e)}"]
    lines += ["            if t < L - 1:", "                for k in range(K):",
              "                    lz[base + k] += dterm[k]", ""]

    # take, once per block: the occupancies and E_q[log e] from the posteriors, then per
    # emission its weights (the posteriors themselves when it explains every step and is
    # unweighted; else times w_t, and 0 where it is not observed, in `work`), their sum
    # and its statistics; every sum over the block's steps is a local, added once
    lines += ["def take(src, t0, nb, post, lz, work, la, ls):",
              f"    {names}, w, dense, dterm, L = src", "    K = c0.shape[2]",
              "    for k in range(K):", "        occ = 0.0", "        elog = 0.0",
              "        for j in range(nb):", "            p = post[j * K + k]",
              "            occ += p", "            elog += p * max(lz[j * K + k], LOG_FLOOR)",
              "        la[1, k] += occ", "        la[2, k] += elog",
              "    if t0 == 0:", "        for k in range(K):", "            la[0, k] += post[k]"]
    for e, (n, off) in enumerate(zip(layout.n_stats, layout.offsets, strict=True)):
        scaled = "post[j * K + k] * w[t0 + j]" if layout.weighted[e] else "post[j * K + k]"

        def fill(pad: str, seen: str, scaled=scaled) -> list[str]:
            return [f"{pad}for j in range(nb):", f"{pad}    seen = {seen}",
                    f"{pad}    for k in range(K):",
                    f"{pad}        work[j * K + k] = {scaled} if seen else 0.0",
                    f"{pad}g = work"]

        if layout.weighted[e]:
            lines += fill("    ", f"dense or o{e}[t0 + j]")
        else:
            lines += ["    if dense:", "        g = post", "    else:",
                      *fill("        ", f"o{e}[t0 + j]")]
        lines += ["    for k in range(K):", "        occ = 0.0", "        for j in range(nb):",
                  "            occ += g[j * K + k]", f"        la[{3 + e}, k] += occ"]
        if n:  # emission 0 writes rows from 0: the accumulator itself, no view
            lines += [f"    ls{e} = ls" if off == 0 else f"    ls{e} = ls[{off}:{off + n}]",
                      "    for k in range(K):",
                      f"        _stats{e}(x{e}, t0, nb, s{e}, k, g, K, ls{e})"]
    lines.append("")
    return "\n".join(lines)


def _file_module(fn):
    """The module `fn` was generated in, if fb_modules loaded it from a file."""
    py_func = getattr(fn, "py_func", None)
    module = sys.modules.get(getattr(py_func, "__module__", None) or "")
    if module is None or not getattr(module, "_CACHE", False):
        return None
    return module


def _entries_for(functions: tuple, layout: Layout) -> fb_driver.Entries:
    """The passes instantiated for these functions ((logpdf, stats) per emission, stats
    None without statistics) and layout: once per process, and once per machine when every
    function comes from a cached generated module."""
    key = (functions, layout)
    found = _entries.get(key)
    if found is not None:
        return found
    with _lock:
        if key in _entries:
            return _entries[key]
        # (the reader's name, the family module's name, the function) of each one bound
        bound = [(f"_{name}{e}", name, fn) for e, pair in enumerate(functions)
                 for name, fn in zip(("logpdf", "stats"), pair, strict=True) if fn is not None]
        modules = [_file_module(fn) for _, _, fn in bound]
        lines = [f"LOG_FLOOR = {LOG_FLOOR!r}"]
        if all(m is not None and getattr(m, name, None) is fn
               for m, (_, name, fn) in zip(modules, bound, strict=True)):
            # cached modules: import their functions by name, keep ours beside them
            lines += [f"from {m.__name__} import {name} as {alias}"
                      for m, (alias, name, _) in zip(modules, bound, strict=True)]
            directory, namespace = Path(modules[0].__file__).parent, None
        else:
            directory, namespace = None, {alias: fn for alias, _, fn in bound}
        reader = "\n\n".join([*lines, _reader_source(layout), f"READER_JIT = {_JIT}\n"])
        found = _entries[key] = fb_driver.entries(reader, directory, namespace)
        return found


# --- public API ------------------------------------------------------------------------------


class FusedResult(NamedTuple):
    """What one fused pass returns for one emission (sums run over sequences i and steps
    t < length_i); `fused_passes` returns one per emission, the pass's shared sums the
    same objects in each.

    Attributes
    ----------
    log_z : (n,) float
        Log normaliser of each sequence (its log-likelihood under the tilted emission).
    expected : float
        ``sum_{i,t,k} q log e``, log e the tilted log emission the pass used (every
        emission's log-density plus the additive terms); terms with q = 0 count 0. Then the
        posterior's entropy is ``sum(log_z) - expected - sum_k first_k log p0_k - sum
        counts log A``.
    occupancy : (K,) float
        ``sum_{i,t} q[i, t, k]``.
    observed_occupancy : (K,) float
        The same over the emission's observed steps only, each weighted by w_t for a
        weighted emission (N_k of an observation family's penalty, W_k of a policy's).
    first : (K,) float
        ``sum_i q[i, 0, k]``.
    counts : (M, K, K) float or None
        Expected transition counts by matrix, as ``forward_backward_indexed`` returns them.
    stats : (n_stats, K, width) float
        ``stats[m, k, w] = sum over observed steps of q[i, t, k] h_m`` (times w_t for a
        weighted emission), as accumulated by the emission's statistics function.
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



@dataclass(frozen=True)
class FusedEmission:
    """One emission of a fused pass: its data, its generated functions and coefficients.

    Attributes
    ----------
    x : (n, T, width) or (n, T) float
        Its data; rows with a NaN entry are missing (no log-density, no statistics), and
        rows beyond each length are never read.
    logpdf : numba dispatcher
        ``logpdf(xs, t, coef, k) -> float``: the log-density of row t of xs (T, width) for
        state k (-inf marks an impossible state, but not every state of a step).
    coef : (D, width, K) float
        Per-state coefficients of `logpdf`; D must be what `logpdf` reads.
    stats : numba dispatcher, optional
        ``stats(xs, t0, nb, stat_coef, k, g, K, out)`` adding ``sum_j g[j K + k]
        h_m(xs[t0 + j])`` (j < nb, steps of weight 0 skipped) to out[m, :, k] (out is
        (n_stats, width, K)); required with n_stats > 0.
    stat_coef : (Ds, width, K) float, optional
        Per-state coefficients of `stats`; Ds must be what `stats` reads.
    n_stats : int
        Rows of `out` that `stats` writes.
    log_term : (K,) float, optional
        Added to the log-density of every observed step (a FAB factor ``-D_k / (2 N_k)``).
    observed : (n, T) bool, optional
        Steps the emission explains (default all); rows with NaN are excluded in any case.
    weighted : bool
        The step's weight w_t is the exponent of this emission (a policy): it enters the
        pass as ``w_t (log f + log_term)``, and its occupancy and statistics carry w_t.
    """

    x: np.ndarray
    logpdf: Callable
    coef: np.ndarray
    stats: Callable | None = None
    stat_coef: np.ndarray | None = None
    n_stats: int = 0
    log_term: np.ndarray | None = None
    observed: np.ndarray | None = None
    weighted: bool = False


class _Checked(NamedTuple):
    """One emission's arrays as the reader takes them."""

    x: np.ndarray  # (n, T, width)
    coef: np.ndarray
    stats: Callable | None
    stat_coef: np.ndarray
    n_stats: int
    log_term: np.ndarray  # (K,)
    observed: np.ndarray  # (n, T) bool: rows explained and present


def _checked(em: FusedEmission, K: int, n: int, T: int, where: str) -> _Checked:
    """`em`'s arrays checked against the pass's (n, T) and K; ValueError otherwise."""
    x = np.asarray(em.x, dtype=np.float64)
    if x.ndim == 2:
        x = x[..., None]
    if x.ndim != 3 or x.shape[:2] != (n, T):
        raise ValueError(f"{where}x needs shape ({n}, {T}, width), got {x.shape}")
    x = np.ascontiguousarray(x)
    width = x.shape[2]
    coef = np.ascontiguousarray(em.coef, dtype=np.float64)
    if coef.ndim != 3 or coef.shape[1:] != (width, K):
        raise ValueError(f"{where}coef needs shape (D, {width}, {K}), got {coef.shape}")
    n_stats = int(em.n_stats)
    if n_stats < 0:
        raise ValueError(f"{where}n_stats must be >= 0, got {n_stats}")
    stats = em.stats
    if n_stats > 0:
        if stats is None or em.stat_coef is None:
            raise ValueError(f"{where}n_stats > 0 needs the stats function and stat_coef")
        stat_coef = np.ascontiguousarray(em.stat_coef, dtype=np.float64)
        if stat_coef.ndim != 3 or stat_coef.shape[1:] != (width, K):
            raise ValueError(f"{where}stat_coef needs shape (Ds, {width}, {K}), got "
                             f"{stat_coef.shape}")
    else:
        stats, stat_coef = None, np.zeros((0, width, K))
    present = ~np.isnan(x).any(axis=-1)
    if em.observed is not None:
        observed = np.asarray(em.observed, dtype=bool)
        if observed.shape != (n, T):
            raise ValueError(f"{where}observed needs shape ({n}, {T}), got {observed.shape}")
        present &= observed
    return _Checked(x, coef, stats, stat_coef, n_stats,
                    _vector(em.log_term, K, f"{where}log_term"), np.ascontiguousarray(present))


def fused_passes(
    emissions: list[FusedEmission],
    lengths: np.ndarray,
    log_p0: np.ndarray,
    A: np.ndarray,
    index: np.ndarray | None = None,
    *,
    weights: np.ndarray | None = None,
    depart_term: np.ndarray | None = None,
    pair_counts: bool = True,
    return_q: bool = False,
) -> list[FusedResult]:
    """Scaled forward-backward with every emission evaluated, and its statistics taken,
    in the passes.

    The log emission of step t in state k is the sum over `emissions` of their log-density
    plus their `log_term` (times w_t for a weighted emission), plus `depart_term` on steps
    t < length - 1.

    Parameters
    ----------
    emissions : list of FusedEmission
        At least one.
    lengths : (n,) int
        Steps of each sequence, in [0, T]; a sequence of length 0 has log_z = 0.
    log_p0 : (K,) float
        Log initial distribution.
    A : (M, K, K) or (K, K) float
        Transition matrices, ``A[m, k', k] = p(s_t = k | s_{t-1} = k')``.
    index : (n, T) int or None
        Matrix of each step (column 0 unused), as for ``forward_backward_indexed``;
        ignored, and may be None, if M = 1.
    weights : (n, T) float, optional
        The step weights w_t; required when an emission is weighted.
    depart_term : (K,) float, optional
        Added to the log emission of every step t < length - 1, observed or not (the
        transition's FAB factor).
    pair_counts : bool
        Whether to accumulate the transition counts.
    return_q : bool
        Also return the posterior marginals (n, T, K); they then double as the alpha/beta
        store.

    Returns
    -------
    list of FusedResult
        One per emission: the pass's shared sums (log Z, sum q log e over all emissions,
        occupancy, first steps, counts, q, the same objects in each) and the emission's
        own observed occupancy and statistics (weighted by w_t for a weighted emission).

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
    if not emissions:
        raise ValueError("a fused pass needs at least one emission")
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    if log_p0.ndim != 1:
        raise ValueError(f"log_p0 needs shape (K,), got {log_p0.shape}")
    K = len(log_p0)
    shape = np.shape(emissions[0].x)
    if len(shape) not in (2, 3):
        raise ValueError(f"x needs shape (n, T, width), got {shape}")
    n, T = shape[:2]
    single = len(emissions) == 1
    checked = [_checked(em, K, n, T, "" if single else f"emission {e}: ")
               for e, em in enumerate(emissions)]
    lengths = fb_driver.checked_lengths(lengths, n, T)
    A, index = fb_driver.checked_transitions(A, index, lengths, K, n, T)
    dterm = _vector(depart_term, K, "depart_term")
    layout = Layout(tuple(bool(em.weighted) for em in emissions),
                    tuple(c.n_stats for c in checked))
    if any(layout.weighted):
        if weights is None:
            raise ValueError("a weighted emission needs the step weights")
        w = np.ascontiguousarray(weights, dtype=np.float64)
        if w.shape != (n, T):
            raise ValueError(f"weights need shape ({n}, {T}), got {w.shape}")
    else:
        w = np.zeros((n, 1))  # never read
    within = np.arange(T)[None, :] < lengths[:, None]
    dense = np.full(n, not dterm.any())
    for c in checked:
        dense &= ~(within & ~c.observed).any(axis=1)

    functions = tuple((em.logpdf, c.stats) for em, c in zip(emissions, checked, strict=True))
    entry = _entries_for(functions, layout)
    data = tuple(a for c in checked
                 for a in (c.x, c.observed, c.coef, c.log_term, c.stat_coef)) + (w, dense, dterm)
    width = max(c.x.shape[2] for c in checked)
    q = np.zeros((n, T, K)) if return_q else None
    log_z, outer, la, st = fb_driver.run(entry, data, np.exp(log_p0), A, index, lengths,
                                         bool(pair_counts), q,
                                         ((3 + len(emissions), K),
                                          (sum(layout.n_stats), width, K)))
    counts = A * outer if pair_counts else None
    expected = float(la[2].sum())
    out = []
    for e, (c, off) in enumerate(zip(checked, layout.offsets, strict=True)):
        rows = st[off:off + c.n_stats, : c.x.shape[2]]
        out.append(FusedResult(log_z=log_z, expected=expected, occupancy=la[1],
                               observed_occupancy=la[3 + e], first=la[0], counts=counts,
                               stats=np.ascontiguousarray(rows.transpose(0, 2, 1)),
                               q=q))
    return out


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
    """`fused_passes` on one unweighted emission (its fields as keywords, see
    `FusedEmission`): the pass of a hidden Markov model.

    Returns
    -------
    FusedResult
    """
    emission = FusedEmission(x, logpdf, coef, stats, stat_coef, n_stats, log_term, observed)
    return fused_passes([emission], lengths, log_p0, A, index, depart_term=depart_term,
                        pair_counts=pair_counts, return_q=return_q)[0]
