import contextlib
import gc
import os
import tempfile

# One compilation cache for the whole run, empty at its start (so no test depends on an earlier
# run's state): programs that several tests, notebook kernels and CLI subprocesses compile are
# compiled once. GRASP_HBM_CACHE set by the caller (a folder, or off) wins.
os.environ.setdefault("GRASP_HBM_CACHE", tempfile.mkdtemp(prefix="grasp-hbm-test-cache-"))
import hbm.cache  # noqa: E402

hbm.cache.enable()

import jax  # noqa: E402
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


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module. Every XLA executable keeps its own
    memory mappings: after test_infer and test_predictive alone the process held 15,605 (1,874
    with this fixture), and the whole suite in one process passed the kernel's limit
    (vm.max_map_count = 65,530) -- XLA then segfaulted while compiling."""
    yield
    jax.clear_caches()
    gc.collect()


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
