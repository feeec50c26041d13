"""The compiled forward-backward's passes: a template, instantiated once per reader.

This file is the source of the kernels that :mod:`fabdsl.engine.fb_driver` runs for both
compiled E-steps; it is not used as it is imported. The driver writes its text, followed
by a reader (the functions ``source``, ``emit`` and ``take``, see fb_driver) and the lines
that jit every function named in ``_JIT``, into one generated module per reader. In that
module the calls below resolve, through the module's globals, to that reader's functions:
numba compiles direct calls that LLVM inlines into the loops, and every function is in a
real file with only global callees, so numba caches the whole module on disk. (Passing
the reader's functions as arguments instead would make numba materialise each function
object's address in the code, which it cannot cache.)

Per sequence: src the reader's, L its length, row its index row (matrix m of step t is
row[t]; unused when M = 1). Scratch: z, lz (BLOCK K: exp(log e - shift) and log e), bits,
shift (BLOCK), vec (6, K), pw (2, BLOCK K: the block's posteriors, pw[0][j K + k] of step
t0 + j, which the reader's `take` reduces once per block, and pw[1] its working space).
Short-range accumulators, flushed every FLUSH steps: lo (M, K, K) the pairs, la and ls the
reader's. outer holds sum_t alpha[t-1, k'] b[t, k] / Z_t per matrix; the caller multiplies
by A (one multiply per pair and step saved). `keep`: posteriors are written to store[t]
(then store is the output q of the sequence).
"""

import math

import numpy as np

TINY = 1e-300  # same floor on the per-step normaliser as forward_backward.py
# The recursions' vectors are rescaled only when their sum leaves [LOW, HIGH], not at every
# step: a step's division then leaves the step-to-step dependency chain (its sum and test
# run beside it, the branch predicted), which took a third off the forward pass at K = 8.
# Every use of a stored vector is normalised where it is used (a posterior by its own sum,
# a pair by its step's), so the scale matters only to log Z, which adds the logarithm of
# each rescaling. The range keeps an entry 1e-270 below its vector's sum a normal float.
LOW = 1e-30
HIGH = 1e30
FLUSH = 512  # steps summed into local accumulators before they are added to the totals
BLOCK = 256  # steps whose exponentials are taken together (2 x 16 KiB scratch at K = 8)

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

# numba options of each kernel. "contract" lets the polynomial use fused multiply-adds;
# the recursions may also reassociate sums and use reciprocals (rounding only), but not
# assume finite values: -inf log-emissions (impossible states) must work. _neumaier must
# keep strict semantics (reassociation would cancel its compensation); LLVM inlines it
# with its own flags.
#
# The passes and their helpers allocate nothing, so they are compiled without numba's
# reference counting (its private option _nrt False; fb_driver.options_known drops it
# where a numba lacks it): otherwise every call increments and decrements the count of
# each array it is passed or slices, an atomic operation each. That was most of a short
# sequence's cost: one step of K = 3 took 560 ns, now 170 ns, and 400 x 30 steps at
# K = 3 went from 55 to 40 ns a step (one thread; the same bits).
_NO_RC = {"_nrt": False}
_FAST = {"fastmath": {"contract", "reassoc", "nsz", "arcp"}, **_NO_RC}
_JIT = {
    "_exp_inplace": {"fastmath": {"contract"}, **_NO_RC},
    "_neumaier": _NO_RC,
    "_scale": _NO_RC,
    "_rescale": _NO_RC,
    "_flush": _NO_RC,
    "_flush_all": _NO_RC,
    "_emissions": _FAST,
    "_forward_first": _FAST,
    "_backward_second": _FAST,
    "_forward_second": _FAST,
    "_backward_first": _FAST,
    "_scratch": {},
    "_chunk": {},
    "_chunks": {"parallel": True},
    "_chunks_serial": {},
    "_split_role": {},
    "_split": {"parallel": True},
    "_split_serial": {},
}

# Bound in each generated module: numba's prange and thread id, and the reader's functions
prange = range
_thread_id = None
source = emit = take = None
# A reader with nothing to reduce sets this False: the passes then keep no block of
# posteriors for it (a global, so numba compiles the stores out)
TAKES = True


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


def _scale(v, c):
    """v /= c, c floored at TINY; returns the floored c."""
    c = max(c, TINY)
    inv = 1.0 / c
    for k in range(v.size):
        v[k] *= inv
    return c


