"""The generated fused E-step against the numpy path it replaces.

Reference: the compiled family's numpy log-densities (`FamilyEmission.log_density`), tilted
as the engine tilts them, the numpy forward-backward (`fabdsl.engine.forward_backward`)
with the transition stack chosen per step by the index, and `ClosedFormMStep.statistics`
with the posterior as weights. Every reduction of the fused pass must agree to 1e-9
relative, for families the compiler derived from declarations (not hand-written kernels).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

pytest.importorskip("numba")

import fabdsl as fd  # noqa: E402
from fabdsl.compiler import fused  # noqa: E402
from fabdsl.compiler.emissions import FamilyEmission  # noqa: E402
from fabdsl.compiler.family import CompiledFamily  # noqa: E402
from fabdsl.engine import fb_driver, fb_fused  # noqa: E402
from fabdsl.engine.forward_backward import forward_backward  # noqa: E402
from fabdsl.language.model import Variable  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
S = sp.Symbol("s", real=True)
RTOL = 1e-9


class Poisson(fd.Family):
    """A user family with a special function of the data (lgamma) and a closed form."""

    parameters = {"rate": fd.positive}
    support = None

    def log_density(self, x, rate):
        return x * sp.log(rate) - rate - sp.loggamma(x + 1)


class BesselWeighted(fd.Family):
    """A data term numba has no implementation of (besseli): closed-form M-step, unfusable."""

    parameters = {"scale": fd.positive}

    def log_density(self, x, scale):
        return -sp.log(scale) - x**2 / (2 * scale**2) + sp.log(sp.besseli(0, x))


def fused_estep(fam, x, lengths, values, params, log_p0, A, index=None, *, centres=None,
                **options):
    """One fused pass of `fam`: the compiler's description (`fused_kernel`) run by the
    engine's kernel, as the engine's E-step does."""
    return fb_fused.fused_forward_backward(x, lengths, log_p0=log_p0, A=A, index=index,
                                           **fused.fused_kernel(fam, values, params, centres),
                                           **options)


def compile_family(family, space):
    if space.dim is None:
        symbols = (sp.Symbol("o", real=True),)
    else:
        symbols = tuple(sp.Symbol(f"o{j}", real=True) for j in range(space.dim))
    return CompiledFamily(family, Variable("observation", "observations", space, symbols), S,
                          "test")


def gaussian_hmm_family():
    """The Normal of models/gaussian_hmm.py, as `fd.load_model` compiles it."""
    return fd.load_model(ROOT / "models" / "gaussian_hmm.py").observation


def _stochastic(rng, shape):
    m = rng.gamma(0.7, size=shape) + 1e-2
    return m / m.sum(axis=-1, keepdims=True)


# ---- problems: (family, data, state values, parameters) ----------------------------------


def _real_data(rng, n, T, width=1, missing=0.15, offset=3.0):
    x = offset + rng.normal(size=(n, T, width)) * 2.0
    x[rng.random((n, T)) < missing] = np.nan  # whole rows missing
    return x


def normal_free(rng, n, T, K):
    fam = gaussian_hmm_family()
    params = {"loc": 3.0 + rng.normal(size=(K, 1)) * 2, "scale": rng.uniform(0.7, 2.5, (K, 1))}
    return fam, _real_data(rng, n, T), np.arange(1.0, K + 1), params


def normal_vector(rng, n, T, K):
    fam = compile_family(fd.Normal(), fd.Real(2))
    params = {"loc": 3.0 + rng.normal(size=(K, 2)) * 2, "scale": rng.uniform(0.7, 2.5, (K, 2))}
    x = _real_data(rng, n, T, width=2)
    x[0, 1, 1] = np.nan  # one entry of a row missing: the whole row is
    return fam, x, np.arange(1.0, K + 1), params


def normal_at_state(rng, n, T, K):
    fam = compile_family(fd.Normal(loc=S, scale=fd.free(fd.positive)), fd.Real())
    values = np.linspace(0.0, 6.0, K)
    return fam, _real_data(rng, n, T), values, {"scale": rng.uniform(0.7, 2.5, (K, 1))}


def normal_fixed(rng, n, T, K):
    fam = compile_family(fd.Normal(loc=S, scale=1.5), fd.Real())
    return fam, _real_data(rng, n, T), np.linspace(0.0, 6.0, K), {}


def categorical(rng, n, T, K):
    fam = compile_family(fd.Categorical(), fd.Discrete(4))
    x = rng.integers(0, 4, size=(n, T, 1)).astype(float)
    x[rng.random((n, T)) < 0.15] = np.nan
    return fam, x, np.arange(1.0, K + 1), {"probs": _stochastic(rng, (K, 4))}


def poisson(rng, n, T, K):
    fam = compile_family(Poisson(), fd.Real())
    x = rng.poisson(4.0, size=(n, T, 1)).astype(float)
    x[rng.random((n, T)) < 0.15] = np.nan
    return fam, x, np.arange(1.0, K + 1), {"rate": rng.uniform(1.0, 8.0, (K, 1))}


PROBLEMS = {"normal (gaussian_hmm.py)": normal_free, "normal 2-d": normal_vector,
            "normal loc=s": normal_at_state, "normal fixed": normal_fixed,
            "categorical": categorical, "poisson (user family)": poisson}
LENGTHS = [9, 0, 1, 6, 2, 9, 4]


# ---- the reference ------------------------------------------------------------------------


def reference(fam, x, lengths, values, params, log_p0, A, index, log_term, depart_term,
              centres):
    """Everything the fused pass returns, from (n, T, K) arrays and the numpy kernel."""
    n, T, _ = x.shape
    K = len(values)
    M = A.shape[0]
    mask = np.arange(T)[None, :] < lengths[:, None]
    emission = FamilyEmission(fam, x, mask, False)
    log_e = emission.log_density(params, values)
    log_e = log_e + emission.observed[..., None] * log_term
    departs = np.arange(T)[None, :] < (lengths - 1)[:, None]
    log_e = log_e + departs[..., None] * depart_term
    counts = np.zeros((M, K, K))

    def transition(t0, t1):
        return A[index[:, t0:t1]] if M > 1 else A[0][None, None]

    def accumulate(t0, t1, xi):
        onehot = index[:, t0:t1, None] == np.arange(M)
        counts[...] += np.einsum("nla,nlij->aij", onehot, xi)

    q, log_z = forward_backward(log_e, log_p0, transition, lengths, accumulate)
    w = q[emission.observed]
    out = {"log_z": log_z, "expected": float(np.sum(q * log_e)),
           "expected_log_f": float(np.sum(q * emission.log_density(params, values))),
           "occupancy": q.sum(axis=(0, 1)),
           "observed_occupancy": w.sum(axis=0), "first": q[:, 0].sum(axis=0),
           "counts": counts, "q": q, "emission": emission, "weights": w}
    if fam.mstep is not None:
        out["stats"] = fam.mstep.statistics(emission.x, w, values, centres)
    return out


def close(actual, expected, rtol=RTOL):
    """Equal to rtol relative to the largest entry (statistics have entries near 0)."""
    actual, expected = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape
    scale = max(1.0, float(np.max(np.abs(expected)))) if expected.size else 1.0
    np.testing.assert_allclose(actual, expected, rtol=0, atol=rtol * scale)


def setup(name, seed, K=3, M=1, lengths=LENGTHS, tilt=False):
    rng = np.random.default_rng(seed)
    lengths = np.asarray(lengths)
    n, T = len(lengths), max(int(lengths.max()), 1)
    fam, x, values, params = PROBLEMS[name](rng, n, T, K)
    log_p0 = np.log(_stochastic(rng, K))
    A = _stochastic(rng, (M, K, K))
    index = rng.integers(0, M, size=(n, T))
    log_term = -rng.uniform(0.1, 2.0, K) if tilt else np.zeros(K)
    depart_term = -rng.uniform(0.1, 2.0, K) if tilt else np.zeros(K)
    centres = None
    if fam.mstep is not None and fam.mstep.centred:
        centres = 3.0 + rng.normal(size=(K, fam.width))  # near the data, not its means
    return fam, x, lengths, values, params, log_p0, A, index, log_term, depart_term, centres


def run_both(name, seed, return_q=True, **kw):
    fam, x, lengths, values, params, log_p0, A, index, log_term, depart_term, centres = \
        setup(name, seed, **kw)
    got = fused_estep(fam, x, lengths, values, params, log_p0, A, index, centres=centres,
                            log_term=log_term, depart_term=depart_term, return_q=return_q)
    ref = reference(fam, x, lengths, values, params, log_p0, A, index, log_term, depart_term,
                    centres)
    return fam, got, ref


def check_all(fam, got, ref):
    close(got.log_z, ref["log_z"])
    assert got.expected == pytest.approx(ref["expected"], rel=RTOL)
    close(got.occupancy, ref["occupancy"])
    close(got.observed_occupancy, ref["observed_occupancy"])
    close(got.first, ref["first"])
    close(got.counts, ref["counts"])
    if got.q is not None:
        close(got.q, ref["q"])
    if fam.mstep is None:  # the one statistic: the log-density, summed under q
        assert got.stats.shape[0] == 1
        assert got.stats.sum() == pytest.approx(ref["expected_log_f"], rel=RTOL)
        return
    n_m = fused.fused_functions(fam).n_mstep_stats
    assert n_m == len(ref["stats"])
    for mine, theirs in zip(got.stats[:n_m], ref["stats"], strict=True):
        close(mine, theirs)


# ---- the tests ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_reductions_equal_numpy(name):
    fam, got, ref = run_both(name, seed=1)
    check_all(fam, got, ref)


@pytest.mark.parametrize("name", ["normal (gaussian_hmm.py)", "categorical", "normal loc=s"])
def test_index_and_tilt(name):
    """Three transition matrices chosen per step, a per-state term on observed steps and
    another on departing steps (the FAB factors), variable lengths with 0 and 1."""
    fam, got, ref = run_both(name, seed=2, K=4, M=3, tilt=True)
    check_all(fam, got, ref)


# The threaded entries are one template for every reader, and compiling them costs up to
# a minute per family: they run for one family, the serial ones for two
@pytest.mark.parametrize("name, mode", [("normal (gaussian_hmm.py)", "serial"),
                                        ("normal (gaussian_hmm.py)", "threads"),
                                        ("categorical", "serial")])
def test_threaded_modes(name, mode, monkeypatch):
    """On the calling thread, or the threaded modes however small the problem: chunks of
    sequences (at least as many sequences as threads), then one sequence split between
    two threads."""
    if mode == "threads":
        import numba

        if numba.get_num_threads() < 2:
            pytest.skip("one numba thread")
        monkeypatch.setattr(fb_driver, "PARALLEL_MIN_WORK", 0)
        monkeypatch.setattr(fb_driver, "ADAPT", False)  # always the threads
    for lengths in (LENGTHS, [40]):
        fam, got, ref = run_both(name, seed=3, K=3, M=2, lengths=lengths, tilt=True)
        check_all(fam, got, ref)


def test_threaded_results_do_not_depend_on_scheduling(monkeypatch):
    import numba

    if numba.get_num_threads() < 2:
        pytest.skip("one numba thread")
    monkeypatch.setattr(fb_driver, "PARALLEL_MIN_WORK", 0)
    monkeypatch.setattr(fb_driver, "ADAPT", False)  # always the threads
    lengths = np.random.default_rng(4).integers(0, 60, size=37)
    runs = [run_both("normal (gaussian_hmm.py)", 4, return_q=False, lengths=lengths)[1]
            for _ in range(3)]
    for r in runs[1:]:
        for field in ("log_z", "occupancy", "first", "counts", "stats"):
            assert np.array_equal(getattr(r, field), getattr(runs[0], field))
        assert r.expected == runs[0].expected


def test_serial_only_is_respected(monkeypatch):
    """A forked worker (serial_only) never enters a parallel region, and gives the bits
    of the threaded run: the mode (chunks, or one sequence split in two) follows the
    data, and only whether its pieces run on two threads follows serial_only."""
    monkeypatch.setattr(fb_driver, "PARALLEL_MIN_WORK", 0)
    monkeypatch.setattr(fb_driver, "ADAPT", False)  # always the threads
    threaded = run_both("normal (gaussian_hmm.py)", 5, lengths=[30])[1]
    monkeypatch.setattr(fb_driver, "_SERIAL_ONLY", True)
    serial = run_both("normal (gaussian_hmm.py)", 5, lengths=[30])[1]
    assert np.array_equal(threaded.log_z, serial.log_z)
    assert np.array_equal(threaded.stats, serial.stats)


def test_without_q_same_reductions():
    fam, got, ref = run_both("normal loc=s", seed=6, return_q=False)
    assert got.q is None
    check_all(fam, got, ref)


def test_all_missing_and_empty():
    """Sequences of length 0 only, and a sequence with every value missing."""
    fam, x, lengths, values, params, log_p0, A, index, *_ = setup("normal (gaussian_hmm.py)", 7)
    c = np.zeros((3, 1))
    r = fused_estep(fam, x, np.zeros(len(lengths), int), values, params, log_p0, A,
                          centres=c)
    assert np.all(r.log_z == 0) and r.occupancy.sum() == 0 and r.counts.sum() == 0
    x[:] = np.nan
    got = fused_estep(fam, x, lengths, values, params, log_p0, A, centres=c,
                            return_q=True)
    ref = reference(fam, x, lengths, values, params, log_p0, A[:1], index * 0, np.zeros(3),
                    np.zeros(3), c)
    close(got.log_z, ref["log_z"])
    close(got.q, ref["q"])
    assert np.all(got.stats == 0) and np.all(got.observed_occupancy == 0)


@pytest.mark.parametrize("name", ["normal (gaussian_hmm.py)", "normal 2-d", "normal loc=s",
                                  "categorical", "poisson (user family)"])
def test_mstep_from_fused_sums_equals_fit(name):
    """The family's own M-step on the fused sums gives what `fit` gives on the posterior:
    centred at the weighted means (as fit centres), and at one-iteration-old centres."""
    fam, x, lengths, values, params, log_p0, A, index, log_term, depart_term, centres = \
        setup(name, 8)
    ref = reference(fam, x, lengths, values, params, log_p0, A, index, log_term, depart_term,
                    centres)
    em, w = ref["emission"], ref["weights"]
    expected = fam.fit(em.x, w, values, params, em.floor)
    if fam.mstep.centred:
        means = (w.T @ em.x) / w.sum(axis=0)[:, None]
        candidates = [means, centres]
    else:
        candidates = [None]
    for c in candidates:
        got = fused_estep(fam, x, lengths, values, params, log_p0, A, index, centres=c)
        if fam.mstep.centred:
            close(fused.weighted_means(fam, got, c), means)
        new = fused.closed_form_params(fam, got, values, c, params, em.floor)
        assert set(new) == set(expected)
        for key in expected:
            close(new[key], expected[key], rtol=1e-8)


def test_generated_code_hoists_parameter_terms():
    """The per-step Normal is a polynomial in x: no log or division left in it."""
    f = fused.fused_functions(gaussian_hmm_family())
    logpdf = f.source.split("def stats")[0]
    assert "math.log" not in logpdf and "/" not in logpdf
    assert f.centred and f.n_stats == f.n_mstep_stats + 2  # + parameter-free part, + x
    assert fused.fused_functions(gaussian_hmm_family()) is f  # cached by its expressions


def test_unfusable_families_are_reported():
    laplace = compile_family(fd.Laplace(), fd.Real())
    assert laplace.mstep.kind == "numerical"
    with pytest.raises(fused.NotFusableError, match="numerical"):
        fused.fused_functions(laplace)
    assert fused.try_fused_functions(laplace) is None
    bessel = compile_family(BesselWeighted(), fd.Real())
    assert bessel.mstep.kind == "closed-form"
    with pytest.raises(NotImplementedError, match="besseli"):
        fused.fused_functions(bessel)
    mixture = fd.load_model(ROOT / "models" / "paper_synthetic_mixture.py").policy
    with pytest.raises(fused.NotFusableError, match="not a plain family"):
        fused.fused_functions(mixture)


def test_bad_shapes_are_refused():
    fam, x, lengths, values, params, log_p0, A, *_ = setup("categorical", 9)
    f = fused.fused_functions(fam)
    coef = f.coefficients(fam, values, params)
    with pytest.raises(ValueError, match="coef"):
        fb_fused.fused_forward_backward(x, lengths, f.logpdf, coef[:, :, :2], log_p0, A)
    with pytest.raises(ValueError, match="stats"):
        fb_fused.fused_forward_backward(x, lengths, f.logpdf, coef, log_p0, A, n_stats=2)
    with pytest.raises(ValueError, match="index"):
        fb_fused.fused_forward_backward(x, lengths, f.logpdf, coef, log_p0,
                                        np.stack([A[0], A[0]]))


def test_observed_mask_equals_missing_values():
    """Steps excluded by `observed` are treated exactly as rows of NaN."""
    fam, x, lengths, values, params, log_p0, A, index, *_ = setup("poisson (user family)", 10)
    rng = np.random.default_rng(10)
    hide = rng.random(x.shape[:2]) < 0.3
    a = fused_estep(fam, x, lengths, values, params, log_p0, A, observed=~hide)
    y = x.copy()
    y[hide] = np.nan
    b = fused_estep(fam, y, lengths, values, params, log_p0, A)
    for field in ("log_z", "occupancy", "observed_occupancy", "first", "counts", "stats"):
        close(getattr(a, field), getattr(b, field), rtol=1e-14)


def test_impossible_state_counts_zero_in_expected():
    """A state made impossible on observed steps (log term -inf): q = 0 there, and q log e
    counts 0, not NaN (0 * -inf)."""
    fam, x, lengths, values, params, log_p0, A, index, _, _, centres = \
        setup("normal loc=s", 11)
    log_term = np.array([0.0, -np.inf, -0.5])
    got = fused_estep(fam, x, lengths, values, params, log_p0, A, log_term=log_term,
                            return_q=True)
    ref = reference(fam, x, lengths, values, params, log_p0, A, index, np.zeros(3),
                    np.zeros(3), centres)
    emission = ref["emission"]
    log_e = emission.log_density(params, values)
    log_e = np.where(emission.observed[..., None], log_e + log_term, log_e)
    q, log_z = forward_backward(log_e, log_p0, lambda t0, t1: A[0][None, None], lengths)
    close(got.log_z, log_z)
    close(got.q, q)
    assert np.all(got.q[..., 1][emission.observed] == 0)
    with np.errstate(invalid="ignore"):  # 0 * -inf, discarded by the where
        expected = float(np.sum(np.where(q > 0, q * log_e, 0.0)))
    assert np.isfinite(got.expected)
    assert got.expected == pytest.approx(expected, rel=RTOL)


# ---- several emissions in one pass ----------------------------------------------------------


def _check_several(names, weighted, missing, seed, lengths=(9, 0, 1, 6, 2, 9, 4)):
    """Emissions `names` (of PROBLEMS) in one pass against the numpy path: the log
    emission is the sum over emissions of log f + tilt, times w_t for a weighted one, plus
    the depart term; a weighted emission's occupancy and statistics carry w_t, as the
    numpy path's w q does. `missing`: each emission's own missing rows (not dense), else
    none (dense)."""
    rng = np.random.default_rng(seed)
    lengths = np.array(lengths)
    n, T, K, M = len(lengths), int(lengths.max()), 3, 2
    values = np.arange(1.0, K + 1)
    mask = np.arange(T)[None, :] < lengths[:, None]
    emissions, passes = [], []
    for name, weigh in zip(names, weighted, strict=True):
        fam, x, _, params = PROBLEMS[name](rng, n, T, K)
        if not missing:
            x = np.where(np.isnan(x), np.nanmin(x), x)
        centres = 3.0 + rng.normal(size=(K, fam.width)) if (
            fam.mstep is not None and fam.mstep.centred) else None
        tilt = -rng.uniform(0.1, 2.0, K)
        emissions.append((fam, FamilyEmission(fam, x, mask, weigh), params, centres, tilt))
        passes.append(fb_fused.FusedEmission(
            x=x, **fused.fused_kernel(fam, values, params, centres), log_term=tilt,
            weighted=weigh))
    w = rng.uniform(0.2, 2.0, (n, T))
    log_p0 = np.log(_stochastic(rng, K))
    A = _stochastic(rng, (M, K, K))
    index = rng.integers(0, M, size=(n, T))
    depart = -rng.uniform(0.1, 2.0, K)
    got = fb_fused.fused_passes(passes, lengths, log_p0, A, index,
                                weights=w if any(weighted) else None, depart_term=depart,
                                return_q=True)

    departs = np.arange(T)[None, :] < (lengths - 1)[:, None]
    log_e = departs[..., None] * depart
    lfs = []
    for (_, e, params, _, tilt), weigh in zip(emissions, weighted, strict=True):
        lf = e.log_density(params, values)
        lfs.append(lf)
        term = lf + e.observed[..., None] * tilt
        log_e = log_e + (w[..., None] * term if weigh else term)
    counts = np.zeros((M, K, K))

    def accumulate(t0, t1, xi):
        counts[...] += np.einsum("nla,nlij->aij", index[:, t0:t1, None] == np.arange(M), xi)

    q, log_z = forward_backward(log_e, log_p0, lambda t0, t1: A[index[:, t0:t1]], lengths,
                                accumulate)
    for r in got:  # the shared sums, the same in each emission's result
        close(r.log_z, log_z)
        close(r.q, q)
        close(r.occupancy, q.sum(axis=(0, 1)))
        close(r.first, q[:, 0].sum(axis=0))
        close(r.counts, counts)
        assert r.expected == pytest.approx(float(np.sum(q * log_e)), rel=RTOL)
    for r, (fam, e, params, centres, _), lf, weigh in zip(got, emissions, lfs, weighted,
                                                         strict=True):
        g = q * w[..., None] if weigh else q
        close(r.observed_occupancy, g[e.observed].sum(axis=0))
        # E_q[(w) log f] from the sums, as the criterion takes it
        assert fused.expected_log_density(fam, r, values, centres, params) == \
            pytest.approx(float(np.sum(g * lf)), rel=RTOL)
        if fam.mstep is None:
            continue
        n_m = fused.fused_functions(fam).n_mstep_stats
        for mine, theirs in zip(r.stats[:n_m],
                                fam.mstep.statistics(e.x, g[e.observed], values, centres),
                                strict=True):
            close(mine, theirs)


@pytest.mark.parametrize("missing", [False, True])
def test_several_emissions_one_weighted(missing):
    """An observation and a reward-weighted policy (as the paper's POMDP: an observation
    without free parameters, a Gaussian policy)."""
    _check_several(["normal fixed", "normal (gaussian_hmm.py)"], [False, True], missing, 12)


def test_weighted_emission_without_free_parameters():
    """A known policy (no free parameters: its one statistic is the log-density) weighted,
    after an observation with statistics: the weighted emission's offset, and its E_q[w log f]
    from the sums."""
    _check_several(["normal (gaussian_hmm.py)", "normal fixed"], [False, True], True, 15)


# The passes hand the reader a block's posteriors at once (fb_driver: `take`): blocks of
# 256 steps, flushes every 512, a long sequence split between two threads
BLOCK_LENGTHS = {"chunks": (700, 0, 1, 257, 256, 513), "split": (1300,)}


@pytest.mark.parametrize("mode", ["serial", "threads"])
@pytest.mark.parametrize("layout", ["chunks", "split"])
def test_blocks_of_posteriors(mode, layout, monkeypatch):
    """Lengths across the block and flush boundaries, missing rows, the POMDP's layout (an
    observation, then a weighted policy with statistics) and a single emission: each sum
    of the reader's blocks against the numpy path. (The emissions and layouts of the
    tests above, whose kernels are compiled once per session: the POMDP's on the calling
    thread only, where a split sequence runs the threaded mode's arithmetic in turn.)"""
    if mode == "threads":
        monkeypatch.setattr(fb_driver, "PARALLEL_MIN_WORK", 0)
        monkeypatch.setattr(fb_driver, "ADAPT", False)
    else:
        _check_several(["normal fixed", "normal (gaussian_hmm.py)"], [False, True], True, 16,
                       BLOCK_LENGTHS[layout])
    fam, got, ref = run_both("normal (gaussian_hmm.py)", seed=17, M=2, tilt=True,
                             lengths=BLOCK_LENGTHS[layout])
    check_all(fam, got, ref)


