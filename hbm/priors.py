"""Named Dirichlet priors on conditional tables.

Every prior turns a network into pseudo-counts ``alpha[name]`` with the table's shape: row
``table[pa]`` of variable ``X`` gets ``Dirichlet(alpha[X][pa])``. The conjugate posterior is then
``Dirichlet(alpha + counts)`` (:func:`hbm.learn.conjugate`).

=====================  =========================================================================
``Dirichlet(a)``       a scalar, or a mapping name -> scalar / array broadcastable to the table
``Uniform()``          Dirichlet(1) everywhere (Laplace smoothing)
``Jeffreys()``         Dirichlet(0.5) everywhere
``BDeu(ess)``          alpha = ess / (q * r): q parent configurations, r states (Heckerman 1995)
``K2()``               Dirichlet(1) everywhere, named as in Cooper & Herskovits (1992)
``Informative()``      a base prior plus pseudo-counts tying the paper's power level to B
``Hierarchical()``     subject-level tables around population tables (NUTS; ``hierarchical``)
=====================  =========================================================================

``BDeu`` spreads one equivalent sample of size ``ess`` over each whole table, so it is score
equivalent; ``Uniform``/``K2`` give every row one pseudo-count per state whatever its parents.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Mapping

from hbm.networks import Network

if TYPE_CHECKING:
    import numpy as np

# numpy loads inside the functions that build pseudo-counts: the command line reads NAMES to
# print its --help, which must not wait for numpy (issue 12, item 3).


class Prior:
    """Base class: a named rule mapping a network to Dirichlet pseudo-counts.

    ``hierarchical`` says whether the prior pools the subjects (False: one set of tables for
    everyone, a conjugate posterior) or learns each subject's tables around population tables
    (:class:`Hierarchical`: NUTS, and a new subject's answers integrate its tables);
    ``draws_setting`` is the study setting that sizes its answers' Monte Carlo budget."""

    name: str = "prior"
    hierarchical = False

    @property
    def draws_setting(self) -> str:
        return "new_subject_draws" if self.hierarchical else "n_draws"

    def concentration(self, network: Network) -> dict[str, np.ndarray]:  # pragma: no cover
        raise NotImplementedError

    def __str__(self) -> str:
        return self.name


def _full(network: Network, value: float) -> dict[str, np.ndarray]:
    import numpy as np

    return {v.name: np.full(network.table_shape(v.name), float(value)) for v in network.variables}


@dataclass(frozen=True)
class Dirichlet(Prior):
    """Dirichlet pseudo-counts: a positive scalar for every entry, or per table.

    ``alpha`` may be a scalar, or a mapping from variable name to a scalar or an array that
    broadcasts to that table's shape; tables not named get ``default``.
    """

    alpha: float | Mapping[str, object] = 1.0
    default: float = 1.0
    name: str = "dirichlet"

    def concentration(self, network: Network) -> dict[str, np.ndarray]:
        import numpy as np

        if isinstance(self.alpha, Mapping):
            unknown = [n for n in self.alpha if n not in network]
            if unknown:
                raise ValueError(f"prior {self.name!r}: unknown variables {unknown}")
            out = _full(network, self.default)
            for n, a in self.alpha.items():
                shape = network.table_shape(n)
                try:
                    out[n] = np.broadcast_to(np.asarray(a, dtype=np.float64), shape).copy()
                except ValueError:
                    raise ValueError(
                        f"prior {self.name!r}: pseudo-counts for {n!r} of shape {np.shape(a)} "
                        f"do not broadcast to the table shape {shape}"
                    ) from None
        else:
            out = _full(network, self.alpha)
        for n, a in out.items():
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f"prior {self.name!r}: pseudo-counts for {n!r} must be finite and > 0")
        return out


@dataclass(frozen=True)
class Uniform(Dirichlet):
    """Dirichlet(1) on every row."""

    alpha: float = 1.0
    name: str = "uniform"


