"""A Gaussian HMM whose chain starts in its stationary distribution: p0 = pi with
pi A = pi, computed from the transition matrix (no parameters of its own), as in
Zucchini & MacDonald's stationary HMMs.

Simulated example (examples/stationary_hmm.truth.json: two states with stationary
distribution (2/3, 1/3); the file gives no "initial"):

    fabdsl simulate models/stationary_hmm.py --params examples/stationary_hmm.truth.json \\
        --n 40 --T 50 --seed 1 -o stat.npz
    fabdsl fit models/stationary_hmm.py stat.npz --criterion fic
"""

import fabdsl as fd

model = fd.Model("stationary-hmm", states=fd.States(max=4))
o = model.observation(fd.Real())
model.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
model.transition(fd.Tabular())
model.initial(fd.Stationary())
