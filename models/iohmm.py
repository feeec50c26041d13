"""An input-output HMM: the hidden regime switches with an observed input u, through a
multinomial-logit (softmax) transition, and emits a Normal observation.

p(s_t = j | s_{t-1} = i, u_t) = softmax_j(w_ij0 + w_ij1 u_t), w_ii = 0: with a large u
the chain moves to state 2 and with a small one back to 1. Each from-state has
(K - 1) x 2 free coefficients, penalised with its departures.

Simulated example (examples/iohmm.truth.json, two states):

    fabdsl simulate models/iohmm.py --params examples/iohmm.truth.json --n 20 --T 150 \\
        --seed 2 -o iohmm.npz
    fabdsl fit models/iohmm.py iohmm.npz --criterion fic
"""

import fabdsl as fd

model = fd.Model("iohmm", states=fd.States(max=4))
o = model.observation(fd.Real())
u = model.input("u", fd.Real(), draw=fd.Normal(loc=0, scale=1))
model.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
model.transition(fd.Softmax(features=[u]))
model.initial(fd.Learned())
