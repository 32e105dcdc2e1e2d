"""NumPyro model, NUTS, EM and the named-prior interface (issue 4)."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special as sp
from numpyro.infer.util import log_density

from hbm import fit, infer, learn, model, networks, priors, sample, tables
from hbm.networks import Network, Variable
from tests.conftest import x64

EQ1 = networks.eq1()
SMALL = Network((Variable("Z", ("a", "b"), "trial"), Variable("Y", ("u", "v", "w"), "sample", ("Z",))), "small")


def dirichlet_logpdf(alpha, theta):
    return np.sum(sp.gammaln(alpha.sum(-1)) - sp.gammaln(alpha).sum(-1) + ((alpha - 1) * np.log(theta)).sum(-1))


def test_pooled_log_density_equals_conjugate_computation(key):
    data = sample.ancestral(EQ1, tables.random(EQ1, key, 2.0), jax.random.key(1), 50, 10)
    stats = model.sufficient_stats(EQ1, data)
    alpha = priors.BDeu(ess=4.0).concentration(EQ1)
    theta = tables.random(EQ1, jax.random.key(2))
    got, _ = log_density(model.pooled_model, (stats, alpha), {}, {f"theta_{n}": t for n, t in theta.items()})
    counts = learn.counts(EQ1, data)
    th = {n: np.asarray(t, np.float64) for n, t in theta.items()}
    want = sum(np.sum(counts[n] * np.log(th[n])) + dirichlet_logpdf(alpha[n], th[n]) for n in EQ1.names)
    assert float(got) == pytest.approx(want, rel=1e-5)


def test_latent_likelihood_sums_power_out_exactly(key):
    truth = tables.random(EQ1, key, 2.0)
    data = sample.ancestral(EQ1, truth, jax.random.key(1), 12, 6)
    observed = {n: v for n, v in data.items() if n != "P"}
    stats = model.sufficient_stats(EQ1, observed, latent=("P",))
    assert stats.latent_tables == ("P", "F1", "F2", "F3")
    assert len(stats.combos) <= 12 * 6
    got = float(model.log_likelihood(stats, {n: jnp.log(t)[None] for n, t in truth.items()}))
    # independent: per-sample log P(row) from the exact query engine, trial terms counted once
    rows = {n: (np.repeat(v[:, None], 6, 1) if v.ndim == 1 else v).ravel() for n, v in observed.items()}
    per_row = np.asarray(infer.log_likelihood(EQ1, truth, rows), np.float64).sum()
    trial = np.asarray(infer.log_likelihood(EQ1, truth, {n: observed[n] for n in "BSOT"}), np.float64).sum()
    assert got == pytest.approx(per_row - 5 * trial, rel=1e-5)


def test_nuts_recovers_the_conjugate_posterior_mean():
    truth = {"Z": np.array([0.3, 0.7], np.float32), "Y": np.array([[0.2, 0.5, 0.3], [0.6, 0.3, 0.1]], np.float32)}
    data = sample.ancestral(SMALL, truth, jax.random.key(1), 40, 5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fit.ConvergenceWarning)
        post = fit.mcmc(SMALL, data, jax.random.key(2), "jeffreys", num_warmup=400, num_samples=1000,
                        num_chains=2, progress=False)
    exact = learn.conjugate(SMALL, data, "jeffreys")
    d = post.diagnostics()
    assert d["r_hat_max"] < 1.01 and d["divergences"] == 0
    for n in SMALL.names:
        a = exact.concentration[n]
        a0 = a.sum(-1, keepdims=True)
        sd = np.sqrt((a / a0) * (1 - a / a0) / (a0 + 1))
        err = np.abs(np.asarray(post.tables()[n]).mean(0) - a / a0)
        # 5 Monte Carlo standard errors with the worst bulk ESS: false alarm < 1e-5 per entry
        assert np.all(err < 5 * sd / np.sqrt(d["ess_bulk_min"])), n


def powered_truth(key):
    """Eq. 1 tables where strong_* behaviours mostly use P=strong: the informative prior's premise."""
    t = {n: np.asarray(a, np.float64) for n, a in tables.random(EQ1, key, 2.0).items()}
    p = np.zeros(EQ1.table_shape("P"))
    p[0::2, ..., :] = [0.15, 0.85]  # strong_sudden, strong_sustained
    p[1::2, ..., :] = [0.85, 0.15]
    t["P"] = p
    t["F1"] = np.array([[0.7, 0.25, 0.05], [0.1, 0.3, 0.6]])
    t["F2"] = np.array([[0.6, 0.3, 0.1], [0.15, 0.25, 0.6]])
    t["F3"] = np.array([[0.5, 0.4, 0.1], [0.2, 0.3, 0.5]])
    return t


