"""Dynamic networks (lagged parents): declaration, exact filtering, counting, sampling.

Filtering is checked three ways: against enumeration of whole sequences (tests/oracle.py, random
small dynamic networks), against the static variable-elimination engine on the unrolled network
(eq1_dynamic, float32 and float64), and against a textbook HMM forward recursion written here
in numpy (Rabiner 1989), independent of every part of hbm.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hbm import infer, learn, networks, priors, sample, tables as tbl
from hbm.networks import Network, Variable
import oracle
from conftest import x64
from helpers import random_codes, random_tables, small_dynamic_networks

DYN = networks.eq1_dynamic()
FEATURES = ("F1", "F2", "F3", "X", "V")


# -- declaration ---------------------------------------------------------------------------------

def test_eq1_dynamic_declares_persistent_power_and_velocity():
    assert DYN.dynamic and not networks.eq1().dynamic
    assert DYN.parents("P") == ("P[t-1]", "B", "S", "O", "T")
    assert DYN.parents("V") == ("V[t-1]", "S", "O", "T")
    assert DYN.lagged == ("P[t-1]", "V[t-1]")
    assert DYN.table_shape("P") == (3, 4, 2, 2, 2, 2)  # light, strong, <start>
    assert DYN["V[t-1]"].states == ("slow", "fast", networks.START)
    assert DYN.children("P") == ("P", "F1", "F2", "F3")  # its own next sample too
    assert "P | P[t-1], B, S, O, T" in DYN.describe()
    assert networks.from_spec(networks.to_spec(DYN), name=DYN.name) == DYN
    # the rest is Eq. 1
    for n in ("B", "S", "O", "T", "F1", "F2", "F3", "X"):
        assert DYN.parents(n) == networks.eq1().parents(n)


@pytest.mark.parametrize("spec, message", [
    ({"A": {"states": [0, 1], "plate": "trial", "parents": ["Y[t-1]"]},
      "Y": {"states": [0, 1], "plate": "sample"}}, "variable 'A': lagged parent 'Y[t-1]'"),
    ({"A": {"states": [0, 1], "plate": "trial"},
      "Y": {"states": [0, 1], "plate": "sample", "parents": ["A[t-1]"]}}, "variable 'Y': lagged parent 'A[t-1]'"),
    ({"Y": {"states": [0, 1], "plate": "sample", "parents": ["Q[t-1]"]}}, "unknown variable 'Q'"),
    ({"Y": {"states": [0, 1], "plate": "sample", "parents": ["Y[t-2]"]}}, "variable 'Y': parent 'Y[t-2]'"),
    ({"Y": {"states": [0, 1], "plate": "sample", "parents": ["Y[t-1]", "Y[t-1]"]}}, "variable 'Y': repeated parent"),
])
def test_bad_lags_are_named(spec, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        networks.from_spec(spec)


def test_lags_never_make_cycles_but_same_sample_edges_still_do():
    a = Variable("A", ("a0", "a1"), "sample", ("B[t-1]",))
    b = Variable("B", ("b0", "b1"), "sample", ("A", "B[t-1]"))
    net = Network((a, b))
    assert net.order == ("A", "B")
    with pytest.raises(ValueError, match="cycle"):
        Network((Variable("A", ("a0", "a1"), "sample", ("B",)), b))


def test_static_only_functions_refuse_a_dynamic_network_by_name(rng):
    t = random_tables(DYN, rng)
    ev = {"F1": np.zeros((2, 3), int)}
    with pytest.raises(ValueError, match="is dynamic.*P\\[t-1\\] of P"):
        infer.posterior(DYN, t, {"F1": np.zeros(2, int)}, "B")
    with pytest.raises(ValueError, match="is dynamic"):
        infer.log_likelihood(DYN, t, {"F1": np.zeros(2, int)})
    with pytest.raises(ValueError, match="semantics='trial'"):
        infer.filter(DYN, t, ev, "B", semantics="paper")
    from hbm import model
    with pytest.raises(ValueError, match="NumPyro model of the dynamic network 'eq1_dynamic'.*latent \\['P'\\]"):
        model.sufficient_stats(DYN, {n: np.zeros((2, 3), int) for n in DYN.names if n != "P"}, latent=("P",))


@given(net=small_dynamic_networks(), seed=st.integers(0, 2 ** 31 - 1))
def test_subject_counts_of_a_dynamic_network_are_the_shifted_static_networks(net, seed):
    """The hierarchical model's statistics of a labelled dynamic network (counts per subject):
    each lagged parent is its variable one sample back (<start> first), so they equal the static
    counting code's on a network where every lag is an observed root of shifted codes."""
    from hbm import model
    from hbm.networks import lag_source

    rng = np.random.default_rng(seed)
    n, t = 7, 5
    data = {v.name: random_codes(net, v.name, rng, (n, t) if v.plate == "sample" else (n,)) for v in net.variables}
    subjects = rng.choice(["a", "b", "c"], n)
    dyn = model.sufficient_stats(net, data, subjects=subjects)
    alias = {p: lag_source(p) + "_prev" for p in net.lagged}
    static = Network(tuple(Variable(alias[p], net[p].states, "sample") for p in net.lagged)
                     + tuple(Variable(v.name, v.states, v.plate, tuple(alias.get(q, q) for q in v.parents))
                             for v in net.variables))
    shifted = dict(data)
    for p, a in alias.items():
        x = np.asarray(data[lag_source(p)])
        shifted[a] = np.concatenate([np.full((n, 1), net[p].card - 1), x[:, :-1]], axis=1)
    ref = model.sufficient_stats(static, shifted, subjects=subjects)
    assert dyn.groups == ref.groups == tuple(sorted(set(subjects.tolist())))
    for name in net.names:
        np.testing.assert_array_equal(dyn.counts[name], ref.counts[name])


