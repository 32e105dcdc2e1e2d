
import numpy as np
import pytest

from hbm import learn, networks, priors
from hbm.networks import Network, Variable
from helpers import random_codes

EQ1 = networks.eq1()


def flat_data(rng, n):
    """One row per observation, every variable labelled (pgmpy's layout)."""
    return {v.name: random_codes(EQ1, v.name, rng, (n,)) for v in EQ1}


def test_counts_follow_the_plates():
    net = Network((Variable("Z", ("a", "b"), "trial"),
                   Variable("Y", ("u", "v", "w"), "sample", ("Z",))))
    data = {"Z": np.array([0, 1]), "Y": np.array([[0, 0, 2], [1, 2, 2]])}
    c = learn.counts(net, data)
    np.testing.assert_array_equal(c["Z"], [1, 1])  # once per trial, not per sample
    np.testing.assert_array_equal(c["Y"], [[2, 0, 1], [0, 1, 2]])
    masked = learn.counts(net, data, mask=np.array([[True, False, True], [True, True, False]]))
    np.testing.assert_array_equal(masked["Y"], [[1, 0, 1], [0, 1, 1]])
    np.testing.assert_array_equal(masked["Z"], [1, 1])
    # trial-level values repeated per sample, with trial_axes saying which axes are trials
    rep = {"Z": np.array([[0, 0, 0], [1, 1, 1]]), "Y": data["Y"]}
    c2 = learn.counts(net, rep, trial_axes=1)
    assert all(np.array_equal(c[n], c2[n]) for n in c)
    with pytest.raises(ValueError, match="'Z': trial-level value varies within trial \\(1,\\)"):
        learn.counts(net, {"Z": np.array([[0, 0, 0], [1, 0, 1]]), "Y": data["Y"]}, trial_axes=1)


def test_conjugate_mean_matches_pgmpy_bayesian_estimator(rng):
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pgmpy")
    from pgmpy.estimators import BayesianEstimator
    from pgmpy.models import DiscreteBayesianNetwork

    data = flat_data(rng, 300)
    prior = priors.Dirichlet({"P": rng.uniform(0.5, 3.0, EQ1.table_shape("P")), "V": 2.0}, default=0.7)
    post = learn.conjugate(EQ1, data, prior)
    mean = post.mean()
    alpha = prior.concentration(EQ1)

    model = DiscreteBayesianNetwork([(p, v.name) for v in EQ1 for p in v.parents])
    df = pd.DataFrame({n: data[n] for n in EQ1.names})
    est = BayesianEstimator(model, df, state_names={n: list(range(EQ1[n].card)) for n in EQ1.names})
    for v in EQ1:
        # pgmpy orders a CPD's parents its own way; read that order off a first estimate
        cpd_parents = est.estimate_cpd(v.name, prior_type="K2").variables[1:]
        a = np.transpose(alpha[v.name], [v.parents.index(p) for p in cpd_parents] + [len(v.parents)])
        pseudo = a.reshape(-1, v.card).T  # (card, parent configs), last parent fastest
        cpd = est.estimate_cpd(v.name, prior_type="dirichlet", pseudo_counts=pseudo)
        assert cpd.variables[1:] == cpd_parents
        values = cpd.get_values().reshape((v.card,) + tuple(EQ1[p].card for p in cpd_parents))
        ref = np.moveaxis(values, 0, -1)  # parents..., child (in pgmpy's parent order)
        ref = np.transpose(ref, [cpd_parents.index(p) for p in v.parents] + [len(v.parents)])
        np.testing.assert_allclose(mean[v.name], ref, atol=1e-6, err_msg=v.name)