def test_em_with_latent_power_is_monotone_and_recovers_the_tables():
    truth = powered_truth(jax.random.key(7))
    data = sample.ancestral(EQ1, truth, jax.random.key(8), 600, 20)
    observed = {n: v for n, v in data.items() if n != "P"}
    r = fit.em(EQ1, observed, jax.random.key(9), "informative", latent=("P",))
    assert r.converged
    assert np.all(np.diff(r.log_posterior) >= -1e-9 * abs(r.log_posterior[-1]))
    for n in ("F1", "F2", "F3"):
        np.testing.assert_allclose(r.tables[n], truth[n], atol=0.03, err_msg=n)


def test_informative_prior_ties_power_to_behaviour():
    a = priors.Informative(strength=5.0).concentration(EQ1)["P"]
    assert np.all(a[0, ..., 1] == 6.0) and np.all(a[0, ..., 0] == 1.0)  # strong_sudden -> strong
    assert np.all(a[1, ..., 0] == 6.0) and np.all(a[1, ..., 1] == 1.0)  # light_sudden -> light
    assert priors.get("informative").name == "informative"


def test_hierarchical_posterior_tables_and_round_trip(tmp_path):
    truth = {"Z": np.array([0.5, 0.5], np.float32), "Y": np.array([[0.2, 0.5, 0.3], [0.6, 0.3, 0.1]], np.float32)}
    data = sample.ancestral(SMALL, truth, jax.random.key(1), 30, 4)
    subjects = np.array(["s1", "s2", "s3"] * 10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fit.ConvergenceWarning)
        post = fit.fit(SMALL, data, "hierarchical", key=jax.random.key(2), subjects=subjects,
                       num_warmup=100, num_samples=100, num_chains=2, progress=False)
    assert post.subjects == ("s1", "s2", "s3")
    assert post.idata.posterior["theta_Y"].dims == ("chain", "draw", "subject", "Z", "Y")
    assert list(post.idata.posterior["Y"].values) == ["u", "v", "w"]
    own = post.tables("s2")
    assert own["Y"].shape == (200, 2, 3)
    new = post.tables(key=jax.random.key(3))
    assert new["Y"].shape == (200, 2, 3) and np.allclose(np.asarray(new["Y"]).sum(-1), 1, atol=1e-5)
    ans = infer.filter(SMALL, new, {"Y": data["Y"][:2]}, "Z", semantics="trial")
    summ = infer.summarize(ans)
    assert summ.mean.shape == (2, 4, 2) and np.all(summ.lower <= summ.mean + 1e-6)
    with pytest.raises(ValueError, match="unknown subject 's9'"):
        post.tables("s9")
    with pytest.raises(ValueError, match="pass key"):
        post.tables()
    post.save(tmp_path / "post.nc")
    again = fit.MCMCPosterior.load(tmp_path / "post.nc")
    assert again.network == SMALL and again.subjects == post.subjects and again.hierarchical
    np.testing.assert_array_equal(again.tables("s1")["Y"], post.tables("s1")["Y"])


def test_summarize_hdi():
    draws = np.linspace(0, 1, 101)[:, None]
    s = infer.summarize(draws, prob=0.9)
    assert s.mean[0] == pytest.approx(0.5)
    assert s.upper[0] - s.lower[0] == pytest.approx(0.9, abs=0.011)
    skewed = np.concatenate([np.zeros(80), np.linspace(0, 1, 20)])[:, None]
    s = infer.summarize(skewed, prob=0.8)
    assert s.lower[0] == 0 and s.upper[0] == 0  # the 80% HDI of a spike at 0 is the spike
    with pytest.raises(ValueError, match="leading draw axis"):
        infer.summarize(np.zeros((1, 3)))


