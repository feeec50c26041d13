"""The fused kernel is a backend of the one engine: step by step and fit by fit it gives
the compiled kernel's iteration."""

from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.engine import backend
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.engine.search import run_restart
from fabdsl.errors import FabdslError

pytest.importorskip("numba")

ROOT = Path(__file__).resolve().parents[1]
GAUSS = ROOT / "models" / "gaussian_hmm.py"


def _categorical_model():
    m = fd.Model("categorical-hmm", states=fd.States(max=3))
    o = m.observation(fd.Discrete(4))
    m.observe(o, fd.Categorical())
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    return fd.load_model(m)


def _gauss_data(seed=3, n=30, T=50, missing=0.05):
    model = fd.load_model(GAUSS)
    arrays = fd.simulate(model, ROOT / "examples" / "gaussian_hmm.truth.json", n, T,
                         seed=seed)
    rng = np.random.default_rng(seed)
    arrays["lengths"] = rng.integers(1, T + 1, size=n)
    arrays["observations"] = np.where(rng.random((n, T)) < missing, np.nan,
                                      arrays["observations"])
    return model, fd.load_data(arrays, model)


def _categorical_data(model, seed=1, n=25, T=40):
    rng = np.random.default_rng(seed)
    states = np.zeros((n, T), dtype=int)
    for t in range(1, T):
        stay = rng.random(n) < 0.85
        states[:, t] = np.where(stay, states[:, t - 1], rng.integers(0, 3, size=n))
    probs = np.array([[0.7, 0.1, 0.1, 0.1], [0.1, 0.7, 0.1, 0.1], [0.05, 0.05, 0.2, 0.7]])
    obs = (rng.random((n, T, 1)) > np.cumsum(probs[states], axis=-1)).sum(-1)
    return fd.load_data({"observations": obs.astype(float),
                         "lengths": rng.integers(5, T + 1, size=n)}, model)


def _same_params(a, b, rtol=1e-9):
    for key in a["emissions"][0]:
        np.testing.assert_allclose(a["emissions"][0][key], b["emissions"][0][key],
                                   rtol=rtol, atol=rtol)
    np.testing.assert_allclose(a["transition"]["probs"], b["transition"]["probs"],
                               rtol=rtol, atol=rtol)


@pytest.mark.parametrize("criterion", ["fic", "ml"])
def test_one_iteration_equals_the_engine(criterion):
    model, data = _gauss_data()
    plain = Engine(model.bind(data), FitOptions(criterion=criterion, max_states=4,
                                                kernel="compiled"))
    fused = Engine(model.bind(data), FitOptions(criterion=criterion, max_states=4,
                                                kernel="fused"))
    assert (plain.kernel, fused.kernel) == ("compiled", "fused")
    a = plain.iterate(plain.start(np.random.default_rng(0)), 2, tol=0.0)
    b = fused.iterate(fused.start(np.random.default_rng(0)), 2, tol=0.0)
    np.testing.assert_allclose(fused.posterior_array(b.q), plain.posterior_array(a.q),
                               rtol=1e-10, atol=1e-12)
    assert b.wfic == pytest.approx(a.wfic, rel=1e-12)
    _same_params(a.params, b.params)
    # the M-step and the criterion from the pass's sums equal those read from arrays
    w = fused.weights(b.states, b.q)
    res = fused.estep(b.states, b.params, fused.estep_logs(b.states, b.params), w, b.q)
    assert res.passes[0] is not None and res.q.passes is res.passes
    new = fused.mstep(b.states, res.q, w, res.trans_stats, b.params, res)
    from_arrays = plain.mstep(b.states, res.q, w, res.trans_stats, b.params)
    _same_params(new, from_arrays)
    from_sums = fused.criterion(b.states, res.q, w, res.entropy, res.trans_stats, new,
                                fused.estep_logs(b.states, new))
    direct = plain.criterion(b.states, res.q, w, res.entropy, res.trans_stats, new,
                             plain.estep_logs(b.states, new))
    assert from_sums == pytest.approx(direct, rel=1e-12)


@pytest.mark.parametrize("case", ["gauss-fic", "gauss-ml", "categorical-fic"])
def test_fit_equals_the_engine(case):
    kind, criterion = case.split("-")
    if kind == "gauss":
        model, data = _gauss_data(seed=5)
        K = 5
    else:
        model = _categorical_model()
        data = _categorical_data(model)
        K = 3
    opts = dict(criterion=criterion, max_states=K, restarts=1, seed=2, merge=True)
    seed = np.random.SeedSequence(2).spawn(1)[0]
    a, moves_a = run_restart(Engine(model.bind(data), FitOptions(**opts, kernel="compiled")),
                             0, seed)
    b, moves_b = run_restart(Engine(model.bind(data), FitOptions(**opts, kernel="fused")),
                             0, seed)
    assert b.K == a.K
    assert [m["move"] for m in moves_b] == [m["move"] for m in moves_a]
    assert len(b.history) == len(a.history)
    assert b.wfic == pytest.approx(a.wfic, rel=1e-10)
    _same_params(a.params, b.params, rtol=1e-8)