def test_unroll_names_and_tables(rng):
    u = DYN.unroll(3)
    assert u.parents("P_0") == ("B", "S", "O", "T")
    assert u.parents("P_2") == ("P_1", "B", "S", "O", "T")
    assert u.parents("V_1") == ("V_0", "S", "O", "T")
    t = random_tables(DYN, rng)
    ut = tbl.unroll(DYN, t, 3)
    np.testing.assert_array_equal(ut["P_0"], t["P"][2])       # the <start> row
    np.testing.assert_array_equal(ut["P_1"], t["P"][:2])
    tbl.validate(u, ut)
    with pytest.raises(ValueError, match="already a trial-level variable"):
        Network((Variable("Y_0", ("a", "b"), "trial"),
                 Variable("Y", ("a", "b"), "sample", ("Y[t-1]",)))).unroll(2)


# -- filtering -----------------------------------------------------------------------------------

@settings(max_examples=20)
@given(net=small_dynamic_networks(), data=st.data())
def test_filter_matches_sequence_enumeration_on_random_dynamic_networks(net, data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    trial = net.in_plate("trial")
    query = (data.draw(st.sampled_from(trial)),)
    sample_vars = net.in_plate("sample")
    observed = data.draw(st.lists(st.sampled_from(sample_vars), unique=True, min_size=1))
    trial_obs = data.draw(st.lists(st.sampled_from([n for n in trial if n not in query]), unique=True)) \
        if len(trial) > 1 else []
    n_t = 3
    t = random_tables(net, rng, dtype=np.float64)
    ev = {n: random_codes(net, n, rng, (2, n_t)) for n in observed}
    ev.update({n: random_codes(net, n, rng, (2,)) for n in trial_obs})
    # with a mask observed chains are carried and may be missing; without, their lags are read
    mask = rng.random((2, n_t)) < 0.75 if data.draw(st.booleans()) else None
    lookup = data.draw(st.sampled_from([None, True, False]))
    with x64():
        got, log_ev = infer.filter(net, {k: jnp.asarray(v) for k, v in t.items()}, ev, query, mask=mask,
                                   lookup=lookup, log_evidence=True)
    for r in range(2):
        ref, marg = oracle.filter_dynamic(net, t, {n: int(ev[n][r]) for n in trial_obs},
                                          {n: ev[n][r] for n in observed}, query,
                                          mask=None if mask is None else mask[r], evidence=True)
        np.testing.assert_allclose(np.asarray(got)[r], ref, atol=1e-10, rtol=0)
        np.testing.assert_allclose(log_ev[r], np.log(marg), atol=1e-9, rtol=0)


def _unrolled_reference(tables, ev, n_t, mask, query=("B", "S")):
    """Answers after each sample by static variable elimination on the unrolled network."""
    u, ut = DYN.unroll(n_t), tbl.unroll(DYN, tables, n_t)
    n = mask.shape[0]
    out = np.zeros((n, n_t) + tuple(DYN[q].card for q in query))
    for r in range(n):
        for t in range(n_t):
            e = {"O": ev["O"][r:r + 1], "T": ev["T"][r:r + 1]}
            e.update({f"{f}_{k}": ev[f][r:r + 1, k] for k in range(t + 1) if mask[r, k] for f in FEATURES})
            out[r, t] = np.asarray(infer.posterior(u, ut, e, query))[0]
    return out


def _dyn_evidence(tables, key, n, n_t):
    d = sample.ancestral(DYN, tables, key, n, n_t)
    return {k: d[k] for k in FEATURES + ("O", "T")}, d


@pytest.mark.parametrize("dtype, atol", [(np.float32, 2e-6), (np.float64, 1e-12)])
def test_filter_eq1_dynamic_matches_elimination_on_the_unrolled_network(rng, dtype, atol):
    t = random_tables(DYN, rng, dtype=dtype)
    ev, _ = _dyn_evidence(t, jax.random.key(1), 5, 4)
    mask = rng.random((5, 4)) < 0.7
    mask[0] = True
    with x64() if dtype == np.float64 else _nothing():
        tj = {k: jnp.asarray(v) for k, v in t.items()}
        for lookup in (None, False):
            got = np.asarray(infer.filter(DYN, tj, ev, ("B", "S"), mask=mask, lookup=lookup))
            assert got.dtype == dtype
            np.testing.assert_allclose(got, _unrolled_reference(tj, ev, 4, mask), atol=atol, rtol=0)


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def test_filter_dynamic_draw_axis_batches_and_log_evidence(rng, key):
    draws = tbl.random(DYN, key, n_draws=3)
    one = {k: v[1] for k, v in draws.items()}
    ev, _ = _dyn_evidence(one, jax.random.key(2), 6, 5)
    ev2 = {k: v.reshape((2, 3) + v.shape[1:]) for k, v in ev.items()}
    a, le = infer.filter(DYN, draws, ev2, "B", log_evidence=True)
    assert a.shape == (3, 2, 3, 5, 4) and le.shape == (3, 2, 3, 5)
    a1, le1 = infer.filter(DYN, one, ev, "B", log_evidence=True)
    np.testing.assert_allclose(np.asarray(a[1]).reshape(a1.shape), a1, atol=1e-6)
    np.testing.assert_allclose(le[1].reshape(le1.shape), le1, rtol=1e-6)
    # the log evidence after the last sample is the unrolled network's log likelihood
    u, ut = DYN.unroll(5), tbl.unroll(DYN, one, 5)
    e = {"O": ev["O"], "T": ev["T"]}
    e.update({f"{f}_{k}": ev[f][:, k] for k in range(5) for f in FEATURES})
    np.testing.assert_allclose(le1[:, -1], np.asarray(infer.log_likelihood(u, ut, e)), atol=2e-5, rtol=0)


def test_filter_dynamic_power_observed_and_impossible_evidence(rng):
    t = random_tables(DYN, rng)
    ev, d = _dyn_evidence(t, jax.random.key(3), 4, 4)
    ev["P"] = d["P"]  # the whole interface observed: no latent chain left
    got = np.asarray(infer.filter(DYN, t, ev, ("B", "S")))
    u, ut = DYN.unroll(4), tbl.unroll(DYN, t, 4)
    for time in range(4):
        e = {"O": ev["O"], "T": ev["T"]}
        e.update({f"{f}_{k}": ev[f][:, k] for k in range(time + 1) for f in FEATURES + ("P",)})
        np.testing.assert_allclose(got[:, time], np.asarray(infer.posterior(u, ut, e, ("B", "S"))), atol=2e-6)
    # a transition of probability zero under every hypothesis: named, not NaN
    t0 = {k: np.array(v) for k, v in t.items()}
    t0["V"][0, ..., 1] = 0.0  # slow -> fast impossible
    t0["V"][0, ..., 0] = 1.0
    bad = {k: v.copy() for k, v in ev.items()}
    bad["V"][:] = 1                  # fast throughout: possible
    bad["V"][2, :] = [0, 1, 1, 1]    # slow then fast: impossible from sample 1 on
    with pytest.raises(ValueError, match=r"probability zero.*index \(2, 1\)"):
        infer.filter(DYN, t0, bad, ("B", "S"))


def _hmm_forward(pi, A, emis, y):
    """Rabiner's normalised forward recursion: filtered P(h_t | y_1..t) and log P(y_1..t)."""
    alpha = pi * emis[:, y[0]]
    c = [alpha.sum()]
    alpha = alpha / c[0]
    out = [alpha]
    for obs in y[1:]:
        alpha = (alpha @ A) * emis[:, obs]
        c.append(alpha.sum())
        alpha = alpha / c[-1]
        out.append(alpha)
    return np.stack(out), np.cumsum(np.log(c))


def test_filter_matches_a_textbook_hmm_forward_recursion(rng):
    """A class C (trial level) selects one of three 3-state HMMs; H is hidden, Y observed. The
    posterior of C after t samples is the normalised product of P(C) and each class's HMM
    likelihood of y_1..t, which the textbook recursion computes."""
    net = Network((
        Variable("C", ("c0", "c1", "c2"), "trial"),
        Variable("H", ("h0", "h1", "h2"), "sample", ("H[t-1]", "C")),
        Variable("Y", ("y0", "y1", "y2", "y3"), "sample", ("H",)),
    ))
    t = random_tables(net, rng, dtype=np.float64)
    t["H"][:3] = 0.8 * np.eye(3)[:, None, :] + 0.2 * t["H"][:3]  # persistent hidden states
    n_t = 60
    y = rng.integers(0, 4, size=(3, n_t))
    with x64():
        got, log_ev = infer.filter(net, {k: jnp.asarray(v) for k, v in t.items()}, {"Y": y}, "C",
                                   log_evidence=True)
    for r in range(3):
        lik = np.stack([_hmm_forward(t["H"][3, c], t["H"][:3, c], t["Y"], y[r])[1] for c in range(3)], -1)
        log_joint = lik + np.log(t["C"])
        ref = np.exp(log_joint - log_joint.max(-1, keepdims=True))
        np.testing.assert_allclose(np.asarray(got)[r], ref / ref.sum(-1, keepdims=True), atol=1e-10)
        m = log_joint.max(-1)
        np.testing.assert_allclose(log_ev[r], m + np.log(np.exp(log_joint - m[:, None]).sum(-1)), atol=1e-9)


def test_long_grasps_stay_finite_and_normalised(rng):
    """10^4 samples in float32: per-hypothesis scaling keeps every answer a distribution."""
    t = random_tables(DYN, rng)
    ev, _ = _dyn_evidence(t, jax.random.key(4), 3, 10_000)
    got = np.asarray(infer.filter(DYN, t, ev, ("B", "S")))
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got.sum((-1, -2)), 1.0, atol=1e-5)