def test_bad_input(key):
    data = sample.ancestral(EQ1, tables.random(EQ1, key), jax.random.key(1), 5, 3)
    with pytest.raises(ValueError, match="'P' is declared latent but present"):
        model.sufficient_stats(EQ1, data, latent=("P",))
    with pytest.raises(ValueError, match="'B' is trial-level"):
        model.sufficient_stats(EQ1, {n: v for n, v in data.items() if n != "B"}, latent=("B",))
    with pytest.raises(ValueError, match="needs subjects"):
        fit.mcmc(EQ1, data, key, hierarchical=True)
    with pytest.raises(ValueError, match="subjects has shape"):
        model.sufficient_stats(EQ1, data, subjects=np.array(["a"] * 4))
    with pytest.raises(ValueError, match="pass key"):
        fit.fit(EQ1, data, "hierarchical", subjects=np.array(["a"] * 5))
    with pytest.raises(ValueError, match="unknown prior 'flat'"):
        fit.fit(EQ1, data, "flat")
    with pytest.raises(ValueError, match="'F1'.*out of range"):
        model.sufficient_stats(EQ1, dict(data, F1=data["F1"] + 3))
    with pytest.warns(UserWarning, match="table 'X': 2 row\\(s\\) without data"):
        fit.em(EQ1, {n: v for n, v in data.items() if n != "P"}, key, latent=("P",), n_iter=2)
    assert isinstance(fit.fit(EQ1, data, "bdeu"), learn.DirichletPosterior)
    with pytest.raises(TypeError, match="unknown NUTS setting\\(s\\) \\['num_warmpu'\\]"):
        fit.mcmc(EQ1, data, key, num_warmpu=10)
    with pytest.raises(ValueError, match="learns subject-level tables by NUTS"):
        learn.conjugate(EQ1, data, "hierarchical")
    with pytest.raises(ValueError, match="pooled model has no subject tables"):
        fit.mcmc(EQ1, data, key, "hierarchical", hierarchical=False)
    with pytest.raises(TypeError):  # settings are keywords, never a positional chain
        fit.mcmc(EQ1, data, key, "uniform", ("P",))


def test_collapsed_hierarchical_likelihood_integrates_the_subject_tables_out():
    from scipy.integrate import quad
    from scipy.stats import beta as beta_dist

    net = Network((Variable("Z", ("a", "b"), "trial"),), "coin")
    data = {"Z": np.array([0, 0, 1, 0, 1, 0, 0])}
    stats = model.sufficient_stats(net, data, subjects=np.array(["s"] * 7))
    mu, kappa = np.array([0.3, 0.7]), 4.0
    alpha = {"Z": np.ones(2)}
    got, _ = log_density(model.collapsed_hierarchical_model, (stats, alpha), {},
                         {"mu_Z": jnp.asarray(mu), "kappa_Z": jnp.asarray(kappa)})
    a, b = kappa * mu
    marginal, _ = quad(lambda t: t**5 * (1 - t) ** 2 * beta_dist.pdf(t, a, b), 0, 1)
    prior = 0.0  # the Dirichlet(1, 1) density of mu is 1
    log_kappa_prior = -np.log(kappa * 1.0 * np.sqrt(2 * np.pi)) - (np.log(kappa) - np.log(model.KAPPA_LOC)) ** 2 / 2
    assert float(got) == pytest.approx(np.log(marginal) + prior + log_kappa_prior, rel=1e-4)


