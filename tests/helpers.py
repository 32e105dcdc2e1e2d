"""Random networks, tables and evidence for the oracle tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from hbm.networks import Network, Variable


@st.composite
def small_networks(draw, max_trial=3, max_sample=3, max_card=3, max_parents=2):
    """Random two-plate DAGs: trial variables Z*, sample variables Y*, parents drawn from earlier
    variables (trial variables only from trial variables)."""
    variables: list[Variable] = []
    for i in range(draw(st.integers(1, max_trial))):
        earlier = [v.name for v in variables]
        parents = draw(st.lists(st.sampled_from(earlier), unique=True, max_size=max_parents)) if earlier else []
        card = draw(st.integers(2, max_card))
        variables.append(Variable(f"Z{i}", tuple(f"z{k}" for k in range(card)), "trial", tuple(parents)))
    for j in range(draw(st.integers(1, max_sample))):
        earlier = [v.name for v in variables]
        parents = draw(st.lists(st.sampled_from(earlier), unique=True, max_size=max_parents))
        card = draw(st.integers(2, max_card))
        variables.append(Variable(f"Y{j}", tuple(f"y{k}" for k in range(card)), "sample", tuple(parents)))
    return Network(tuple(variables), name="random")


def random_tables(network: Network, rng: np.random.Generator, alpha: float = 1.0, dtype=np.float32):
    return {v.name: rng.dirichlet(np.full(v.card, alpha), size=network.table_shape(v.name)[:-1]).astype(dtype)
            for v in network.variables}


def random_codes(network: Network, name: str, rng: np.random.Generator, shape):
    return rng.integers(0, network[name].card, size=shape)


@st.composite
def small_dynamic_networks(draw, max_trial=2, max_sample=2, max_card=2):
    """Random two-slice dynamic networks: :func:`small_networks` plus, for each sample-level
    variable, lagged parents drawn from all sample-level variables (itself included); at least
    one lag somewhere."""
    net = draw(small_networks(max_trial=max_trial, max_sample=max_sample, max_card=max_card))
    sample = net.in_plate("sample")
    variables = []
    for v in net.variables:
        lags = ()
        if v.plate == "sample":
            lags = tuple(draw(st.lists(st.sampled_from(sample), unique=True, max_size=2)))
        parents = list(v.parents)
        for src in lags:  # at a drawn position among the parents: the axis order is free
            parents.insert(draw(st.integers(0, len(parents))), src + "[t-1]")
        variables.append(Variable(v.name, v.states, v.plate, tuple(parents)))
    if not any("[t-1]" in p for v in variables for p in v.parents):
        y = next(i for i, v in enumerate(variables) if v.plate == "sample")
        v = variables[y]
        variables[y] = Variable(v.name, v.states, v.plate, (v.name + "[t-1]",) + v.parents)
    return Network(tuple(variables), name="random_dynamic")
