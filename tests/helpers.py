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
