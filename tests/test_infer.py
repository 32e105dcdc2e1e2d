"""Exact queries against brute-force enumeration of the joint (tests/oracle.py) and pgmpy."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hbm import infer, networks, tables as tbl
import oracle
from conftest import x64
from helpers import random_codes, random_tables, small_networks

EQ1 = networks.eq1()
EQ1_EVIDENCE = ("F1", "F2", "F3", "X", "V", "O", "T")


def eq1_evidence(rng, batch, time=None):
    """Per-trial O, T and per-sample features."""
    ev = {n: random_codes(EQ1, n, rng, batch) for n in ("O", "T")}
    shape = batch if time is None else batch + (time,)
    ev.update({n: random_codes(EQ1, n, rng, shape) for n in ("F1", "F2", "F3", "X", "V")})
    return ev


def row(evidence, idx):
    return {n: int(np.asarray(v)[idx]) for n, v in evidence.items()}


# -- posterior -----------------------------------------------------------------------------------

@pytest.mark.parametrize("query", [("B", "S"), ("B",), ("S",), ("P",), ("S", "B")])
def test_posterior_eq1_matches_brute_force(rng, query):
    t = random_tables(EQ1, rng)
    ev = eq1_evidence(rng, (6,))
    got = np.asarray(infer.posterior(EQ1, t, ev, query))
    assert got.shape == (6,) + tuple(EQ1[q].card for q in query)
    for i in range(6):
        np.testing.assert_allclose(got[i], oracle.posterior(EQ1, t, row(ev, i), query), atol=1e-5)


def test_posterior_partial_evidence_and_2d_batch(rng):
    t = random_tables(EQ1, rng)
    ev = {"F1": random_codes(EQ1, "F1", rng, (2, 3)), "V": random_codes(EQ1, "V", rng, (1, 3))}
    got = np.asarray(infer.posterior(EQ1, t, ev, ("B", "O")))
    assert got.shape == (2, 3, 4, 2)
    for i in range(2):
        for j in range(3):
            r = {"F1": int(ev["F1"][i, j]), "V": int(ev["V"][0, j])}
            np.testing.assert_allclose(got[i, j], oracle.posterior(EQ1, t, r, ("B", "O")), atol=1e-5)


def test_posterior_float64_to_1e10(rng):
    t = random_tables(EQ1, rng, dtype=np.float64)
    ev = eq1_evidence(rng, (5,))
    with x64():
        got = np.asarray(infer.posterior(EQ1, {n: jnp.asarray(a) for n, a in t.items()}, ev, ("B", "S")))
        assert got.dtype == np.float64
    for i in range(5):
        np.testing.assert_allclose(got[i], oracle.posterior(EQ1, t, row(ev, i), ("B", "S")), atol=1e-10, rtol=0)


@given(net=small_networks(), data=st.data())
def test_posterior_random_networks(net, data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    names = list(net.names)
    query = tuple(data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=2, unique=True)))
    observable = [n for n in names if n not in query]
    observed = data.draw(st.lists(st.sampled_from(observable), unique=True)) if observable else []
    t = random_tables(net, rng)
    ev = {n: random_codes(net, n, rng, (3,)) for n in observed}
    got = np.asarray(infer.posterior(net, t, ev, query))
    if not ev:  # no evidence, no batch: the prior marginal
        np.testing.assert_allclose(got, oracle.posterior(net, t, {}, query), atol=1e-5)
        return
    for i in range(3):
        np.testing.assert_allclose(got[i], oracle.posterior(net, t, row(ev, i), query), atol=1e-5)


def test_posterior_matches_pgmpy_variable_elimination(rng):
    pgmpy_models = pytest.importorskip("pgmpy.models")
    from pgmpy.factors.discrete import TabularCPD
    from pgmpy.inference import VariableElimination

    t = random_tables(EQ1, rng, dtype=np.float64)
    model = pgmpy_models.DiscreteBayesianNetwork([(p, v.name) for v in EQ1 for p in v.parents])
    for v in EQ1:
        values = np.asarray(t[v.name]).reshape(-1, v.card).T  # (card, parent configs), last parent fastest
        model.add_cpds(TabularCPD(v.name, v.card, values, evidence=list(v.parents) or None,
                                  evidence_card=[EQ1[p].card for p in v.parents] or None))
    ve = VariableElimination(model)
    ev = eq1_evidence(rng, (4,))
    got = np.asarray(infer.posterior(EQ1, t, ev, ("B", "S")))
    for i in range(4):
        f = ve.query(["B", "S"], evidence=row(ev, i), show_progress=False)
        ref = np.transpose(f.values, [f.variables.index("B"), f.variables.index("S")])
        np.testing.assert_allclose(got[i], ref, atol=1e-6)


def test_log_likelihood_matches_brute_force(rng):
    t = random_tables(EQ1, rng, dtype=np.float64)
    ev = eq1_evidence(rng, (3,))
    with x64():
        got = np.asarray(infer.log_likelihood(EQ1, {n: jnp.asarray(a) for n, a in t.items()}, ev))
    for i in range(3):
        r = row(ev, i)
        total = sum(oracle.joint_prob(EQ1, t, a) for a in oracle.configurations(EQ1, EQ1.names)
                    if all(a[n] == v for n, v in r.items()))
        assert got[i] == pytest.approx(np.log(total), abs=1e-10)


# -- filter ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("semantics", ["paper", "trial"])
@pytest.mark.parametrize("lookup", [True, False])
def test_filter_eq1_matches_brute_force(rng, semantics, lookup):
    t = random_tables(EQ1, rng)
    ev = eq1_evidence(rng, (3,), time=6)
    got = np.asarray(infer.filter(EQ1, t, ev, ("B", "S"), semantics=semantics, lookup=lookup))
    assert got.shape == (3, 6, 4, 2)
    for i in range(3):
        trial_ev = {n: int(ev[n][i]) for n in ("O", "T")}
        sample_ev = {n: ev[n][i] for n in ("F1", "F2", "F3", "X", "V")}
        if semantics == "trial":
            ref = oracle.filter_trial(EQ1, t, trial_ev, sample_ev, ("B", "S"))
        else:
            ref = oracle.filter_paper(EQ1, t, trial_ev, sample_ev, ("B", "S"), carry=("B",))
        np.testing.assert_allclose(got[i], ref, atol=1e-5)


@pytest.mark.parametrize("semantics", ["paper", "trial"])
def test_filter_mask_skips_samples(rng, semantics):
    t = random_tables(EQ1, rng)
    ev = eq1_evidence(rng, (3,), time=6)
    mask = np.array([[True] * 6, [False, False, True, False, True, True], [False] * 6])
    got = np.asarray(infer.filter(EQ1, t, ev, ("B", "S"), semantics=semantics, mask=mask))
    for i in range(3):
        trial_ev = {n: int(ev[n][i]) for n in ("O", "T")}
        sample_ev = {n: ev[n][i] for n in ("F1", "F2", "F3", "X", "V")}
        if semantics == "trial":
            ref = oracle.filter_trial(EQ1, t, trial_ev, sample_ev, ("B", "S"), mask=mask[i])
        else:
            ref = oracle.filter_paper(EQ1, t, trial_ev, sample_ev, ("B", "S"), ("B",), mask=mask[i])
        np.testing.assert_allclose(got[i], ref, atol=1e-5)


@pytest.mark.parametrize("semantics", ["paper", "trial"])
def test_filter_float64_to_1e10(rng, semantics):
    t = random_tables(EQ1, rng, dtype=np.float64)
    ev = eq1_evidence(rng, (2,), time=5)
    with x64():
        got = np.asarray(infer.filter(EQ1, {n: jnp.asarray(a) for n, a in t.items()}, ev,
                                      ("B", "S"), semantics=semantics))
    for i in range(2):
        trial_ev = {n: int(ev[n][i]) for n in ("O", "T")}
        sample_ev = {n: ev[n][i] for n in ("F1", "F2", "F3", "X", "V")}
        ref = (oracle.filter_trial(EQ1, t, trial_ev, sample_ev, ("B", "S")) if semantics == "trial"
               else oracle.filter_paper(EQ1, t, trial_ev, sample_ev, ("B", "S"), ("B",)))
        np.testing.assert_allclose(got[i], ref, atol=1e-10, rtol=0)


@given(net=small_networks(), data=st.data())
def test_filter_random_networks(net, data):
    _check_filter_on_random_network(net, data, np.float32, 1e-5)


@settings(max_examples=10)
@given(net=small_networks(), data=st.data())
def test_filter_and_posterior_random_networks_float64(net, data):
    with x64():
        _check_filter_on_random_network(net, data, np.float64, 1e-10)
        rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
        t = random_tables(net, rng, dtype=np.float64)
        q = net.in_plate("trial")[:1]
        ev = {n: random_codes(net, n, rng, (2,)) for n in net.in_plate("sample")}
        got = np.asarray(infer.posterior(net, {n: jnp.asarray(a) for n, a in t.items()}, ev, q))
        for i in range(2):
            np.testing.assert_allclose(got[i], oracle.posterior(net, t, row(ev, i), q), atol=1e-10, rtol=0)


def _check_filter_on_random_network(net, data, dtype, atol):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    semantics = data.draw(st.sampled_from(["paper", "trial"]))
    trial_vars, sample_vars = list(net.in_plate("trial")), list(net.in_plate("sample"))
    query = tuple(data.draw(st.lists(st.sampled_from(trial_vars), min_size=1, max_size=2, unique=True)))
    rest = [n for n in trial_vars if n not in query]
    t_obs = data.draw(st.lists(st.sampled_from(rest), unique=True)) if rest else []
    s_obs = data.draw(st.lists(st.sampled_from(sample_vars), min_size=1, unique=True))
    use_mask = data.draw(st.booleans())
    lookup = data.draw(st.sampled_from([None, True, False]))
    n_time = 4
    t = random_tables(net, rng, dtype=dtype)
    ev = {n: random_codes(net, n, rng, (2,)) for n in t_obs}
    ev.update({n: random_codes(net, n, rng, (2, n_time)) for n in s_obs})
    mask = rng.random((2, n_time)) < 0.6 if use_mask else None
    got = np.asarray(infer.filter(net, {n: jnp.asarray(a) for n, a in t.items()}, ev, query,
                                  semantics=semantics, mask=mask, lookup=lookup))
    assert got.dtype == dtype
    carry = tuple(n for n in net.roots() if net.plate(n) == "trial")
    for i in range(2):
        trial_ev = {n: int(ev[n][i]) for n in t_obs}
        sample_ev = {n: ev[n][i] for n in s_obs}
        m = None if mask is None else mask[i]
        ref = (oracle.filter_trial(net, t, trial_ev, sample_ev, query, mask=m) if semantics == "trial"
               else oracle.filter_paper(net, t, trial_ev, sample_ev, query, carry, mask=m))
        np.testing.assert_allclose(got[i], ref, atol=atol, rtol=0)


@settings(max_examples=15)
@given(net=small_networks(), data=st.data())
def test_paper_log_evidence_random_networks_float64(net, data):
    """The paper model's likelihood (every sample a full instance, the carried roots shared)
    against brute force, masks included; the answers are those without log_evidence."""
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    trial_vars, sample_vars = list(net.in_plate("trial")), list(net.in_plate("sample"))
    query = (data.draw(st.sampled_from(trial_vars)),)
    rest = [n for n in trial_vars if n not in query]
    t_obs = data.draw(st.lists(st.sampled_from(rest), unique=True)) if rest else []
    s_obs = data.draw(st.lists(st.sampled_from(sample_vars), min_size=1, unique=True))
    mask = rng.random((2, 4)) < 0.6 if data.draw(st.booleans()) else None
    with x64():
        t = random_tables(net, rng, dtype=np.float64)
        ev = {n: random_codes(net, n, rng, (2,)) for n in t_obs}
        ev.update({n: random_codes(net, n, rng, (2, 4)) for n in s_obs})
        tabs = {n: jnp.asarray(a) for n, a in t.items()}
        got, log_ev = infer.filter(net, tabs, ev, query, semantics="paper", mask=mask, log_evidence=True)
        plain = infer.filter(net, tabs, ev, query, semantics="paper", mask=mask)
    np.testing.assert_allclose(np.asarray(got), np.asarray(plain), atol=1e-12, rtol=0)
    carry = tuple(n for n in net.roots() if net.plate(n) == "trial")
    for i in range(2):
        ref, ref_ev = oracle.filter_paper(net, t, {n: int(ev[n][i]) for n in t_obs}, {n: ev[n][i] for n in s_obs},
                                          query, carry, mask=None if mask is None else mask[i], evidence=True)
        np.testing.assert_allclose(np.asarray(got[i]), ref, atol=1e-10, rtol=0)
        np.testing.assert_allclose(log_ev[i], ref_ev, atol=1e-9, rtol=0)


def test_filter_trial_evidence_per_sample_equals_per_trial(rng):
    t = random_tables(EQ1, rng)
    ev = eq1_evidence(rng, (3,), time=5)
    per_sample = dict(ev, O=np.repeat(ev["O"][:, None], 5, 1), T=np.repeat(ev["T"][:, None], 5, 1))
    for sem in ("paper", "trial"):
        a = infer.filter(EQ1, t, ev, semantics=sem)
        b = infer.filter(EQ1, t, per_sample, semantics=sem)
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_filter_first_sample_paper_equals_posterior_and_last_trial_equals_full_posterior(rng):
    t = random_tables(EQ1, rng)
    ev = eq1_evidence(rng, (4,), time=3)
    first = {n: (v[:, 0] if v.ndim == 2 else v) for n, v in ev.items()}
    paper = infer.filter(EQ1, t, ev, semantics="paper")
    np.testing.assert_allclose(paper[:, 0], infer.posterior(EQ1, t, first, ("B", "S")), atol=1e-6)
    trial = infer.filter(EQ1, t, ev, semantics="trial")
    np.testing.assert_allclose(trial[:, 0], paper[:, 0], atol=1e-6)  # one sample: they agree


def test_filter_with_draw_axis(rng, key):
    t = tbl.random(EQ1, key, n_draws=3)
    ev = eq1_evidence(rng, (2,), time=4)
    for sem in ("paper", "trial"):
        got = infer.filter(EQ1, t, ev, semantics=sem)
        assert got.shape == (3, 2, 4, 4, 2)
        for d in range(3):
            single = infer.filter(EQ1, {n: a[d] for n, a in t.items()}, ev, semantics=sem)
            np.testing.assert_allclose(got[d], single, atol=1e-6)
    got = infer.posterior(EQ1, t, {n: v[:, 0] if v.ndim == 2 else v for n, v in ev.items()}, "B")
    assert got.shape == (3, 2, 4)


def test_variants_share_the_machinery(rng):
    for net in (networks.force_velocity(), networks.grasp_network(flexure_on_power=True)):
        t = random_tables(net, rng)
        ev = {n: random_codes(net, n, rng, (2,)) for n in ("F1", "X", "V", "O")}
        got = np.asarray(infer.posterior(net, t, ev, ("B", "S")))
        for i in range(2):
            np.testing.assert_allclose(got[i], oracle.posterior(net, t, row(ev, i), ("B", "S")), atol=1e-5)
    net = networks.five_fingers()
    t = random_tables(net, rng)
    sample_ev = [n for n in net.in_plate("sample") if n != "P"]
    ev = {n: random_codes(net, n, rng, (2, 3)) for n in sample_ev}
    ev.update({n: random_codes(net, n, rng, (2,)) for n in ("O", "T")})
    got = np.asarray(infer.filter(net, t, ev, ("B", "S"), semantics="trial"))
    assert got.shape == (2, 3, 4, 2) and np.allclose(got.sum((-1, -2)), 1, atol=1e-5)


def test_second_call_does_not_recompile(rng):
    t = random_tables(EQ1, rng)
    ev = eq1_evidence(rng, (5,), time=7)
    for sem in ("paper", "trial"):
        infer.filter(EQ1, t, ev, semantics=sem)
        before = infer.trace_count()
        ev2 = eq1_evidence(rng, (5,), time=7)
        infer.filter(EQ1, random_tables(EQ1, rng), ev2, semantics=sem)
        assert infer.trace_count() == before
    one = {n: v[:, 0] if v.ndim == 2 else v for n, v in ev.items()}
    infer.posterior(EQ1, t, one, ("B", "S"))
    before = infer.trace_count()
    infer.posterior(EQ1, t, one, ("B", "S"))
    assert infer.trace_count() == before


def test_informative_eq1_flexure_cannot_inform_behaviour_or_success():
    info = infer.informative(EQ1, ("B", "S"), EQ1_EVIDENCE)
    assert "X" not in info["B"] and "X" not in info["S"]
    assert set(info["B"]) == {"F1", "F2", "F3", "V", "O", "T"}
    # without O and T observed, flexure does carry information about B (through O and T)
    assert "X" in infer.informative(EQ1, "B", ("F1", "X"))["B"]
    # and the claim is true numerically: changing X leaves P(B, S | ...) unchanged
    t = random_tables(EQ1, np.random.default_rng(1))
    ev = {n: np.zeros(3, int) for n in EQ1_EVIDENCE}
    ev["X"] = np.arange(3)
    p = np.asarray(infer.posterior(EQ1, t, ev, ("B", "S")))
    np.testing.assert_allclose(p[0], p[1], atol=1e-6)
    np.testing.assert_allclose(p[0], p[2], atol=1e-6)


# -- bad input -------------------------------------------------------------------------------------

@pytest.fixture
def eq1_tables(rng):
    return random_tables(EQ1, rng)


@pytest.mark.parametrize("evidence, err, match", [
    ({"F1": np.array([3])}, ValueError, "'F1'.*out of range"),
    ({"F1": np.array([-1])}, ValueError, "'F1'.*out of range"),
    ({"F1": np.array([0.0])}, TypeError, "'F1'.*integers"),
    ({"F1": np.array([True])}, TypeError, "'F1'.*integers"),
    ({"Q": np.array([0])}, ValueError, "unknown variable 'Q'"),
    ({"F1": np.zeros(3, int), "V": np.zeros(2, int)}, ValueError, "do not broadcast"),
    ({"B": np.zeros(3, int)}, ValueError, "'B' is both queried and observed"),
])
def test_posterior_bad_evidence(eq1_tables, evidence, err, match):
    with pytest.raises(err, match=match):
        infer.posterior(EQ1, eq1_tables, evidence, ("B", "S"))


def test_bad_tables(eq1_tables):
    bad = dict(eq1_tables)
    bad["V"] = np.asarray(bad["V"]).copy()
    bad["V"][0, 1, 0] = np.nan
    with pytest.raises(ValueError, match="table 'V'.*non-finite.*S=failure, O=rubik_cube, T=pickup_place"):
        infer.posterior(EQ1, bad, {"F1": np.zeros(1, int)}, "B")
    bad["V"] = np.asarray(eq1_tables["V"]) * 2
    with pytest.raises(ValueError, match="table 'V'.*sums to"):
        infer.filter(EQ1, bad, {"F1": np.zeros((1, 2), int)}, "B")
    bad["V"] = np.asarray(eq1_tables["V"])[..., :1]
    with pytest.raises(ValueError, match="table 'V': shape"):
        infer.posterior(EQ1, bad, {"F1": np.zeros(1, int)}, "B")
    draws = {n: np.stack([a, a]) for n, a in eq1_tables.items()}
    draws["P"] = np.stack([eq1_tables["P"]] * 3)
    with pytest.raises(ValueError, match="draw axis 3 does not match"):
        infer.posterior(EQ1, draws, {"F1": np.zeros(1, int)}, "B")
    missing = {n: a for n, a in eq1_tables.items() if n != "X"}
    with pytest.raises(ValueError, match="lack variables \\['X'\\]"):
        infer.posterior(EQ1, missing, {"F1": np.zeros(1, int)}, "B")


def test_impossible_evidence_raises_instead_of_nan(eq1_tables):
    t = dict(eq1_tables)
    f1 = np.asarray(t["F1"]).copy()
    f1[:, 2] = 0.0  # "high" force is impossible under either power level
    f1 /= f1.sum(-1, keepdims=True)
    t["F1"] = f1
    with pytest.raises(ValueError, match="probability zero.*index \\(1,\\)"):
        infer.posterior(EQ1, t, {"F1": np.array([0, 2])}, "B")
    for sem in ("trial", "paper"):
        with pytest.raises(ValueError, match="probability zero.*index \\(1, 1\\)"):
            infer.filter(EQ1, t, {"F1": np.array([[0, 0, 0], [0, 2, 0]])}, "B", semantics=sem)


def test_filter_bad_input(eq1_tables):
    f = {"F1": np.zeros((2, 4), int)}
    with pytest.raises(ValueError, match="semantics"):
        infer.filter(EQ1, eq1_tables, f, "B", semantics="bayes")
    with pytest.raises(ValueError, match="'P' is sample-level"):
        infer.filter(EQ1, eq1_tables, f, "P")
    with pytest.raises(ValueError, match="needs sample-level evidence"):
        infer.filter(EQ1, eq1_tables, {"O": np.zeros(2, int)}, "B")
    with pytest.raises(ValueError, match="'O'.*fits neither"):
        infer.filter(EQ1, eq1_tables, {**f, "O": np.zeros((2, 4, 1), int)}, "B")
    with pytest.raises(ValueError, match="'O'.*changes along time in trial \\(1,\\)"):
        infer.filter(EQ1, eq1_tables, {**f, "O": np.array([[0] * 4, [0, 1, 1, 1]])}, "B", semantics="trial")
    with pytest.raises(TypeError, match="mask must be boolean"):
        infer.filter(EQ1, eq1_tables, f, "B", mask=np.ones((2, 4)))
    with pytest.raises(ValueError, match="mask.*do not broadcast"):
        infer.filter(EQ1, eq1_tables, f, "B", mask=np.ones((3, 4), bool))
    with pytest.raises(ValueError, match="carry: 'S' must be a trial-level root"):
        infer.filter(EQ1, eq1_tables, f, "B", carry="S")
