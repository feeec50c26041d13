"""The compiled (numba) forward-backward kernels against the numpy version and brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.special import logsumexp

pytest.importorskip("numba")

from fabdsl.engine import fb_compiled, fb_driver  # noqa: E402
from fabdsl.engine.fb_compiled import forward_backward_indexed  # noqa: E402
from fabdsl.engine.forward_backward import forward_backward  # noqa: E402


@pytest.fixture(params=["serial", "threads"])
def mode(request, monkeypatch):
    """Run on the calling thread, or force the threaded modes however small the problem:
    chunks of sequences when there are at least as many sequences as threads, else each
    sequence split between a forward and a backward thread."""
    if request.param == "threads":
        import numba

        if numba.get_num_threads() < 2:
            pytest.skip("one numba thread")
        monkeypatch.setattr(fb_driver, "PARALLEL_MIN_WORK", 0)
        monkeypatch.setattr(fb_driver, "ADAPT", False)  # always the threads
    return request.param


def _stochastic(rng, shape):
    m = rng.gamma(0.7, size=shape) + 1e-3
    return m / m.sum(axis=-1, keepdims=True)


def _numpy_fb(log_e, log_p0, A, index, lengths):
    """The numpy forward-backward with callables built from the stack A and the index."""
    n, T, K = log_e.shape
    M = A.shape[0]
    counts = np.zeros((M, K, K))

    def transition(t0, t1):
        if M == 1:
            return A[0][None, None]
        return A[index[:, t0:t1]]

    def accumulate(t0, t1, xi):
        if M == 1:
            counts[0] += xi.sum(axis=(0, 1))
            return
        onehot = index[:, t0:t1, None] == np.arange(M)
        counts[...] += np.einsum("nla,nlij->aij", onehot, xi)

    q, log_z = forward_backward(log_e, log_p0, transition, lengths, accumulate)
    return q, log_z, counts


def _problem(rng, n, T, K, M, lengths, scale=3.0):
    log_e = scale * rng.normal(size=(n, T, K))
    log_p0 = np.log(_stochastic(rng, K))
    A = _stochastic(rng, (M, K, K))
    index = rng.integers(0, M, size=(n, T))
    return log_e, log_p0, A, index, np.asarray(lengths)


def test_available():
    assert fb_compiled.available()


@pytest.mark.parametrize("K", [1, 2, 3, 4])
@pytest.mark.parametrize("M", [1, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_indexed_equals_numpy(K, M, seed, mode):
    rng = np.random.default_rng(100 * K + 10 * M + seed)
    lengths = [7, 1, 4, 7, 2]
    log_e, log_p0, A, index, lengths = _problem(rng, 5, 7, K, M, lengths)
    q, log_z, counts = forward_backward_indexed(log_e, log_p0, A, index, lengths)
    q_ref, log_z_ref, counts_ref = _numpy_fb(log_e, log_p0, A, index, lengths)
    np.testing.assert_allclose(q, q_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(log_z, log_z_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(counts, counts_ref, rtol=0, atol=1e-10)
    assert np.all(q[1, 1:] == 0) and np.all(q[4, 2:] == 0)


@pytest.mark.parametrize("M", [1, 2])
@pytest.mark.parametrize("lengths", [[1300, 257, 1, 512, 513, 256, 255], [1300], [1], [2],
                                     [3]])
def test_indexed_across_block_boundaries(M, lengths, mode):
    """Lengths past the exp block (256) and the flush interval (512), -inf emissions; one
    sequence (split between two threads in "threads" mode) of various lengths. A
    sequence's backward pass reuses the emissions of the forward pass's last block (one
    block, 256 steps or fewer, holds a whole sequence): lengths on either side of a block
    boundary check that it reuses the right ones."""
    rng = np.random.default_rng(7 + M)
    T = max(lengths)
    log_e, log_p0, A, index, lengths = _problem(rng, len(lengths), T, 3, M, lengths,
                                                scale=20.0)
    log_e[0, 100:400:3, 1] = -np.inf  # state 1 impossible on those steps (if any)
    q, log_z, counts = forward_backward_indexed(log_e, log_p0, A, index, lengths)
    q_ref, log_z_ref, counts_ref = _numpy_fb(log_e, log_p0, A, index, lengths)
    np.testing.assert_allclose(q, q_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(log_z, log_z_ref, rtol=1e-12)
    np.testing.assert_allclose(counts, counts_ref, rtol=1e-10, atol=1e-10)
    assert np.all(q[0, 100:400:3, 1] == 0)


def test_indexed_against_brute_force(mode):
    rng = np.random.default_rng(3)
    T, K, M = 4, 2, 2
    log_e, log_p0, A, index, lengths = _problem(rng, 3, T, K, M, [4, 3, 1])
    q, log_z, counts = forward_backward_indexed(log_e, log_p0, A, index, lengths)
    counts_ref = np.zeros((M, K, K))
    for i, L in enumerate(lengths):
        paths = list(itertools.product(range(K), repeat=int(L)))
        logp = np.array([
            log_p0[p[0]] + sum(log_e[i, t, p[t]] for t in range(L))
            + sum(np.log(A[index[i, t], p[t - 1], p[t]]) for t in range(1, L))
            for p in paths
        ])
        assert log_z[i] == pytest.approx(logsumexp(logp), rel=1e-12)
        prob = np.exp(logp - logsumexp(logp))
        q_ref = np.zeros((T, K))
        for w, p in zip(prob, paths, strict=True):
            for t in range(L):
                q_ref[t, p[t]] += w
            for t in range(1, L):
                counts_ref[index[i, t], p[t - 1], p[t]] += w
        np.testing.assert_allclose(q[i], q_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(counts, counts_ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("case", ["flat", "sticky against the data", "mixed"])
def test_rescaling_where_the_sums_leave_their_range(case, mode):
    """The recursions rescale their vectors only when a sum leaves [LOW, HIGH]
    (fb_passes). "flat": emissions nearly equal, so a sum shrinks slowly and goes
    hundreds of steps unrescaled; "sticky against the data": a chain that stays put where
    the data say move, so every step's sum is below 1e-40 and every step rescales; "mixed":
    runs of both, and a state impossible on some steps. Against the numpy version, which
    normalises every step."""
    rng = np.random.default_rng(21)
    n, T, K = 3, 3000, 4
    if case == "flat":
        log_e = 1e-3 * rng.normal(size=(n, T, K))
        A = _stochastic(rng, (1, K, K))
    else:
        A = np.full((1, K, K), 1e-45)
        A[0][np.diag_indices(K)] = 1.0
        A /= A.sum(axis=-1, keepdims=True)
        states = np.arange(T) % K  # the data move every step
        log_e = np.full((n, T, K), -200.0)
        log_e[:, np.arange(T), states] = 0.0
        if case == "mixed":
            log_e[:, 1000:2000] = 1e-3 * rng.normal(size=(n, 1000, K))
            log_e[1, 1500:1700:7, 2] = -np.inf
    log_p0 = np.log(_stochastic(rng, K))
    lengths = np.array([T, T - 1, 977])
    q, log_z, counts = forward_backward_indexed(log_e, log_p0, A, None, lengths)
    q_ref, log_z_ref, counts_ref = _numpy_fb(log_e, log_p0, A, None, lengths)
    np.testing.assert_allclose(log_z, log_z_ref, rtol=1e-12)
    np.testing.assert_allclose(q, q_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(counts, counts_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(q[0].sum(axis=-1), 1.0, rtol=1e-12)


@pytest.fixture(scope="module")
def long_problem():
    """T = 200 000, K = 3, with the numpy version's results (computed once: ~3 s)."""
    rng = np.random.default_rng(11)
    T, K = 200_000, 3
    log_e, log_p0, A, _, lengths = _problem(rng, 1, T, K, 1, [T])
    _, log_z_ref, counts_ref = _numpy_fb(log_e, log_p0, A, None, lengths)
    return log_e, log_p0, A, lengths, log_z_ref, counts_ref


