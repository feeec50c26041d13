"""Compiled (numba) scaled forward-backward kernels; numba is optional.

Two entry points, both looping over steps in compiled code:

- :func:`forward_backward_indexed`: the generic E-step for a stack of tabular transition
  matrices selected per step by an index (one shared matrix, or one per previous discrete
  action). Same inputs and results as :func:`fabdsl.engine.forward_backward.forward_backward`
  with the expected transition counts reduced in the kernel.
- :func:`gaussian_em_stats`: a fused E-step for a 1-D Gaussian HMM that evaluates the
  emission densities inside the passes and returns only the M-step's sufficient statistics.
  On long sequences a forward-backward is bound by memory traffic and per-value overheads
  (libm calls), not by the K^2 arithmetic: not writing (n, T, K) emission or posterior
  arrays, and exponentials vectorised over blocks of steps, are what make it fast.

How the work is spread over threads:

- many sequences: contiguous chunks of sequences handed to the threads one at a time, each
  chunk with its own accumulators (no atomics; a numpy sum over chunks at the end), each
  thread with its own alpha store;
- fewer sequences than threads (one long sequence): each sequence is split at m = L / 2. In
  a first parallel region one thread runs the forward recursion over [0, m) storing alpha
  while another runs the backward recursion over [m, L) storing beta; in a second region
  the first continues forward over [m, L) and the second backward over [0, m), each
  forming the posteriors of its half from the stored other recursion. Two cores, the same
  single (T, K) array as a plain forward-backward, about half the time (1.9x measured);
- small problems run on the calling thread: a parallel region costs a scheduler time
  slice whenever another process holds a core.

One thread running the four phases in turn with m = L is the classic scaled
forward-backward, which is what the chunked and serial modes do.

numba is imported, and the kernels compiled (``cache=True``, so once per machine), on the
first call, never at import: importing this module is free and fabdsl works without numba.
Check :func:`available` before calling; the pure-numpy forward-backward is the fallback.
The kernels below are plain Python until ``_ensure_compiled`` rebinds the module globals
to numba dispatchers (numba resolves calls between jitted functions, and ``prange``,
through the module globals at compile time, so the rebinding comes first).
"""

from __future__ import annotations

import math
import threading
from functools import cache, lru_cache

import numpy as np

TINY = 1e-300  # same floor on the per-step normaliser as forward_backward.py
FLUSH = 512  # steps summed into local accumulators before they are added to the totals
BLOCK = 256  # steps whose exponentials are taken together (2 x 16 KiB scratch at K = 8)
# Chunks of sequences: about CHUNK_WORK steps x K^2 each, at most MAX_CHUNKS. Their number
# depends on the data alone, never on the threads, and their sums are added in chunk
# order: one thread (a `jobs` worker) and two give the same bits. Handed out one at a
# time, so unequal lengths and a busy core balance.
CHUNK_WORK = 2**16
MAX_CHUNKS = 64
# steps x K^2 from which threads pay (measured: 400 x 30 at K = 8, 2.1 ms serial, 1.4 ms
# on two threads; 100 x 30, 0.55 and 0.38 ms)
PARALLEL_MIN_WORK = 2**17
_SERIAL_ONLY = False  # set in forked workers, see `serial_only`

# exp(v) = 2^k exp(r), k = round(v / ln 2), |r| <= ln(2) / 2, exp(r) by its Taylor polynomial
# of degree 12 (truncation below 2e-16; measured error under 1.5 ulp). Written so that LLVM
# vectorises it over a block: math.exp is a libm call per value (5-20 ns), which was half
# of the fused pass at K = 8; this runs at about 2 ns per value.
LOG2E = 1.4426950408889634
LN2_HI = 6.93147180369123816490e-01  # ln 2 split in two so k * LN2_HI is exact
LN2_LO = 1.90821492927058770002e-10
EXP_MIN = -708.0  # below: set to 0 (2^k would leave the normal range; exp < 3.4e-308)
EXP_MAX = 709.0  # above: overflow; arguments here are at most 0
C2, C3, C4, C5, C6, C7 = 1 / 2, 1 / 6, 1 / 24, 1 / 120, 1 / 720, 1 / 5040
C8, C9, C10, C11, C12 = 1 / 40320, 1 / 362880, 1 / 3628800, 1 / 39916800, 1 / 479001600

