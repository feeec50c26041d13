"""Nested families through sums: the mixture's and the linear-Gaussian policy's M-step is
`solve` on sums of `partial`, so the data may be split into parts (shards) and the sums
added. Here the sequences are split two and three ways and `solve` on the summed
partials must give `mstep` on the whole; the mixture's start (components at weighted
quantiles, found by bisection on sums) must give the quantiles a sort gives."""

from __future__ import annotations

import numpy as np
import pytest
from test_linear_policy import linear_model, simulated
from test_mixture import mixture_model, one_gaussian_data, random_mixture_params

from fabdsl.engine.backend import tree_sum
from fabdsl.io.data import dataset_from_arrays

SPLITS = [(0, 11, 30), (0, 4, 17, 30)]  # two and three parts of 30 sequences


def parts_of(cm, arrays, cuts, role):
    """The emission of `role` bound to each part of the sequences (and to the whole)."""
    index = [i for i, e in enumerate(cm.bind(dataset_from_arrays(cm, arrays)).emissions)
             if e.role == role][0]

    def bound(lo, hi):
        part = {k: v[lo:hi] for k, v in arrays.items()}
        return cm.bind(dataset_from_arrays(cm, part)).emissions[index]

    pieces = zip(cuts[:-1], cuts[1:], strict=True)
    return bound(0, cuts[-1]), [(lo, hi, bound(lo, hi)) for lo, hi in pieces]


def summed(parts, weights, values):
    """``reduce``: each part's `partial` on its sequences' weights, added up."""
    def reduce(name, *args):
        return tree_sum([e.partial(weights[lo:hi], values, name, *args)
                         for lo, hi, e in parts])
    return reduce


def assert_same(a: dict, b: dict, rtol=1e-10):
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=rtol, atol=1e-12, err_msg=key)


def mixture_case(seed):
    cm = mixture_model(K_max=3, J=4)
    arrays = one_gaussian_data(seed=seed, n=30, T=20)
    rng = np.random.default_rng(seed)
    arrays = {"observations": arrays["observations"], "actions": arrays["actions"],
              "rewards": rng.normal(size=arrays["actions"].shape)}
    q = rng.dirichlet(np.ones(3), size=(30, 20))
    weights = q * rng.uniform(0.2, 2.0, size=(30, 20))[..., None]
    return cm, arrays, weights, rng


@pytest.mark.parametrize("cuts", SPLITS)
@pytest.mark.parametrize("penalise", [True, False])
def test_mixture_solve_on_summed_parts_is_the_mstep(cuts, penalise):
    """From no parameters (the quantile start), from previous parameters, and with a
    shrinkage that removes components: the same parameters to 1e-10."""
    cm, arrays, weights, rng = mixture_case(seed=7)
    whole, parts = parts_of(cm, arrays, cuts, "action")
    values = cm.values[:3]
    reduce = summed(parts, weights, values)
    first = whole.mstep(weights, values, None, penalise, shrink=1e-3)
    assert_same(whole.solve(reduce, values, None, whole.floor, penalise=penalise,
                            shrink=1e-3), first)
    _, previous = random_mixture_params(cm, 3, 4, rng)
    pe = previous["emissions"][1]
    pe["occupancy"][0, 1] = 0.5  # a tiny component: its tilt makes it shrink
    again = whole.mstep(weights, values, pe, penalise, shrink=0.05)
    assert_same(whole.solve(reduce, values, pe, whole.floor, penalise=penalise,
                            shrink=0.05), again)
    assert again["active"].sum() < 12  # the shrinkage branch ran
    assert_same(whole.solve(reduce, values, again, whole.floor, penalise=penalise),
                whole.mstep(weights, values, again, penalise))


@pytest.mark.parametrize("cuts", SPLITS)
def test_mixture_moves_from_summed_parts(cuts):
    """Component merges (pair gaps, merged refits) and deletions from the parts' sums."""
    cm, arrays, weights, rng = mixture_case(seed=8)
    whole, parts = parts_of(cm, arrays, cuts, "action")
    values = cm.values[:3]
    _, previous = random_mixture_params(cm, 3, 4, rng)
    pe = previous["emissions"][1]
    local = whole.moves(pe, values, weights)
    split = whole.moves_from(summed(parts, weights, values), pe, values)
    assert [label for label, _ in split] == [label for label, _ in local]
    assert len(local) == 9  # per state: two merges and a deletion
    for (_, a), (_, b) in zip(split, local, strict=True):
        assert_same(a, b)


def sorted_quantile_start(x, wts, J):
    """The start as a sort computes it: per state, J centres at the weighted quantiles
    (levels (j + 1/2) / J) and Gaussian soft assignments; (J, N, K)."""
    N, K = wts.shape
    z = x[:, 0]
    order = np.argsort(z, kind="stable")
    r = np.empty((J, N, K))
    for k in range(K):
        cum = np.cumsum(wts[order, k])
        cum = cum / cum[-1] if cum[-1] > 0 else np.linspace(0, 1, N)
        centres = z[order][np.minimum(np.searchsorted(cum, (np.arange(J) + 0.5) / J), N - 1)]
        width = max(np.ptp(centres) / J, 1e-3 * (np.ptp(z) + 1e-12))
        logit = -0.5 * ((z[:, None] - centres[None]) / width) ** 2
        logit -= logit.max(axis=1, keepdims=True)
        r[:, :, k] = (np.exp(logit) / np.exp(logit).sum(axis=1, keepdims=True)).T
    return r


@pytest.mark.parametrize("cuts", [(0, 30)] + SPLITS)
def test_quantile_start_from_sums_is_the_sorted_one(cuts):
    """Bisection on the float's bits with `below` sums finds the data values a sort does,
    also for a state without weight (order statistics) and with tied data values."""
    cm, arrays, weights, _ = mixture_case(seed=9)
    arrays["actions"][3:6] = np.round(arrays["actions"][3:6], 1)  # ties
    weights[..., 2] = 0.0
    whole, parts = parts_of(cm, arrays, cuts, "action")
    values = cm.values[:3]
    centres, widths = whole._start(summed(parts, weights, values), 3)
    got = whole._start_responsibilities(centres, widths, np.ones((3, 4), dtype=bool))
    want = sorted_quantile_start(whole.x, whole.rows(weights), 4)
    np.testing.assert_allclose(got.transpose(0, 2, 1), want, rtol=1e-12, atol=1e-300)
    assert np.all(np.isin(centres, whole.x[:, 0]))  # centres are data values


@pytest.mark.parametrize("cuts", SPLITS)
@pytest.mark.parametrize("select", ["exhaustive", "greedy", "none"])
@pytest.mark.parametrize("penalise", [True, False])
def test_linear_solve_on_summed_parts_is_the_mstep(cuts, select, penalise):
    cm = linear_model(select)
    data = simulated(5, n=30, T=20)
    arrays = {k: data[k] for k in ("observations", "actions", "features")}
    whole, parts = parts_of(cm, arrays, cuts, "action")
    rng = np.random.default_rng(3)
    K = 4
    values = cm.values[:K]
    weights = rng.dirichlet(np.ones(K), size=(30, 20))
    reduce = summed(parts, weights, values)
    first = whole.mstep(weights, values, None, penalise)
    assert_same(whole.solve(reduce, values, None, whole.floor, penalise=penalise), first)
    assert_same(whole.solve(reduce, values, first, whole.floor, penalise=penalise),
                whole.mstep(weights, values, first, penalise))
