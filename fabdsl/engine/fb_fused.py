"""A generic fused E-step: emissions evaluated, and posteriors reduced, inside the passes.

:func:`fused_forward_backward` is the scaled forward-backward of
:mod:`fabdsl.engine.fb_compiled` (same four phases, threading modes and numerics: per-step
max shift, the TINY floor on the normaliser, the vectorised exponential) with two jitted
scalar functions as arguments instead of a precomputed (n, T, K) log-emission array:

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
family's sympy expressions). numba compiles the kernels once per pair of functions passed
(a dispatcher argument is part of the signature), so the calls are direct and LLVM
inlines them into the emission and posterior loops. What is returned are reductions: the
log normalisers, the expected log emission, occupancies, first-step posteriors, transition
counts and the statistics; the posterior q only on request. Besides the inputs, memory is
one (max length, K) alpha/beta store per thread.

Threads are used as in fb_compiled, and the results do not depend on thread scheduling:
each chunk of sequences (or each half of a split sequence) owns its accumulators, and they
are summed in chunk order after the parallel region. The chunking itself depends on the
number of numba threads, so runs with different thread counts agree to rounding only.
``fb_compiled.serial_only()`` (forked workers) is respected.

numba is imported, and the kernels wrapped, on the first call; nothing here is cached on
disk (a kernel specialised on generated functions could not be reused by another process).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from . import fb_compiled
from .fb_compiled import BLOCK, FLUSH, TINY

# q log e is summed with log e floored here: 0 where q = 0, also at log e = -inf (e = 0
# exactly there, so a positive q never meets the floor)
LOG_FLOOR = -1.7976931348623157e308
PARALLEL_MIN_WORK = fb_compiled.PARALLEL_MIN_WORK  # steps x K^2 below which threads cost more

prange = range  # rebound to numba.prange by _ensure_compiled
_exp_inplace = _neumaier = _flush = None  # fb_compiled's kernels, bound by _ensure_compiled


def _thread_id():
    """Rebound to numba.get_thread_id by _ensure_compiled."""
    return 0


def _no_stats(xs, t, cr, k, g, out):
    """The statistics function of a family without free parameters."""
    return


# the flags of fb_compiled's passes: reassociation and reciprocals (rounding only), never
# an assumption of finite values (-inf log-densities mark impossible states)
_FAST = {"fastmath": {"contract", "reassoc", "nsz", "arcp"}}
_JIT = {
    "_no_stats": {},
    "_emissions": _FAST,
    "_flush_all": {},
    "_forward_first": _FAST,
    "_backward_second": _FAST,
    "_forward_second": _FAST,
    "_backward_first": _FAST,
    "_scratch": {},
    "_chunk": {},
    "_chunks": {"parallel": True},
    "_split_role": {},
    "_split": {"parallel": True},
    "_split_serial": {},
}
_lock = threading.Lock()
_compiled = False


def _ensure_compiled() -> None:
    """Import numba and wrap the kernels in dispatchers (compilation itself is lazy)."""
    global _compiled
    if _compiled:
        return
    with _lock:
        if _compiled:
            return
        fb_compiled._ensure_compiled()  # raises ImportError without numba
        import numba

        g = globals()
        g["prange"] = numba.prange
        g["_thread_id"] = numba.get_thread_id
        for name in ("_exp_inplace", "_neumaier", "_flush"):
            g[name] = getattr(fb_compiled, name)
        for name, options in _JIT.items():
            g[name] = numba.njit(nogil=True, **options)(g[name])
        _compiled = True


# --- kernels (plain Python until _ensure_compiled wraps them) -----------------------------
#
# Per sequence: xs (T, width) data, obs (T,) observed steps, dense: every step observed
# and no depart term (the common case, without a branch per step), L its length. coef (D, w, K)
# and scoef (Ds, w, K) are the functions' per-state coefficients; oterm (K,) is added to
# the log-density of observed steps, dterm (K,) to every step t < L - 1. Scratch: z, lz
# (BLOCK K: exp(log e - shift) and log e), bits, shift (BLOCK), vec (6, K). Short-range
# accumulators, flushed every FLUSH steps: lo (M, K, K) pairs (times A at the end), la
# (4, K) rows first-step posteriors, occupancy of observed steps, of the other steps (kept
# apart: one sum per state and step where all are observed), sum q log e per state;
# ls (n_stats, width, K) the statistics. `keep`: posteriors are also written to store[t]
# (then store is the output q of the sequence).


def _emissions(logpdf, xs, obs, dense, coef, oterm, dterm, L, t0, nb, z, lz, bits, shift):
    """lz[j K + k] = log e[t0 + j, k]; z = exp(lz - shift[j]), shift the step's largest.

    The shift keeps the largest emission of every step at 1, so they cannot all underflow.
    """
    K = coef.shape[2]
    for j in range(nb):
        t = t0 + j
        base = j * K
        if dense:
            for k in range(K):
                lz[base + k] = logpdf(xs, t, coef, k) + oterm[k]
        else:
            if obs[t]:
                for k in range(K):
                    lz[base + k] = logpdf(xs, t, coef, k) + oterm[k]
            else:
                for k in range(K):
                    lz[base + k] = 0.0
            if t < L - 1:
                for k in range(K):
                    lz[base + k] += dterm[k]
        top = -np.inf
        for k in range(K):
            top = max(top, lz[base + k])
        shift[j] = top
        for k in range(K):
            z[base + k] = lz[base + k] - top
    _exp_inplace(z, bits, nb * K)


def _flush_all(lo, outer, la, ltot, ls, stot):
    _flush(lo, outer)
    _flush(la, ltot)
    _flush(ls, stot)


def _forward_first(m, logpdf, xs, obs, dense, coef, oterm, dterm, L, p0, AT, row, store, carry,
                   z, lz, bits, shift, vec):
    """Forward over steps [0, m): store[t] = alpha_t (sums to 1), carry[0] = alpha_{m-1}.

    Returns the sum of the steps' log normalisers (shifts included); see fb_compiled.
    """
    K = coef.shape[2]
    M = AT.shape[0]
    b = vec[0]
    inv = 1.0
    total = 0.0
    comp = 0.0
    for t0 in range(0, m, BLOCK):
        nb = min(BLOCK, m - t0)
        _emissions(logpdf, xs, obs, dense, coef, oterm, dterm, L, t0, nb, z, lz, bits, shift)
        for j in range(nb):
            t = t0 + j
            if t == 0:
                for k in range(K):
                    b[k] = p0[k]
            else:
                mt = row[t] if M > 1 else 0
                for k in range(K):
                    acc = 0.0
                    for i in range(K):
                        acc += store[t - 1, i] * AT[mt, k, i]
                    b[k] = acc
                for k in range(K):
                    store[t - 1, k] *= inv
            c = 0.0
            for k in range(K):
                a = b[k] * (z[j * K + k] * inv)
                store[t, k] = a
                c += a
            c = max(c, TINY)
            inv = 1.0 / c
            total, comp = _neumaier(total, comp, shift[j] + math.log(c))
    for k in range(K):
        store[m - 1, k] *= inv
        carry[0, k] = store[m - 1, k]
    return total + comp


def _backward_second(m, L, logpdf, xs, obs, dense, coef, oterm, dterm, A, row, store, carry, z, lz,
                     bits, shift, vec):
    """Backward over steps [m, L): store[t] = beta_t (rescaled to sum 1), carry[1] =
    beta_{m-1}."""
    K = coef.shape[2]
    M = A.shape[0]
    w = vec[1]
    beta = vec[2]
    for k in range(K):
        beta[k] = 1.0
    end = L
    while end > m:
        t0 = max(m, end - BLOCK)
        nb = end - t0
        _emissions(logpdf, xs, obs, dense, coef, oterm, dterm, L, t0, nb, z, lz, bits, shift)
        for j in range(nb - 1, -1, -1):
            t = t0 + j
            mt = row[t] if M > 1 else 0
            for k in range(K):
                store[t, k] = beta[k]
                w[k] = z[j * K + k] * beta[k]
            total = 0.0
            for i in range(K):
                acc = 0.0
                for k in range(K):
                    acc += A[mt, i, k] * w[k]
                beta[i] = acc
                total += acc
            r = 1.0 / max(total, TINY)
            for i in range(K):
                beta[i] *= r
        end = t0
    for k in range(K):
        carry[1, k] = beta[k]


def _forward_second(m, L, logpdf, stats, xs, obs, dense, coef, oterm, dterm, scoef, AT, row, keep,
                    store, carry, pairs, outer, ltot, stot, z, lz, bits, shift, vec, lo, la,
                    ls):
    """Forward over steps [m, L) from carry[0] = alpha_{m-1}, with their posteriors.

    beta_t is store[t]. With pred = alpha_{t-1} A and w = e_t * beta_t: gamma_t =
    pred * w / Z and xi_t = alpha_{t-1} (x) w * A / Z, Z = pred . w. Returns the sum of
    the steps' log normalisers.
    """
    K = coef.shape[2]
    M = AT.shape[0]
    pred = vec[0]
    w = vec[1]
    ap = vec[3]
    an = vec[4]
    g = vec[5]
    for k in range(K):
        ap[k] = carry[0, k]
    inv = 1.0
    total = 0.0
    comp = 0.0
    since = 0
    for t0 in range(m, L, BLOCK):
        nb = min(BLOCK, L - t0)
        _emissions(logpdf, xs, obs, dense, coef, oterm, dterm, L, t0, nb, z, lz, bits, shift)
        for j in range(nb):
            t = t0 + j
            mt = row[t] if M > 1 else 0
            for k in range(K):
                acc = 0.0
                for i in range(K):
                    acc += ap[i] * AT[mt, k, i]
                pred[k] = acc * inv
            for k in range(K):
                an[k] = ap[k] * inv
            c = 0.0
            norm = 0.0
            for k in range(K):
                e = z[j * K + k]
                a = pred[k] * e
                ap[k] = a
                c += a
                w[k] = e * store[t, k]
                g[k] = pred[k] * w[k]
                norm += g[k]
            ig = 1.0 / max(norm, TINY)
            # the posterior g * ig, reduced; written out here, not in a helper: as a jitted
            # helper called per step it was not inlined, and this pass took twice as long;
            # inlined by numba (inline="always"), 10-15 % longer (1 x 10^6, one thread)
            base = j * K
            if dense or obs[t]:
                for k in range(K):
                    gk = g[k] * ig
                    la[1, k] += gk
                    la[3, k] += gk * max(lz[base + k], LOG_FLOOR)
                    stats(xs, t, scoef, k, gk, ls)
            else:
                for k in range(K):
                    gk = g[k] * ig
                    la[2, k] += gk
                    la[3, k] += gk * max(lz[base + k], LOG_FLOOR)
            if t == 0:
                for k in range(K):
                    la[0, k] += g[k] * ig
            if keep:
                for k in range(K):
                    store[t, k] = g[k] * ig
            if pairs:
                for i in range(K):
                    ai = an[i] * ig
                    for k in range(K):
                        lo[mt, i, k] += ai * w[k]
            c = max(c, TINY)
            inv = 1.0 / c
            total, comp = _neumaier(total, comp, shift[j] + math.log(c))
            since += 1
            if since == FLUSH:
                _flush_all(lo, outer, la, ltot, ls, stot)
                since = 0
    _flush_all(lo, outer, la, ltot, ls, stot)
    return total + comp


def _backward_first(m, L, logpdf, stats, xs, obs, dense, coef, oterm, dterm, scoef, A, row, keep,
                    store, carry, pairs, outer, ltot, stot, z, lz, bits, shift, vec, lo, la,
                    ls):
    """Backward over steps m - 1 .. 0 from carry[1] = beta_{m-1}, with their posteriors.

    alpha_t is store[t]. gamma_t = alpha_t * beta_t normalised; for t >= 1, with
    w = e_t * beta_t and b' = A w: xi_t = alpha_{t-1} (x) w * A / Z where
    Z = alpha_{t-1} . b', and beta_{t-1} = b' rescaled to sum 1.
    """
    K = coef.shape[2]
    M = A.shape[0]
    w = vec[1]
    beta = vec[2]
    bp = vec[4]
    g = vec[5]
    for k in range(K):
        beta[k] = carry[1, k]
    since = 0
    end = m
    while end > 0:
        t0 = max(0, end - BLOCK)
        nb = end - t0
        _emissions(logpdf, xs, obs, dense, coef, oterm, dterm, L, t0, nb, z, lz, bits, shift)
        for j in range(nb - 1, -1, -1):
            t = t0 + j
            norm = 0.0
            for k in range(K):
                g[k] = store[t, k] * beta[k]
                norm += g[k]
            ig = 1.0 / max(norm, TINY)
            if t >= 1:
                mt = row[t] if M > 1 else 0
                for k in range(K):
                    w[k] = z[j * K + k] * beta[k]
                total = 0.0
                pair_norm = 0.0
                for i in range(K):
                    acc = 0.0
                    for k in range(K):
                        acc += A[mt, i, k] * w[k]
                    bp[i] = acc
                    total += acc
                    pair_norm += store[t - 1, i] * acc
                if pairs:
                    iz = 1.0 / max(pair_norm, TINY)
                    for i in range(K):
                        ai = store[t - 1, i] * iz
                        for k in range(K):
                            lo[mt, i, k] += ai * w[k]
                r = 1.0 / max(total, TINY)
                for i in range(K):
                    beta[i] = bp[i] * r
            # the posterior g * ig, reduced; written out here, not in a helper: as a jitted
            # helper called per step it was not inlined, and this pass took twice as long;
            # inlined by numba (inline="always"), 10-15 % longer (1 x 10^6, one thread)
            base = j * K
            if dense or obs[t]:
                for k in range(K):
                    gk = g[k] * ig
                    la[1, k] += gk
                    la[3, k] += gk * max(lz[base + k], LOG_FLOOR)
                    stats(xs, t, scoef, k, gk, ls)
            else:
                for k in range(K):
                    gk = g[k] * ig
                    la[2, k] += gk
                    la[3, k] += gk * max(lz[base + k], LOG_FLOOR)
            if t == 0:
                for k in range(K):
                    la[0, k] += g[k] * ig
            if keep:
                for k in range(K):
                    store[t, k] = g[k] * ig
            since += 1
            if since == FLUSH:
                _flush_all(lo, outer, la, ltot, ls, stot)
                since = 0
        end = t0
    _flush_all(lo, outer, la, ltot, ls, stot)


def _scratch(K, M, n_stats, width):
    """One thread's working arrays: exponentials and log-densities of a block (z, lz,
    bits, shift), vectors, and the short-range pair, moment and statistic accumulators."""
    return (np.empty(BLOCK * K), np.empty(BLOCK * K), np.empty(BLOCK * K, dtype=np.int64),
            np.empty(BLOCK), np.empty((6, K)), np.zeros((M, K, K)), np.zeros((4, K)),
            np.zeros((n_stats, width, K)))


def _chunk(c, slot, starts, logpdf, stats, x, obs, dense_seq, coef, oterm, dterm, scoef, p0, A, AT,
           index, lengths, pairs, keep, q, scratch, outer, ltot, stot, log_z):
    """The sequences of chunk c in turn on one thread, into outer[c], ltot[c], stot[c].

    Each runs the phases with m = L: the plain forward pass, then the backward pass with
    the posteriors. The alpha store is q[i] when q is kept, else scratch[slot], one per
    thread.
    """
    K = coef.shape[2]
    M = A.shape[0]
    z, lz, bits, shift, vec, lo, la, ls = _scratch(K, M, stot.shape[1], stot.shape[2])
    carry = np.empty((2, K))
    for i in range(starts[c], starts[c + 1]):
        L = lengths[i]
        if L == 0:
            log_z[i] = 0.0
            continue
        xs = x[i]
        ob = obs[i]
        dense = dense_seq[i]
        row = index[i] if M > 1 else index[0]
        store = q[i] if keep else scratch[slot]
        log_z[i] = _forward_first(L, logpdf, xs, ob, dense, coef, oterm, dterm, L, p0, AT, row,
                                  store, carry, z, lz, bits, shift, vec)
        _backward_second(L, L, logpdf, xs, ob, dense, coef, oterm, dterm, A, row, store, carry, z,
                         lz, bits, shift, vec)
        _backward_first(L, L, logpdf, stats, xs, ob, dense, coef, oterm, dterm, scoef, A, row, keep,
                        store, carry, pairs, outer[c], ltot[c], stot[c], z, lz, bits, shift,
                        vec, lo, la, ls)


def _chunks(starts, logpdf, stats, x, obs, dense_seq, coef, oterm, dterm, scoef, p0, A, AT, index,
            lengths, pairs, keep, q, scratch, outer, ltot, stot, log_z):
    """All chunks, in parallel (chunks own their outputs: no races, no atomics)."""
    for c in prange(len(starts) - 1):
        _chunk(c, _thread_id(), starts, logpdf, stats, x, obs, dense_seq, coef, oterm, dterm,
               scoef, p0, A, AT, index, lengths, pairs, keep, q, scratch, outer, ltot, stot,
               log_z)


def _split_role(role, phase, m, L, logpdf, stats, xs, ob, dense, coef, oterm, dterm, scoef, p0,
                A, AT, row, pairs, keep, store, carry, outer, ltot, stot, part):
    """Role `role` of phase `phase` of a split sequence (see `_split`)."""
    K = coef.shape[2]
    M = A.shape[0]
    z, lz, bits, shift, vec, lo, la, ls = _scratch(K, M, stot.shape[1], stot.shape[2])
    if phase == 0 and role == 0:
        part[0] = _forward_first(m, logpdf, xs, ob, dense, coef, oterm, dterm, L, p0, AT, row,
                                 store, carry, z, lz, bits, shift, vec)
    elif phase == 0:
        _backward_second(m, L, logpdf, xs, ob, dense, coef, oterm, dterm, A, row, store,
                         carry, z, lz, bits, shift, vec)
    elif role == 0:
        part[1] = _forward_second(m, L, logpdf, stats, xs, ob, dense, coef, oterm, dterm, scoef,
                                  AT, row, keep, store, carry, pairs, outer[0], ltot[0],
                                  stot[0], z, lz, bits, shift, vec, lo, la, ls)
    else:
        _backward_first(m, L, logpdf, stats, xs, ob, dense, coef, oterm, dterm, scoef, A, row,
                        keep, store, carry, pairs, outer[1], ltot[1], stot[1], z, lz, bits,
                        shift, vec, lo, la, ls)


def _split(phase, m, L, logpdf, stats, xs, ob, dense, coef, oterm, dterm, scoef, p0, A, AT, row,
           pairs, keep, store, carry, outer, ltot, stot, part):
    """One of the two parallel regions of a split sequence: forward on role 0, backward on 1.

    Phase 0 runs the halves' plain recursions (store rows [0, m) get alpha, [m, L) beta);
    phase 1 the other halves with the posteriors. The roles touch disjoint rows of store
    and their own slot of outer, ltot, stot and part; carry passes the boundary vectors.
    """
    for role in prange(2):
        _split_role(role, phase, m, L, logpdf, stats, xs, ob, dense, coef, oterm, dterm, scoef,
                    p0, A, AT, row, pairs, keep, store, carry, outer, ltot, stot, part)


def _split_serial(phase, m, L, logpdf, stats, xs, ob, dense, coef, oterm, dterm, scoef, p0, A,
                  AT, row, pairs, keep, store, carry, outer, ltot, stot, part):
    """`_split` on the calling thread: role 0, then role 1, with the same arithmetic."""
    for role in range(2):
        _split_role(role, phase, m, L, logpdf, stats, xs, ob, dense, coef, oterm, dterm, scoef,
                    p0, A, AT, row, pairs, keep, store, carry, outer, ltot, stot, part)


# --- driver ---------------------------------------------------------------------------------


def _run(logpdf, stats, x, obs, dense_seq, coef, oterm, dterm, scoef, n_stats, p0, A, index,
         lengths, pairs, keep):
    """Choose serial, chunked or split mode and run it.

    Returns (log_z (n,), outer (M, K, K), la (4, K), stats (n_stats, width, K), q).
    """
    import numba

    n, T, width = x.shape
    K = coef.shape[2]
    M = A.shape[0]
    AT = np.ascontiguousarray(A.transpose(0, 2, 1))
    threads = numba.get_num_threads()
    work = int(lengths.sum()) * K * K
    log_z = np.zeros(n)
    q = np.zeros((n, T, K)) if keep else np.zeros((1, 1, K))
    t_store = max(1, int(lengths.max()) if n else 1)
    parallel = (not fb_compiled._SERIAL_ONLY and threads >= 2
                and work >= PARALLEL_MIN_WORK)
    if n == 1 and work >= PARALLEL_MIN_WORK:  # as in fb_compiled: chosen by the data
        split = _split if parallel else _split_serial
        scratch = None if keep else np.empty((t_store, K))
        outer = np.zeros((2, M, K, K))
        ltot = np.zeros((2, 4, K))
        stot = np.zeros((2, n_stats, width, K))
        carry = np.empty((2, K))
        part = np.zeros(2)
        for i in range(n):
            L = int(lengths[i])
            if L == 0:
                continue
            m = max(1, L // 2)
            row = index[i] if M > 1 else index[0]
            store = q[i] if keep else scratch
            for phase in (0, 1):
                split(phase, m, L, logpdf, stats, x[i], obs[i], bool(dense_seq[i]), coef, oterm,
                      dterm, scoef, p0, A, AT, row, pairs, keep, store, carry, outer, ltot,
                      stot, part)
            log_z[i] = part.sum()
        return log_z, outer.sum(axis=0), ltot.sum(axis=0), stot.sum(axis=0), q

    starts = fb_compiled._chunk_starts(lengths, fb_compiled.chunk_count(work))
    n_chunks = len(starts) - 1
    threaded = parallel and n_chunks > 1
    slots = threads if threaded else 1
    scratch = np.empty((1, 1, K)) if keep else np.empty((slots, t_store, K))
    outer = np.zeros((n_chunks, M, K, K))
    ltot = np.zeros((n_chunks, 4, K))
    stot = np.zeros((n_chunks, n_stats, width, K))
    args = (starts, logpdf, stats, x, obs, dense_seq, coef, oterm, dterm, scoef, p0, A, AT, index,
            lengths, pairs, keep, q, scratch, outer, ltot, stot, log_z)
    if not threaded:
        for c in range(n_chunks):
            _chunk(c, 0, *args)
    else:
        # chunks handed out one at a time, as in fb_compiled (a busy core slows one thread)
        previous = numba.set_parallel_chunksize(1)
        try:
            _chunks(*args)
        finally:
            numba.set_parallel_chunksize(previous)
    # chunk order, not thread order: the sums do not depend on the scheduling
    return log_z, outer.sum(axis=0), ltot.sum(axis=0), stot.sum(axis=0), q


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
    :func:`fabdsl.compiler.fused.fused_functions` and its ``fused_estep`` match them.
    """
    _ensure_compiled()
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
    A = np.asarray(A, dtype=np.float64)
    if A.ndim == 2:
        A = A[None]
    if A.ndim != 3 or A.shape[1:] != (K, K) or A.shape[0] < 1:
        raise ValueError(f"transition matrices need shape (M, {K}, {K}), got {A.shape}")
    A = np.ascontiguousarray(A)
    M = A.shape[0]
    lengths = fb_compiled._checked_lengths(lengths, n, T)
    if M > 1:
        if index is None:
            raise ValueError(f"index is needed with {M} transition matrices")
        index = np.ascontiguousarray(index, dtype=np.int64)
        if index.shape != (n, T):
            raise ValueError(f"index needs shape ({n}, {T}), got {index.shape}")
        used = (np.arange(T)[None, :] < lengths[:, None]) & (np.arange(T) >= 1)[None, :]
        if used.any() and (index[used].min() < 0 or index[used].max() >= M):
            raise ValueError(f"index values must lie in [0, {M}) on steps 1 .. length - 1")
    else:
        index = np.zeros((1, 1), dtype=np.int64)  # never read with M = 1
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
        stats = _no_stats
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

    log_z, outer, la, st, q = _run(logpdf, stats, x, obs, dense_seq, coef, oterm, dterm,
                                   stat_coef, n_stats, np.exp(log_p0), A, index, lengths,
                                   bool(pair_counts), bool(return_q))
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
