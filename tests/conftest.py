import gc
import os
import subprocess
import sys
import tempfile

# One compilation cache for the whole run, empty at its start (so no test depends on an earlier
# run's state): programs that several tests, notebook kernels and CLI subprocesses compile are
# compiled once. GRASP_HBM_CACHE set by the caller (a folder, or off) wins.
os.environ.setdefault("GRASP_HBM_CACHE", tempfile.mkdtemp(prefix="grasp-hbm-test-cache-"))
# Two XLA settings that make compiling cheaper, for the tests, notebook kernels and subprocesses
# (they inherit the environment): most of the suite's time is compiling programs that then run
# for milliseconds. Each is set unless the caller's XLA_FLAGS names it. Every test passes with
# and without them.
# - the backend's (LLVM's) optimisation off: from a clean clone on 2 cores (2026-12-20),
#   12.6 -> 10.7 min;
# - XLA CPU's older loop emitters instead of its fusion emitters: the pooling checks' tiny run
#   (three NUTS fits, compile-bound) 48 -> 31-35 s, notebook 04 39 -> 33 s (2026-12-21).
# Notebook 06 computes more than it compiles; its kernel keeps the backend's optimisation
# (tests/test_notebooks.py).
# XLA aborts a process whose XLA_FLAGS name a flag it does not know, so each is tried first in a
# throwaway interpreter (~1 s, once: pytest-xdist's workers inherit the result) and left out if
# this jaxlib lacks it.
TEST_XLA_FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}


def _xla_accepts(flags: str) -> bool:
    env = {**os.environ, "XLA_FLAGS": flags}
    try:
        r = subprocess.run([sys.executable, "-c", "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"],
                           env=env, capture_output=True, timeout=300)
    except subprocess.SubprocessError:   # a probe that hangs: the flags are left out, the suite goes on
        return False
    return r.returncode == 0


if "GRASP_HBM_TEST_XLA_ADDED" not in os.environ:    # else pytest's first process has decided
    _theirs = os.environ.get("XLA_FLAGS", "")
    _wanted = [f"--{k}={v}" for k, v in TEST_XLA_FLAGS.items() if k not in _theirs]
    _ok = _wanted if not _wanted or _xla_accepts(" ".join([_theirs] + _wanted)) else \
        [f for f in _wanted if _xla_accepts(f"{_theirs} {f}")]
    os.environ["XLA_FLAGS"] = " ".join([_theirs] + _ok).strip()
    # which of them are ours, not the caller's (tests/test_notebooks.py reads it)
    os.environ["GRASP_HBM_TEST_XLA_ADDED"] = ",".join(f[2:].split("=")[0] for f in _ok)
import hbm.cache  # noqa: E402

hbm.cache.enable()

import jax  # noqa: E402
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from hbm.learn import double_precision  # noqa: E402

# Hypothesis: tests compile a fresh XLA program per generated network, so examples are slow-ish
# and few; derandomised so CI is reproducible.
settings.register_profile(
    "ci", max_examples=25, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


#: Test files by their measured cost, the dearest first (2026-12-18, 2 processes on 2 cores:
#: test_scripts + test_benchmarks 557 s, test_fit 245 s, test_cli 228 s, ...). pytest-xdist hands
#: whole files (--dist loadfile) to whichever process is free in collection order, and pyproject
#: turns off its own reordering by test count; starting with the longest files is the
#: longest-processing-time rule, so no long file starts last and becomes the run's tail. Files
#: not named keep their order after these. The order changes no test's outcome: every file
#: builds its own fixtures.
DEAREST_FIRST = ("test_scripts.py", "test_cli.py", "test_fit.py", "test_dynamic.py", "test_notebooks.py",
                 "test_benchmarks.py", "test_study_dynamic.py", "test_study.py", "test_shard.py",
                 "test_hostile.py", "test_infer.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(DEAREST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order within a file kept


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


#: Double precision for the duration of a block (JAX_ENABLE_X64 for one test): the package's own.
x64 = double_precision
