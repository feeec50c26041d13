"""The one compiled scaled forward-backward driver, its emission reader a parameter.

Both compiled E-steps run the passes of :mod:`fabdsl.engine.fb_passes`:
:mod:`fabdsl.engine.fb_compiled` reads a precomputed (n, T, K) log-emission array,
:mod:`fabdsl.engine.fb_fused` evaluates a family's log-density and reduces the posteriors
to its M-step statistics inside the pass. What differs is the *reader*, three functions
the passes call:

- ``source(data, i, L) -> src``: what the reader needs of sequence i (a tuple), from its
  arrays ``data``;
- ``emit(src, t0, nb, lz)``: ``lz[j K + k] = log e[t0 + j, k]`` for j < nb;
- ``take(src, t0, nb, post, lz, work, la, ls)``: reduce the posteriors of a block of nb
  steps from t0, ``post[j K + k]`` of step t0 + j (their log emissions at
  ``lz[j K + k]``), into the reader's accumulators la (R, K) and ls (S, W, K), whose
  shapes the caller chooses; ``work`` (as long as post) is scratch for it. Called once per
  block, not per step: summed state by state over the block, a reduction's accumulators
  stay in registers (per step, each was a load and a store: 0.29 against 0.15 s a pass
  over 10^6 steps at K = 8, the Gaussian's five statistics).

The passes themselves write the posteriors (``keep``: the store is then the output q) and
the transition counts (``pairs``). :func:`entries` instantiates the passes for a reader's
source text, in a generated module (see fb_passes for why not with function arguments);
given a directory, numba caches it there, so a reader compiles once per machine, not
once per process. :func:`run` chooses the mode and runs it.

How the work is spread over threads:

- many sequences: contiguous chunks of sequences handed to the threads one at a time, each
  chunk with its own accumulators (no atomics; a numpy sum over chunks at the end), each
  thread with its own alpha store;
- one long sequence: split at m = L / 2. In a first parallel region one thread runs the
  forward recursion over [0, m) storing alpha while another runs the backward recursion
  over [m, L) storing beta; in a second region the first continues forward over [m, L)
  and the second backward over [0, m), each forming the posteriors of its half from the
  stored other recursion. Two cores, the one (T, K) store, about half the time (1.9x
  measured);
- small problems run on the calling thread: a parallel region costs a scheduler time
  slice whenever another process holds a core;
- otherwise the faster of the two lately (`ModeChooser`): the same pass timed on threads
  and on the calling thread, the other retried now and then, so a fit on a busy machine
  leaves the threads and an idle one keeps them.

The chunks and the split depend on the data alone, never on the threads, and partial
sums are added in chunk (role) order: one thread (a ``jobs`` worker) and two give the
same bits. One thread running the phases in turn with m = L is the classic scaled
forward-backward, which is what the chunked mode does.

numba is imported on the first use, never at import.
"""

from __future__ import annotations

import hashlib
import inspect
import sys
import time
from functools import cache, lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import fb_modules

# Chunks of sequences: about CHUNK_WORK steps x K^2 each, at most MAX_CHUNKS. Their number
# depends on the data alone, never on the threads, and their sums are added in chunk
# order. Handed out one at a time, so unequal lengths and a busy core balance.
CHUNK_WORK = 2**16
MAX_CHUNKS = 64
# steps x K^2 from which threads pay (measured: 400 x 30 at K = 8, 2.1 ms serial, 1.4 ms
# on two threads; 100 x 30, 0.55 and 0.38 ms)
PARALLEL_MIN_WORK = 2**17
_SERIAL_ONLY = False  # set in forked workers, see `serial_only`
ADAPT = True  # follow the measured times of the threaded and serial modes (`ModeChooser`)



@cache
def serial_only() -> None:
    """Never start numba's threads in this process: a forked worker (``jobs``) inherits
    the parent's thread pool state, which threading layers such as OpenMP do not survive;
    the workers are the parallelism there."""
    global _SERIAL_ONLY
    _SERIAL_ONLY = True


def available() -> bool:
    """Whether numba can be imported (a broken install counts as absent)."""
    try:
        import numba  # noqa: F401
    except Exception:
        return False
    return True


