"""Queries and chains over several devices (issue 12, item 6): the same answers on 1 and 4 host
CPU devices. Four devices need XLA_FLAGS before JAX starts, so the measurements run in a fresh
interpreter (tests/multidevice_check.py) and are asserted on here."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hbm import infer, networks, shard, tables

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def four_devices():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "PYTHONPATH": str(ROOT)}
    env.pop("JAX_ENABLE_X64", None)
    r = subprocess.run([sys.executable, "-m", "tests.multidevice_check"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_the_check_ran_on_four_devices(four_devices):
    assert four_devices["devices"] == 4
    assert four_devices["placed_on"] == 4


def test_one_table_set_gives_the_answers_of_one_device(four_devices):
    # grasps are independent and each device runs the same program on its slice of padded,
    # broadcast shapes: equal up to float32 rounding (bitwise in the cases measured so far)
    for sem in ("trial", "paper"):
        assert four_devices[f"filter/{sem}/float32"] < 1e-6, sem


def test_table_draws_split_over_grasps_or_draws_agree_with_one_device(four_devices):
    for split in ("grasp", "draw"):
        assert four_devices[f"draws/trial/{split}/float32"] < 1e-6, split
        # the paper recursion's contractions round differently per batch shape in float32 (one
        # device does so too between 2 and 6 draws); in float64 the difference is float64 rounding
        assert four_devices[f"draws/paper/{split}/float32"] < 4e-6, split
    assert four_devices["draws/paper/draw/float64"] < 1e-12


def test_the_predictive_with_its_draws_on_four_devices(four_devices):
    # float32 weighted means and their standard errors over 37 draws in chunks of 16
    for sem in ("trial", "paper"):
        assert four_devices[f"predictive/{sem}"] < 2e-5, sem


def test_chains_in_parallel_on_devices_are_the_vectorised_chains(four_devices):
    # the parallel chain method (a chain per device, shard_map) against vmapped chains, same key: the same
    # draws up to float64 rounding amplified by 120 iterations of the sampler, so certainly the
    # same distribution (a wrong key, order or model per chain differs at O(1)). Measured: 0
    # with XLA's lgamma in the likelihood, 1.6e-10 relative (1.7e-8 absolute) with
    # hbm.special.lgamma, whose fused arithmetic rounds differently in the vmapped program
    # (review: with other data the float64 sites differed by up to 4e-9). Two parts of
    # fit.mcmc_folds on the same data and their own keys, each device running one chain of
    # both: a part or chain out of place differs at O(1). The subject tables drawn from the
    # draws afterwards go through Gamma draws that amplify a last-digit difference: apart
    assert four_devices["chains/draws"] == 4 * 60
    assert four_devices["chains/parallel_vs_vectorized"] < 1e-8
    assert four_devices["chains/subject_tables"] < 1e-6


def test_the_collapsed_predictive_and_a_study_give_one_devices_answers_on_four(four_devices):
    """The study pipeline's held-out path (hbm.collapsed: the particle filter and the exact sum)
    split over grasps, on Eq. 1 and on a network unlike it; and pipeline.run of the flex-glove
    study. Each grasp keeps its own key and each device runs the one-device program on its
    share: float64 is bit for bit (the particle filter's answers equal across chunkings),
    float32 to its rounding, which XLA's vector width can change with the share (measured: 0)."""
    for net in ("eq1", "other"):
        assert four_devices[f"collapsed/{net}/particles/float64"] == 0.0, net
        assert four_devices[f"collapsed/{net}/particles/float64/resampled"] == 0.0, net
        assert four_devices[f"collapsed/{net}/particles/float32"] < 1e-5, net
        assert four_devices[f"collapsed/{net}/exact"] < 1e-12, net
    assert four_devices["study/probs"] < 1e-6
    assert four_devices["study/devices"] == [1, 4]
    # each kernel was built for no split and for 4 devices, several chunks a call: the split ran
    assert four_devices["kernels_built_for"] == {"particles": [0, 4], "exact": [0, 4]}
    # a dynamic network's gap: table draws weighted through infer.predictive, draws split (float32)
    assert four_devices["collapsed/dynamic_gap"] < 2e-5
    assert "importance sampling (method='importance') runs on one device" in four_devices["importance_refused"]


def test_bad_devices_are_named():
    net = networks.eq1()
    t = tables.random(net, __import__("jax").random.key(0))
    ev = {"X": np.zeros((2, 3), np.int32)}
    with pytest.raises(ValueError, match="xla_force_host_platform_device_count=64"):
        infer.filter(net, t, ev, query=("B",), devices=64)
    with pytest.raises(ValueError, match="empty"):
        shard.devices_of([])
    with pytest.raises(ValueError, match="split must be one of"):
        infer.filter(net, t, ev, query=("B",), split="trial")
    with pytest.raises(ValueError, match="names a device twice"):
        import jax

        shard.devices_of([jax.devices()[0]] * 2)
    from hbm import collapsed

    dt = collapsed.DirichletTables(net, {n: np.ones((1,) + net.table_shape(n)) for n in net.names})
    with pytest.raises(ValueError, match="xla_force_host_platform_device_count=64"):   # before any work
        collapsed.predictive(dt, {"X": np.zeros((2, 3), np.int32)}, ("B",), key=jax.random.key(0), n_draws=4,
                             devices=64)