def test_explicit_hierarchical_log_density_with_latent_variable():
    from scipy.stats import dirichlet, lognorm

    net = Network((Variable("Z", ("a", "b"), "trial"), Variable("L", ("l0", "l1"), "sample", ("Z",)),
                   Variable("Y", ("u", "v", "w"), "sample", ("L",))), "latent")
    rng = np.random.default_rng(3)
    data = {"Z": rng.integers(0, 2, 6), "Y": rng.integers(0, 3, (6, 4))}
    subjects = np.array(["s1", "s2"] * 3)
    stats = model.sufficient_stats(net, data, latent=("L",), subjects=subjects)
    alpha = priors.Uniform().concentration(net)
    params = {}
    for n in net.names:
        shape = net.table_shape(n)
        params[f"mu_{n}"] = rng.dirichlet(np.ones(shape[-1]), size=shape[:-1])
        params[f"kappa_{n}"] = np.array(7.0)
        params[f"theta_{n}"] = rng.dirichlet(np.ones(shape[-1]), size=(2,) + shape[:-1])
    got, _ = log_density(model.hierarchical_model, (stats, alpha), {},
                         {k: jnp.asarray(v, jnp.float32) for k, v in params.items()})

    def dir_rows(a, x):
        a, x = np.broadcast_to(a, x.shape).reshape(-1, x.shape[-1]), x.reshape(-1, x.shape[-1])
        return sum(dirichlet.logpdf(xi, ai) for ai, xi in zip(a, x))

    want = 0.0
    for n in net.names:
        want += dir_rows(alpha[n], params[f"mu_{n}"])
        want += lognorm.logpdf(7.0, s=model.KAPPA_SCALE, scale=model.KAPPA_LOC)
        want += dir_rows(7.0 * params[f"mu_{n}"] + 1e-6, params[f"theta_{n}"])
    for g, s in enumerate(("s1", "s2")):  # likelihood by brute force, L summed per sample
        th = {n: params[f"theta_{n}"][g] for n in net.names}
        for i in np.flatnonzero(subjects == s):
            z = data["Z"][i]
            want += np.log(th["Z"][z])
            for y in data["Y"][i]:
                want += np.log(sum(th["L"][z, l] * th["Y"][l, y] for l in range(2)))
    assert float(got) == pytest.approx(want, rel=1e-4)


def test_batch_model_density_is_the_sum_of_the_parts_collapsed_densities(rng):
    """Several folds in one NUTS target: the log density must be exactly the sum of each fold's
    collapsed hierarchical log density, with empty padding groups contributing nothing."""
    net = EQ1
    parts = []
    for n_sub in (3, 2):  # the second part is padded with an empty group
        data = sample.ancestral(net, tables.random(net, jax.random.key(n_sub), 1.0), jax.random.key(10 + n_sub),
                                8 * n_sub, 5)
        subj = np.repeat([f"s{i}" for i in range(n_sub)], 8)
        parts.append(model.sufficient_stats(net, data, (), subj))
    packing = model.Packing.of(net)
    alpha = priors.get("jeffreys").concentration(net)
    g = 3
    counts = packing.pack({n: np.stack([np.concatenate([st.counts[n], np.zeros((g - st.n_groups,) + st.counts[n].shape[1:])])
                                        for st in parts]) for n in net.names}, lead=2)
    mus = [{n: rng.dirichlet(np.ones(net[n].card), size=net.table_shape(n)[:-1]) for n in net.names} for _ in parts]
    kappas = [{n: float(rng.uniform(2, 60)) for n in net.names} for _ in parts]
    values = {f"mu_card{k}": np.stack([packing.pack(m)[k] for m in mus]) for k in packing.cards}
    values["kappa"] = np.array([[kp[n] for n in net.names] for kp in kappas])
    with x64():
        batch, _ = log_density(model.collapsed_hierarchical_batch_model,
                               (counts, packing.pack(alpha), packing.table_index, len(net)), {}, values)
        want = 0.0
        for st, m, kp in zip(parts, mus, kappas):
            v = {**{f"mu_{n}": m[n] for n in net.names}, **{f"kappa_{n}": kp[n] for n in net.names}}
            lp, _ = log_density(model.collapsed_hierarchical_model, (st, alpha), {}, v)
            want += float(lp)
    assert float(batch) == pytest.approx(want, rel=1e-10)
    # packing round trip
    again = packing.unpack(packing.pack(mus[0]), net)
    for n in net.names:
        np.testing.assert_array_equal(again[n], mus[0][n])