# The lines after the passes and the reader in a generated module: numba bound, and every
# function named in the passes' and the reader's _JIT jitted, to be cached with it
_WRAP = """
import numba as _numba

prange = _numba.prange
_thread_id = _numba.get_thread_id
for _name, _options in {**_JIT, **READER_JIT}.items():
    globals()[_name] = _numba.njit(nogil=True, cache=_CACHE, **_options)(globals()[_name])
"""


class Entries(NamedTuple):
    """The compiled loops of one reader (`_chunks`, ... of fb_passes) and their module."""

    chunks: object
    chunks_serial: object
    split: object
    split_serial: object
    module: object  # the generated module (see fb_modules.call)


@cache
def _stamp() -> str:
    """What the generated code depends on besides its text: numba and Python."""
    import numba

    return hashlib.sha256(f"{numba.__version__} {sys.version}".encode()).hexdigest()[:16]


def reader_text(*functions, jit: str, extra: str = "") -> str:
    """A reader's text for :func:`entries`: the plain Python functions' source, `extra`
    lines (constants, imports), and ``READER_JIT = `` `jit` (a dict literal: written out,
    since the repr of a set of flags changes order between processes)."""
    parts = [inspect.getsource(f) for f in functions]
    return "\n\n".join([extra, *parts, f"READER_JIT = {jit}\n"])


def entries(reader: str, directory: Path | None, namespace: dict | None = None) -> Entries:
    """The passes instantiated for a reader: generated, loaded (from `directory` if given).

    Parameters
    ----------
    reader : str
        Python source defining ``source``, ``emit`` and ``take`` as plain Python
        functions, with any names they use, and ``READER_JIT`` (name -> numba options of
        each function to jit, those three included); see :func:`reader_text`. The text
        is the key of the module, so it must not import what may change unseen.
    directory : path or None
        Where the generated module is kept, so that numba caches its compilation; None:
        in memory, compiled again in each process.
    namespace : dict, optional
        Objects the reader uses without importing them (forces an in-memory module).
    """
    if not available():
        raise ImportError(
            "fabdsl's compiled forward-backward needs numba (pip install numba); "
            "use fabdsl.engine.forward_backward.forward_backward without it"
        )
    text = (f"# generated by fabdsl.engine.fb_driver from fb_passes.py and a reader; "
            f"{_stamp()}\n{_passes_text()}\n\n# --- the reader\n{reader}\n{_WRAP}")
    module = fb_modules.load(text, directory, namespace)
    return Entries(module._chunks, module._chunks_serial, module._split, module._split_serial,
                   module)


@cache
def _passes_text() -> str:
    return options_known((Path(__file__).parent / "fb_passes.py").read_text(encoding="utf-8"))


_NO_RC_LINE = '_NO_RC = {"_nrt": False}'


@cache
def _takes_nrt_option() -> bool:
    """Whether this numba's jit takes ``_nrt`` (a private option; numba 0.68 has it)."""
    try:
        from numba.core.cpu import CPUTargetOptions
    except ImportError:
        return False
    return hasattr(CPUTargetOptions, "_nrt")


def options_known(template: str) -> str:
    """A passes template (fb_passes, viterbi_passes) with its jit options as this numba
    takes them: where it lacks ``_nrt``, the functions keep reference counting (slower on
    short sequences, the same results) rather than fail to compile. The text is the
    generated module's key, so the two versions are cached apart."""
    if _takes_nrt_option():
        return template
    return template.replace(_NO_RC_LINE, "_NO_RC = {}  # this numba has no _nrt option")


# --- running ------------------------------------------------------------------------------