def test_three_emissions():
    """Three streams, the middle one weighted: every emission's statistics at its own
    offset of the accumulator, widths 1, 2 and 1."""
    _check_several(["categorical", "normal 2-d", "poisson (user family)"],
                   [False, True, False], True, 14)


def test_several_emissions_check_their_inputs():
    rng = np.random.default_rng(13)
    fam, x, values, params = normal_free(rng, 2, 5, 3)
    kernel = fused.fused_kernel(fam, values, params, np.zeros((3, 1)))
    one = fb_fused.FusedEmission(x=x, **kernel)
    log_p0, A = np.log(np.full(3, 1 / 3)), np.full((3, 3), 1 / 3)
    with pytest.raises(ValueError, match="at least one emission"):
        fb_fused.fused_passes([], [5, 5], log_p0, A)
    with pytest.raises(ValueError, match="weighted emission needs the step weights"):
        fb_fused.fused_passes([one, fb_fused.FusedEmission(x=x, **kernel, weighted=True)],
                              [5, 5], log_p0, A)
    with pytest.raises(ValueError, match=r"emission 1: x needs shape \(2, 5, width\)"):
        fb_fused.fused_passes([one, fb_fused.FusedEmission(x=x[:, :4], **kernel)],
                              [5, 5], log_p0, A)