def test_mcmc_folds_gives_one_posterior_per_part():
    truth = {"Z": np.array([0.5, 0.5], np.float32), "Y": np.array([[0.2, 0.5, 0.3], [0.6, 0.3, 0.1]], np.float32)}
    data = sample.ancestral(SMALL, truth, jax.random.key(1), 30, 4)
    subjects = np.array(["s1", "s2", "s3"] * 10)
    keep = subjects != "s3"
    parts = [(data, subjects), ({n: v[keep] for n, v in data.items()}, subjects[keep])]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fit.ConvergenceWarning)
        posts = fit.mcmc_folds(SMALL, parts, jax.random.key(2), num_warmup=100, num_samples=100, num_chains=2,
                               progress=False)
    assert [p.subjects for p in posts] == [("s1", "s2", "s3"), ("s1", "s2")]
    assert posts[1].idata.posterior["theta_Y"].dims == ("chain", "draw", "subject", "Z", "Y")
    assert posts[1].tables("s2")["Y"].shape == (200, 2, 3)
    # subject tables concentrate on the subject's counts: the mean is near the data frequencies
    y = data["Y"][subjects == "s1"]
    z = data["Z"][subjects == "s1"]
    freq = np.bincount(y[z == 0].ravel(), minlength=3) / max((z == 0).sum() * 4, 1)
    assert np.abs(np.asarray(posts[0].tables("s1")["Y"]).mean(0)[0] - freq).max() < 0.25
    new = fit.table_draws(posts[1], jax.random.key(4), 450)
    assert new["Y"].shape == (450, 2, 3)
    with pytest.raises(ValueError, match="part 0"):
        fit.mcmc_folds(SMALL, [(data,)], jax.random.key(0))


def test_dirichlet_posterior_save_load(tmp_path):
    data = sample.ancestral(EQ1, tables.random(EQ1, jax.random.key(0)), jax.random.key(1), 20, 3)
    post = learn.conjugate(EQ1, data, "bdeu")
    post.save(tmp_path / "p.nc")
    with pytest.raises(FileExistsError):
        post.save(tmp_path / "p.nc")
    again = fit.load_posterior(tmp_path / "p.nc")
    assert isinstance(again, learn.DirichletPosterior) and again.prior == post.prior and again.network == EQ1
    for n in EQ1.names:
        np.testing.assert_array_equal(again.concentration[n], post.concentration[n])


def test_vectorised_diagnostics_are_arviz_rank_rhat_and_ess():
    """fit.rank_diagnostics against ArviZ's own per-entry loop, on AR(1) chains of varied
    persistence with a constant, a binary and a stuck-apart column; shapes with odd draws, one
    chain and too few draws."""
    import arviz as az

    rng = np.random.default_rng(0)
    for c, n, k in [(4, 120, 40), (2, 9, 12), (1, 60, 6), (3, 7, 5), (4, 3, 4)]:
        phi = rng.uniform(-0.3, 0.99, k)
        x = np.zeros((c, n, k))
        e = rng.normal(size=(c, n, k))
        for t in range(n):
            x[:, t] = (phi * x[:, t - 1] if t else 0) + e[:, t]
        x[:, :, 0] = 3.0
        x[:, :, 1] = rng.integers(0, 2, (c, n))
        x[:, :, 2] += np.arange(c)[:, None] * 2
        idata = az.from_dict(posterior={"a": x})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            want = (az.rhat(idata)["a"].values, az.ess(idata, method="bulk")["a"].values,
                    az.ess(idata, method="tail")["a"].values)
        got = fit.rank_diagnostics(x)
        for name, g, w in zip(("rhat", "bulk", "tail"), got, want):
            np.testing.assert_array_equal(np.isnan(g), np.isnan(w), err_msg=f"{name} {(c, n, k)}")
            np.testing.assert_allclose(g[~np.isnan(w)], w[~np.isnan(w)], rtol=1e-12, err_msg=f"{name} {(c, n, k)}")


