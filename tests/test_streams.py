"""Several observation streams (issue 13): `model.observation` called more than once, one
family per stream, the streams independent given the state."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import fabdsl as fd
from fabdsl.errors import DataError, ModelError


def speed_model(max_states=5):
    """A response time (Normal) and a correct/incorrect flag (Categorical) per trial."""
    m = fd.Model("speed", states=fd.States(max=max_states))
    rt = m.observation(fd.Real(), name="rt")
    correct = m.observation(fd.Discrete(2), name="correct")
    m.observe(rt, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    m.observe(correct, fd.Categorical())
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    return fd.load_model(m)


# three states that only the two streams together tell apart: 1 and 2 share the response
# time, 2 and 3 the accuracy
TRUTH = {"states": [
    {"value": 1, "observation": {"loc": 6.0, "scale": 0.25}, "correct": {"probs": [0.5, 0.5]}},
    {"value": 2, "observation": {"loc": 6.0, "scale": 0.25}, "correct": {"probs": [0.05, 0.95]}},
    {"value": 3, "observation": {"loc": 7.0, "scale": 0.25}, "correct": {"probs": [0.05, 0.95]}}],
    "transition": {"probs": [[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.05, 0.05, 0.9]]},
    "initial": {"probs": [0.4, 0.3, 0.3]}}


def test_each_stream_has_its_family_and_its_count():
    c = speed_model()
    assert [f.variable.key for f in c.families] == ["observations", "correct"]
    counts = c.counts()
    assert int(counts["observation"]) == 2 and int(counts["observation correct"]) == 1
    assert "observation stream 'correct': Categorical" in c.describe()


def test_the_log_likelihood_is_the_sum_over_streams(tmp_path):
    c = speed_model(3)
    arrays = fd.simulate(c, TRUTH, n=3, T=5, seed=0)
    data = fd.load_data(arrays, c)
    bound = c.bind(data)
    from fabdsl.io.params import params_from_json

    _, params = params_from_json(c, TRUTH, "truth")
    values = c.values
    got = sum(e.log_density(p, values) for e, p in zip(bound.emissions, params["emissions"],
                                                        strict=True))
    x, y = arrays["observations"], arrays["correct"]
    want = (stats.norm.logpdf(x[..., None], [6.0, 6.0, 7.0], 0.25)
            + np.log(np.array([[0.5, 0.05, 0.05], [0.5, 0.95, 0.95]])[y]))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # the penalty: each stream's parameters, per state (2 + 1), with the state's occupancy
    assert [e.n_free() for e in bound.emissions] == [2, 1]


def test_two_streams_recover_three_states_that_neither_shows_alone():
    c = speed_model()
    arrays = fd.simulate(c, TRUTH, n=30, T=60, seed=3)
    both = fd.fit(c, arrays, criterion="fic", seed=0)
    assert both.n_states == 3
    rows = sorted(both.parameters()["states"],
                  key=lambda r: (round(r["observation"]["loc"]), r["correct"]["probs"][1]))
    np.testing.assert_allclose([r["observation"]["loc"] for r in rows], [6.0, 6.0, 7.0],
                               atol=0.05)
    np.testing.assert_allclose([r["correct"]["probs"][1] for r in rows], [0.5, 0.95, 0.95],
                               atol=0.06)
    # the response time alone sees two states
    m = fd.Model("rt-only", states=fd.States(max=5))
    rt = m.observation(fd.Real(), name="rt")
    m.observe(rt, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    alone = fd.fit(m, {"observations": arrays["observations"]}, criterion="fic", seed=0)
    assert alone.n_states == 2


def test_a_missing_value_in_one_stream_leaves_the_other():
    c = speed_model(3)
    arrays = fd.simulate(c, TRUTH, n=4, T=6, seed=1)
    full = fd.fit(c, arrays, criterion="ml", max_states=3, restarts=1, seed=0)
    gappy = dict(arrays, correct=arrays["correct"].astype(float))
    gappy["correct"][0, 2] = np.nan
    data = fd.load_data(gappy, c)
    assert np.isnan(data.streams["correct"][0, 2, 0])
    lost = full.log_likelihood(data)
    assert np.isfinite(lost) and lost > full.train_log_likelihood  # one term fewer


def test_a_table_reads_each_stream_from_its_column():
    pd = pytest.importorskip("pandas")
    c = speed_model(3)
    df = pd.DataFrame({"id": [0, 0, 1], "rt": [6.1, 5.9, 7.2],
                       "correct": ["yes", "no", "yes"]})
    data = fd.load_data(df, c, sequence="id")
    np.testing.assert_array_equal(data.streams["correct"][..., 0], [[1, 0], [1, np.nan]])
    assert data.categories == {"correct": ["no", "yes"]}


def test_the_result_and_simulate_round_trip_the_stream():
    c = speed_model(3)
    arrays = fd.simulate(c, TRUTH, n=5, T=20, seed=2)
    result = fd.fit(c, arrays, criterion="ml", max_states=3, restarts=1, seed=0)
    again = fd.simulate(c, result.to_dict(), n=2, T=4, seed=0)
    assert set(again) == {"observations", "correct", "states"}
    assert set(np.unique(again["correct"])) <= {0, 1}


def test_a_missing_stream_key_and_a_clashing_name_are_named():
    c = speed_model(3)
    arrays = fd.simulate(c, TRUTH, n=2, T=3, seed=0)
    with pytest.raises(DataError, match="key 'correct' is missing, but the model declares "
                                        "the observation stream 'correct'"):
        fd.load_data({"observations": arrays["observations"]}, c)
    m = fd.Model("clash", states=2)
    rt = m.observation(fd.Real(), name="rt")
    m.observe(rt, fd.Normal())
    with pytest.raises(ModelError, match="'rt' is already declared"):
        m.observation(fd.Real(), name="rt")
    with pytest.raises(ModelError, match="'actions' is a data-file key"):
        m.observation(fd.Real(), name="actions")
    m.observation(fd.Real(), name="x")
    with pytest.raises(ModelError, match="observation stream 'x' has no family"):
        fd.load_model(m)


def test_the_shipped_speed_example_recovers_its_three_states(tmp_path):
    from pathlib import Path

    from fabdsl.cli import main

    root = Path(__file__).resolve().parents[1]
    data, out = tmp_path / "speed.npz", tmp_path / "speed.json"
    assert main(["simulate", str(root / "models" / "speed.py"), "--params",
                 str(root / "examples" / "speed.truth.json"), "--n", "30", "--T", "60",
                 "--seed", "3", "-o", str(data)]) == 0
    assert main(["fit", str(root / "models" / "speed.py"), str(data), "--criterion", "fic",
                 "--quiet", "-o", str(out)]) == 0
    import json

    states = json.loads(out.read_text())["states"]
    got = sorted((round(s["observation"]["loc"]), round(s["correct"]["p"], 1)) for s in states)
    assert got == [(6, 0.5), (6, 0.9), (7, 0.9)]


def test_the_fused_kernel_fits_both_streams_in_one_pass():
    """Both streams' log-densities and statistics inside the one fused pass (a Normal and
    a Categorical, a few values missing in each): the compiled kernel's fit, to 1e-10."""
    pytest.importorskip("numba")
    c = speed_model(4)
    arrays = fd.simulate(c, TRUTH, n=20, T=40, seed=2)
    rng = np.random.default_rng(2)
    arrays["observations"] = np.where(rng.random((20, 40)) < 0.05, np.nan,
                                      arrays["observations"])
    arrays["correct"] = np.where(rng.random((20, 40)) < 0.05, np.nan,
                                 arrays["correct"].astype(float))
    fits = [fd.fit(c, arrays, kernel=kernel, restarts=1, seed=3, criterion="fic")
            for kernel in ("compiled", "fused")]
    assert fits[1].n_states == fits[0].n_states
    assert fits[1].wfic == pytest.approx(fits[0].wfic, rel=1e-10)
    for a, b in zip(fits[0].params["emissions"], fits[1].params["emissions"], strict=True):
        for key in a:
            np.testing.assert_allclose(b[key], a[key], rtol=1e-8, atol=1e-10)
