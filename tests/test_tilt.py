"""The E-step's emission term: log p* (a policy's term times its weight) with the FAB
factors subtracted in place (`DataPart._tilted_log_star`), on its fast paths (a weight
repeated over the states; a coefficient that is 1 on each row's first steps and 0
beyond, a state-major product otherwise), against the formula
sum_emissions [w] log f - sum_terms coef[..., None] * scale written out: the same bits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.engine.parts import DataPart

ROOT = Path(__file__).resolve().parent.parent


def _part(model: str, n: int, T: int, lengths=None, missing: bool = False):
    cm = fd.load_model(ROOT / "models" / f"{model}.py")
    truth = ROOT / "examples" / f"{model}.truth.json"
    arrays = fd.simulate(cm, truth, n, T, seed=3)
    if lengths is not None:
        arrays["lengths"] = np.asarray(lengths)
    if missing:
        arrays["observations"][0, 1] = np.nan
    return DataPart(cm.bind(fd.load_data(arrays, cm)), "numpy")


def _terms(part, rng):
    K = 4
    n_terms = len(part.p.emissions) + 1  # the emissions', then the transition's
    return [(f"term {i}", np.full(K, 2.0), rng.uniform(0.01, 1.0, K)) for i in range(n_terms)]


@pytest.mark.parametrize("model, lengths, missing", [
    ("gaussian_hmm", None, False),  # both coefficients a prefix of ones: tiled
    ("gaussian_hmm", [6, 2, 6, 1], False),  # ragged: the transition's is general
    ("gaussian_hmm", None, True),  # a missing value: the observation's is general
    ("paper_synthetic", None, False),  # a policy: its weights are general
])
def test_tilted_log_star_is_the_formula_to_the_bit(model, lengths, missing):
    part = _part(model, 4, 6, lengths, missing)
    rng = np.random.default_rng(len(model) + (lengths is not None) + 2 * missing)
    K = 4
    logs = [rng.normal(size=(4, 6, K)) for _ in part.p.emissions]
    w = rng.uniform(0.0, 3.0, size=(4, 6)) * part.mask
    terms = _terms(part, rng)
    want = sum(lg * w[..., None] if e.weighted else lg
               for e, lg in zip(part.p.emissions, logs, strict=True))
    for coef, (_, _, scale) in zip(part.coefficients(w, len(terms)), terms, strict=True):
        want = want - coef[..., None] * scale
    for _ in range(2):  # the second time from the part's kept prefixes
        got = part._tilted_log_star(logs, w, terms)
        np.testing.assert_array_equal(got, want)


def test_tilt_of_a_one_step_sequence_and_a_strided_array():
    """T = 1 (the transition's coefficient all 0), and an array that is not C-ordered (the
    reshapes of the fast paths would be copies)."""
    part = _part("gaussian_hmm", 3, 1)
    rng = np.random.default_rng(5)
    scale = rng.uniform(0.1, 1.0, 4)
    departs = part.coefficients(np.ones((3, 1)), 2)[1]
    assert not departs.any()
    log_e = rng.normal(size=(3, 1, 4))
    want = log_e.copy()
    part._tilt(log_e, departs, scale, part._fixed(1)[1])
    np.testing.assert_array_equal(log_e, want)
    strided = np.asfortranarray(rng.normal(size=(3, 1, 4)))
    want = strided - part.coefficients(np.ones((3, 1)), 1)[0][..., None] * scale
    part._tilt(strided, part.coefficients(np.ones((3, 1)), 1)[0], scale, part._fixed(0)[1])
    np.testing.assert_array_equal(strided, want)