def test_paper_pomdp_fit_equals_the_engine():
    """The paper's POMDP (an observation without free parameters, a reward-weighted
    policy, weights refreshed from the posterior, nearest-rank transitions), both
    emissions in the fused pass: the compiled kernel's fit, move for move."""
    model = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    arrays = fd.simulate(model, ROOT / "examples" / "paper_synthetic.truth.json", 30, 25,
                         seed=4)
    data = fd.load_data(arrays, model)
    opts = dict(criterion="wfic", max_states=5, restarts=1, seed=1)
    seed = np.random.SeedSequence(1).spawn(1)[0]
    a, moves_a = run_restart(Engine(model.bind(data), FitOptions(**opts, kernel="compiled")),
                             0, seed)
    engine = Engine(model.bind(data), FitOptions(**opts, kernel="fused"))
    assert engine.kernel == "fused"
    b, moves_b = run_restart(engine, 0, seed)
    assert b.K == a.K
    assert [m["move"] for m in moves_b] == [m["move"] for m in moves_a]
    assert len(b.history) == len(a.history)
    assert b.wfic == pytest.approx(a.wfic, rel=1e-10)
    for key in ("loc", "scale"):
        np.testing.assert_allclose(b.params["emissions"][1][key], a.params["emissions"][1][key],
                                   rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(b.params["transition"]["probs"],
                               a.params["transition"]["probs"], rtol=1e-8, atol=1e-8)


def test_which_kernel_a_fit_gets(monkeypatch):
    model, data = _gauss_data(n=4, T=10)
    bound = model.bind(data)
    assert Engine(bound, FitOptions()).kernel == "compiled"  # short data: no compile
    assert Engine(bound, FitOptions(kernel="fused")).kernel == "fused"
    assert Engine(bound, FitOptions(kernel="numpy")).kernel == "numpy"
    monkeypatch.setattr(backend, "FUSED_MIN_STEPS", 1)
    assert Engine(bound, FitOptions()).kernel == "fused"
    assert Engine(bound, FitOptions(kernel="compiled")).kernel == "compiled"
    paper = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    pdata = fd.load_data(ROOT / "examples" / "paper_synthetic.npz", paper)
    assert Engine(paper.bind(pdata), FitOptions()).kernel == "fused"  # both emissions
    mixture = fd.load_model(ROOT / "models" / "paper_synthetic_mixture.py")
    assert Engine(mixture.bind(fd.load_data(ROOT / "examples" / "paper_synthetic.npz",
                                            mixture)), FitOptions()).kernel == "compiled"
    with pytest.raises(FabdslError, match="the action family needs a closed-form M-step"):
        fd.fit(mixture, pdata, kernel="fused", restarts=1)


@pytest.mark.parametrize("criterion", ["fic", "ml"])
def test_fused_parts_equal_the_fused_whole(criterion):
    """The fused kernel on data in parts: every part's pass takes its statistics at the
    same centres, so that their sums add up to the pass over the whole."""
    model, data = _gauss_data(seed=11)
    opts = FitOptions(criterion=criterion, max_states=4, kernel="fused", merge=True,
                      restarts=1, seed=3)
    seed = np.random.SeedSequence(3).spawn(1)[0]
    whole, moves_w = run_restart(Engine(model.bind(data), opts), 0, seed)
    split = backend.split_backend(model, data, opts, 3)
    assert split.kernel == "fused" and len(split.parts) == 3
    parts, moves_p = run_restart(Engine(split.p, opts, backend=split), 0, seed)
    assert parts.K == whole.K
    assert [m["move"] for m in moves_p] == [m["move"] for m in moves_w]
    assert parts.wfic == pytest.approx(whole.wfic, rel=1e-10)
    _same_params(whole.params, parts.params, rtol=1e-8)


def test_fit_with_the_fused_kernel_through_the_api():
    model, data = _gauss_data(seed=7, n=20, T=40, missing=0.0)
    a = fd.fit(model, data, criterion="fic", max_states=4, restarts=1, kernel="compiled")
    b = fd.fit(model, data, criterion="fic", max_states=4, restarts=1, kernel="fused")
    assert b.n_states == a.n_states
    assert b.wfic == pytest.approx(a.wfic, rel=1e-10)
    assert b.train_log_likelihood == pytest.approx(a.train_log_likelihood, rel=1e-10)
