"""The plain Gaussian hidden Markov model: no actions, no reward.

A free Normal emission per state, tabular transitions and a learned initial distribution:
the special case hmmlearn's GaussianHMM covers. FIC chooses the number of states.
"""

import fabdsl as fd

model = fd.Model("gaussian-hmm", states=fd.States(max=6))
o = model.observation(fd.Real())
model.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
model.transition(fd.Tabular())
model.initial(fd.Learned())
