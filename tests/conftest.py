import contextlib
import os

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# Hypothesis: tests compile a fresh XLA program per generated network, so examples are slow-ish
# and few; derandomised so CI is reproducible.
settings.register_profile(
    "ci", max_examples=25, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture
def rng():
    """A seeded numpy Generator: every test's randomness comes from here or a PRNG key."""
    return np.random.default_rng(20261212)


@pytest.fixture
def key():
    return jax.random.key(20261212)


@contextlib.contextmanager
def x64():
    """Double precision for the duration of a block (JAX_ENABLE_X64 for one test)."""
    enable = getattr(jax, "enable_x64", None)
    if enable is None:  # older jax
        from jax.experimental import enable_x64 as enable
    with enable(True):
        yield
