"""Run by tests/test_shard.py in a fresh interpreter with 4 host CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4`` must be set before JAX is imported, so
it cannot run inside the test process). Prints one JSON object of measured differences between
the answers on one device and on four; the test asserts on them."""

import json
import os
import sys
import warnings

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from hbm import collapsed, fit, infer, networks, particles, pipeline, shard, tables  # noqa: E402
from hbm.learn import double_precision  # noqa: E402
from hbm.networks import Network, Variable  # noqa: E402


def max_rel_diff(a, b) -> float:
    """The largest difference relative to the larger magnitude of the two entries."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), np.finfo(np.float64).tiny)
    return float(np.max(np.abs(a - b) / scale, initial=0.0))


def max_diff(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    both_nan = np.isnan(a) & np.isnan(b)
    return float(np.max(np.where(both_nan, 0.0, np.abs(a - b)), initial=0.0))


def main() -> dict:
    out = {"devices": len(jax.devices())}
    rng = np.random.default_rng(0)
    net = networks.eq1()
    grasps, samples = 10, 40  # 10 grasps: not a multiple of 4, so the split pads
    ev = {n: rng.integers(0, net[n].card, (grasps, samples)) for n in ("F1", "F2", "F3", "X", "V", "P")}
    ev["O"] = rng.integers(0, net["O"].card, grasps)
    ev["T"] = rng.integers(0, net["T"].card, grasps)
    mask = rng.random((grasps, samples)) > 0.2
    one = tables.random(net, jax.random.key(0))
    draws = tables.random(net, jax.random.key(1), n_draws=6)
    for sem in ("trial", "paper"):
        a, la = infer.filter(net, one, ev, semantics=sem, mask=mask, log_evidence=True)
        b, lb = infer.filter(net, one, ev, semantics=sem, mask=mask, log_evidence=True, devices=4)
        out[f"filter/{sem}/float32"] = max(max_diff(a, b), max_diff(la, lb))
        a = infer.filter(net, draws, ev, semantics=sem, mask=mask)
        for split in ("grasp", "draw"):
            b = infer.filter(net, draws, ev, semantics=sem, mask=mask, devices=4, split=split)
            out[f"draws/{sem}/{split}/float32"] = max_diff(a, b)
    # in float64 the paper semantics' float32 differences shrink to float64 rounding: they are
    # XLA's per-shape code generation (one device gives them too between 2 and 6 draws)
    with double_precision():
        draws = tables.random(net, jax.random.key(1), n_draws=6, dtype=jax.numpy.float64)
        a = infer.filter(net, draws, ev, semantics="paper", mask=mask)
        b = infer.filter(net, draws, ev, semantics="paper", mask=mask, devices=4, split="draw")
        out["draws/paper/draw/float64"] = max_diff(a, b)
    # the arguments really are laid out over the four devices
    placed = shard.place(4, "grasp", {"F1": np.ones(3)}, {"X": ev["X"]}, {}, None,
                         (grasps, samples), None, False)
    out["placed_on"] = len({s.device for s in placed.sample["X"].addressable_shards})
    draws = tables.random(net, jax.random.key(2), n_draws=37)
    p1 = infer.predictive(net, draws, ev, semantics=("trial", "paper"), mask=mask, chunk=16)
    p4 = infer.predictive(net, draws, ev, semantics=("trial", "paper"), mask=mask, chunk=16, devices=4)
    for sem in p1:
        out[f"predictive/{sem}"] = max(max_diff(p1[sem].mean, p4[sem].mean), max_diff(p1[sem].se, p4[sem].se))
    out.update(collapsed_predictive(np.random.default_rng(1)))   # its own generator: the data below stay as they were
    # chains across devices: the parallel chain method (shard_map) against the vectorised one, same key
    small = Network((Variable("Z", ("a", "b"), "trial"),
                     Variable("Y", ("u", "v", "w"), "sample", ("Z",))), "small")
    z = rng.integers(0, 2, 24)
    y = np.where(z[:, None] == 0, rng.choice(3, (24, 5), p=[0.2, 0.5, 0.3]), rng.choice(3, (24, 5), p=[0.6, 0.3, 0.1]))
    subjects = np.repeat(["s1", "s2", "s3"], 8)
    # two parts (fit.mcmc_folds: each device runs one chain of every part), the same data on
    # their own keys: a part's or a chain's draws landing in another's place differ at O(1), and
    # the rounding is that of the one-part run whose differences the test bounds
    parts = [({"Z": z, "Y": y}, subjects)] * 2
    runs = {}
    for method in ("parallel", "vectorized"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", fit.ConvergenceWarning)
            runs[method] = fit.mcmc_folds(small, parts, jax.random.key(3), "hierarchical", num_warmup=60,
                                          num_samples=60, num_chains=4, chain_method=method, progress=False)
    # relative: the draws are kappa (~10-100) and table entries (~1e-3-1); the chains are the same
    # Markov chains, and each run's float64 rounding is amplified by the sampler's iterations.
    # NUTS's own sites (mu, kappa) are float64; the subject tables drawn from them afterwards
    # (theta, by Gamma draws that amplify a last-digit difference) are compared apart
    both = [(p.idata.posterior, v.idata.posterior) for p, v in zip(runs["parallel"], runs["vectorized"])]
    out["chains/parallel_vs_vectorized"] = max(max_rel_diff(pa[s].values, ve[s].values) for pa, ve in both
                                               for s in pa.data_vars if not s.startswith("theta_"))
    out["chains/subject_tables"] = max((max_rel_diff(pa[s].values, ve[s].values) for pa, ve in both
                                       for s in pa.data_vars if s.startswith("theta_")), default=0.0)
    pa = both[0][0]
    out["chains/draws"] = int(pa.sizes["chain"] * pa.sizes["draw"])
    return out


def collapsed_predictive(rng) -> dict:
    """The study pipeline's held-out path on 1 and 4 devices: the collapsed particle filter
    (float64: bit for bit; float32: to its rounding), the exact sum, and a study run end to end.
    On Eq. 1 and on a second study's network unlike it (a latent phase under a hidden user)."""
    out = {}
    other = Network((Variable("grip", ("pinch", "power", "lateral"), "trial"),
                     Variable("user", ("novice", "expert"), "trial", ("grip",)),
                     Variable("phase", ("reach", "hold"), "sample", ("grip",)),
                     Variable("flex", ("lo", "hi"), "sample", ("phase",)),
                     Variable("emg", ("off", "on", "max"), "sample", ("phase", "user")),
                     Variable("speed", ("slow", "fast"), "sample", ("grip",))), "other")
    grasps, samples = 7, 9    # 7: not a multiple of 4
    # the devices each kernel is built for (a dropped devices= would give one device's answers too)
    seen = {"particles": [], "exact": []}
    real_kernel, real_exact = particles._kernel, collapsed._exact_on

    def kernel_spy(*args, **kw):
        seen["particles"].append(0 if kw["devices"] is None else len(kw["devices"]))
        return real_kernel(*args, **kw)

    def exact_spy(devices, *args):
        seen["exact"].append(0 if devices is None else len(devices))
        return real_exact(devices, *args)

    particles._kernel, collapsed._exact_on = kernel_spy, exact_spy
    sizes = collapsed.EXACT_GRASPS, particles.PARTICLE_BUDGET
    # several chunks per call (8 replicates x 6 particles x 8 hypotheses of Eq. 1 a grasp at 48 draws)
    collapsed.EXACT_GRASPS, particles.PARTICLE_BUDGET = 1, 8 * 6 * 8     # one grasp a device and chunk
    for net, query, latent in ((networks.eq1(), ("B", "S"), "P"), (other, ("grip",), "phase")):
        conc = {n: rng.gamma(1.0, 2.0, (3,) + net.table_shape(n)) + 0.5 for n in net.names}
        dt = collapsed.DirichletTables(net, conc)
        ev = {n: rng.integers(0, net[n].card, (grasps, samples) if net.plate(n) == "sample" else grasps)
              for n in net.names if n not in query and n != "user" and n not in ("P", "phase")}
        mask = rng.random((grasps, samples)) > 0.15
        key = jax.random.key(4)
        for dtype, below in (("float64", 0.0), ("float32", 0.0), ("float64", 0.5)):
            particles.DTYPE, particles.RESAMPLE_BELOW = dtype, below
            a = collapsed.predictive(dt, ev, query, key=key, n_draws=48, mask=mask)
            b = collapsed.predictive(dt, ev, query, key=key, n_draws=48, mask=mask, devices=4)
            name = dtype + ("/resampled" if below else "")   # resampling behind a branch, inside shard_map
            out[f"collapsed/{net.name}/particles/{name}"] = max(max_diff(a.mean, b.mean), max_diff(a.se, b.se),
                                                                *(max_diff(x, y) for x, y in
                                                                  zip(a.marginal_se, b.marginal_se)))
        particles.DTYPE, particles.RESAMPLE_BELOW = "float32", 0.0
        ev[latent] = rng.integers(0, net[latent].card, (grasps, samples))   # nothing latent: the exact sum
        a = collapsed.predictive(dt, ev, query, key=key, n_draws=48, mask=mask)
        b = collapsed.predictive(dt, ev, query, key=key, n_draws=48, mask=mask, devices=4)
        out[f"collapsed/{net.name}/exact"] = max_diff(a.mean, b.mean)
    # a dynamic network, a grasp with a gap in its mask: the exact path for the others, weighted
    # table draws (infer.predictive, draws split) for it
    dyn = networks.eq1_dynamic()
    conc = {n: rng.gamma(1.0, 2.0, (3,) + dyn.table_shape(n)) + 0.5 for n in dyn.names}
    dt = collapsed.DirichletTables(dyn, conc)
    ev = {n: rng.integers(0, dyn[n].card, (grasps, samples) if dyn.plate(n) == "sample" else grasps)
          for n in dyn.names if n not in ("B", "S")}
    gap = np.ones((grasps, samples), bool)
    gap[2, 4] = False
    a = collapsed.predictive(dt, ev, ("B", "S"), key=jax.random.key(8), n_draws=40, mask=gap)
    b = collapsed.predictive(dt, ev, ("B", "S"), key=jax.random.key(8), n_draws=40, mask=gap, devices=4)
    out["collapsed/dynamic_gap"] = max(max_diff(a.mean, b.mean), max_diff(a.se, b.se))
    out["kernels_built_for"] = {k: sorted(set(v)) for k, v in seen.items()}
    particles._kernel, collapsed._exact_on = real_kernel, real_exact
    collapsed.EXACT_GRASPS, particles.PARTICLE_BUDGET = sizes
    try:
        collapsed.predictive(dt, ev, ("B", "S"), key=jax.random.key(8), n_draws=40, method="importance", devices=4)
        out["importance_refused"] = ""
    except ValueError as e:
        out["importance_refused"] = str(e)
    # a study end to end through pipeline.run (the flex glove: another rig, network and label)
    from features.simulate import simulate_study
    from hbm import study as hstudy

    st = hstudy.load("flex_glove")
    sim = simulate_study(st, jax.random.key(5), subjects=3, repetitions=1, n_samples=30)
    runs = []
    for devices in (None, 4):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            runs.append(pipeline.run(st, sim.dataset, jax.random.key(6), priors=("uniform",), progress=False,
                                     say=lambda msg: None, devices=devices))
    one, four = runs
    out["study/probs"] = max(max_diff(one.probs[k], four.probs[k]) for k in one.probs)
    out["study/devices"] = (one.settings["devices"], four.settings["devices"])
    return out


if __name__ == "__main__":
    json.dump(main(), sys.stdout)
