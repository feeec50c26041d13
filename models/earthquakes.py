"""Yearly counts of major earthquakes (examples/earthquakes.csv) as a Poisson hidden Markov
model: a free rate per state, tabular transitions and a learned initial distribution.

The observation is the table's column ``count``; fit it with

    fabdsl fit models/earthquakes.py examples/earthquakes.csv --order year --criterion fic

(docs/real-data.md: the fit for K = 1..4, the criterion beside AIC and BIC).
"""

import fabdsl as fd

model = fd.Model("earthquakes", states=fd.States(max=6))
counts = model.observation(fd.Real(), name="count")
model.observe(counts, fd.Poisson(rate=fd.free()))
model.transition(fd.Tabular())
model.initial(fd.Learned())
