"""Two observation streams per trial: a response time (Normal) and a correct/incorrect
flag (Bernoulli), independent given the state, as in depmixS4's `speed` data.

Simulated example (examples/speed.truth.json: three states, two of which share the
response time and two the accuracy, so only the two streams together tell them apart):

    fabdsl simulate models/speed.py --params examples/speed.truth.json --n 30 --T 60 \\
        --seed 3 -o speed.npz
    fabdsl fit models/speed.py speed.npz --criterion fic
"""

import fabdsl as fd

model = fd.Model("speed", states=fd.States(max=5))
rt = model.observation(fd.Real(), name="rt")
correct = model.observation(fd.Discrete(2, labels=("inc", "cor")), name="correct")
model.observe(rt, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
model.observe(correct, fd.Bernoulli(p=fd.free()))
model.transition(fd.Tabular())
model.initial(fd.Learned())