def test_long_sequence_log_z(long_problem, mode):
    log_e, log_p0, A, lengths, log_z_ref, counts_ref = long_problem
    T = lengths[0]
    q, log_z, counts = forward_backward_indexed(log_e, log_p0, A[0], None, lengths)
    assert np.isfinite(log_z[0])
    assert log_z[0] == pytest.approx(log_z_ref[0], rel=1e-9)
    np.testing.assert_allclose(counts, counts_ref, rtol=1e-9)
    assert counts.sum() == pytest.approx(T - 1, rel=1e-12)
    np.testing.assert_allclose(q.sum(axis=-1), 1.0, rtol=1e-12)


def test_pair_counts_off_and_bad_index():
    rng = np.random.default_rng(5)
    log_e, log_p0, A, index, lengths = _problem(rng, 2, 5, 3, 2, [5, 3])
    q, log_z, counts = forward_backward_indexed(log_e, log_p0, A, index, lengths,
                                                pair_counts=False)
    assert counts is None
    q_ref, log_z_ref, _ = _numpy_fb(log_e, log_p0, A, index, lengths)
    np.testing.assert_allclose(q, q_ref, atol=1e-12)
    index[1, 4] = 7  # beyond sequence 1's length: ignored
    forward_backward_indexed(log_e, log_p0, A, index, lengths)
    index[0, 2] = 2
    with pytest.raises(ValueError, match="index values"):
        forward_backward_indexed(log_e, log_p0, A, index, lengths)


