"""Keeping a fit: `fd.load_result` from the result file, and pickles of a `FitResult` and a
fitted `FABPS` that unpickle in a fresh process (the model rebuilt from its source)."""

from __future__ import annotations

import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
GAUSSIAN = str(ROOT / "models" / "gaussian_hmm.py")
TRUTH = str(ROOT / "examples" / "paper_synthetic.truth.json")
GAUSSIAN_TRUTH = str(ROOT / "examples" / "gaussian_hmm.truth.json")


@pytest.fixture(scope="module")
def fitted():
    sim = fd.simulate(SYNTHETIC, TRUTH, n=15, T=20, seed=7)
    return fd.fit(SYNTHETIC, sim, restarts=1, max_iter=40), sim


def test_load_result_does_what_the_fresh_result_does(tmp_path, fitted):
    result, sim = fitted
    path = tmp_path / "result.json"
    result.save(path)
    loaded = fd.load_result(path, SYNTHETIC)
    assert loaded.q is None
    assert loaded.n_states == result.n_states
    assert loaded.wfic == result.wfic and loaded.criterion == result.criterion
    np.testing.assert_array_equal(loaded.state_values, result.state_values)
    assert loaded.summary() == result.summary()
    assert loaded.log_likelihood(sim) == pytest.approx(result.log_likelihood(sim), rel=1e-12)
    a, b = loaded.decode(sim), result.decode(sim)
    for key, value in a.arrays().items():
        np.testing.assert_allclose(value, b.arrays()[key], rtol=1e-12, atol=1e-12)
    # and it saves the same file again
    again = tmp_path / "again.json"
    loaded.save(again)
    assert fd.read_result(again) == fd.read_result(path)
    # from the dict as well
    assert fd.load_result(result.to_dict(), SYNTHETIC).n_states == result.n_states


def test_load_result_errors(tmp_path, fitted):
    result, _ = fitted
    path = tmp_path / "result.json"
    result.save(path)
    with pytest.raises(fd.FabdslError, match="fitted with model 'paper-synthetic'"):
        fd.load_result(path, GAUSSIAN)
    with pytest.raises(fd.FabdslError, match="not a result file"):
        fd.load_result(TRUTH, SYNTHETIC)
    with pytest.raises(fd.FabdslError, match="no such file"):
        fd.load_result(tmp_path / "none.json", SYNTHETIC)
    with pytest.raises(fd.FabdslError, match="result file path or its dict"):
        fd.load_result(3, SYNTHETIC)


@pytest.mark.parametrize("key, value, expected", [
    ("options", None, "'options' must be an object, got null"),
    ("n_iter", None, "'n_iter' must be an integer, got null"),
    ("n_iter", 2.5, "'n_iter' must be an integer, got 2.5"),
    ("seed", "0", "'seed' must be an integer, got \"0\""),
    ("converged", 1, "'converged' must be true or false, got 1"),
    ("wfic", "high", "'wfic' must be a number or null, got \"high\""),
    ("seconds", [], "'seconds' must be a number or null, got \\[\\]"),
    ("history", [1, 2], "'history' must be a list of objects, got \\[1, 2\\]"),
    ("data", "x.npz", "'data' must be an object"),
    ("states", [], "'states' must be a non-empty list of objects"),
])
def test_load_result_names_a_field_of_the_wrong_type(fitted, key, value, expected):
    """Found by tests/test_fuzz.py's long run: a result whose 'options' or 'n_iter' was
    null raised TypeError from deep inside; each field load_result reads is now checked,
    and the error names the field, what it must be and what it was."""
    result, _ = fitted
    obj = result.to_dict()
    obj[key] = value
    with pytest.raises(fd.FabdslError, match=f"^result: {expected}"):
        fd.load_result(obj, SYNTHETIC)
    for occupancy in ("many", None, True):
        bad = result.to_dict()
        bad["states"][1]["occupancy"] = occupancy
        with pytest.raises(fd.FabdslError, match="state 1 needs its 'occupancy', a number"):
            fd.load_result(bad, SYNTHETIC)


def test_pickles_in_this_process(fitted):
    result, sim = fitted
    copy = pickle.loads(pickle.dumps(result))
    np.testing.assert_array_equal(copy.q, result.q)
    assert copy.model.source_hash == result.model.source_hash
    np.testing.assert_allclose(copy.smooth(sim), result.smooth(sim))


FRESH = textwrap.dedent("""
    import pickle, sys
    import numpy as np
    with open(sys.argv[1], "rb") as fh:
        result, est, expected = pickle.load(fh)
    data = {k: np.asarray(v) for k, v in expected["data"].items()}
    np.testing.assert_allclose(result.score_samples(data), expected["scores"], rtol=1e-12)
    np.testing.assert_array_equal(est.predict(data), expected["path"])
    np.testing.assert_allclose(est.predict_proba(data), expected["proba"], atol=1e-12)
    assert result.summary() == expected["summary"]
    print("ok", result.n_states, est.n_states_)
""")


def test_fit_result_and_estimator_unpickle_in_a_fresh_process(tmp_path):
    sim = fd.simulate(GAUSSIAN, GAUSSIAN_TRUTH, n=10, T=25, seed=1)
    est = fd.FABPS(GAUSSIAN, criterion="fic", restarts=1, max_iter=50).fit(sim)
    est_compiled = fd.FABPS(fd.load_model(GAUSSIAN), criterion="fic", restarts=1,
                            max_iter=50).fit(sim)
    result = est_compiled.result_
    expected = {"data": sim, "scores": result.score_samples(sim), "path": est.predict(sim),
                "proba": est.predict_proba(sim), "summary": result.summary()}
    path = tmp_path / "fit.pickle"
    path.write_bytes(pickle.dumps((result, est, expected)))
    script = tmp_path / "fresh.py"
    script.write_text(FRESH)
    run = subprocess.run([sys.executable, str(script), str(path)], capture_output=True,
                         text=True, cwd=tmp_path, timeout=300,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["ok", str(result.n_states), str(est.n_states_)]


def test_a_changed_source_is_refused_on_unpickling(fitted):
    from fabdsl.persist import rebuild_model

    result, _ = fitted
    ref = ("source", result.model.source + "\n# edited\n", "model file x.py",
           result.model.source_hash)
    with pytest.raises(fd.FabdslError, match="hash"):
        rebuild_model(ref)