def _rescale(v, c, total, comp):
    """`_scale`, and log c added to the compensated sum (total, comp): log Z's share."""
    return _neumaier(total, comp, math.log(_scale(v, c)))


def _flush(local, total):
    """total += local; local = 0 (two-level summation keeps long sums accurate)."""
    flat_l = local.reshape(-1)
    flat_t = total.reshape(-1)
    for k in range(flat_l.size):
        flat_t[k] += flat_l[k]
        flat_l[k] = 0.0


def _flush_all(lo, outer, la, ltot, ls, stot):
    _flush(lo, outer)
    _flush(la, ltot)
    _flush(ls, stot)


def _emissions(src, K, t0, nb, z, lz, bits, shift):
    """lz[j K + k] = log e[t0 + j, k]; z = exp(lz - shift[j]), shift the step's largest.

    The shift keeps the largest emission of every step at 1, so they cannot all underflow.
    """
    emit(src, t0, nb, lz)
    for j in range(nb):
        base = j * K
        top = -np.inf
        for k in range(K):
            top = max(top, lz[base + k])
        shift[j] = top
        for k in range(K):
            z[base + k] = lz[base + k] - top
    _exp_inplace(z, bits, nb * K)


def _forward_first(m, src, p0, AT, row, store, carry, z, lz, bits, shift, vec):
    """Forward over steps [0, m): store[t] = alpha_t up to a scale (see LOW), carry[0] =
    alpha_{m-1} (sums to 1).

    Returns the sum of the steps' log normalisers (shifts included). The product with AT
    (A transposed) is a contiguous dot product per state.
    """
    K = AT.shape[1]
    M = AT.shape[0]
    b = vec[0]
    total = 0.0
    comp = 0.0
    for t0 in range(0, m, BLOCK):
        nb = min(BLOCK, m - t0)
        _emissions(src, K, t0, nb, z, lz, bits, shift)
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
            c = 0.0
            for k in range(K):
                a = b[k] * z[j * K + k]
                store[t, k] = a
                c += a
            total, comp = _neumaier(total, comp, shift[j])
            if not (LOW <= c <= HIGH):
                total, comp = _rescale(store[t], c, total, comp)
    c = 0.0
    for k in range(K):
        c += store[m - 1, k]
    total, comp = _rescale(store[m - 1], c, total, comp)
    for k in range(K):
        carry[0, k] = store[m - 1, k]
    return total + comp


def _backward_second(m, L, src, A, row, store, carry, z, lz, bits, shift, vec):
    """Backward over steps [m, L): store[t] = beta_t, carry[1] = beta_{m-1}.

    beta is rescaled when its sum leaves [LOW, HIGH]: any scale will do, the posteriors
    formed from it are normalised step by step.
    """
    K = A.shape[1]
    M = A.shape[0]
    w = vec[1]
    beta = vec[2]
    for k in range(K):
        beta[k] = 1.0
    end = L
    while end > m:
        t0 = max(m, end - BLOCK)
        nb = end - t0
        _emissions(src, K, t0, nb, z, lz, bits, shift)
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
            if not (LOW <= total <= HIGH):
                _scale(beta, total)  # beta's scale is free: no log
        end = t0
    for k in range(K):
        carry[1, k] = beta[k]


def _forward_second(m, L, src, AT, row, keep, store, carry, pairs, outer, ltot,
                    stot, z, lz, bits, shift, vec, lo, la, ls, pw):
    """Forward over steps [m, L) from carry[0] = alpha_{m-1}, with their posteriors.

    beta_t is store[t] (from _backward_second). With pred = alpha_{t-1} A and
    w = e_t * beta_t: gamma_t = pred * w / Z and xi_t = alpha_{t-1} (x) w * A / Z, where
    Z = pred . w (both free of alpha's scale). Returns the sum of the steps' log
    normalisers.
    """
    K = AT.shape[1]
    M = AT.shape[0]
    pred = vec[0]
    w = vec[1]
    ap = vec[3]
    an = vec[4]
    g = vec[5]
    post = pw[0]
    for k in range(K):
        ap[k] = carry[0, k]
    total = 0.0
    comp = 0.0
    since = 0
    for t0 in range(m, L, BLOCK):
        nb = min(BLOCK, L - t0)
        _emissions(src, K, t0, nb, z, lz, bits, shift)
        for j in range(nb):
            t = t0 + j
            mt = row[t] if M > 1 else 0
            for k in range(K):
                acc = 0.0
                for i in range(K):
                    acc += ap[i] * AT[mt, k, i]
                pred[k] = acc
            for k in range(K):
                an[k] = ap[k]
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
            if TAKES:
                for k in range(K):
                    post[j * K + k] = g[k] * ig
            if keep:
                for k in range(K):
                    store[t, k] = g[k] * ig
            if pairs:
                for i in range(K):
                    ai = an[i] * ig
                    for k in range(K):
                        lo[mt, i, k] += ai * w[k]
            total, comp = _neumaier(total, comp, shift[j])
            if not (LOW <= c <= HIGH):
                total, comp = _rescale(ap, c, total, comp)
            since += 1
            if since == FLUSH:
                _flush_all(lo, outer, la, ltot, ls, stot)
                since = 0
        if TAKES:
            take(src, t0, nb, post, lz, pw[1], la, ls)
    _flush_all(lo, outer, la, ltot, ls, stot)
    c = 0.0
    for k in range(K):
        c += ap[k]
    total, comp = _rescale(ap, c, total, comp)
    return total + comp


