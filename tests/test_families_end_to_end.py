"""Families and dynamics beyond the paper's example, simulated and fitted end to end."""

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.compiler import cache


def _fit(model, truth, n, T, seed, **options):
    arrays = fd.simulate(model, truth, n=n, T=T, seed=seed)
    return arrays, fd.fit(model, arrays, seed=seed, **options)


def test_vector_actions_diagonal_normal_policy():
    m = fd.Model("two-d", states=fd.States(max=4))
    a = m.action(fd.Real(dim=2))
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=0.5))
    m.act(a, fd.Normal())
    m.transition(fd.Tabular())
    compiled = fd.load_model(m)
    assert int(compiled.policy.count) == 4  # loc and scale for each of two entries
    truth = {"states": [
        {"value": 1, "policy": {"loc": [1.0, -1.0], "scale": [0.3, 0.5]}},
        {"value": 2, "policy": {"loc": [-1.0, 1.0], "scale": [0.5, 0.3]}}],
        "transition": {"probs": [[0.9, 0.1], [0.2, 0.8]]}}
    arrays, result = _fit(compiled, truth, 30, 40, seed=1, criterion="fic", restarts=1)
    assert arrays["actions"].shape == (30, 40, 2)
    assert result.n_states == 2
    rows = result.parameters()["states"]
    assert np.allclose(rows[0]["policy"]["loc"], [1.0, -1.0], atol=0.1)
    assert np.allclose(rows[1]["policy"]["scale"], [0.5, 0.3], atol=0.1)


def test_discrete_observations_and_action_dependent_transitions():
    m = fd.Model("discrete", states=fd.States(max=4))
    a = m.action(fd.Discrete(2))
    o = m.observation(fd.Discrete(3))
    m.observe(o, fd.Categorical())
    m.act(a, fd.Categorical())
    m.transition(fd.Tabular(by_action=True))
    m.initial(fd.Learned())
    compiled = fd.load_model(m)
    counts = compiled.counts()
    assert int(counts["observation"]) == 2 and int(counts["policy"]) == 1
    truth = {"states": [
        {"value": 1, "observation": {"probs": [0.8, 0.1, 0.1]}, "policy": {"probs": [0.9, 0.1]}},
        {"value": 2, "observation": {"probs": [0.1, 0.1, 0.8]}, "policy": {"probs": [0.2, 0.8]}}],
        "transition": {"probs": [[[0.9, 0.1], [0.3, 0.7]], [[0.5, 0.5], [0.1, 0.9]]]},
        "initial": {"probs": [0.5, 0.5]}}
    _, result = _fit(compiled, truth, 60, 40, seed=2, criterion="fic", restarts=2)
    assert result.n_states == 2
    rows = result.parameters()["states"]
    obs = sorted((r["observation"]["probs"] for r in rows), key=lambda p: -p[0])
    assert np.allclose(obs[0], [0.8, 0.1, 0.1], atol=0.06)
    assert np.allclose(obs[1], [0.1, 0.1, 0.8], atol=0.06)
    probs = np.array(result.parameters()["transition"]["probs"])
    assert probs.shape == (2, 2, 2) and np.allclose(probs.sum(axis=-1), 1.0)


def test_numerical_family_is_reported_and_fitted():
    m = fd.Model("laplace-policy", states=fd.States(max=3))
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=0.4))
    m.act(a, fd.Laplace())
    m.transition(fd.Tabular())
    compiled = fd.load_model(m)
    assert compiled.policy.mstep.kind == "numerical"
    assert "numerical" in compiled.describe() and "Abs" in compiled.describe()
    truth = {"states": [{"value": 1, "policy": {"loc": -1.0, "scale": 0.3}},
                        {"value": 2, "policy": {"loc": 1.0, "scale": 0.5}}],
             "transition": {"probs": [[0.8, 0.2], [0.2, 0.8]]}}
    _, result = _fit(compiled, truth, 30, 30, seed=3, criterion="fic", restarts=1)
    assert result.n_states == 2
    locs = [r["policy"]["loc"] for r in result.parameters()["states"]]
    assert np.allclose(locs, [-1.0, 1.0], atol=0.1)


def test_solved_mstep_is_cached_and_a_corrupt_entry_is_a_miss(tmp_path, monkeypatch):
    monkeypatch.setenv("FABDSL_CACHE_DIR", str(tmp_path))
    calls = []
    import fabdsl.compiler.family as family_module

    original = family_module.derive_closed_form

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(family_module, "derive_closed_form", counting)
    fd.load_model("models/paper_synthetic.py")
    first = len(calls)
    assert first >= 1
    fd.load_model("models/paper_synthetic.py")
    assert len(calls) == first  # the second compile read the solved roots from disk
    entries = list(tmp_path.glob("*.json"))
    assert entries
    for entry in entries:
        entry.write_bytes(b"not JSON")
    compiled = fd.load_model("models/paper_synthetic.py")
    assert len(calls) == 2 * first and compiled.policy.mstep.kind == "closed-form"
    assert cache.load("no such key") is None


@pytest.mark.parametrize("binding", [fd.free(fd.simplex), "not a number"])
def test_malformed_declarations_are_model_errors(binding):
    m = fd.Model("bad", states=2)
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=1))
    m.act(a, fd.Normal(loc=binding))
    with pytest.raises(fd.ModelError, match="loc"):
        fd.load_model(m)


def test_fixed_parameter_violating_its_constraint():
    m = fd.Model("bad-scale", states=3)
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=0, scale=m.state - 2))  # scale -1 at state value 1
    m.act(a, fd.Normal())
    with pytest.raises(fd.ModelError, match="scale.*positive.*value 1"):
        fd.load_model(m)
