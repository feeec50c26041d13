"""An autoregressive HMM, AR(1) within each regime: o_t = b_k + phi_k o_{t-1} + noise_k.

`model.lag(o)` is the previous observation o_{t-1} (0 before each sequence's first
step); with the `fd.coef` coefficients it enters the Normal's mean, so each state has
3 free parameters (b, phi, scale), fitted by weighted least squares (the closed form
sympy derives; `fabdsl check` shows it). `fabdsl simulate` generates the series step by
step.

Simulated example (examples/ar_hmm.truth.json: a persistent regime around 2 and a
mean-reverting one around -1):

    fabdsl simulate models/ar_hmm.py --params examples/ar_hmm.truth.json --n 20 --T 100 \\
        --seed 4 -o ar.npz
    fabdsl fit models/ar_hmm.py ar.npz --criterion fic
"""

import fabdsl as fd

model = fd.Model("ar-hmm", states=fd.States(max=4))
o = model.observation(fd.Real())
previous = model.lag(o, start=0.0)
b, phi = fd.coef("b phi")
model.observe(o, fd.Normal(loc=b + phi * previous, scale=fd.free(fd.positive)))
model.transition(fd.Tabular())
model.initial(fd.Learned())