def test_named_priors():
    uni = priors.Uniform().concentration(EQ1)
    assert np.all(uni["P"] == 1)
    assert np.all(priors.Jeffreys().concentration(EQ1)["X"] == 0.5)
    assert np.all(priors.K2().concentration(EQ1)["V"] == 1)
    bdeu = priors.BDeu(ess=8).concentration(EQ1)
    assert np.allclose(bdeu["P"], 8 / (32 * 2)) and np.allclose(bdeu["B"], 8 / 4)
    assert np.isclose(bdeu["T"].sum(), 8)  # one equivalent sample spread over the whole table
    assert priors.get("bdeu", ess=2).ess == 2
    # one registry: every name a study may give is a prior object, the hierarchical one included
    assert [priors.get(n).name for n in priors.NAMES] == list(priors.NAMES)
    assert [n for n in priors.NAMES if priors.get(n).hierarchical] == ["hierarchical"]
    h = priors.get("hierarchical", base=priors.BDeu(ess=8))
    assert h.draws_setting == "new_subject_draws" and priors.get("k2").draws_setting == "n_draws"
    assert np.allclose(h.concentration(EQ1)["P"], bdeu["P"])  # pseudo-counts on the population tables
    with pytest.raises(ValueError, match="unknown prior 'flat'"):
        priors.get("flat")
    with pytest.raises(ValueError, match="'P'.*do not broadcast"):
        priors.Dirichlet({"P": np.ones(3)}).concentration(EQ1)
    with pytest.raises(ValueError, match="'B'.*> 0"):
        priors.Dirichlet({"B": 0.0}).concentration(EQ1)


def test_sample_draws_have_the_posterior_mean(rng, key):
    data = flat_data(rng, 50)
    post = learn.conjugate(EQ1, data, "jeffreys")
    draws = post.sample(key, 4000)
    assert draws["P"].shape == (4000,) + EQ1.table_shape("P")
    mean = post.mean()
    for n in EQ1.names:
        a = post.concentration[n]
        a0 = a.sum(-1, keepdims=True)
        sd = np.sqrt((a / a0) * (1 - a / a0) / (a0 + 1))
        # 6 standard errors of a 4000-draw mean: false alarm rate < 1e-8 per entry
        assert np.all(np.abs(np.asarray(draws[n]).mean(0) - mean[n]) < 6 * sd / np.sqrt(4000) + 1e-6), n
    again = post.sample(key, 4000)
    assert np.array_equal(draws["P"], again["P"])


def test_log_marginal_likelihood_equals_sequential_predictive(rng):
    net = Network((Variable("Z", ("a", "b"), "trial"),
                   Variable("Y", ("u", "v", "w"), "sample", ("Z",))))
    z = rng.integers(0, 2, 20)
    y = rng.integers(0, 3, (20, 1))
    prior = priors.BDeu(ess=3.0)
    got = learn.conjugate(net, {"Z": z, "Y": y}, prior).log_marginal_likelihood()
    alpha = prior.concentration(net)
    cz, cy = alpha["Z"].copy(), alpha["Y"].copy()
    total = 0.0
    for zi, yi in zip(z, y[:, 0]):  # Polya urn: predictive of each observation given the past
        total += np.log(cz[zi] / cz.sum()) + np.log(cy[zi, yi] / cy[zi].sum())
        cz[zi] += 1
        cy[zi, yi] += 1
    assert got == pytest.approx(total, abs=1e-9)


@pytest.mark.parametrize("mutate, err, match", [
    (lambda d: d.pop("P"), ValueError, "lacks variables \\['P'\\].*latent"),
    (lambda d: d.update(F1=d["F1"] + 5), ValueError, "'F1'.*out of range"),
    (lambda d: d.update(F1=d["F1"].astype(float)), TypeError, "'F1'.*integers"),
    (lambda d: d.update(Q=d["F1"]), ValueError, "unknown variables \\['Q'\\]"),
    (lambda d: d.update(B=d["B"][:3]), ValueError, "trial shape .* differs"),
])
def test_bad_data(rng, mutate, err, match):
    data = flat_data(rng, 10)
    mutate(data)
    with pytest.raises(err, match=match):
        learn.conjugate(EQ1, data)


def test_mode_and_xarray(rng):
    post = learn.conjugate(EQ1, flat_data(rng, 40), priors.Uniform())
    mode = post.mode()
    counts = post.counts
    np.testing.assert_allclose(mode["B"], counts["B"] / counts["B"].sum(), atol=1e-6)  # alpha=1: MLE
    xs = post.to_xarray()
    assert xs["P"].dims == ("B", "S", "O", "T", "P")
