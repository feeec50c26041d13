"""The earthquake counts (docs/real-data.md): Poisson HMMs for K = 1..4, by maximum
likelihood and by FIC, beside AIC and BIC, and the figure of the page.

    PYTHONPATH=. python examples/earthquakes.py [--out docs/figures/earthquakes.png]

Prints the page's table (markdown) and draws the counts with the rates of the states FIC
selects (each year at its most probable state) and the criteria against K. Needs the
`tables` extra (pandas) and, for the figure, `plot` (matplotlib). About a minute.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import fabdsl as fd

ROOT = Path(__file__).resolve().parents[1]
RESTARTS = 40  # seeded; the ``spread`` start reaches the best K = 4 fit in about 1 of 10


def n_free(K: int) -> int:
    """Free parameters of the model: K rates, K (K - 1) transitions, K - 1 initial."""
    return K + K * (K - 1) + (K - 1)


def fits(model, data, ks):
    """Per K: the ML fit and the FIC fit with K held (no shrinkage, no moves)."""
    rows = []
    for K in ks:
        ml = fd.fit(model, data, criterion="ml", max_states=K, restarts=RESTARTS, seed=0,
                    init="spread")
        fic = fd.fit(model, data, criterion="fic", max_states=K, restarts=RESTARTS, seed=0,
                     init="spread", moves=False, shrink_threshold=0.0)
        ll, k, T = ml.train_log_likelihood, n_free(K), data.n_steps
        rows.append({"K": K, "loglik": ll, "k": k, "aic": -2 * ll + 2 * k,
                     "bic": -2 * ll + k * np.log(T), "fic": fic.wfic, "ml": ml})
    return rows


def table(rows) -> str:
    lines = ["| K | free parameters | log-likelihood (ML) | AIC | BIC | FIC |",
             "|---|---|---|---|---|---|"]
    best = {c: (min if c in ("aic", "bic") else max)(rows, key=lambda r, c=c: r[c])["K"]
            for c in ("aic", "bic", "fic")}
    for r in rows:
        cells = [f"{r[c]:.2f}" + (" **best**" if best[c] == r["K"] else "")
                 for c in ("aic", "bic", "fic")]
        lines.append(f"| {r['K']} | {r['k']} | {r['loglik']:.4f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(data, chosen, rows, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = data.observations[0, :, 0]
    years = 1900 + np.arange(len(counts))
    rates = np.array([float(np.ravel(s["observation"]["rate"])[0])
                      for s in chosen.parameters()["states"]])
    path = rates[chosen.q[0].argmax(axis=1)]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.8),
                                      gridspec_kw={"width_ratios": [2.2, 1]})
    left.bar(years, counts, color="0.75", width=0.9, label="earthquakes of magnitude 7+")
    left.step(years, path, where="mid", color="C3", lw=2,
              label=f"rate of the most probable state (K = {chosen.n_states}, FIC)")
    for r in sorted(rates):
        left.axhline(r, color="C3", lw=0.5, ls=":")
    left.set_xlabel("year")
    left.set_ylabel("count per year")
    left.legend(loc="upper left", fontsize=8, frameon=False)
    ks = [r["K"] for r in rows]
    for key, label, scale in (("fic", "FIC", 1.0), ("aic", "-AIC / 2", -0.5),
                              ("bic", "-BIC / 2", -0.5)):
        right.plot(ks, [scale * r[key] for r in rows], "o-", label=label)
    right.plot(ks, [r["loglik"] for r in rows], "k--", lw=0.8, label="log-likelihood")
    right.set_xticks(ks)
    right.set_xlabel("K (states)")
    right.set_ylabel("criterion (log-likelihood scale)")
    right.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "figures" / "earthquakes.png"))
    args = parser.parse_args()
    model = fd.load_model(ROOT / "models" / "earthquakes.py")
    data = fd.load_data(ROOT / "examples" / "earthquakes.csv", model, order="year")
    rows = fits(model, data, [1, 2, 3, 4])
    print(table(rows))
    chosen = fd.fit(model, data, criterion="fic", seed=0)  # from K = 6, with moves
    print(f"\nFIC from K = 6 with moves: K = {chosen.n_states}, FIC {chosen.wfic:.2f}")
    print(chosen.summary())
    figure(data, chosen, rows, Path(args.out))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
