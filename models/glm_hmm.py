"""A GLM-HMM: a binary choice whose dependence on a per-trial stimulus u switches with
the hidden state (an "engaged" state with a steep psychometric curve, two biased ones),
as in the mouse decision-making models of Ashwood et al. (2022).

p(choice = 1 | state k, u) = sigmoid(b0_k + b1_k u): the input u is declared with
`model.input` (data key or table column "u"), the coefficients with `fd.coef`; the
compiler counts 2 free parameters per state and fits them by a numerical weighted
logistic regression with the sympy gradient. The stimulus is drawn from N(0, 1) when
simulating (`draw=`).

Simulated example (examples/glm_hmm.truth.json, three states):

    fabdsl simulate models/glm_hmm.py --params examples/glm_hmm.truth.json --n 40 --T 100 \\
        --seed 5 -o glm.npz
    fabdsl fit models/glm_hmm.py glm.npz --criterion fic
"""

import fabdsl as fd

model = fd.Model("glm-hmm", states=fd.States(max=5))
choice = model.observation(fd.Discrete(2), name="choice")
u = model.input("u", fd.Real(), draw=fd.Normal(loc=0, scale=1))
b0, b1 = fd.coef("b0 b1")
model.observe(choice, fd.Bernoulli(p=fd.sigmoid(b0 + b1 * u)))
model.transition(fd.Tabular())
model.initial(fd.Learned())