def test_predictive_takes_a_dynamic_network(rng, key):
    draws = tbl.random(DYN, key, n_draws=8)
    one = {k: v[0] for k, v in draws.items()}
    ev, _ = _dyn_evidence(one, jax.random.key(5), 3, 6)
    pred = infer.predictive(DYN, draws, ev, ("B",), keep_draws=True)
    # X (a leaf below O and T only) changes no answer; the predictive leaves it out of the weights
    a, le = infer.filter(DYN, draws, {k: v for k, v in ev.items() if k != "X"}, "B", log_evidence=True)
    w = np.exp(le - le.max(0))
    ref = (w[..., None] * np.asarray(a)).sum(0) / w.sum(0)[..., None]
    np.testing.assert_allclose(pred.mean, ref, atol=1e-5)


# -- tempering ------------------------------------------------------------------------------------

def _tempered_reference(net, t, ev, n_t, mask, tau):
    """P(z, trial evidence) * P(samples 1..t | z, trial evidence)^tau from two elimination
    answers on the unrolled network: with the samples (prop. to prior x likelihood) and without."""
    u, ut = net.unroll(n_t), tbl.unroll(net, t, n_t)
    base = {"O": ev["O"], "T": ev["T"]}
    prior = np.asarray(infer.posterior(u, ut, base, ("B", "S")), np.float64)
    out = np.zeros((len(ev["O"]), n_t, 4, 2))
    sample_names = [k for k in ev if net.plate(k) == "sample"]
    for time in range(n_t):
        for r in range(len(ev["O"])):
            e_r = {k: v[r:r + 1] for k, v in base.items()}
            e_r.update({f"{f}_{k}": ev[f][r:r + 1, k] for k in range(time + 1) if mask[r, k] for f in sample_names})
            full = np.asarray(infer.posterior(u, ut, e_r, ("B", "S")), np.float64)[0]
            w = prior[r] * (full / prior[r]) ** tau
            out[r, time] = w / w.sum()
    return out


