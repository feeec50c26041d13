"""What a fit imports: scipy's optimiser, signal and special-function packages only where
they are used.

A fresh process spent 0.3 s importing scipy.optimize and 0.5 s importing scipy.signal
(2026-12-19), most of a second `fabdsl fit`'s time before its first iteration; a fit with
closed-form M-steps and no reward weights needs neither. scipy.special (0.3 s) is needed
only by a family whose log-density has a special function (a Poisson's log-gamma).
"""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

CODE = """
import sys
import numpy as np
import fabdsl as fd
model = fd.load_model({model!r})
x = np.random.default_rng(0).normal(size=(4, 30))
fd.fit(model, {{"observations": x}}, restarts=1, max_iter=2, kernel="numpy")
print(" ".join(m for m in ("scipy.optimize", "scipy.signal", "scipy.special")
               if m in sys.modules))
"""


def imported(model: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", CODE.format(model=model)],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    return set(out.stdout.split())


def test_a_closed_form_hmm_fit_imports_neither():
    assert imported(str(ROOT / "models" / "gaussian_hmm.py")) == set()


def test_a_special_function_brings_scipy_special():
    """A Poisson HMM's log-density has log-gamma: its code is scipy's, and it fits."""
    assert "scipy.special" in imported(str(ROOT / "models" / "poisson_hmm.py"))


POMDP = """
import sys
import fabdsl as fd
fd.fit(fd.load_model({model!r}), {data!r}, restarts=1, max_iter=2)
print("scipy.signal" in sys.modules)
"""


def test_reward_weights_without_scipy_signal_where_numba_is():
    """The reward-to-go is compiled where numba is installed: a wFIC fit of the paper's
    POMDP (weights refreshed from the posterior) then never imports scipy.signal (0.5 to
    0.8 s)."""
    pytest.importorskip("numba")
    code = POMDP.format(model=str(ROOT / "models" / "paper_synthetic.py"),
                        data=str(ROOT / "examples" / "paper_synthetic.npz"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    assert out.stdout.split()[-1] == "False"
