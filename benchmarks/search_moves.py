"""Measure what the model search gains over FAB shrinkage alone (spec §4).

For several simulated data sets from `models/paper_synthetic.py` (n T = 3000, K from 8),
fits with FAB alone, FAB + delete moves, and FAB + delete + merge moves; prints the
selected K, the final wFIC and the seconds per fit.

    python benchmarks/search_moves.py [--seeds 1 2 3 4] [--restarts 1]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import fabdsl as fd

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--restarts", type=int, default=1)
    parser.add_argument("--n", type=int, default=100)
    parser.add_argument("--T", type=int, default=30)
    args = parser.parse_args()
    model = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    truth = json.loads((ROOT / "examples" / "paper_synthetic.truth.json").read_text())
    variants = {"FAB alone": {"moves": False},
                "+ delete": {"moves": True, "merge": False},
                "+ delete + merge": {"moves": True, "merge": True}}
    print(f"n T = {args.n * args.T}, K from {model.n_max}, restarts {args.restarts}")
    print(f"{'seed':>4}  " + "  ".join(f"{name:>28}" for name in variants))
    for seed in args.seeds:
        data = fd.simulate(model, truth, n=args.n, T=args.T, seed=seed)
        cells = []
        for options in variants.values():
            r = fd.fit(model, data, seed=seed, restarts=args.restarts, **options)
            cells.append(f"K={r.n_states} wFIC={r.wfic:10.1f} {r.seconds:5.1f}s")
        print(f"{seed:>4}  " + "  ".join(f"{c:>28}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