@pytest.mark.parametrize("net", [networks.eq1(), DYN], ids=["eq1", "eq1_dynamic"])
def test_tempered_filter_is_prior_times_likelihood_to_the_tau(rng, net):
    t = random_tables(net, rng, dtype=np.float64)
    d = sample.ancestral(net, t, jax.random.key(8), 3, 4)
    ev = {k: d[k] for k in FEATURES + ("O", "T")}
    mask = np.ones((3, 4), bool)
    mask[1, 2] = False
    with x64():
        tj = {k: jnp.asarray(v) for k, v in t.items()}
        for tau in (0.3, 1.7):
            got = np.asarray(infer.filter(net, tj, ev, ("B", "S"), semantics="trial", mask=mask, temper=tau))
            np.testing.assert_allclose(got, _tempered_reference(net, tj, ev, 4, mask, tau), atol=1e-10)
        one = infer.filter(net, tj, ev, ("B", "S"), semantics="trial", mask=mask, temper=1.0)
        np.testing.assert_allclose(one, infer.filter(net, tj, ev, ("B", "S"), semantics="trial", mask=mask),
                                   atol=1e-12)


def test_temper_two_is_every_sample_seen_twice(rng):
    """In a static network (samples independent given the trial) tau = 2 counts each sample twice."""
    net = networks.eq1()
    t = random_tables(net, rng)
    d = sample.ancestral(net, t, jax.random.key(9), 4, 5)
    ev = {k: d[k] for k in FEATURES + ("O", "T")}
    twice = {k: np.repeat(v, 2, axis=1) if v.ndim == 2 else v for k, v in ev.items()}
    got = np.asarray(infer.filter(net, t, ev, "B", semantics="trial", temper=2.0))
    ref = np.asarray(infer.filter(net, t, twice, "B", semantics="trial"))[:, 1::2]
    np.testing.assert_allclose(got, ref, atol=2e-6)