@pytest.mark.parametrize("n", [1, 7, 400, 2**16 + 5])
def test_chunk_starts_partition_the_sequences(n):
    """Contiguous chunks covering every sequence once, of about equal steps; the cached
    answer (few sequences) is the computed one."""
    lengths = np.random.default_rng(n).integers(0, 60, size=n)
    for count in (1, 3, 64):
        starts = fb_compiled._chunk_starts(lengths, count)
        assert starts[0] == 0 and starts[-1] == n and np.all(np.diff(starts) > 0)
        assert len(starts) - 1 <= count
        np.testing.assert_array_equal(starts, fb_compiled._starts(lengths, count))
        if n > 10 * count:
            steps = np.add.reduceat(lengths, starts[:-1])
            assert steps.max() <= lengths.sum() / (len(starts) - 1) + 2 * lengths.max()


def _assert_one_thread_as_two(monkeypatch, log_e, log_p0, A, index, lengths):
    """The threaded kernel and the kernel of a `jobs` worker (serial_only) agree bitwise."""
    monkeypatch.setattr(fb_driver, "PARALLEL_MIN_WORK", 0)
    monkeypatch.setattr(fb_driver, "ADAPT", False)  # always the threads
    threaded = fb_compiled.forward_backward_indexed(log_e, log_p0, A, index, lengths)
    monkeypatch.setattr(fb_driver, "_SERIAL_ONLY", True)
    serial = fb_compiled.forward_backward_indexed(log_e, log_p0, A, index, lengths)
    for a, b in zip(threaded, serial, strict=True):
        np.testing.assert_array_equal(a, b)


def test_one_thread_and_two_give_the_same_bits(monkeypatch):
    """Chunks follow the data, not the threads, so a `jobs` worker (one thread) sums as
    the threaded parent does: the basis of --jobs giving the serial result bit for bit."""
    import numba

    if numba.get_num_threads() < 2:
        pytest.skip("one numba thread")
    rng = np.random.default_rng(11)
    n, T, K = 300, 40, 6
    log_e = rng.normal(size=(n, T, K))
    A = _stochastic(rng, (2, K, K))
    index = rng.integers(0, 2, size=(n, T))
    lengths = rng.integers(1, T + 1, size=n)
    log_p0 = np.log(np.full(K, 1.0 / K))
    assert fb_compiled.chunk_count(int(lengths.sum()) * K * K) > 1
    _assert_one_thread_as_two(monkeypatch, log_e, log_p0, A, index, lengths)


def test_a_split_sequence_gives_the_same_bits_on_one_thread(monkeypatch):
    """One long sequence is met from both ends on two threads, or one after the other
    on one: the same arithmetic either way."""
    import numba

    if numba.get_num_threads() < 2:
        pytest.skip("one numba thread")
    rng = np.random.default_rng(12)
    T, K = 3000, 5
    log_e = rng.normal(size=(1, T, K))
    A = _stochastic(rng, (1, K, K))
    log_p0 = np.log(np.full(K, 1.0 / K))
    lengths = np.array([T])
    _assert_one_thread_as_two(monkeypatch, log_e, log_p0, A, None, lengths)