class ModeChooser:
    """Whether to run a pass on threads or on the calling thread: the faster lately.

    The two give the same bits (the chunks and the halves are cut by the data, and their
    sums added in order), so the choice is free to follow the machine. On an idle one two
    threads pay (400 x 30 at K = 8: 1.4 against 2.1 ms); with another process on a core a
    parallel region waits for its second thread's time slice (measured with a test run on
    the other core: 6.2 ms against about 1.2 serial). Per key (a reader and the shape of
    the work), the first calls try threads, then the calling thread, each first call
    unrecorded (it may compile or load the code); after that the mode whose last
    `SAMPLES` runs have the smaller median is taken (one slow run among them changes
    nothing; a lasting change of load does), and the other is tried again every `PROBE`
    calls, so that the end of a load is followed too."""

    SAMPLES = 5
    PROBE = 32

    def __init__(self) -> None:
        self._keys: dict = {}

    def pick(self, key) -> bool:
        """True: threads."""
        state = self._keys.setdefault(key, {"calls": 0, True: [], False: [], "seen": set()})
        state["calls"] += 1
        for mode in (True, False):  # each mode's first SAMPLES runs, threads first
            if len(state[mode]) < self.SAMPLES:
                return mode
        best = _median(state[True]) <= _median(state[False])
        return (not best) if state["calls"] % self.PROBE == 0 else best

    def record(self, key, threaded: bool, seconds: float) -> None:
        state = self._keys[key]
        if threaded not in state["seen"]:  # a first call: compiling or loading
            state["seen"].add(threaded)
            return
        runs = state[threaded]
        runs.append(seconds)
        del runs[: -self.SAMPLES]


_chooser = ModeChooser()