def test_temper_errors_name_the_setting(rng):
    t = random_tables(networks.eq1(), rng)
    ev = {"F1": np.zeros((2, 3), int)}
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="temper must be a finite number > 0"):
            infer.filter(networks.eq1(), t, ev, "B", semantics="trial", temper=bad)
    with pytest.raises(ValueError, match="temper applies to semantics='trial'"):
        infer.filter(networks.eq1(), t, ev, "B", semantics="paper", temper=0.5)


# -- learning and sampling -----------------------------------------------------------------------

def test_counts_read_the_previous_sample_and_start_rows():
    net = Network((Variable("C", ("c0", "c1"), "trial"),
                   Variable("Y", ("y0", "y1"), "sample", ("Y[t-1]", "C"))))
    data = {"C": np.array([0, 1]), "Y": np.array([[0, 0, 1, 1], [1, 0, 1, 0]])}
    c = learn.counts(net, data)["Y"]
    assert c.shape == (3, 2, 2)
    np.testing.assert_array_equal(c[2], [[1, 0], [0, 1]])            # first samples: <start> rows
    np.testing.assert_array_equal(c[:2, 0], [[1, 1], [0, 1]])        # trial 0: 0->0, 0->1, 1->1
    np.testing.assert_array_equal(c[:2, 1], [[0, 1], [2, 0]])        # trial 1: 1->0, 0->1, 1->0
    # a masked sample breaks the chain: neither it nor the sample after it counts a transition
    mask = np.array([[True, False, True, True], [True, True, True, False]])
    cm = learn.counts(net, data, mask=mask)["Y"]
    np.testing.assert_array_equal(cm[:2, 0], [[0, 0], [0, 1]])
    np.testing.assert_array_equal(cm[:2, 1], [[0, 1], [1, 0]])
    with pytest.raises(ValueError, match="needs a time axis"):
        learn.counts(net, {"C": np.array([0]), "Y": np.array([1])}, trial_axes=1)


