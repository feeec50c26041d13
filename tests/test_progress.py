"""The progress line: elapsed time, restart r of R, the best criterion so far; its last line
is the selected model (fd.fit(progress=True) and fabdsl fit alike)."""

from __future__ import annotations

import io
import re
from pathlib import Path

import fabdsl as fd
from fabdsl.cli import main
from fabdsl.progress import Progress

ROOT = Path(__file__).resolve().parents[1]
GAUSSIAN = str(ROOT / "models" / "gaussian_hmm.py")
GAUSSIAN_TRUTH = str(ROOT / "examples" / "gaussian_hmm.truth.json")


def test_fit_with_progress_true_prints_a_line_ending_with_the_selected_model(capsys):
    sim = fd.simulate(GAUSSIAN, GAUSSIAN_TRUTH, n=10, T=20, seed=0)
    result = fd.fit(GAUSSIAN, sim, criterion="fic", restarts=2, max_iter=30, progress=True)
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "nothing printed"
    last = err[-1]
    assert f"selected K = {result.n_states}" in last and f"{result.wfic:.3f}" in last
    assert re.search(r"\d+\.\d s", last), last  # the elapsed time


def test_progress_line_shows_restart_of_total_and_the_best_so_far():
    class State:
        def __init__(self, wfic, restart, K=3):
            self.wfic, self.K, self.n_iter = wfic, K, 5
            self.history = [{"iteration": 1, "wfic": wfic, "stage": f"restart {restart}"}]

    out = io.StringIO()
    line = Progress(restarts=3, stream=out)
    line.every = 0.0  # every call prints, as a terminal's would every 0.2 s
    line(State(-10.0, 0))
    candidate = State(-5.0, 0)  # a move candidate being screened: not a kept path
    candidate.history.append({"iteration": 2, "wfic": -5.0, "stage": "delete state 3"})
    line(candidate)
    line(State(-12.0, 1))
    lines = out.getvalue().splitlines()
    assert "restart 1/3" in lines[0] and "restart 2/3" in lines[2]
    assert lines[1].endswith("best      -10.000  moves 0")  # the candidate does not count
    assert lines[2].endswith("best      -10.000  moves 0")  # restart 1's, not the current


def test_cli_progress_last_line_is_the_selected_model(tmp_path, capsys):
    sim = fd.simulate(GAUSSIAN, GAUSSIAN_TRUTH, n=10, T=20, seed=0)
    import numpy as np

    np.savez(tmp_path / "d.npz", **sim)
    assert main(["fit", GAUSSIAN, str(tmp_path / "d.npz"), "--criterion", "fic",
                 "--restarts", "2", "--max-iter", "30"]) == 0
    captured = capsys.readouterr()
    last = captured.err.strip().splitlines()[-1]
    k = re.search(r"selected K = (\d+)", captured.out).group(1)
    assert f"done: selected K = {k}" in last