def _median(runs: list) -> float:
    return sorted(runs)[len(runs) // 2]


def _timed(key, threaded: bool, fn, *args) -> None:
    """``fn(*args)``, its wall time recorded for the chooser under `key` (when adapting)."""
    if not ADAPT:
        fn(*args)
        return
    t0 = time.perf_counter()
    fn(*args)
    _chooser.record(key, threaded, time.perf_counter() - t0)


def chunk_count(work: int) -> int:
    """Chunks for `work` steps x K^2: a function of the data, not of the threads."""
    return int(min(MAX_CHUNKS, max(1, work // CHUNK_WORK)))


def chunk_starts(lengths: np.ndarray, n_chunks: int) -> np.ndarray:
    """Cut the sequences into at most n_chunks contiguous chunks of about equal steps."""
    lengths = np.asarray(lengths, dtype=np.int64)
    if len(lengths) <= 2**16:  # every E-step of a fit asks again with the same lengths
        return _cached_starts(lengths.tobytes(), n_chunks)
    return starts_of(lengths, n_chunks)


@lru_cache(maxsize=8)
def _cached_starts(key: bytes, n_chunks: int) -> np.ndarray:
    return starts_of(np.frombuffer(key, dtype=np.int64), n_chunks)


def starts_of(lengths: np.ndarray, n_chunks: int) -> np.ndarray:
    """`chunk_starts` without its cache."""
    n = len(lengths)
    cum = np.cumsum(lengths)
    if n_chunks <= 1 or n <= 1 or cum[-1] == 0:
        return np.array([0, n], dtype=np.int64)
    targets = cum[-1] * np.arange(1, n_chunks) / n_chunks
    cuts = np.searchsorted(cum, targets, side="left") + 1
    return np.unique(np.concatenate([[0], np.minimum(cuts, n), [n]])).astype(np.int64)


def checked_lengths(lengths, n: int, T: int) -> np.ndarray:
    """`lengths` as int64 (n,), each in [0, T]; ValueError otherwise."""
    lengths = np.asarray(lengths)
    if lengths.shape != (n,):
        raise ValueError(f"lengths need shape ({n},), got {lengths.shape}")
    lengths = lengths.astype(np.int64)
    if n and (lengths.min() < 0 or lengths.max() > T):
        raise ValueError(f"lengths must lie in [0, {T}]")
    return lengths


def checked_transitions(A, index, lengths: np.ndarray, K: int, n: int, T: int):
    """(A as C-contiguous (M, K, K), index as (n, T) int64, or a dummy when M = 1)."""
    A = np.asarray(A, dtype=np.float64)
    if A.ndim == 2:
        A = A[None]
    if A.ndim != 3 or A.shape[1:] != (K, K) or A.shape[0] < 1:
        raise ValueError(f"transition matrices need shape (M, {K}, {K}), got {A.shape}")
    A = np.ascontiguousarray(A)
    M = A.shape[0]
    if M == 1:
        return A, np.zeros((1, 1), dtype=np.int64)  # never read with M = 1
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
    return A, index


def run(entry: Entries, data: tuple, p0: np.ndarray, A: np.ndarray, index: np.ndarray,
        lengths: np.ndarray, pairs: bool, q: np.ndarray | None, reductions: tuple):
    """Choose the chunked or split mode, threaded or not, and run the reader's entries.

    Parameters
    ----------
    entry : Entries
        The reader's compiled loops.
    data : tuple
        The reader's arrays, handed to its ``source``.
    p0 : (K,) float
        Initial distribution.
    A : (M, K, K) float, C-contiguous
        Transition matrices; `index` (n, T) int64 picks one per step when M > 1.
    lengths : (n,) int64
        Sequence lengths.
    pairs : bool
        Accumulate transition counts.
    q : (n, T, K) float or None
        Zeros: the posteriors are written there (it is also the alpha/beta store).
    reductions : ((R, K), (S, W, K))
        Shapes of the reader's accumulators la and ls.

    Returns
    -------
    log_z (n,), outer (M, K, K) (times A: the counts), la (R, K), ls (S, W, K), each summed
    over chunks (or halves) in order.
    """
    import numba

    n = len(lengths)
    M, K = A.shape[0], A.shape[1]
    AT = np.ascontiguousarray(A.transpose(0, 2, 1))
    threads = numba.get_num_threads()
    work = int(lengths.sum()) * K * K
    log_z = np.zeros(n)
    keep = q is not None
    t_store = max(1, int(lengths.max()) if n else 1)
    la_shape, ls_shape = reductions
    eligible = not _SERIAL_ONLY and threads >= 2 and work >= PARALLEL_MIN_WORK

    # a single sequence is split in two halves met from both ends, on two threads if
    # there are, else one after the other: chosen by the data, so the bits are the same
    if n == 1 and work >= PARALLEL_MIN_WORK:
        key = (entry.module.__name__, "split", work)
        threaded = eligible and (not ADAPT or _chooser.pick(key))
        split = entry.split if threaded else entry.split_serial
        outer = np.zeros((2, M, K, K))
        ltot = np.zeros((2, *la_shape))
        stot = np.zeros((2, *ls_shape))
        part = np.zeros(2)
        store = q[0] if keep else np.empty((t_store, K))
        m = max(1, int(lengths[0]) // 2)
        args = (p0, A, AT, index, lengths, pairs, keep, store, np.empty((2, K)), outer, ltot,
                stot, part, *data)

        def phases():
            for phase in (0, 1):
                fb_modules.call(entry.module, split, phase, m, 0, *args)

        if eligible:
            _timed(key, threaded, phases)
        else:
            phases()
        log_z[0] = part.sum()
        return log_z, outer.sum(axis=0), ltot.sum(axis=0), stot.sum(axis=0)

    starts = chunk_starts(lengths, chunk_count(work))
    n_chunks = len(starts) - 1
    eligible = eligible and n_chunks > 1
    key = (entry.module.__name__, "chunks", n_chunks, work)
    threaded = eligible and (not ADAPT or _chooser.pick(key))
    slots = threads if threaded else 1
    store = np.empty((1, 1, K)) if keep else np.empty((slots, t_store, K))
    outer = np.zeros((n_chunks, M, K, K))
    ltot = np.zeros((n_chunks, *la_shape))
    stot = np.zeros((n_chunks, *ls_shape))
    qq = q if keep else np.zeros((1, 1, K))
    args = (starts, p0, A, AT, index, lengths, pairs, keep, qq, store, outer, ltot, stot, log_z,
            *data)
    if not eligible:  # no choice to make
        fb_modules.call(entry.module, entry.chunks_serial, *args)
    elif not threaded:
        _timed(key, False, fb_modules.call, entry.module, entry.chunks_serial, *args)
    else:
        # chunks handed out one at a time: with numba's default static split a region
        # lasts as long as its slowest thread, e.g. one sharing its core with a process
        previous = numba.set_parallel_chunksize(1)
        try:
            _timed(key, True, fb_modules.call, entry.module, entry.chunks, *args)
        finally:
            numba.set_parallel_chunksize(previous)
    # chunk order, not thread order: the sums do not depend on the scheduling
    return log_z, outer.sum(axis=0), ltot.sum(axis=0), stot.sum(axis=0)
