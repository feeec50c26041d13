"""Fits on data in shards of sequences equal fits on the data in one piece.

In this process (`InProcess` parts): the engine on a split backend against the engine on
the data in one part, for closed-
form and numerical M-steps, state-dependent reward weights, nearest-rank and by-action
transitions. On a Dask `LocalCluster` (two worker processes): `fd.fit(..., dask=client)`
on .npz shards against `fd.fit` on the same sequences in one file, to 1e-10.
"""

from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.engine import init
from fabdsl.engine.backend import InProcess, split_backend
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.engine.search import run_restart
from fabdsl.engine.weights import apply_weights, combine_summaries, transform, weight_summary
from fabdsl.errors import DataError, FabdslError

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
PAPER = ROOT / "models" / "paper_synthetic.py"
GAUSS = ROOT / "models" / "gaussian_hmm.py"
HELI = ROOT / "models" / "helicopter.py"
STUDENT = ROOT / "examples" / "custom_family.py"  # a numerical M-step (L-BFGS)
DISCRETE = TESTS / "models" / "discrete_actions.py"
MIXTURE = ROOT / "models" / "paper_synthetic_mixture.py"
LINEAR = TESTS / "models" / "linear_policy.py"


def _simulated(model, truth, n, T, seed, lengths=True):
    arrays = fd.simulate(model, truth, n, T, seed=seed)
    if lengths:  # unequal lengths, so shards pad differently from the whole
        rng = np.random.default_rng(seed)
        arrays["lengths"] = rng.integers(T // 2, T + 1, size=n)
    return arrays


def _student_truth():
    return {"states": [
        {"value": 1, "policy": {"loc": 0.5, "scale": 1.0}},
        {"value": 2, "policy": {"loc": 1.5, "scale": 1.5}},
        {"value": 3, "policy": {"loc": 1.0, "scale": 0.5}}],
        "transition": {"probs": [0.6, 0.3, 0.1]}}


def _discrete_truth():
    return {"n_states": 2, "states": [
        {"value": 1, "observation": {"loc": -1.0}, "policy": {"probs": [0.7, 0.2, 0.1]}},
        {"value": 2, "observation": {"loc": 1.5}, "policy": {"probs": [0.1, 0.3, 0.6]}}],
        "transition": {"family": "tabular", "probs": [[0.85, 0.15], [0.25, 0.75]]}}


CASES = {
    "paper-wfic": (PAPER, ROOT / "examples" / "paper_synthetic.truth.json", 36, 25, "wfic", 4),
    "gauss-fic": (GAUSS, ROOT / "examples" / "gaussian_hmm.truth.json", 30, 30, "fic", 4),
    "heli-wfic": (HELI, ROOT / "examples" / "helicopter_simulated.truth.json", 24, 30, "wfic",
                  4),
    "student-wfic": (STUDENT, _student_truth(), 24, 25, "wfic", 4),
    "discrete-wfic": (DISCRETE, _discrete_truth(), 24, 25, "wfic", 3),
    # a closed-form M-step over a lagged input: the input's centre is summed over shards
    "ar-fic": (ROOT / "models" / "ar_hmm.py", ROOT / "examples" / "ar_hmm.truth.json", 24, 30,
               "fic", 3),
}


def _in_process(model, data, opts, n_shards=3):
    split = split_backend(model, data, opts, n_shards)
    return Engine(split.p, opts, backend=split)


def _assert_same_params(a, b, rtol):
    for pa, pb in zip(a["emissions"], b["emissions"], strict=True):
        assert pa.keys() == pb.keys()
        for key in pa:
            np.testing.assert_allclose(pa[key], pb[key], rtol=rtol, atol=rtol)
    np.testing.assert_allclose(a["transition"]["probs"], b["transition"]["probs"],
                               rtol=rtol, atol=rtol)
    np.testing.assert_allclose(a["initial"]["probs"], b["initial"]["probs"], rtol=rtol,
                               atol=rtol)


@pytest.mark.parametrize("case", sorted(CASES))
def test_sharded_fit_equals_local_fit(case):
    path, truth, n, T, criterion, K = CASES[case]
    model = fd.load_model(path)
    data = fd.load_data(_simulated(model, truth, n, T, seed=5), model)
    opts = FitOptions(criterion=criterion, max_states=K, restarts=1, seed=2, max_iter=200,
                      merge=case == "gauss-fic")  # merge moves too, once
    seed = np.random.SeedSequence(opts.seed).spawn(1)[0]
    local, local_moves = run_restart(Engine(model.bind(data), opts), 0, seed)
    sharded = _in_process(model, data, opts)
    state, moves = run_restart(sharded, 0, seed)
    assert state.K == local.K
    assert [m["move"] for m in moves] == [m["move"] for m in local_moves]
    assert state.wfic == pytest.approx(local.wfic, rel=1e-10)
    assert len(state.history) == len(local.history)
    # the Student family's numerical M-step sums its objective over the shards in another
    # order, and L-BFGS then agrees to its own tolerance, not to rounding: the occupancies
    # follow the parameters (1.6e-9 relative seen on a fresh clone)
    _assert_same_params(state.params, local.params, 1e-8)
    np.testing.assert_allclose(state.q.occupancy, local.q.occupancy, rtol=1e-8)
    assert sharded.log_likelihood(state) == pytest.approx(
        Engine(model.bind(data), opts).log_likelihood(local), rel=1e-10)


@pytest.mark.parametrize("method", ["kmeans", "random"])
def test_initial_posterior_does_not_depend_on_the_split(method):
    model = fd.load_model(PAPER)
    data = fd.load_data(ROOT / "examples" / "paper_synthetic.npz", model)
    opts = FitOptions(max_states=5)
    states = np.arange(5)
    engine = Engine(model.bind(data), opts)
    whole = engine.posterior_array(engine.data.initial_q(states, np.random.default_rng(7),
                                                         method))
    sharded = _in_process(model, data, opts, n_shards=4)
    parts = sharded.data.initial_q(states, np.random.default_rng(7), method)
    for cut, q in zip(np.array_split(np.arange(data.n_sequences), 4), parts.parts,
                      strict=True):
        T = q.shape[1]
        np.testing.assert_allclose(q, whole[cut, :T], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(parts.occupancy, whole.sum(axis=(0, 1)), rtol=1e-12)
    assert np.allclose(whole.sum(-1)[data.mask], 1.0)


def test_counter_based_noise_is_dirichlet_one():
    """Rows of the initial noise are Dirichlet(1): uniform on the simplex, so each entry
    is Beta(1, K - 1) with mean 1/K and variance (K - 1) / (K^2 (K + 1))."""
    K = 4
    rows = init.dirichlet_noise(123, 0, 500, 40, K).reshape(-1, K)
    assert np.allclose(rows.sum(axis=1), 1.0)
    np.testing.assert_allclose(rows.mean(axis=0), 1 / K, atol=3e-3)
    np.testing.assert_allclose(rows.var(axis=0), (K - 1) / (K**2 * (K + 1)), rtol=3e-2)
    other = init.dirichlet_noise(124, 0, 500, 40, K).reshape(-1, K)
    assert abs(np.corrcoef(rows[:, 0], other[:, 0])[0, 1]) < 0.02  # keys are independent
    shifted = init.dirichlet_noise(123, 100, 400, 40, K)  # sequences 100.. of the same key
    np.testing.assert_array_equal(shifted, rows.reshape(500, 40, K)[100:])


@pytest.mark.parametrize("kind", ["shift", "exp", "raw"])
@pytest.mark.parametrize("normalise", ["mean", "none"])
def test_weights_from_part_summaries_equal_the_whole(kind, normalise):
    rng = np.random.default_rng(1)
    mask = np.arange(20)[None, :] < rng.integers(5, 21, size=12)[:, None]
    Q = rng.gamma(2.0, 3.0, size=(12, 20)) * mask
    whole = transform(Q, mask, kind, normalise, 2.0)
    cuts = [slice(0, 5), slice(5, 6), slice(6, 12)]
    constants = combine_summaries([weight_summary(Q[c], mask[c], kind, 2.0) for c in cuts], 2.0)
    parts = np.concatenate([apply_weights(Q[c], mask[c], kind, normalise, 2.0, constants)
                            for c in cuts])
    np.testing.assert_allclose(parts, whole, rtol=1e-12)
    if normalise == "mean":
        assert whole[mask].mean() == pytest.approx(1.0, rel=1e-12)


def test_load_data_takes_shards_in_order(tmp_path):
    model = fd.load_model(GAUSS)
    arrays = _simulated(model, ROOT / "examples" / "gaussian_hmm.truth.json", 9, 12, seed=1)
    paths = _write_shards(arrays, tmp_path, 3)
    whole = fd.load_data(arrays, model)
    joined = fd.load_data(paths, model)
    np.testing.assert_array_equal(joined.lengths, whole.lengths)
    np.testing.assert_array_equal(joined.observations[joined.mask],
                                  whole.observations[whole.mask])
    with pytest.raises(DataError, match="no-such.npz"):
        fd.load_data([paths[0], tmp_path / "no-such.npz"], model)


def _write_shards(arrays, folder, n_shards):
    n = len(arrays["observations"])
    paths = []
    for i, cut in enumerate(np.array_split(np.arange(n), n_shards)):
        path = Path(folder) / f"shard-{i}.npz"
        np.savez(path, **{k: v[cut] for k, v in arrays.items() if np.ndim(v) >= 1})
        paths.append(path)
    return paths


# ---- on a Dask cluster ----------------------------------------------------------------------

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as c:
        yield c


@pytest.mark.parametrize("case", ["gauss-fic", "paper-wfic", "ar-fic"])
def test_dask_fit_equals_local_fit(client, tmp_path, case):
    path, truth, n, T, criterion, K = CASES[case]
    model = fd.load_model(path)
    arrays = _simulated(model, truth, n, T, seed=8)
    paths = _write_shards(arrays, tmp_path, 3)
    # kept small: every iteration waits on the cluster a few times (about 10 ms each)
    kwargs = dict(criterion=criterion, max_states=3, restarts=1, seed=4, max_iter=40)
    local = fd.fit(model, arrays, **kwargs)
    remote = fd.fit(path, [str(p) for p in paths], dask=client, **kwargs)
    assert remote.n_states == local.n_states
    assert remote.wfic == pytest.approx(local.wfic, rel=1e-10)
    assert remote.train_log_likelihood == pytest.approx(local.train_log_likelihood, rel=1e-10)
    _assert_same_params(remote.params, local.params, 1e-8)
    np.testing.assert_allclose(remote.occupancy, local.occupancy, rtol=1e-9)
    assert remote.q is None  # the posterior stayed on the workers
    assert [r["wfic"] for r in remote.restarts] == pytest.approx(
        [r["wfic"] for r in local.restarts], rel=1e-10)
    assert remote.data_info["shards"] == 3 and remote.data_info["n_steps"] == local.data_info[
        "n_steps"]
    out = tmp_path / "remote.json"
    remote.save(out)
    assert fd.read_result(out)["n_states"] == local.n_states


@pytest.mark.parametrize("case", ["gauss-fic", "paper-wfic"])
def test_dask_fit_with_the_fused_kernel_equals_local_fit(client, tmp_path, case):
    """An HMM, and the paper's POMDP (an observation and a reward-weighted policy in one
    pass, the weights refreshed from the posterior)."""
    pytest.importorskip("numba")
    path, truth, n, T, criterion, K = CASES[case]
    model = fd.load_model(path)
    arrays = _simulated(model, truth, n, T, seed=9)
    paths = [str(p) for p in _write_shards(arrays, tmp_path, 2)]
    kwargs = dict(criterion=criterion, max_states=3, restarts=1, seed=2, max_iter=30,
                  kernel="fused")
    local = fd.fit(model, arrays, **kwargs)
    remote = fd.fit(path, paths, dask=client, **kwargs)
    assert remote.n_states == local.n_states
    assert remote.wfic == pytest.approx(local.wfic, rel=1e-10)
    assert remote.train_log_likelihood == pytest.approx(local.train_log_likelihood, rel=1e-10)
    _assert_same_params(remote.params, local.params, 1e-8)


def _linear_arrays(seed, n=24, T=20):
    from test_linear_policy import simulated

    arrays = simulated(seed, n, T)
    del arrays["states"]
    return arrays


@pytest.mark.parametrize("case", ["mixture", "linear"])
def test_nested_families_on_parts_equal_the_whole(case):
    """Mixture and linear-Gaussian policies on data in three parts: inner posteriors,
    component refits, inner shrinkage and moves (mixture) from summed sums."""
    if case == "mixture":
        model = fd.load_model(MIXTURE)  # on the paper's data: one component suffices
        arrays = _simulated(fd.load_model(PAPER), ROOT / "examples" / "paper_synthetic.truth.json",
                            30, 20, seed=6)
    else:
        model = fd.load_model(LINEAR)
        arrays = _linear_arrays(3)
    data = fd.load_data(arrays, model)
    opts = FitOptions(criterion="wfic", max_states=3, restarts=1, seed=1, max_iter=60)
    seed = np.random.SeedSequence(opts.seed).spawn(1)[0]
    local, local_moves = run_restart(Engine(model.bind(data), opts), 0, seed)
    state, moves = run_restart(_in_process(model, data, opts), 0, seed)
    assert state.K == local.K
    assert [m["move"] for m in moves] == [m["move"] for m in local_moves]
    assert state.wfic == pytest.approx(local.wfic, rel=1e-10)
    _assert_same_params(state.params, local.params, 1e-8)


@pytest.mark.parametrize("case", ["mixture", "linear"])
def test_dask_nested_families_equal_local_fit(client, tmp_path, case):
    if case == "mixture":
        path = MIXTURE
        arrays = _simulated(fd.load_model(PAPER), ROOT / "examples" / "paper_synthetic.truth.json",
                            24, 20, seed=7)
    else:
        path = LINEAR
        arrays = _linear_arrays(4)
    paths = [str(p) for p in _write_shards(arrays, tmp_path, 2)]
    # no moves (the in-process test checks them): each of a mixture's inner moves asks
    # the cluster for its sums
    kwargs = dict(criterion="wfic", max_states=3, restarts=1, seed=3, max_iter=15,
                  moves=False)
    local = fd.fit(path, arrays, **kwargs)
    remote = fd.fit(path, paths, dask=client, **kwargs)
    assert remote.n_states == local.n_states
    assert remote.wfic == pytest.approx(local.wfic, rel=1e-10)
    _assert_same_params(remote.params, local.params, 1e-8)


def test_dask_numerical_mstep_sums_objective_over_shards(client, tmp_path):
    path, truth, n, T, criterion, K = CASES["student-wfic"]
    model = fd.load_model(path)
    arrays = _simulated(model, truth, n, T, seed=3)
    paths = [str(p) for p in _write_shards(arrays, tmp_path, 2)]
    kwargs = dict(criterion=criterion, max_states=3, restarts=1, seed=1, max_iter=6,
                  moves=False)
    local = fd.fit(model, arrays, **kwargs)
    remote = fd.fit(path, paths, dask=client, **kwargs)
    assert remote.wfic == pytest.approx(local.wfic, rel=1e-10)
    _assert_same_params(remote.params, local.params, 1e-8)


def test_dask_errors_name_what_is_wrong(client, tmp_path):
    model = fd.load_model(GAUSS)
    arrays = _simulated(model, ROOT / "examples" / "gaussian_hmm.truth.json", 6, 10, seed=1)
    paths = [str(p) for p in _write_shards(arrays, tmp_path, 2)]
    with pytest.raises(DataError, match="missing.npz"):
        fd.fit(GAUSS, [paths[0], str(tmp_path / "missing.npz")], dask=client, restarts=1)
    with pytest.raises(FabdslError, match="not available on a Dask cluster"):
        fd.fit(GAUSS, paths, dask=client, criterion="bic")
    with pytest.raises(FabdslError, match="jobs"):
        fd.fit(GAUSS, paths, dask=client, jobs=2)
    with pytest.raises(FabdslError, match="kernel 'fused' is not available for this model"):
        fd.fit(MIXTURE, [str(ROOT / "examples" / "paper_synthetic.npz")], dask=client,
               kernel="fused", restarts=1)


def test_cli_fit_on_dask(client, tmp_path, capsys):
    from fabdsl.cli import main

    model = fd.load_model(GAUSS)
    arrays = _simulated(model, ROOT / "examples" / "gaussian_hmm.truth.json", 12, 20, seed=2)
    paths = [str(p) for p in _write_shards(arrays, tmp_path, 2)]
    out_remote, out_local = tmp_path / "remote.json", tmp_path / "local.json"
    address = client.scheduler.address
    common = ["--max-states", "2", "--restarts", "1", "--criterion", "fic", "-q",
              "--max-iter", "30"]
    assert main(["fit", str(GAUSS), *paths, "--dask", address, "--out", str(out_remote),
                 *common]) == 0
    assert main(["fit", str(GAUSS), *paths, "--out", str(out_local), *common]) == 0
    remote, local = fd.read_result(out_remote), fd.read_result(out_local)
    assert remote["wfic"] == pytest.approx(local["wfic"], rel=1e-10)
    assert remote["n_states"] == local["n_states"]
    import dask

    capsys.readouterr()
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        assert main(["fit", str(GAUSS), *paths, "--dask", "tcp://127.0.0.1:1", "-q",
                     "--restarts", "1"]) != 0
    err = capsys.readouterr().err
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:1" in err
    assert "Traceback" not in err


def test_the_first_mstep_sum_comes_with_the_estep(monkeypatch):
    """Each shard returns, with its E-step, the sum the M-step asks for first (the
    weighted means of a centred closed form): one trip to the shards fewer, same fit."""
    model = fd.load_model(GAUSS)
    data = fd.load_data(_simulated(model, ROOT / "examples" / "gaussian_hmm.truth.json", 12,
                                   20, seed=2), model)
    opts = FitOptions(criterion="fic", max_states=3)
    sharded = _in_process(model, data, opts)
    calls = []
    run = InProcess.run

    def counted(self, name, *args):
        calls.append(name)
        return run(self, name, *args)

    monkeypatch.setattr(InProcess, "run", counted)
    state = sharded.start(np.random.default_rng(0))
    calls.clear()
    after = sharded.iterate(state, 3, tol=0.0)
    asked = [name for name in calls if name in ("partial", "estep")]
    assert asked == ["estep", "partial"] * 3  # the statistics; the means came ahead
    local = Engine(model.bind(data), opts)
    expected = local.iterate(local.start(np.random.default_rng(0)), 3, tol=0.0)
    assert after.wfic == pytest.approx(expected.wfic, rel=1e-12)
