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


def test_inner_moves_run_out_before_state_moves_are_screened_again(monkeypatch):
    """The order of `improve` on a scripted search: a state move whenever one helps;
    otherwise inner moves until none helps, then the state moves once more; the search
    ends where neither kind helps (and never screens inner moves twice on one state)."""
    from types import SimpleNamespace

    import fabdsl.engine.search as search

    # criterion gains each kind of move offers, by the number of moves made so far
    state_gains = {0: 5.0, 4: 2.0}  # a state move helps at the start and after 4 moves
    inner_gains = {1: 1.0, 2: 1.0, 3: 1.0, 5: 1.0}
    calls = []

    def fake_state(wfic, made):
        return SimpleNamespace(wfic=wfic, made=made, K=3, history=[])

    def candidates(kind, gains):
        def moves(engine, state):
            calls.append((kind, state.made))
            gain = gains.get(state.made)
            return [] if gain is None else [(kind, fake_state(state.wfic + gain,
                                                              state.made + 1))]
        return moves

    monkeypatch.setattr(search, "state_moves", candidates("state", state_gains))
    monkeypatch.setattr(search, "inner_moves", candidates("inner", inner_gains))
    monkeypatch.setattr(search, "_best_move", lambda runner, state, c: c[0] if c else None)
    engine = SimpleNamespace(iterate=lambda state, *a, **k: state,
                             opt=SimpleNamespace(max_iter=1))
    final, accepted = search.improve(engine, fake_state(0.0, 0), runner=object())
    assert [m["move"] for m in accepted] == ["state", "inner", "inner", "inner", "state",
                                             "inner"]
    assert final.wfic == 11.0
    assert calls == [("state", 0), ("state", 1), ("inner", 1), ("inner", 2), ("inner", 3),
                     ("inner", 4), ("state", 4), ("state", 5), ("inner", 5), ("inner", 6),
                     ("state", 6)]
