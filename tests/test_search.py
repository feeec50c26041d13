"""The move operators of the model search, on a fit with a duplicated state."""

import json

import numpy as np

import fabdsl as fd
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.engine.search import closest_pairs, delete, improve, merge

TRUTH = json.load(open("examples/gaussian_hmm.truth.json"))


def _duplicated_state_fit():
    """A converged ML fit at K = 4 on 3-state data: one true state is split in two."""
    model = fd.load_model("models/gaussian_hmm.py")
    data = fd.load_data(fd.simulate(model, TRUTH, n=30, T=40, seed=5), model)
    engine = Engine(model.bind(data), FitOptions(criterion="fic", merge=True, max_states=4))
    ml = Engine(engine.p, FitOptions(criterion="ml", max_states=4))
    state = ml.iterate(ml.start(np.random.default_rng(5)), 200)
    return engine, engine.iterate(state, 1)  # one FIC iteration: its criterion at K = 4


def test_merge_adds_posteriors_and_keeps_the_larger_state():
    engine, state = _duplicated_state_fit()
    k1, k2 = closest_pairs(engine, state, 1)[0]
    cand = merge(engine, state, k1, k2)
    occ = state.q.occupancy
    keep, gone = (k1, k2) if occ[k1] >= occ[k2] else (k2, k1)
    assert cand.K == state.K - 1
    assert state.states[keep] in cand.states and state.states[gone] not in cand.states
    pos = list(cand.states).index(state.states[keep])
    q, merged = engine.posterior_array(state.q), engine.posterior_array(cand.q)
    assert np.allclose(merged[..., pos], q[..., keep] + q[..., gone])
    assert np.allclose(merged.sum(-1)[engine.p.mask], 1.0)
    np.testing.assert_allclose(cand.q.occupancy, merged.sum(axis=(0, 1)), rtol=1e-12)


def test_delete_renormalises_over_the_others():
    engine, state = _duplicated_state_fit()
    cand = delete(engine, state, 0)
    assert cand.K == state.K - 1 and state.states[0] not in cand.states
    assert np.allclose(engine.posterior_array(cand.q).sum(-1)[engine.p.mask], 1.0)


def test_search_with_merges_reaches_three_states_and_each_move_raises_fic():
    engine, state = _duplicated_state_fit()
    final, moves = improve(engine, state)
    assert final.K == 3 and moves
    assert all(m["wfic_after"] > m["wfic_before"] for m in moves)
    assert final.wfic > state.wfic
