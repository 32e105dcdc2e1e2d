"""Long grasps stay exact, and x64 on or off gives the same draws (issue 13, item 3)."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from hbm import infer, networks, sample
from tests import oracle
from tests.helpers import random_codes, random_tables

EQ1 = networks.eq1()
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("n_samples", [10**4, 10**6])
def test_log_evidence_of_a_long_grasp_matches_float64_brute_force(n_samples):
    rng = np.random.default_rng(n_samples)
    tables = random_tables(EQ1, rng)
    sev = {n: random_codes(EQ1, n, rng, (n_samples,)) for n in ("F1", "F2", "F3", "V")}
    _, log_ev = infer.filter(EQ1, tables, {**sev, "O": np.int32(1), "T": np.int32(0)}, semantics="trial",
                             log_evidence=True)
    ref = oracle.log_evidence_trial(EQ1, tables, {"O": 1, "T": 0}, sev)
    assert log_ev.dtype == np.float64
    rel = np.abs(log_ev - ref) / np.abs(ref)
    assert rel.max() < 1e-6, rel.max()  # float32 accumulation was 1.2e-5 at 10^4, 2e-3 at 10^6


@pytest.mark.parametrize("n_samples", [10**4, 10**6])
def test_predictive_weights_a_long_grasp_as_float64_does(n_samples):
    """The predictive's answer is the mixture of the draws' answers under weights from the
    float64 brute-force evidence; at 10^5 samples the float32 sum used to flip it."""
    rng = np.random.default_rng(7)
    n_draws = 4
    base = random_tables(EQ1, rng)
    # draws close to one another, so several keep weight for a while and the weights matter
    draws = {n: np.stack([random_tables(EQ1, rng, alpha=200.0)[n] * 0.2 + base[n] * 0.8 for _ in range(n_draws)])
             for n in EQ1.names}
    draws = {n: (d / d.sum(-1, keepdims=True)).astype(np.float32) for n, d in draws.items()}
    truth = {n: d[0] for n, d in draws.items()}
    ev = sample.ancestral(EQ1, truth, jax.random.key(1), 1, n_samples)
    sev = {n: ev[n][0] for n in ("F1", "F2", "F3", "V")}
    tev = {"O": int(ev["O"][0]), "T": int(ev["T"][0])}
    evidence = {**sev, "O": np.int32(tev["O"]), "T": np.int32(tev["T"])}
    t_idx = np.unique(np.linspace(0, n_samples - 1, 50).astype(int))
    got = infer.predictive(EQ1, draws, evidence, ("B",), chunk=4).mean[t_idx]
    per_draw = infer.filter(EQ1, draws, evidence, ("B",), semantics="trial")[:, t_idx]
    log_w = np.stack([oracle.log_evidence_trial(EQ1, {n: d[i] for n, d in draws.items()}, tev, sev)[t_idx]
                      for i in range(n_draws)])
    w = np.exp(log_w - log_w.max(0))
    w /= w.sum(0)
    want = np.einsum("dt,dtb->tb", w, np.asarray(per_draw, np.float64))
    np.testing.assert_allclose(got, want, atol=2e-4)


_X64_SCRIPT = textwrap.dedent("""
    import sys, numpy as np, jax, arviz as az
    from hbm import fit, infer, networks, tables, sample
    from features.simulate import subject_tables
    net = networks.Network((networks.Variable("Z", ("a", "b"), "trial"),
                            networks.Variable("Y", ("u", "v", "w"), "sample", ("Z",))), "small")
    # a hierarchical posterior of fixed float32 draws (as NUTS writes them): 2 chains x 50 draws
    rng = np.random.default_rng(0)
    mu = {n: rng.dirichlet(np.ones(net[n].card), (2, 50) + net.table_shape(n)[:-1]).astype(np.float32)
          for n in net.names}
    kappa = {n: rng.gamma(5.0, 4.0, (2, 50)).astype(np.float32) for n in net.names}
    idata = az.from_dict(posterior={**{f"mu_{n}": m for n, m in mu.items()}, **{f"kappa_{n}": k for n, k in kappa.items()}})
    post = fit.MCMCPosterior(net, idata, True, ("s1", "s2"), "hierarchical")
    new = post.tables(key=jax.random.key(3))
    ev = {"Y": np.array([[0, 1, 2, 1, 1, 0]], np.int32)}
    pred = infer.predictive(net, new, ev, ("Z",))
    rnd = tables.random(net, jax.random.key(4), n_draws=3)
    anc = sample.ancestral(net, {n: t[0] for n, t in rnd.items()}, jax.random.key(5), 4, 5)
    own = subject_tables(net, {n: t[0] for n, t in rnd.items()}, jax.random.key(6), ("s1", "s2"), 20.0)
    np.savez(sys.argv[1], new_Y=np.asarray(new["Y"]), new_Z=np.asarray(new["Z"]), pred=pred.mean,
             rnd=np.asarray(rnd["Y"]), anc=anc["Y"], own=own["s2"]["Y"])
""")


def test_x64_on_or_off_gives_the_same_draws_and_answers(tmp_path):
    (tmp_path / "x64.py").write_text(_X64_SCRIPT)
    out = {}
    for flag in ("0", "1"):
        env = {**os.environ, "JAX_ENABLE_X64": flag, "PYTHONPATH": str(ROOT)}
        subprocess.run([sys.executable, str(tmp_path / "x64.py"), str(tmp_path / f"{flag}.npz")],
                       check=True, env=env, cwd=ROOT, timeout=300)
        out[flag] = np.load(tmp_path / f"{flag}.npz")
    for name in out["0"].files:
        a, b = out["0"][name], out["1"][name]
        if np.issubdtype(a.dtype, np.integer):
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=name)
