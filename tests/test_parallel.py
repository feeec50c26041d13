"""``jobs``: restarts and move candidates on several processes give the serial result."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "examples" / "paper_synthetic.npz"


def same_fit(a, b):
    assert a.wfic == b.wfic  # bit for bit
    assert [h["wfic"] for h in a.history] == [h["wfic"] for h in b.history]
    assert a.events == b.events and a.restarts == b.restarts
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.q, b.q)
    for pa, pb in zip(a.params["emissions"], b.params["emissions"], strict=True):
        assert pa.keys() == pb.keys()
        for key in pa:
            np.testing.assert_array_equal(pa[key], pb[key])


@pytest.mark.parametrize("restarts", [1, 2])
def test_jobs_give_the_serial_result(restarts):
    """restarts = 2: the restarts run in parallel; restarts = 1: the move candidates do."""
    model = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    serial = fd.fit(model, DATA, restarts=restarts, seed=3, jobs=1)
    parallel = fd.fit(model, DATA, restarts=restarts, seed=3, jobs=2)
    assert any(e.get("event") == "move" for e in serial.events)  # moves were searched
    same_fit(serial, parallel)


def test_jobs_with_a_mixture_policy():
    model = fd.load_model(ROOT / "models" / "paper_synthetic_mixture.py")
    kw = {"restarts": 1, "seed": 0, "max_states": 4, "criterion": "fic"}
    same_fit(fd.fit(model, DATA, jobs=1, **kw), fd.fit(model, DATA, jobs=2, **kw))


def test_jobs_must_be_a_positive_integer():
    model = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    with pytest.raises(fd.FabdslError, match="jobs must be an integer of at least 1"):
        fd.fit(model, DATA, jobs=0)


def test_cli_jobs_and_kernel(tmp_path):
    """fabdsl fit --jobs 2 writes the result of --jobs 1; --kernel numpy agrees to 1e-9."""
    import json
    import subprocess
    import sys

    # 40 of the demo's sequences: the CLI's paths are under test, not the fit's size
    data = tmp_path / "data.npz"
    with np.load(DATA) as full:
        np.savez(data, observations=full["observations"][:40], actions=full["actions"][:40])
    outs = tmp_path / "out"
    outs.mkdir()

    def run(*flags):
        out = outs / f"r{len(list(outs.iterdir()))}.json"
        subprocess.run([sys.executable, "-m", "fabdsl", "fit", str(ROOT / "models" /
                        "paper_synthetic.py"), str(data), "--restarts", "2", "--quiet",
                        "--out", str(out), *flags], check=True, cwd=ROOT)
        return json.loads(out.read_text())

    one, two, plain = run("--jobs", "1"), run("--jobs", "2"), run("--kernel", "numpy")
    assert one["wfic"] == two["wfic"] and one["states"] == two["states"]
    assert plain["n_states"] == one["n_states"]
    assert plain["wfic"] == pytest.approx(one["wfic"], rel=1e-9)
    assert one["options"]["jobs"] == 1 and two["options"]["jobs"] == 2


def _input_driven_fit(transition: str, restarts: int, jobs: int):
    model = fd.Model("input-driven", states=3)
    o = model.observation(fd.Real())
    u = model.input("u", fd.Real())
    model.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    if transition == "softmax":
        model.transition(fd.Softmax(features=[u]))
    else:
        lam = fd.coef("lam")
        model.transition(fd.LogScore(-lam * (fd.s_next - fd.s_prev) ** 2))
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.normal(0, 1, (4, 20)), rng.normal(4, 1, (4, 20))], axis=1)
    data = {"observations": x, "u": rng.normal(size=x.shape)}
    return fd.fit(model, data, criterion="fic", seed=0, max_iter=30, restarts=restarts,
                  jobs=jobs)


@pytest.mark.parametrize("transition, restarts", [("log_score", 1), ("log_score", 3),
                                                   ("softmax", 1)])
def test_jobs_give_the_serial_result_with_an_input_driven_transition(transition, restarts):
    """Found by tests/test_fuzz_models.py's hunt: `docs/cli.md` promises the serial
    result bit for bit whatever --jobs. The softmax and log-score M-steps started from the
    last M-step the bound model had run (a restart or move candidate from whatever ran
    before it); they now start from the path's own previous parameters."""
    serial = _input_driven_fit(transition, restarts, jobs=1)
    parallel = _input_driven_fit(transition, restarts, jobs=2)
    same_fit(serial, parallel)
    np.testing.assert_array_equal(serial.params["transition"]["coef"],
                                  parallel.params["transition"]["coef"])