prange = range  # rebound to numba.prange by _ensure_compiled


def _thread_id():
    """Rebound to numba.get_thread_id by _ensure_compiled."""
    return 0


# numba options of each kernel, callees first. "contract" lets the polynomial use fused
# multiply-adds; the recursions may also reassociate sums and use reciprocals (rounding
# only), but not assume finite values: -inf log-emissions (impossible states) must work.
# _neumaier must keep strict semantics (reassociation would cancel its compensation); LLVM
# inlines it with its own flags.
_FAST = {"fastmath": {"contract", "reassoc", "nsz", "arcp"}}
_JIT = {
    "_exp_inplace": {"fastmath": {"contract"}},
    "_neumaier": {},
    "_flush": {},
    "_emissions": _FAST,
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


@cache
def serial_only() -> None:
    """Never start numba's threads in this process: a forked worker (``jobs``) inherits
    the parent's thread pool state, which threading layers such as OpenMP do not survive;
    the workers are the parallelism there."""
    global _SERIAL_ONLY
    _SERIAL_ONLY = True


def available() -> bool:
    """Whether numba can be imported, so the compiled kernels can be used.

    Returns
    -------
    bool
        True if ``import numba`` succeeds (it is attempted once and remembered).
    """
    try:
        import numba  # noqa: F401
    except Exception:  # a broken install (e.g. numpy too new for it) counts as absent
        return False
    return True


def _ensure_compiled() -> None:
    """Import numba and wrap the kernels in dispatchers (compilation itself is lazy)."""
    global _compiled
    if _compiled:
        return
    with _lock:
        if _compiled:
            return
        if not available():
            raise ImportError(
                "fabdsl's compiled forward-backward needs numba (pip install numba); "
                "use fabdsl.engine.forward_backward.forward_backward without it"
            )
        import numba

        g = globals()
        g["prange"] = numba.prange
        g["_thread_id"] = numba.get_thread_id
        for name, options in _JIT.items():
            g[name] = numba.njit(cache=True, nogil=True, **options)(g[name])
        _compiled = True


# --- kernels (plain Python until _ensure_compiled wraps them) -----------------------------
#
# Shared arguments: `gauss` selects the emission (1-D Normal from xs, mu, h = 1 / (2 sd^2),
# cst = -log(sd sqrt(2 pi)); or the log_e rows `le`) and what happens to each posterior
# (moments into `ls`, or written to store[t]: then `store` is the output q). `row` is the
# sequence's index row (matrix m of step t is row[t]; unused when M = 1). Scratch: z, bits
# (BLOCK K), shift (BLOCK), vec (6, K); lo (M, K, K) and ls (4, K) are short-range
# accumulators flushed into outer (M, K, K) and stats (4, K): rows of stats are the start
# posteriors, sum q, sum q x, sum q x^2. outer holds sum_t alpha[t-1, k'] b[t, k] / Z_t
# per matrix; the caller multiplies by A (one multiply per pair and step saved).


def _exp_inplace(z, bits, n):
    """z[:n] = exp(z[:n]); bits is int64 scratch of the same size."""
    scale = bits.view(np.float64)
    for j in range(n):
        v = min(max(z[j], EXP_MIN), EXP_MAX)
        k = math.floor(v * LOG2E + 0.5)
        r = (v - k * LN2_HI) - k * LN2_LO
        p = C12 * r + C11
        p = p * r + C10
        p = p * r + C9
        p = p * r + C8
        p = p * r + C7
        p = p * r + C6
        p = p * r + C5
        p = p * r + C4
        p = p * r + C3
        p = p * r + C2
        p = p * r + 1.0
        p = p * r + 1.0
        bits[j] = (np.int64(k) + 1023) << 52  # the bit pattern of 2^k
        z[j] = p if z[j] >= EXP_MIN else 0.0
    for j in range(n):
        z[j] *= scale[j]


def _neumaier(total, comp, v):
    """One step of Neumaier's compensated sum: (total, compensation) + v."""
    tmp = total + v
    if abs(total) >= abs(v):
        comp += (total - tmp) + v
    else:
        comp += (v - tmp) + total
    return tmp, comp


def _flush(local, total):
    """total += local; local = 0 (two-level summation keeps long sums accurate)."""
    flat_l = local.reshape(-1)
    flat_t = total.reshape(-1)
    for k in range(flat_l.size):
        flat_t[k] += flat_l[k]
        flat_l[k] = 0.0


def _emissions(gauss, le, xs, mu, h, cst, t0, nb, z, bits, shift):
    """z[j K + k] = exp(log e[t0 + j, k] - shift[j]), shift[j] the step's largest log e.

    The shift keeps the largest emission of every step at 1, so they cannot all underflow.
    """
    K = mu.shape[0]
    for j in range(nb):
        t = t0 + j
        top = -np.inf
        if gauss:
            xt = xs[t]
            for k in range(K):
                d = xt - mu[k]
                v = cst[k] - h[k] * d * d
                z[j * K + k] = v
                top = max(top, v)
        else:
            for k in range(K):
                v = le[t, k]
                z[j * K + k] = v
                top = max(top, v)
        shift[j] = top
        for k in range(K):
            z[j * K + k] -= top
    _exp_inplace(z, bits, nb * K)


def _forward_first(m, gauss, le, xs, mu, h, cst, p0, AT, row, store, carry, z, bits, shift,
                   vec):
    """Forward over steps [0, m): store[t] = alpha_t (sums to 1), carry[0] = alpha_{m-1}.

    Returns the sum of the steps' log normalisers (shifts included). alpha_{t-1} stays
    unnormalised until step t's product with AT (A transposed: a contiguous dot product
    per state) is formed, which takes the division off the step-to-step dependency chain.
    """
    K = mu.shape[0]
    M = AT.shape[0]
    b = vec[0]
    inv = 1.0
    total = 0.0
    comp = 0.0
    for t0 in range(0, m, BLOCK):
        nb = min(BLOCK, m - t0)
        _emissions(gauss, le, xs, mu, h, cst, t0, nb, z, bits, shift)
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


def _backward_second(m, L, gauss, le, xs, mu, h, cst, A, row, store, carry, z, bits, shift,
                     vec):
    """Backward over steps [m, L): store[t] = beta_t, carry[1] = beta_{m-1}.

    Each beta is rescaled to sum 1: any scale will do, the posteriors formed from it are
    normalised step by step.
    """
    K = mu.shape[0]
    M = A.shape[0]
    w = vec[1]
    beta = vec[2]
    for k in range(K):
        beta[k] = 1.0
    end = L
    while end > m:
        t0 = max(m, end - BLOCK)
        nb = end - t0
        _emissions(gauss, le, xs, mu, h, cst, t0, nb, z, bits, shift)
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


def _forward_second(m, L, gauss, le, xs, mu, h, cst, AT, row, store, carry, pairs, outer,
                    stats, z, bits, shift, vec, lo, ls):
    """Forward over steps [m, L) from carry[0] = alpha_{m-1}, with their posteriors.

    beta_t is store[t] (from _backward_second). With pred = alpha_{t-1} A and
    w = e_t * beta_t: gamma_t = pred * w / Z and xi_t = alpha_{t-1} (x) w * A / Z, where
    Z = pred . w. Returns the sum of the steps' log normalisers.
    """
    K = mu.shape[0]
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
        _emissions(gauss, le, xs, mu, h, cst, t0, nb, z, bits, shift)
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
                norm += pred[k] * w[k]
            iz = 1.0 / max(norm, TINY)
            for k in range(K):
                g[k] = pred[k] * w[k] * iz
            if gauss:
                xt = xs[t]
                for k in range(K):
                    ls[1, k] += g[k]
                    ls[2, k] += g[k] * xt
                    ls[3, k] += g[k] * xt * xt
            else:
                for k in range(K):
                    store[t, k] = g[k]
            if pairs:
                for i in range(K):
                    ai = an[i] * iz
                    for k in range(K):
                        lo[mt, i, k] += ai * w[k]
            c = max(c, TINY)
            inv = 1.0 / c
            total, comp = _neumaier(total, comp, shift[j] + math.log(c))
            since += 1
            if since == FLUSH:
                _flush(lo, outer)
                _flush(ls, stats)
                since = 0
    _flush(lo, outer)
    _flush(ls, stats)
    return total + comp


def _backward_first(m, gauss, le, xs, mu, h, cst, A, row, store, carry, pairs, outer, stats,
                    z, bits, shift, vec, lo, ls):
    """Backward over steps m - 1 .. 0 from carry[1] = beta_{m-1}, with their posteriors.

    alpha_t is store[t] (from _forward_first). gamma_t = alpha_t * beta_t normalised; for
    t >= 1, with w = e_t * beta_t and b' = A w: xi_t = alpha_{t-1} (x) w * A / Z where
    Z = alpha_{t-1} . b', and beta_{t-1} = b' rescaled to sum 1.
    """
    K = mu.shape[0]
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
        _emissions(gauss, le, xs, mu, h, cst, t0, nb, z, bits, shift)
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
            if gauss:
                xt = xs[t]
                for k in range(K):
                    gk = g[k] * ig
                    ls[1, k] += gk
                    ls[2, k] += gk * xt
                    ls[3, k] += gk * xt * xt
                    if t == 0:
                        ls[0, k] += gk
            else:
                for k in range(K):
                    store[t, k] = g[k] * ig
            since += 1
            if since == FLUSH:
                _flush(lo, outer)
                _flush(ls, stats)
                since = 0
        end = t0
    _flush(lo, outer)
    _flush(ls, stats)


def _scratch(K, M):
    """One thread's working arrays: exponentials (z, bits, shift), vectors, and the
    short-range pair and moment accumulators."""
    return (np.empty(BLOCK * K), np.empty(BLOCK * K, dtype=np.int64), np.empty(BLOCK),
            np.empty((6, K)), np.zeros((M, K, K)), np.zeros((4, K)))


def _chunk(c, slot, starts, gauss, log_e, x, mu, h, cst, p0, A, AT, index, lengths, pairs,
           q, scratch, outer, stats, log_z):
    """The sequences of chunk c in turn on one thread, into outer[c], stats[c], log_z.

    Each runs the four phases with m = L: the plain forward pass, then the backward pass.
    The Gaussian kernel's alpha store is scratch[slot], one per thread (not per chunk: there
    are several chunks per thread, and the store is the one array of length T).
    """
    K = mu.shape[0]
    M = A.shape[0]
    z, bits, shift, vec, lo, ls = _scratch(K, M)
    carry = np.empty((2, K))
    for i in range(starts[c], starts[c + 1]):
        L = lengths[i]
        if L == 0:
            log_z[i] = 0.0
            continue
        le = log_e[0] if gauss else log_e[i]
        xs = x[i] if gauss else x[0]
        row = index[i] if M > 1 else index[0]
        store = scratch[slot] if gauss else q[i]
        log_z[i] = _forward_first(L, gauss, le, xs, mu, h, cst, p0, AT, row, store, carry, z,
                                  bits, shift, vec)
        _backward_second(L, L, gauss, le, xs, mu, h, cst, A, row, store, carry, z, bits,
                         shift, vec)
        _backward_first(L, gauss, le, xs, mu, h, cst, A, row, store, carry, pairs, outer[c],
                        stats[c], z, bits, shift, vec, lo, ls)


def _chunks(starts, gauss, log_e, x, mu, h, cst, p0, A, AT, index, lengths, pairs, q,
            scratch, outer, stats, log_z):
    """All chunks, in parallel (chunks own their outputs: no races, no atomics)."""
    for c in prange(len(starts) - 1):
        _chunk(c, _thread_id(), starts, gauss, log_e, x, mu, h, cst, p0, A, AT, index, lengths,
               pairs, q, scratch, outer, stats, log_z)


def _split_role(role, phase, m, L, gauss, le, xs, mu, h, cst, p0, A, AT, row, pairs, store,
                carry, outer, stats, part):
    """Role `role` of phase `phase` of a split sequence (see `_split`)."""
    K = mu.shape[0]
    M = A.shape[0]
    z, bits, shift, vec, lo, ls = _scratch(K, M)
    if phase == 0 and role == 0:
        part[0] = _forward_first(m, gauss, le, xs, mu, h, cst, p0, AT, row, store, carry,
                                 z, bits, shift, vec)
    elif phase == 0:
        _backward_second(m, L, gauss, le, xs, mu, h, cst, A, row, store, carry, z, bits,
                         shift, vec)
    elif role == 0:
        part[1] = _forward_second(m, L, gauss, le, xs, mu, h, cst, AT, row, store, carry,
                                  pairs, outer[0], stats[0], z, bits, shift, vec, lo, ls)
    else:
        _backward_first(m, gauss, le, xs, mu, h, cst, A, row, store, carry, pairs,
                        outer[1], stats[1], z, bits, shift, vec, lo, ls)


def _split(phase, m, L, gauss, le, xs, mu, h, cst, p0, A, AT, row, pairs, store, carry, outer,
           stats, part):
    """One of the two parallel regions of a split sequence: forward on role 0, backward on 1.

    Phase 0 runs the halves' plain recursions (store rows [0, m) get alpha, [m, L) beta);
    phase 1 the other halves with the posteriors. The roles touch disjoint rows of store
    and their own slot of outer, stats and part; carry passes the boundary vectors.
    """
    for role in prange(2):
        _split_role(role, phase, m, L, gauss, le, xs, mu, h, cst, p0, A, AT, row, pairs, store,
                    carry, outer, stats, part)


def _split_serial(phase, m, L, gauss, le, xs, mu, h, cst, p0, A, AT, row, pairs, store, carry,
                  outer, stats, part):
    """`_split` on the calling thread: role 0, then role 1, with the same arithmetic
    (a ``jobs`` worker runs no threads, and must give the threaded result's bits)."""
    for role in range(2):
        _split_role(role, phase, m, L, gauss, le, xs, mu, h, cst, p0, A, AT, row, pairs, store,
                    carry, outer, stats, part)


# --- drivers ------------------------------------------------------------------------------


def chunk_count(work: int) -> int:
    """Chunks for `work` steps x K^2: a function of the data, not of the threads."""
    return int(min(MAX_CHUNKS, max(1, work // CHUNK_WORK)))


def _chunk_starts(lengths: np.ndarray, n_chunks: int) -> np.ndarray:
    """Cut the sequences into at most n_chunks contiguous chunks of about equal steps."""
    lengths = np.asarray(lengths, dtype=np.int64)
    if len(lengths) <= 2**16:  # every E-step of a fit asks again with the same lengths
        return _cached_starts(lengths.tobytes(), n_chunks)
    return _starts(lengths, n_chunks)


@lru_cache(maxsize=8)
def _cached_starts(key: bytes, n_chunks: int) -> np.ndarray:
    return _starts(np.frombuffer(key, dtype=np.int64), n_chunks)


def _starts(lengths: np.ndarray, n_chunks: int) -> np.ndarray:
    n = len(lengths)
    cum = np.cumsum(lengths)
    if n_chunks <= 1 or n <= 1 or cum[-1] == 0:
        return np.array([0, n], dtype=np.int64)
    targets = cum[-1] * np.arange(1, n_chunks) / n_chunks
    cuts = np.searchsorted(cum, targets, side="left") + 1
    return np.unique(np.concatenate([[0], np.minimum(cuts, n), [n]])).astype(np.int64)


def _run(gauss, log_e, x, mu, h, cst, p0, A, index, lengths, pairs, q, t_store):
    """Choose serial, chunked or split mode and run it.

    Returns (log_z (n,), outer summed (M, K, K), stats summed (4, K)).
    """
    import numba

    n = len(lengths)
    K = len(mu)
    M = A.shape[0]
    AT = np.ascontiguousarray(A.transpose(0, 2, 1))
    threads = numba.get_num_threads()
    work = int(lengths.sum()) * K * K
    log_z = np.zeros(n)
    parallel = not _SERIAL_ONLY and threads >= 2 and work >= PARALLEL_MIN_WORK
    # a single sequence is split in two halves met from both ends, on two threads if
    # there are, else one after the other: chosen by the data, so the bits are the same
    if n == 1 and work >= PARALLEL_MIN_WORK:
        split = _split if parallel else _split_serial
        scratch = np.empty((1, t_store, K)) if gauss else None  # q is the store otherwise
        outer = np.zeros((2, M, K, K))
        stats = np.zeros((2, 4, K))
        carry = np.empty((2, K))
        part = np.zeros(2)
        for i in range(n):
            L = int(lengths[i])
            if L == 0:
                continue
            m = max(1, L // 2)
            le = log_e[0] if gauss else log_e[i]
            xs = x[i] if gauss else x[0]
            row = index[i] if M > 1 else index[0]
            store = scratch[0] if gauss else q[i]
            for phase in (0, 1):
                split(phase, m, L, gauss, le, xs, mu, h, cst, p0, A, AT, row, pairs, store,
                      carry, outer, stats, part)
            log_z[i] = part.sum()
        return log_z, outer.sum(axis=0), stats.sum(axis=0)

    starts = _chunk_starts(lengths, chunk_count(work))
    n_chunks = len(starts) - 1
    threaded = parallel and n_chunks > 1
    slots = threads if threaded else 1
    scratch = np.empty((slots, t_store, K)) if gauss else np.empty((1, 1, K))
    outer = np.zeros((n_chunks, M, K, K))
    stats = np.zeros((n_chunks, 4, K))
    args = (starts, gauss, log_e, x, mu, h, cst, p0, A, AT, index, lengths, pairs, q,
            scratch, outer, stats, log_z)
    if not threaded:
        for c in range(n_chunks):
            _chunk(c, 0, *args)
    else:
        # chunks handed out one at a time: with numba's default static split a region
        # lasts as long as its slowest thread, e.g. one sharing its core with a process
        previous = numba.set_parallel_chunksize(1)
        try:
            _chunks(*args)
        finally:
            numba.set_parallel_chunksize(previous)
    return log_z, outer.sum(axis=0), stats.sum(axis=0)


def _checked_lengths(lengths, n: int, T: int) -> np.ndarray:
    lengths = np.asarray(lengths)
    if lengths.shape != (n,):
        raise ValueError(f"lengths need shape ({n},), got {lengths.shape}")
    lengths = lengths.astype(np.int64)
    if n and (lengths.min() < 0 or lengths.max() > T):
        raise ValueError(f"lengths must lie in [0, {T}]")
    return lengths


# --- public API ----------------------------------------------------------------------------


def forward_backward_indexed(
    log_e: np.ndarray,
    log_p0: np.ndarray,
    A: np.ndarray,
    index: np.ndarray | None,
    lengths: np.ndarray,
    pair_counts: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Scaled forward-backward with tabular transitions chosen per step by an index.

    Parameters
    ----------
    log_e : (n, T, K) float
        Log emission of each step and state (any tilting already included); -inf marks an
        impossible state, but not every state of a step. Steps beyond a length are ignored.
    log_p0 : (K,) float
        Log initial distribution.
    A : (M, K, K) float
        Stack of transition matrices, ``A[m, k', k] = p(s_t = k | s_{t-1} = k')``; a single
        (K, K) matrix is taken as M = 1.
    index : (n, T) int or None
        ``index[i, t]`` is the matrix taking s_{t-1} to s_t at step t of sequence i (column
        0 unused; entries beyond a length are ignored). Ignored, and may be None, if M = 1.
    lengths : (n,) int
        Steps of each sequence, in [0, T]; a sequence of length 0 has log_z = 0.
    pair_counts : bool
        Whether to accumulate the expected transition counts.

    Returns
    -------
    q : (n, T, K) float
        Posterior marginals, zero beyond each sequence's length.
    log_z : (n,) float
        Log normaliser (log-likelihood) of each sequence.
    counts : (M, K, K) float or None
        ``sum_{i, t : index[i, t] = m} xi[i, t, k', k]``, the pairwise posteriors summed by
        matrix; None if `pair_counts` is False.

    Notes
    -----
    Equals :func:`fabdsl.engine.forward_backward.forward_backward` (same per-step max
    shift and floor on the normaliser) up to rounding. q doubles as the alpha/beta store,
    so besides the inputs and outputs only O(threads (M K^2 + BLOCK K)) scratch is used:
    nothing of size (n, T, K, K), nor a second (n, T, K).
    """
    _ensure_compiled()
    log_e = np.ascontiguousarray(log_e, dtype=np.float64)
    if log_e.ndim != 3:
        raise ValueError(f"log_e needs shape (n, T, K), got {log_e.shape}")
    n, T, K = log_e.shape
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    if log_p0.shape != (K,):
        raise ValueError(f"log_p0 needs shape ({K},), got {log_p0.shape}")
    A = np.asarray(A, dtype=np.float64)
    if A.ndim == 2:
        A = A[None]
    if A.ndim != 3 or A.shape[1:] != (K, K) or A.shape[0] < 1:
        raise ValueError(f"transition matrices need shape (M, {K}, {K}), got {A.shape}")
    A = np.ascontiguousarray(A)
    M = A.shape[0]
    lengths = _checked_lengths(lengths, n, T)
    if M > 1:
        if index is None:
            raise ValueError(f"index is needed with {M} transition matrices")
        index = np.ascontiguousarray(index, dtype=np.int64)
        if index.shape != (n, T):
            raise ValueError(f"index needs shape ({n}, {T}), got {index.shape}")
        if index.size and (index.min() < 0 or index.max() >= M):  # then look closer:
            # only steps 1 .. length - 1 are read
            used = (np.arange(T)[None, :] < lengths[:, None]) & (np.arange(T) >= 1)[None, :]
            if used.any() and (index[used].min() < 0 or index[used].max() >= M):
                raise ValueError(f"index values must lie in [0, {M}) on steps 1 .. length - 1")
    else:
        index = np.zeros((1, 1), dtype=np.int64)  # never read with M = 1

    q = np.zeros((n, T, K))  # calloc: rows beyond the lengths stay zero, untouched
    none = np.zeros(K)
    log_z, outer, _ = _run(False, log_e, np.zeros((1, 1)), none, none, none, np.exp(log_p0), A,
                           index, lengths, bool(pair_counts), q, T)
    return q, log_z, (A * outer if pair_counts else None)


def gaussian_em_stats(
    x: np.ndarray,
    lengths: np.ndarray,
    log_p0: np.ndarray,
    A: np.ndarray,
    means: np.ndarray,
    sds: np.ndarray,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fused E-step of a 1-D Gaussian HMM: sufficient statistics without (n, T, K) arrays.

    Parameters
    ----------
    x : (n, T) float
        Observations, finite; values beyond each length are ignored.
    lengths : (n,) int
        Steps of each sequence, in [0, T].
    log_p0 : (K,) float
        Log initial distribution.
    A : (K, K) float
        Transition matrix, ``A[k', k] = p(s_t = k | s_{t-1} = k')``.
    means, sds : (K,) float
        Mean and standard deviation (> 0) of each state's Normal emission.

    Returns
    -------
    log_z_total : float
        Log-likelihood summed over sequences.
    gamma_sum : (K,) float
        ``sum_{i, t} q[i, t, k]``.
    gamma_x : (K,) float
        ``sum_{i, t} q[i, t, k] x[i, t]``.
    gamma_x2 : (K,) float
        ``sum_{i, t} q[i, t, k] x[i, t]^2``.
    counts : (K, K) float
        Expected transition counts ``sum_{i, t} xi[i, t, k', k]``.
    first : (K,) float
        ``sum_i q[i, 0, k]``, the initial distribution's statistic.

    Notes
    -----
    The emission log-density is evaluated inside the passes and the posteriors are reduced
    as they are formed, so the only array of length T is the alpha/beta store, one
    (max length, K) per chunk of sequences (one in all for a single sequence): peak memory
    is 8 K max(lengths) bytes per thread on top of x.
    """
    _ensure_compiled()
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"x needs shape (n, T), got {x.shape}")
    n, T = x.shape
    means = np.ascontiguousarray(means, dtype=np.float64)
    K = len(means)
    sds = np.asarray(sds, dtype=np.float64)
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    if means.shape != (K,) or sds.shape != (K,) or log_p0.shape != (K,):
        raise ValueError("means, sds and log_p0 need the same shape (K,)")
    if np.any(~(sds > 0)):
        raise ValueError("sds must be positive")
    A = np.asarray(A, dtype=np.float64)
    if A.shape != (K, K):
        raise ValueError(f"A needs shape ({K}, {K}), got {A.shape}")
    A = np.ascontiguousarray(A[None])
    lengths = _checked_lengths(lengths, n, T)

    h = 0.5 / sds**2
    cst = -0.5 * np.log(2 * np.pi) - np.log(sds)
    t_store = max(1, int(lengths.max()) if n else 1)
    log_z, outer, stats = _run(True, np.zeros((1, 1, K)), x, means, h, cst, np.exp(log_p0), A,
                               np.zeros((1, 1), dtype=np.int64), lengths, True,
                               np.zeros((1, 1, K)), t_store)
    return (float(log_z.sum()), stats[1], stats[2], stats[3], A[0] * outer[0], stats[0])
