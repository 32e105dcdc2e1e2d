"""grasp-hbm: the visuo-haptic hierarchical Bayesian model of grasping behaviours.

Submodules: :mod:`hbm.networks` (networks as data, Eq. 1 and variants), :mod:`hbm.tables`
(conditional tables), :mod:`hbm.priors` (named Dirichlet priors), :mod:`hbm.learn` (counts and
conjugate posteriors), :mod:`hbm.infer` (jitted exact queries).
"""

from hbm import fit, infer, learn, model, networks, priors, sample, tables
from hbm.networks import Network, Variable, eq1

__all__ = ["fit", "infer", "learn", "model", "networks", "priors", "sample", "tables", "Network", "Variable", "eq1"]
__version__ = "0.1.0"