def test_conjugate_posterior_and_every_prior_take_lag_axes(rng):
    t = random_tables(DYN, rng)
    d = sample.ancestral(DYN, t, jax.random.key(6), 40, 30)
    for name in priors.NAMES[:-1]:
        post = learn.conjugate(DYN, d, prior=name)
        assert post.mean()["P"].shape == DYN.table_shape("P")
    bdeu = priors.BDeu(ess=6.0).concentration(DYN)
    assert np.isclose(bdeu["V"].sum(), 6.0)  # the <start> rows are rows like any other


def test_ancestral_sampling_follows_the_transition_tables(rng):
    """Empirical transition and start frequencies against the tables, within 5 binomial SEs."""
    net = Network((Variable("C", ("c0", "c1"), "trial"),
                   Variable("Y", ("y0", "y1", "y2"), "sample", ("C", "Y[t-1]"))))
    t = random_tables(net, rng, alpha=2.0)
    d = sample.ancestral(net, t, jax.random.key(7), 400, 50)
    c = learn.counts(net, d)["Y"]
    freq = c / np.maximum(c.sum(-1, keepdims=True), 1)
    se = np.sqrt(t["Y"] * (1 - t["Y"]) / np.maximum(c.sum(-1, keepdims=True), 1))
    assert np.all(np.abs(freq - t["Y"]) <= 5 * se + 1e-9)
    assert c[:, 3].sum() == 400  # one <start> transition per trial


def test_with_persistence_keeps_levels_and_start_rows(rng):
    t = random_tables(DYN, rng)
    p = tbl.with_persistence(DYN, t, {"V": 0.9})
    tbl.validate(DYN, p)
    np.testing.assert_allclose(p["V"][2], t["V"][2])                   # <start> rows unchanged
    np.testing.assert_allclose(p["V"][0, ..., 0], 0.1 * t["V"][0, ..., 0] + 0.9)  # slow stays slow
    np.testing.assert_array_equal(p["P"], t["P"])
    with pytest.raises(ValueError, match=r"\['F1'\] have no lag of themselves"):
        tbl.with_persistence(DYN, t, {"F1": 0.5})
    with pytest.raises(ValueError, match="persistence of 'P' must be in"):
        tbl.with_persistence(DYN, t, 1.0)