def _backward_first(m, src, A, row, keep, store, carry, pairs, outer, ltot, stot,
                    z, lz, bits, shift, vec, lo, la, ls, pw, held, since):
    """Backward over steps m - 1 .. 0 from carry[1] = beta_{m-1}, with their posteriors.

    alpha_t is store[t] (from _forward_first). gamma_t = alpha_t * beta_t normalised; for
    t >= 1, with w = e_t * beta_t and b' = A w: xi_t = alpha_{t-1} (x) w * A / Z where
    Z = alpha_{t-1} . b', and beta_{t-1} = b' (rescaled when its sum leaves [LOW, HIGH]).

    The blocks are _forward_first's, last first. `held`: the scratch still holds the
    emissions of the last one, as _forward_first over [0, m) left them on this thread;
    they are not evaluated again (a whole sequence of up to BLOCK steps is one block: on
    short sequences this halves the emission work, each step's exponentials are the same
    values either way).

    `since`: steps in the short-range accumulators lo, la, ls since their last flush; the
    count after this pass is returned, and the caller flushes them at its end.
    """
    K = A.shape[1]
    M = A.shape[0]
    w = vec[1]
    beta = vec[2]
    bp = vec[4]
    g = vec[5]
    post = pw[0]
    for k in range(K):
        beta[k] = carry[1, k]
    end = m
    while end > 0:
        t0 = ((end - 1) // BLOCK) * BLOCK  # the forward pass's block ending at `end`
        nb = end - t0
        if not (held and end == m):
            _emissions(src, K, t0, nb, z, lz, bits, shift)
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
                for i in range(K):
                    beta[i] = bp[i]
                if not (LOW <= total <= HIGH):
                    _scale(beta, total)  # beta's scale is free: no log
            if TAKES:
                for k in range(K):
                    post[j * K + k] = g[k] * ig
            if keep:
                for k in range(K):
                    store[t, k] = g[k] * ig
            since += 1
            if since == FLUSH:
                _flush_all(lo, outer, la, ltot, ls, stot)
                since = 0
        if TAKES:
            take(src, t0, nb, post, lz, pw[1], la, ls)
        end = t0
    return since


def _scratch(K, M, ltot, stot):
    """One thread's working arrays: exponentials and log emissions of a block (z, lz,
    bits, shift), vectors, the short-range pair and reader accumulators, and a block's
    posteriors with the reader's working space (pw)."""
    return (np.empty(BLOCK * K), np.empty(BLOCK * K), np.empty(BLOCK * K, dtype=np.int64),
            np.empty(BLOCK), np.empty((6, K)), np.zeros((M, K, K)),
            np.zeros(ltot.shape[1:]), np.zeros(stot.shape[1:]), np.empty((2, BLOCK * K)))


def _chunk(c, slot, starts, data, p0, A, AT, index, lengths, pairs, keep,
          q, scratch, outer, ltot, stot, log_z):
    """The sequences of chunk c in turn on one thread, into outer[c], ltot[c], stot[c].

    Each runs the phases with m = L: the plain forward pass, then the backward pass with
    the posteriors (the second backward phase has no steps then: beta_{L-1} = 1). The
    alpha store is q[i] when q is kept, else scratch[slot], one per thread (not per chunk:
    there are several chunks per thread, and the store is the one array of length T).
    The short-range accumulators are flushed every FLUSH steps across the chunk's
    sequences and once at its end, not at the end of each sequence: with many short
    sequences, each call and flush was a fifth of the kernel (400 x 30, K = 8).
    """
    K = A.shape[1]
    M = A.shape[0]
    z, lz, bits, shift, vec, lo, la, ls, pw = _scratch(K, M, ltot, stot)
    carry = np.empty((2, K))
    outer_c, ltot_c, stot_c = outer[c], ltot[c], stot[c]
    since = 0
    for i in range(starts[c], starts[c + 1]):
        L = lengths[i]
        if L == 0:
            log_z[i] = 0.0
            continue
        src = source(data, i, L)
        row = index[i] if M > 1 else index[0]
        store = q[i] if keep else scratch[slot]
        log_z[i] = _forward_first(L, src, p0, AT, row, store, carry, z, lz, bits, shift,
                                  vec)
        for k in range(K):
            carry[1, k] = 1.0  # _backward_second over no steps
        since = _backward_first(L, src, A, row, keep, store, carry, pairs, outer_c,
                                ltot_c, stot_c, z, lz, bits, shift, vec, lo, la, ls, pw, True,
                                since)
    _flush_all(lo, outer_c, la, ltot_c, ls, stot_c)


def _split_role(role, phase, m, i, data, p0, A, AT, index, lengths, pairs,
               keep, store, carry, outer, ltot, stot, part):
    """Role `role` of phase `phase` of sequence i split at m.

    Phase 0 runs the halves' plain recursions (store rows [0, m) get alpha on role 0,
    [m, L) beta on role 1); phase 1 the other halves with the posteriors. The roles touch
    disjoint rows of store and their own slot of outer, ltot, stot and part; carry passes
    the boundary vectors between the phases.
    """
    K = A.shape[1]
    M = A.shape[0]
    L = lengths[i]
    z, lz, bits, shift, vec, lo, la, ls, pw = _scratch(K, M, ltot, stot)
    src = source(data, i, L)
    row = index[i] if M > 1 else index[0]
    if phase == 0 and role == 0:
        part[0] = _forward_first(m, src, p0, AT, row, store, carry, z, lz, bits, shift,
                                 vec)
    elif phase == 0:
        _backward_second(m, L, src, A, row, store, carry, z, lz, bits, shift, vec)
    elif role == 0:
        part[1] = _forward_second(m, L, src, AT, row, keep, store, carry, pairs,
                                  outer[0], ltot[0], stot[0], z, lz, bits, shift, vec, lo,
                                  la, ls, pw)
    else:
        _backward_first(m, src, A, row, keep, store, carry, pairs, outer[1],
                        ltot[1], stot[1], z, lz, bits, shift, vec, lo, la, ls, pw, False, 0)
        _flush_all(lo, outer[1], la, ltot[1], ls, stot[1])


def _chunks(starts, p0, A, AT, index, lengths, pairs, keep, q, scratch, outer, ltot, stot,
            log_z, *data):
    """All chunks, in parallel (chunks own their outputs: no races, no atomics). The
    reader's arrays come last, one by one (a parallel loop takes no tuple argument)."""
    for c in prange(len(starts) - 1):
        _chunk(c, _thread_id(), starts, data, p0, A, AT, index, lengths, pairs, keep, q,
               scratch, outer, ltot, stot, log_z)


def _chunks_serial(starts, p0, A, AT, index, lengths, pairs, keep, q, scratch, outer, ltot,
                   stot, log_z, *data):
    """`_chunks` on the calling thread, chunk after chunk."""
    for c in range(len(starts) - 1):
        _chunk(c, 0, starts, data, p0, A, AT, index, lengths, pairs, keep, q, scratch,
               outer, ltot, stot, log_z)


def _split(phase, m, i, p0, A, AT, index, lengths, pairs, keep, store, carry, outer, ltot,
           stot, part, *data):
    """One of the two parallel regions of a split sequence: forward on role 0, backward
    on role 1."""
    for role in prange(2):
        _split_role(role, phase, m, i, data, p0, A, AT, index, lengths, pairs, keep, store,
                    carry, outer, ltot, stot, part)


def _split_serial(phase, m, i, p0, A, AT, index, lengths, pairs, keep, store, carry, outer,
                  ltot, stot, part, *data):
    """`_split` on the calling thread: role 0, then role 1, with the same arithmetic (a
    ``jobs`` worker runs no threads, and must give the threaded result's bits)."""
    for role in range(2):
        _split_role(role, phase, m, i, data, p0, A, AT, index, lengths, pairs, keep, store,
                    carry, outer, ltot, stot, part)