@dataclass(frozen=True)
class Jeffreys(Dirichlet):
    """Dirichlet(1/2) on every row: the Jeffreys prior of a categorical distribution."""

    alpha: float = 0.5
    name: str = "jeffreys"


@dataclass(frozen=True)
class K2(Dirichlet):
    """The K2 prior (Cooper & Herskovits): one pseudo-count per entry."""

    alpha: float = 1.0
    name: str = "k2"


@dataclass(frozen=True)
class BDeu(Prior):
    """Bayesian Dirichlet, likelihood-equivalent, uniform: alpha = ess / (q * r) per entry."""

    ess: float = 1.0
    name: str = field(default="bdeu")

    def concentration(self, network: Network) -> dict[str, np.ndarray]:
        import numpy as np

        if not (np.isfinite(self.ess) and self.ess > 0):
            raise ValueError(f"prior 'bdeu': equivalent sample size must be > 0, got {self.ess}")
        return {
            v.name: np.full(network.table_shape(v.name),
                            self.ess / (network.n_parent_configs(v.name) * v.card))
            for v in network.variables
        }


_NAMED = {"uniform": Uniform, "dirichlet": Uniform, "jeffreys": Jeffreys, "k2": K2, "bdeu": BDeu}


def get(name: str | Prior, **kwargs) -> Prior:
    """A prior by name (:data:`NAMES`, and ``"dirichlet"`` for uniform); a Prior passes through."""
    if isinstance(name, Prior):
        return name
    try:
        cls = _NAMED[name.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown prior {name!r}; known priors: {sorted(_NAMED)}") from None
    return cls(**kwargs)


@dataclass(frozen=True)
class Informative(Prior):
    """A base prior plus pseudo-counts tying the power level P to the power B names.

    Rows of ``P``'s table whose ``B`` state starts with ``strong`` get ``strength`` extra
    pseudo-counts on ``P = strong``; rows whose ``B`` starts with ``light`` on ``P = light``.
    This encodes the behaviour definitions (strong/sudden = "with much energy") and breaks the
    label symmetry of a latent P: without it, swapping "light" and "strong" in P and in the
    tables of its children leaves the likelihood unchanged.
    """

    strength: float = 8.0
    base: Prior = field(default_factory=lambda: Uniform())
    name: str = "informative"

    def concentration(self, network: Network) -> dict[str, np.ndarray]:
        out = self.base.concentration(network)
        if "P" not in network or "B" not in network.parents("P"):
            raise ValueError("prior 'informative': needs a variable 'P' with parent 'B'")
        p_states = network.states("P")
        ax = network.parents("P").index("B")
        a = out["P"]
        for b, label in enumerate(network.states("B")):
            power = label.split("_")[0]
            if power not in p_states:
                continue
            idx = [slice(None)] * a.ndim
            idx[ax] = b
            idx[-1] = p_states.index(power)
            a[tuple(idx)] += self.strength
        return out


_NAMED["informative"] = Informative


@dataclass(frozen=True)
class Hierarchical(Prior):
    """Subjects' tables drawn around population tables: ``theta_s ~ Dirichlet(kappa mu)`` per
    row, with ``mu ~ Dirichlet(base)`` and a log-normal ``kappa`` per table (:mod:`hbm.model`),
    learnt by NUTS (:func:`hbm.fit.mcmc` with ``hierarchical=True``). Its pseudo-counts are the
    base prior's, on the population tables."""

    base: Prior = field(default_factory=lambda: Uniform())
    name: str = "hierarchical"
    hierarchical = True

    def concentration(self, network: Network) -> dict[str, np.ndarray]:
        return self.base.concentration(network)


_NAMED["hierarchical"] = Hierarchical
#: the names a study, the command line and :func:`hbm.fit.fit` accept, in the order reports use
NAMES = ("uniform", "jeffreys", "bdeu", "k2", "informative", "hierarchical")
