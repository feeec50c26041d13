"""Policy complexity chosen by the criterion (spec §4b): per data set, the selected K, the
components J_k or features per state, the criterion and the seconds per fit.

Cases:

* ``gaussian``: the paper's synthetic POMDP (one Gaussian policy per state), fitted with
  `models/paper_synthetic_mixture.py` (J <= 5) under FIC and wFIC; under wFIC also the
  J = 1 refit (`models/paper_synthetic.py`) and its criterion, since the reward-weighted
  action distribution need not be Gaussian.
* ``bimodal``: state 2's policy is an equal mixture of N(-1.5, 0.5^2) and N(2.5, 0.5^2),
  states 1 and 3 are Gaussian; tabular transitions; FIC.
* ``features``: a linear-Gaussian policy whose mean uses f0 of the candidates f0, f1 and
  f0 * f1 (the tests' data); FIC and wFIC.

Usage: ``python benchmarks/policy_complexity.py [--seeds 1 2 3] [--cases gaussian ...]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import fabdsl as fd  # noqa: E402


def describe(res) -> str:
    rows = res.parameters()["states"]
    chosen = [row.get("complexity", {}).get("policy", {}) for row in rows]
    if all("components" in c for c in chosen):
        return "J = (" + ", ".join(str(c["components"]) for c in chosen) + ")"
    return "; ".join(",".join(c.get("features", [])) or "none" for c in chosen)


def timed_fit(model, data, criterion, restarts):
    t = time.perf_counter()
    res = fd.fit(model, data, criterion=criterion, restarts=restarts, seed=0)
    return res, time.perf_counter() - t


def gaussian_case(seed, restarts, rows):
    truth = json.loads((ROOT / "examples" / "paper_synthetic.truth.json").read_text())
    data = fd.simulate(ROOT / "models" / "paper_synthetic.py", truth, n=100, T=30, seed=seed)
    mixture = fd.load_model(ROOT / "models" / "paper_synthetic_mixture.py")
    single = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    for criterion in ("fic", "wfic"):
        res, sec = timed_fit(mixture, data, criterion, restarts)
        ref = ""
        if criterion == "wfic":
            one, _ = timed_fit(single, data, criterion, restarts)
            ref = f"{one.wfic:.1f} (K = {one.n_states})"
        rows.append(("gaussian", criterion, seed, res.n_states, describe(res),
                     f"{res.wfic:.1f}", ref, f"{sec:.1f}"))


def bimodal_case(seed, restarts, rows):
    from test_mixture import mixture_model

    cm = mixture_model(K_max=8, J=5, transition="tabular")
    states = [
        {"value": 1, "policy": {"weights": [1.0], "components": [{"loc": 0.5, "scale": 0.7}]}},
        {"value": 2, "policy": {"weights": [0.5, 0.5], "components": [
            {"loc": -1.5, "scale": 0.5}, {"loc": 2.5, "scale": 0.5}]}},
        {"value": 3, "policy": {"weights": [1.0], "components": [{"loc": 1.0, "scale": 0.5}]}},
    ]
    trans = [[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]]
    data = fd.simulate(cm, {"states": states, "transition": {"probs": trans}}, n=100, T=30,
                       seed=seed)
    res, sec = timed_fit(cm, data, "fic", restarts)
    rows.append(("bimodal", "fic", seed, res.n_states, describe(res), f"{res.wfic:.1f}", "",
                 f"{sec:.1f}"))


def features_case(seed, restarts, rows):
    from test_linear_policy import linear_model, simulated

    data = simulated(seed)
    data.pop("states")
    for criterion in ("fic", "wfic"):
        res, sec = timed_fit(linear_model(K_max=8), data, criterion, restarts)
        rows.append(("features", criterion, seed, res.n_states, describe(res),
                     f"{res.wfic:.1f}", "", f"{sec:.1f}"))


CASES = {"gaussian": gaussian_case, "bimodal": bimodal_case, "features": features_case}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--restarts", type=int, default=1)
    args = parser.parse_args(argv)
    rows = []
    for case in args.cases:
        for seed in args.seeds:
            CASES[case](seed, args.restarts, rows)
            print(" | ".join(map(str, rows[-1])), flush=True)
    head = ("case", "criterion", "seed", "K", "J or features per state", "criterion value",
            "J = 1 refit", "s per fit")
    print("\n| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row in rows:
        print("| " + " | ".join(map(str, row)) + " |")


if __name__ == "__main__":
    main()
