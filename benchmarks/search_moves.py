"""Measure what the model search gains over FAB shrinkage alone (spec §4).

For several data sets simulated from a bundled model (default `paper_synthetic`, n T =
3000, K from the model's maximum), fits with FAB alone, FAB + delete moves, and FAB + delete
+ merge moves; prints the selected K, the final criterion and the seconds per fit.

    python benchmarks/search_moves.py [--model paper_synthetic|helicopter|gaussian_hmm]
                                      [--seeds 1 2 3 4] [--restarts 1] [--n 100 --T 30]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import fabdsl as fd

ROOT = Path(__file__).resolve().parents[1]
TRUTHS = {"paper_synthetic": "paper_synthetic.truth.json",
          "helicopter": "helicopter_simulated.truth.json",
          "gaussian_hmm": "gaussian_hmm.truth.json"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=sorted(TRUTHS), default="paper_synthetic")
    parser.add_argument("--criterion", choices=["wfic", "fic"], default=None,
                        help="default: wfic, or fic for the model without actions")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--restarts", type=int, default=1)
    parser.add_argument("--n", type=int, default=100)
    parser.add_argument("--T", type=int, default=30)
    args = parser.parse_args()
    model = fd.load_model(ROOT / "models" / f"{args.model}.py")
    truth = json.loads((ROOT / "examples" / TRUTHS[args.model]).read_text())
    criterion = args.criterion or ("fic" if model.policy is None else "wfic")
    variants = {"FAB alone": {"moves": False},
                "+ delete": {"moves": True, "merge": False},
                "+ delete + merge": {"moves": True, "merge": True}}
    print(f"{args.model}: n T = {args.n * args.T}, K from {model.n_max}, criterion "
          f"{criterion}, restarts {args.restarts}")
    print(f"{'seed':>4}  " + "  ".join(f"{name:>28}" for name in variants))
    for seed in args.seeds:
        data = fd.simulate(model, truth, n=args.n, T=args.T, seed=seed)
        cells = []
        for options in variants.values():
            r = fd.fit(model, data, seed=seed, restarts=args.restarts, criterion=criterion,
                       **options)
            cells.append(f"K={r.n_states} {criterion}={r.wfic:10.1f} {r.seconds:5.1f}s")
        print(f"{seed:>4}  " + "  ".join(f"{c:>28}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