# ---- the threaded or serial mode, chosen by measured time --------------------------------------


def test_mode_chooser_follows_the_faster_mode():
    """Threads first, then the calling thread, each first run unrecorded; then the mode
    whose recent runs were faster, the other retried every PROBE calls; one slow run
    changes nothing, and a slowed mode is left within SAMPLES runs."""
    chooser = fb_driver.ModeChooser()
    key = "k"
    cost = {True: 1.0, False: 2.0}  # threads faster
    picks = []
    for _ in range(3 * chooser.PROBE):
        mode = chooser.pick(key)
        picks.append(mode)
        chooser.record(key, mode, cost[mode])
    probing = 2 * (chooser.SAMPLES + 1)
    assert picks[:probing] == [True] * (chooser.SAMPLES + 1) + [False] * (chooser.SAMPLES + 1)
    rest = picks[probing:]
    # every PROBE-th call tries the slower mode once; the others take the faster
    calls = range(probing + 1, 3 * chooser.PROBE + 1)
    assert rest == [call % chooser.PROBE != 0 for call in calls]
    mode = chooser.pick(key)
    assert mode is True
    chooser.record(key, True, 10.0)  # one slow run: still threads
    assert chooser.pick(key) is True
    chooser.record(key, True, cost[True])
    cost[True] = 10.0  # a busy core: threads now wait
    after = []
    for _ in range(chooser.SAMPLES + 3):
        mode = chooser.pick(key)
        after.append(mode)
        chooser.record(key, mode, cost[mode])
    assert after[-1] is False and after.count(True) <= chooser.SAMPLES
    assert chooser.pick("other") is True  # keys are independent


def test_adaptive_mode_gives_the_same_bits(monkeypatch):
    """Whichever mode the chooser takes call by call, the E-step's bits are the same."""
    import numba

    if numba.get_num_threads() < 2:
        pytest.skip("one numba thread")
    monkeypatch.setattr(fb_driver, "PARALLEL_MIN_WORK", 0)
    monkeypatch.setattr(fb_driver, "ADAPT", True)
    chooser = fb_driver.ModeChooser()
    monkeypatch.setattr(fb_driver, "_chooser", chooser)
    for lengths in (np.random.default_rng(13).integers(20, 60, size=400), np.array([500])):
        assert len(lengths) == 1 or fb_driver.chunk_count(int(lengths.sum()) * 16) > 1
        rng = np.random.default_rng(14)
        log_e, log_p0, A, index, lengths = _problem(rng, len(lengths), int(lengths.max()), 4,
                                                    2, lengths)
        runs = [forward_backward_indexed(log_e, log_p0, A, index, lengths)
                for _ in range(2 * (chooser.SAMPLES + 1) + 2)]
        for run in runs[1:]:
            for a, b in zip(runs[0], run, strict=True):
                np.testing.assert_array_equal(a, b)
    modes = [{m for m in (True, False) if state[m]} for state in chooser._keys.values()]
    assert len(modes) == 2 and all(m == {True, False} for m in modes)  # both modes ran


@pytest.mark.parametrize("template", ["fb_passes.py", "viterbi_passes.py"])
def test_jit_options_as_this_numba_takes_them(template, monkeypatch):
    """The passes run without numba's reference counting (its private `_nrt` option);
    a numba without that option gets the templates with it removed, not a compile error.
    The option is set in one line of each template, which `options_known` rewrites."""
    from pathlib import Path

    text = (Path(fb_driver.__file__).parent / template).read_text(encoding="utf-8")
    assert text.count(fb_driver._NO_RC_LINE) == 1

    def jit_options(source):
        namespace = {}
        exec(compile(source, template, "exec"), namespace)  # the template: plain Python
        return namespace["_JIT"]

    assert fb_driver._takes_nrt_option()  # the numba the tests run with has it
    assert fb_driver.options_known(text) == text
    found = jit_options(text)
    assert found["_forward" if template.startswith("viterbi") else "_forward_first"][
        "_nrt"] is False
    monkeypatch.setattr(fb_driver, "_takes_nrt_option", lambda: False)
    plain = fb_driver.options_known(text)
    assert plain != text
    assert all("_nrt" not in options for options in jit_options(plain).values())
    assert set(jit_options(plain)) == set(found)