def test_mcmc_folds_runs_each_part_on_its_own_density():
    # each part's chains run on that part's posterior alone (their own step size and trajectories),
    # so a part's draws are the same whatever parts run beside it -- in a single NUTS run on the
    # product density they were not -- and they sample the posterior NumPyro's own MCMC driver
    # samples on that part (means within a few Monte Carlo errors)
    from unittest import mock

    from numpyro.infer import MCMC, NUTS

    from hbm import model as _model
    from hbm import priors as _priors

    truth = {"Z": np.array([0.5, 0.5], np.float32), "Y": np.array([[0.2, 0.5, 0.3], [0.6, 0.3, 0.1]], np.float32)}
    data = sample.ancestral(SMALL, truth, jax.random.key(1), 30, 4)
    subjects = np.array(["s1", "s2", "s3"] * 10)
    keep = subjects != "s3"
    other = sample.ancestral(SMALL, truth, jax.random.key(5), 45, 4)
    parts = [({n: v[keep] for n, v in data.items()}, subjects[keep]),
             (other, np.array(["a", "b", "c", "d", "e"] * 9))]       # more subjects: the first part padded
    # long enough runs for the comparison with NumPyro below; the part alone is that comparison's
    # run too (one program fewer to trace: tracing NUTS takes seconds, running these draws less)
    nuts = fit.NutsSettings(num_warmup=300, num_samples=1500, num_chains=2, chain_method="vectorized")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fit.ConvergenceWarning)
        both = fit.mcmc_folds(SMALL, parts, jax.random.key(2), nuts=nuts, progress=False)
        long = alone = fit.mcmc_folds(SMALL, parts[:1], jax.random.key(2), nuts=nuts, progress=False)[0]
        # the same shapes and settings again: the kept program (one for both calls above, traced
        # once per shape), not traced again; the same draws
        with mock.patch.object(fit, "_nuts_program", wraps=fit._nuts_program) as spy:
            again = fit.mcmc_folds(SMALL, parts[:1], jax.random.key(2), nuts=nuts, progress=False)[0]
            # the prior's pseudo-counts are the program's argument, not a constant traced into it
            other_prior = fit.mcmc_folds(SMALL, parts[:1], jax.random.key(2), "jeffreys", nuts=nuts,
                                         progress=False)[0]
    program = fit._nuts_program(*spy.call_args.args)[0]
    assert spy.call_count == 2 and program._cache_size() == 2      # 2 parts and 1 part
    np.testing.assert_array_equal(again.idata.posterior["mu_Y"].values, alone.idata.posterior["mu_Y"].values)
    assert not np.allclose(other_prior.idata.posterior["mu_Y"].values, alone.idata.posterior["mu_Y"].values)
    for site in ("mu_Y", "kappa_Y", "mu_Z"):
        a = both[0].idata.posterior[site].values
        np.testing.assert_allclose(a, alone.idata.posterior[site].values, rtol=1e-7, atol=1e-10)
        assert not np.allclose(a, both[1].idata.posterior[site].values)
    assert both[1].idata.sample_stats["diverging"].shape == (2, 1500)
    # the same part's density under NumPyro's MCMC driver (as mcmc_folds ran it before)
    st = _model.sufficient_stats(SMALL, parts[0][0], (), np.asarray(parts[0][1]), None)
    packing = _model.Packing.of(SMALL)
    counts = packing.pack({n: np.asarray(st.counts[n])[None] for n in SMALL.names}, lead=2)
    alpha = packing.pack(_priors.get("uniform").concentration(SMALL))
    run = MCMC(NUTS(_model.collapsed_hierarchical_batch_model, target_accept_prob=nuts.target_accept),
               num_warmup=nuts.num_warmup, num_samples=nuts.num_samples, num_chains=2, chain_method="vectorized",
               progress_bar=False)
    with fit._double_precision():
        run.run(jax.random.key(4), counts, alpha, packing.table_index, len(SMALL), kappa_loc=nuts.kappa_loc,
                kappa_scale=nuts.kappa_scale)
        ref = {k: np.asarray(v) for k, v in run.get_samples(group_by_chain=True).items()}
    mus = packing.unpack({k: ref[f"mu_card{k}"] for k in packing.cards}, SMALL)
    theirs = {"mu_Y": mus["Y"][:, :, 0], "mu_Z": mus["Z"][:, :, 0],
              "log_kappa_Y": np.log(ref["kappa"][:, :, 0, SMALL.names.index("Y")])}
    ours = {"mu_Y": long.idata.posterior["mu_Y"].values, "mu_Z": long.idata.posterior["mu_Z"].values,
            "log_kappa_Y": np.log(long.idata.posterior["kappa_Y"].values)}
    for site in theirs:
        a, b = ours[site], theirs[site]
        se = [np.std(x, axis=(0, 1)) / np.sqrt(fit.rank_diagnostics(x.reshape(2, x.shape[1], -1))[1].reshape(
            x.shape[2:])) for x in (a, b)]
        z = np.abs(a.mean((0, 1)) - b.mean((0, 1))) / np.sqrt(se[0] ** 2 + se[1] ** 2)
        assert z.max() < 4.5, (site, z.max())