def test_informative_follows_trails_through_time():
    """Y reads only the previous hidden state: in one slice it looks cut off from C, unrolled it
    is not. In eq1_dynamic, X still cannot inform B or S given O and T."""
    net = Network((
        Variable("C", ("c0", "c1"), "trial"),
        Variable("H", ("h0", "h1"), "sample", ("H[t-1]", "C")),
        Variable("Y", ("y0", "y1"), "sample", ("H[t-1]",)),
        Variable("W", ("w0", "w1"), "sample", ("C",)),
    ))
    assert infer.informative(net, "C", ["Y", "W"]) == {"C": ("Y", "W")}
    got = infer.informative(DYN, ("B", "S"), ["F1", "X", "V", "O", "T"])
    assert got == {"B": ("F1", "V", "O", "T"), "S": ("F1", "V", "O", "T")}


# -- EM with latent chains -------------------------------------------------------------------------

def test_expected_counts_match_enumeration_of_latent_sequences(rng):
    """The gradient of the forward algorithm's log likelihood gives forward-backward's counts."""
    net = Network((
        Variable("C", ("c0", "c1"), "trial"),
        Variable("H", ("h0", "h1"), "sample", ("H[t-1]", "C")),
        Variable("G", ("g0", "g1"), "sample", ("H", "G[t-1]")),
        Variable("Y", ("y0", "y1", "y2"), "sample", ("H", "G")),
    ))
    t = random_tables(net, rng, dtype=np.float64)
    data = {"C": np.array([0, 1]), "Y": rng.integers(0, 3, size=(2, 4))}
    got, loglik = learn.expected_counts(net, t, data)
    ref = {n: np.zeros(net.table_shape(n)) for n in net.names}
    log_ref = 0.0
    for r in range(2):
        c, p = oracle.expected_counts_dynamic(net, t, {"C": int(data["C"][r])}, {"Y": data["Y"][r]}, ("H", "G"))
        log_ref += np.log(p)
        for n in net.names:
            ref[n] += c[n]
    np.testing.assert_allclose(loglik, log_ref, atol=1e-10)
    for n in net.names:
        np.testing.assert_allclose(got[n], ref[n], atol=1e-10, err_msg=n)


def test_em_without_latent_variables_is_the_conjugate_mode(rng):
    t = random_tables(DYN, rng)
    d = sample.ancestral(DYN, t, jax.random.key(10), 30, 20)
    from hbm import fit

    res = fit.em(DYN, d, jax.random.key(11), "uniform", latent=())
    mode = learn.conjugate(DYN, d, prior="uniform").mode()
    assert res.converged
    for n in DYN.names:
        np.testing.assert_allclose(res.tables[n], mode[n], atol=1e-6, err_msg=n)


def test_em_with_the_power_chain_latent_never_decreases_and_names_bad_data(rng):
    from hbm import fit

    truth = tbl.with_persistence(DYN, tbl.random(DYN, jax.random.key(12)), 0.8)
    d = sample.ancestral(DYN, truth, jax.random.key(13), 40, 30)
    data = {k: v for k, v in d.items() if k != "P"}
    res = fit.em(DYN, data, jax.random.key(14), "informative", latent=("P",), n_iter=30)
    trace = np.asarray(res.log_posterior)
    assert np.all(np.diff(trace) >= -1e-9 * np.abs(trace[1:]))
    assert trace[-1] > trace[0]
    tbl.validate(DYN, res.tables)
    with pytest.raises(ValueError, match=r"latent variables \[.P.\] are in the data"):
        fit.em(DYN, d, jax.random.key(14), latent=("P",), n_iter=2)
    with pytest.raises(ValueError, match=r"data lack \['P'\], which are not declared latent"):
        fit.em(DYN, data, jax.random.key(14), latent=(), n_iter=2)


