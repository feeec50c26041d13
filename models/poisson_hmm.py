"""A Poisson hidden Markov model: counts with a free rate per state, no actions, no reward.

The Poisson family is a user family (written here with its log-density only; fabdsl derives
the closed-form M-step). Tabular transitions and a learned initial distribution, as in
`gaussian_hmm.py`; FIC chooses the number of states.
"""

import numpy as np
import sympy as sp

import fabdsl as fd


class Poisson(fd.Family):
    """P(x) = rate^x exp(-rate) / x!, x = 0, 1, 2, ..."""

    parameters = {"rate": fd.positive}
    support = None

    def log_density(self, x, rate):
        return x * sp.log(rate) - rate - sp.loggamma(x + 1)

    def sample(self, rng: np.random.Generator, rate: np.ndarray) -> np.ndarray:
        return rng.poisson(rate).astype(float)


model = fd.Model("poisson-hmm", states=fd.States(max=6))
o = model.observation(fd.Real())
model.observe(o, Poisson(rate=fd.free(fd.positive)))
model.transition(fd.Tabular())
model.initial(fd.Learned())
