"""grasp-hbm: the visuo-haptic hierarchical Bayesian model of grasping behaviours.

Submodules: :mod:`hbm.networks` (networks as data, Eq. 1 and variants), :mod:`hbm.tables`
(conditional tables), :mod:`hbm.priors` (named Dirichlet priors), :mod:`hbm.learn` (counts and
conjugate posteriors), :mod:`hbm.infer` (jitted exact queries).

The submodules load on first use (``hbm.fit`` imports JAX and NumPyro, ~1.5 s): ``import hbm``
and the command line's ``--help`` stay instant (docs/architecture.md, "Imports").
"""

import importlib

__all__ = ["fit", "infer", "learn", "model", "networks", "priors", "sample", "tables", "Network", "Variable", "eq1"]
__version__ = "0.1.0"

_SUBMODULES = frozenset(__all__[:8])
_FROM_NETWORKS = frozenset(("Network", "Variable", "eq1"))


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f"hbm.{name}")
    if name in _FROM_NETWORKS:
        return getattr(importlib.import_module("hbm.networks"), name)
    raise AttributeError(f"module 'hbm' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