def _completed_posterior_mean(net, data, latent_name, prior="uniform"):
    """The exact posterior mean of every table with a latent chain, by enumerating its values at
    every sample of every trial: a mixture of conjugate posteriors, each completion weighted by
    its Dirichlet-multinomial evidence."""
    import itertools

    shape = data["Y"].shape
    card = net[latent_name].card
    logs, means = [], []
    for seq in itertools.product(range(card), repeat=int(np.prod(shape))):
        full = dict(data)
        full[latent_name] = np.array(seq).reshape(shape)
        post = learn.conjugate(net, full, prior=prior)
        logs.append(post.log_marginal_likelihood())
        means.append({n: post.concentration[n] / post.concentration[n].sum(-1, keepdims=True) for n in net.names})
    w = np.exp(np.array(logs) - max(logs))
    w /= w.sum()
    return {n: sum(wi * m[n] for wi, m in zip(w, means)) for n in net.names}


def test_nuts_with_a_latent_chain_matches_the_enumerated_posterior(key):
    """Pooled NUTS with the forward algorithm in the likelihood: posterior means within 5 Monte
    Carlo standard errors of the exact mixture over every completion of the hidden chain."""
    import arviz as az

    from hbm import fit

    net = Network((
        Variable("C", ("c0", "c1"), "trial"),
        Variable("H", ("h0", "h1"), "sample", ("H[t-1]",)),
        Variable("Y", ("y0", "y1"), "sample", ("H", "C")),
    ))
    data = {"C": np.array([0, 1]), "Y": np.array([[0, 0, 0, 1, 1], [1, 1, 1, 1, 0]])}
    # pseudo-counts tying Y to H name the hidden states, so the transition rows are learnt (the
    # exact posterior's h1 row is (0.36, 0.64): a likelihood that ignored the lag would miss it)
    tie = np.ones((2, 2, 2))
    tie[0, :, 0] = tie[1, :, 1] = 4.0
    prior = priors.Dirichlet(alpha={"Y": tie}, name="tied")
    exact = _completed_posterior_mean(net, data, "H", prior)
    post = fit.mcmc(net, data, key, prior, latent=("H",), num_warmup=500, num_samples=1000, num_chains=4,
                    progress=False, init=None)
    mcse = az.mcse(post.idata.posterior)
    draws = post.tables()
    for n in net.names:
        got = np.asarray(draws[n]).mean(0)
        tol = 5 * np.asarray(mcse[f"theta_{n}"].values) + 1e-3
        assert np.all(np.abs(got - exact[n]) <= tol), (n, got, exact[n], tol)


def test_lift_keeps_the_marginals_and_the_simulator_draws_persistent_levels():
    """Lifted tables with persistence: per-sample marginals are the static rows, levels last
    ~1/(1 - rho) samples; features.simulate draws such level sequences for any dynamic network."""
    from features import simulate

    pop = simulate.default_population(DYN, persistence={"V": 0.9, "P": 0.8})
    static = simulate.default_population()
    tbl.validate(DYN, pop)
    np.testing.assert_allclose(pop["V"][2], static["V"])   # the <start> rows are the static ones
    sim = simulate.draw_levels(DYN, pop, jax.random.key(15), ("s1", "s2"), repetitions=20, n_samples=60,
                               kappa=float("inf"), design=("B", "O", "T"))
    v = sim.levels["V"].values
    s, o, t = (sim.levels[n].values for n in ("S", "O", "T"))
    p_fast = static["V"][s, o, t, 1][:, None]
    # marginal: the fraction of fast samples against the table's, within 5 standard errors (the
    # binomial variance inflated by (1 + rho) / (1 - rho) for a chain that stays with prob. rho)
    n, inflation = v.size, (1 + 0.9) / (1 - 0.9)
    q = p_fast.mean()
    assert abs((v == 1).mean() - q) <= 5 * np.sqrt(q * (1 - q) / n * inflation)
    # persistence: a level changes between samples far less often than independent draws would
    changes = (v[:, 1:] != v[:, :-1]).mean()
    independent = (2 * p_fast * (1 - p_fast)).mean()
    assert changes < 0.25 * independent
    with pytest.raises(ValueError, match="persistence of 'V' must be in"):
        simulate.default_population(DYN, persistence={"V": 1.0})
