"""Table draws fitted to each grasp (hbm.proposal) and the importance-weighted, per-trial
predictive they go through (hbm.infer.predictive's ``log_weights`` and ``per_trial``)."""

import jax
import numpy as np
import pytest
from scipy.special import gammaln, logsumexp

from hbm import collapsed, infer, proposal, sample
from hbm.networks import Network, Variable


def _rig():
    """A second study's network, unlike Eq. 1: a grip and its outcome (queried), the hand used
    (observed, trial-level), a latent phase read by an EMG level, and a speed given the outcome."""
    return Network((Variable("grip", ("pinch", "power", "lateral"), "trial"),
                    Variable("ok", ("no", "yes"), "trial", ("grip",)),
                    Variable("hand", ("left", "right"), "trial"),
                    Variable("phase", ("reach", "hold"), "sample", ("grip", "ok", "hand")),
                    Variable("emg", ("off", "on", "max"), "sample", ("phase",)),
                    Variable("speed", ("slow", "fast"), "sample", ("ok",))), name="emg_rig")


def _new_subject(net, rng, components=3, kappa=8.0, spread=None):
    """A hierarchical prior's new subject: a few components (posterior draws of ``mu, kappa``),
    each row ``kappa * mu``; ``spread``: the components' ``mu`` drawn around one population row
    at that concentration (a posterior's draws), else independently (components unlike each
    other)."""
    conc = {}
    for n in net.names:
        shape = net.table_shape(n)
        if spread is None:
            mu = rng.dirichlet(np.ones(shape[-1]) * 2.0, size=(components,) + shape[:-1])
        else:
            mu0 = rng.dirichlet(np.ones(shape[-1]) * 2.0, size=shape[:-1])
            mu = np.stack([np.apply_along_axis(lambda r: rng.dirichlet(spread * r + 1e-3), -1, mu0)
                           for _ in range(components)])
        conc[n] = kappa * rng.uniform(0.8, 1.25, (components,) + shape[:-1] + (1,)) * mu
    return collapsed.DirichletTables(net, conc)


def _grasps(net, dist, key, n, t):
    k1, k2 = jax.random.split(key)
    own = {k: np.asarray(v[0]) for k, v in dist.sample(k1, 1).items()}
    data = sample.ancestral(net, own, k2, n, t)
    return {k: np.asarray(data[k]) for k in ("hand", "emg", "speed")}


QUERY = ("grip", "ok")


def test_per_trial_draws_and_log_weights_change_nothing_they_should_not(rng, key):
    """The same draws for every trial give the shared draws' answers; a constant log weight
    changes nothing (self-normalised); any log weights give, fused on the device, what the
    host path and a brute-force mix of every draw's answers give."""
    net = _rig()
    dist = _new_subject(net, rng)
    ev = _grasps(net, dist, key, 5, 9)
    mask = np.ones((5, 9), bool)
    mask[1, 6:] = False
    mask[3, :2] = False
    dr = dist.sample(jax.random.fold_in(key, 1), 300)
    base = infer.predictive(net, dr, ev, QUERY, semantics=("paper", "trial"), mask=mask, chunk=128)
    same = {k: np.broadcast_to(np.asarray(v)[:, None], (300, 5) + v.shape[1:]) for k, v in dr.items()}
    per = infer.predictive(net, same, ev, QUERY, semantics=("paper", "trial"), mask=mask, chunk=128, per_trial=True)
    for s in ("paper", "trial"):
        np.testing.assert_allclose(per[s].mean, base[s].mean, rtol=0, atol=1e-6)
        np.testing.assert_allclose(per[s].ess, base[s].ess, rtol=1e-5)
        np.testing.assert_allclose(per[s].se, base[s].se, rtol=0, atol=1e-6)
    shifted = infer.predictive(net, dr, ev, QUERY, semantics="paper", mask=mask, chunk=128,
                               log_weights=np.full(300, 321.5))
    np.testing.assert_allclose(shifted.mean, base["paper"].mean, rtol=0, atol=1e-6)
    lw = rng.normal(size=(300, 5)) * 3.0
    lw[7] = -np.inf                                   # a draw of weight zero
    fused = infer.predictive(net, dr, ev, QUERY, semantics="paper", mask=mask, chunk=128, log_weights=lw)
    host = infer.predictive(net, dr, ev, QUERY, semantics="paper", mask=mask, chunk=128, log_weights=lw,
                            keep_draws=True)
    np.testing.assert_allclose(fused.mean, host.mean, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fused.se, host.se, rtol=0, atol=1e-6)
    assert np.all(host.weights[7] == 0)
    _, log_ev = infer.filter(net, dr, infer._weighting_evidence(net, ev, QUERY), QUERY, semantics="trial",
                             mask=mask, log_evidence=True)
    logw = log_ev + lw[..., None]
    w = np.exp(logw - logw.max(0))
    w /= w.sum(0)
    brute = np.einsum("ngt,ngtij->gtij", w, np.asarray(host.draws, np.float64))
    np.testing.assert_allclose(fused.mean, brute, rtol=0, atol=1e-6)


def _log_dir(x_log, a):
    """log Dirichlet density of every row (last axis), at the draw's log ``x_log``, float64."""
    return gammaln(a.sum(-1)) - gammaln(a).sum(-1) + ((a - 1) * x_log).sum(-1)


def test_the_log_ratio_is_the_mixture_density_ratio(rng, key):
    """Each draw's log weight is ``log p(tables | c) - log q_g(tables | c)`` of the grasp's
    mixture, recomputed here in float64 from every table's full Dirichlet density under the
    prior and under every component (no table or row left out): equal to the float32 kernel's
    rounding (~1e-4 for entries of tens of counts)."""
    net = _rig()
    dist = _new_subject(net, rng, components=4)
    ev = _grasps(net, dist, key, 4, 14)
    mask = np.ones((4, 14), bool)
    mask[2, 10:] = False
    mix = proposal.fit(dist, ev, QUERY, mask=mask)
    n = 64
    draws, comps, log_ratio = mix.sample(jax.random.fold_in(key, 2), n, with_components=True)
    assert log_ratio.shape == (n, 4) and np.all(np.isfinite(log_ratio))
    want = np.zeros((n, 4))
    for g in range(4):
        share = mix.log_share[g]
        for d in range(n):
            c = comps[d, g]
            lp = sum(_log_dir(np.log(np.asarray(draws[k][d, g], np.float64)), dist.concentration[k][c]).sum()
                     for k in net.names)
            lq = []
            for j in range(len(share)):
                lq.append(share[j] + sum(_log_dir(np.log(np.asarray(draws[k][d, g], np.float64)),
                                                  dist.concentration[k][c] + mix.counts[k][g, j]).sum()
                                         if k in mix.counts else
                                         _log_dir(np.log(np.asarray(draws[k][d, g], np.float64)),
                                                  dist.concentration[k][c]).sum() for k in net.names))
            want[d, g] = lp - logsumexp(lq)
    np.testing.assert_allclose(log_ratio, want, rtol=0, atol=2e-4)
    # the mixture is fitted: some component gives the grasp's counts to its rows
    assert all(np.abs(mix.counts["emg"][g]).sum() > 0 for g in range(4))
    assert np.allclose(np.exp(mix.log_share).sum(1), 1.0)


def test_fitted_draws_give_the_prior_draws_answer_with_more_effective_draws(rng, key):
    """The paper answers from 2,000 draws fitted to each grasp, weighed against a new subject's
    prior (components like a posterior's draws of ``mu, kappa``), agree with 30,000 of the
    prior's own draws within a few standard errors at every sample of every grasp -- the same
    posterior predictive -- and where the grasp has outgrown its prior (its last sample), the
    fitted draws keep more effective draws than as many of the prior's (measured: 1.2-6.4
    times a grasp, the median over the grasps 1.7-4.6, over four seeds of this setting). Components unlike each other are where
    the fitted draws gain nothing (docs/architecture.md)."""
    net = _rig()
    dist = _new_subject(net, rng, components=5, kappa=20.0, spread=300.0)
    ev = _grasps(net, dist, key, 6, 40)
    mask = np.ones((6, 40), bool)
    mask[4, 30:] = False
    fd, log_w = proposal.draws(dist, ev, QUERY, key=jax.random.fold_in(key, 3), n_draws=2000, mask=mask)
    fitted = infer.predictive(net, fd, ev, QUERY, semantics="paper", mask=mask, log_weights=log_w, per_trial=True)
    ref = infer.predictive(net, dist.sample(jax.random.fold_in(key, 4), 30_000), ev, QUERY, semantics="paper",
                           mask=mask, chunk=4096)
    few = infer.predictive(net, dist.sample(jax.random.fold_in(key, 5), 2000), ev, QUERY, semantics="paper",
                           mask=mask)
    se = np.sqrt(np.asarray(fitted.se, np.float64) ** 2 + np.asarray(ref.se, np.float64) ** 2)
    z = np.abs(np.asarray(fitted.mean, np.float64) - np.asarray(ref.mean, np.float64)) / np.maximum(se, 1e-6)
    assert z.max() < 5.0, z.max()
    last = np.array([np.flatnonzero(m)[-1] for m in mask])
    gain = fitted.ess[np.arange(6), last] / few.ess[np.arange(6), last]
    assert np.median(gain) > 1.5, gain
    assert np.all(np.isfinite(fitted.mean)) and np.allclose(np.asarray(fitted.mean).sum((-1, -2)), 1.0, atol=1e-5)


def test_bad_per_trial_draws_and_log_weights_are_named(rng, key):
    net = _rig()
    dist = _new_subject(net, rng)
    ev = _grasps(net, dist, key, 3, 5)
    dr = dist.sample(key, 10)
    with pytest.raises(ValueError, match="log_weights has shape"):
        infer.predictive(net, dr, ev, QUERY, semantics="paper", log_weights=np.zeros(9))
    with pytest.raises(ValueError, match="log_weights is nan"):
        infer.predictive(net, dr, ev, QUERY, semantics="paper", log_weights=np.r_[np.zeros(9), np.nan])
    with pytest.raises(ValueError, match="per_trial draws of table 'grip'"):
        infer.predictive(net, dr, ev, QUERY, semantics="paper", per_trial=True)
    same = {k: np.broadcast_to(np.asarray(v)[:, None], (10, 3) + v.shape[1:]) for k, v in dr.items()}
    with pytest.raises(ValueError, match="cannot be kept"):
        infer.predictive(net, same, ev, QUERY, semantics="paper", per_trial=True, keep_draws=True)
    with pytest.raises(ValueError, match="one batch axis"):
        infer.predictive(net, same, {k: v[None] for k, v in ev.items()}, QUERY, semantics="paper", per_trial=True)
    with pytest.raises(ValueError, match="log_weights has shape"):
        infer.predictive(net, same, ev, QUERY, semantics="paper", per_trial=True, log_weights=np.zeros(10))
    with pytest.raises(ValueError, match="n_draws must be >= 1"):
        proposal.draws(dist, ev, QUERY, key=key, n_draws=0)
    with pytest.raises(ValueError, match=r"\(grasps, time\)"):
        proposal.draws(dist, {k: v[None] for k, v in ev.items()}, QUERY, key=key, n_draws=4)


def test_the_pipeline_answers_a_new_subject_paper_semantics_from_fitted_draws(rng, key):
    """pipeline.answers with ``fitted_draws``: the paper answers are each grasp's own fitted
    draws (``fitted_draws`` of them weigh in, so the effective number is at most that), the
    trial answers and the draws returned for the bands are those of the run without it."""
    from hbm import pipeline

    net = _rig()
    dist = _new_subject(net, rng, components=4, kappa=20.0, spread=300.0)
    ev = _grasps(net, dist, key, 4, 20)
    mask = np.ones((4, 20), bool)
    mask[0, 14:] = False
    plain, d0 = pipeline.answers(net, dist, ev, QUERY, ("paper", "trial"), mask, key, 400, want_draws=True)
    fitted, d1 = pipeline.answers(net, dist, ev, QUERY, ("paper", "trial"), mask, key, 400, want_draws=True,
                                  fitted_draws=200)
    np.testing.assert_array_equal(fitted["trial"].mean, plain["trial"].mean)
    for n in net.names:
        np.testing.assert_array_equal(d0[n], d1[n])
    assert np.all(np.asarray(fitted["paper"].ess) <= 200 + 1e-3)
    assert not np.allclose(fitted["paper"].mean, plain["paper"].mean)
    se = np.sqrt(np.asarray(fitted["paper"].se, np.float64) ** 2 + np.asarray(plain["paper"].se, np.float64) ** 2)
    assert np.max(np.abs(np.asarray(fitted["paper"].mean) - np.asarray(plain["paper"].mean)) / np.maximum(se, 1e-6)) < 5


def test_fitted_answers_go_block_by_block_of_grasps(rng, key):
    """proposal.predictive answers the grasps ``block`` at a time (memory bounded whatever
    their number): block b's answers are those of its grasps alone on ``fold_in(key, b)``."""
    net = _rig()
    dist = _new_subject(net, rng, components=3, kappa=20.0, spread=300.0)
    ev = _grasps(net, dist, key, 5, 12)
    mask = np.ones((5, 12), bool)
    mask[4, 7:] = False
    k = jax.random.fold_in(key, 9)
    whole = proposal.predictive(dist, ev, QUERY, key=k, n_draws=200, mask=mask, block=2)
    assert whole.mean.shape == (5, 12, 3, 2) and whole.se.shape == whole.mean.shape and whole.ess.shape == (5, 12)
    first = proposal.predictive(dist, {n: e[:2] for n, e in ev.items()}, QUERY, key=k, n_draws=200, mask=mask[:2])
    last = proposal.predictive(dist, {n: e[4:] for n, e in ev.items()}, QUERY, key=jax.random.fold_in(k, 2),
                               n_draws=200, mask=mask[4:])
    np.testing.assert_array_equal(whole.mean[:2], first.mean)
    np.testing.assert_array_equal(whole.mean[4:], last.mean)
    np.testing.assert_array_equal(whole.se[4:], last.se)


def test_the_draws_and_their_ratio_agree_and_components_count_alike(rng, key):
    """The sampler and its log ratio belong together: the mean of ``p / q`` over a grasp's draws
    is 1 within its standard error (a draw from one mixture weighed as if from another would
    not be), a grasp with no valid sample included; and when the draws do not split evenly over
    the components, each draw of a component with one draw more weighs that much less, so the
    components count alike (here ``q = p``: the ratio is that correction alone)."""
    net = _rig()
    dist = _new_subject(net, rng, components=4, kappa=20.0, spread=300.0)
    ev = _grasps(net, dist, key, 3, 25)
    mask = np.ones((3, 25), bool)
    mask[1] = False                                       # no valid sample
    mix = proposal.fit(dist, ev, QUERY, mask=mask)
    _, log_ratio = mix.sample(jax.random.fold_in(key, 6), 20_000)
    r = np.exp(log_ratio)
    assert np.all(np.abs(r.mean(0) - 1.0) < 5 * r.std(0) / np.sqrt(len(r)) + 1e-9), r.mean(0)
    prior_only = proposal.Mixture(dist, {}, np.zeros((3, 1)))
    _, comps, ratio = prior_only.sample(key, 6, with_components=True)   # 6 draws over 4 components
    np.testing.assert_array_equal(comps[:, 0], [0, 1, 2, 3, 0, 1])
    np.testing.assert_allclose(ratio[:, 0], np.log(6 / (4 * np.array([2, 2, 1, 1, 2, 2]))), rtol=0, atol=1e-12)
    np.testing.assert_allclose(prior_only.sample(key, 8)[1], 0.0, atol=0)


def test_distinct_per_trial_draws_are_each_trials_own(rng, key):
    """Per-trial draws that differ from trial to trial: every trial's answers are those of its
    own draws alone (one call per trial), fused and mixed with their log weights."""
    net = _rig()
    dist = _new_subject(net, rng, components=2, kappa=20.0, spread=300.0)
    ev = _grasps(net, dist, key, 4, 10)
    mask = np.ones((4, 10), bool)
    mask[2, 6:] = False
    d, log_w = proposal.draws(dist, ev, QUERY, key=jax.random.fold_in(key, 7), n_draws=150, mask=mask)
    together = infer.predictive(net, d, ev, QUERY, semantics=("paper", "trial"), mask=mask, log_weights=log_w,
                                per_trial=True, chunk=64)
    for g in range(4):
        one = infer.predictive(net, {n: t[:, g] for n, t in d.items()}, {n: e[g:g + 1] for n, e in ev.items()},
                               QUERY, semantics=("paper", "trial"), mask=mask[g:g + 1], log_weights=log_w[:, g],
                               chunk=64)
        for s in ("paper", "trial"):
            np.testing.assert_allclose(together[s].mean[g], one[s].mean[0], rtol=0, atol=1e-6)
            np.testing.assert_allclose(together[s].se[g], one[s].se[0], rtol=0, atol=1e-6)
            np.testing.assert_allclose(together[s].ess[g], one[s].ess[0], rtol=1e-5)


def test_bad_blocks_and_shapes_of_fitted_answers_are_named(rng, key):
    net = _rig()
    dist = _new_subject(net, rng)
    ev = _grasps(net, dist, key, 3, 5)
    with pytest.raises(ValueError, match="block must be >= 1"):
        proposal.predictive(dist, ev, QUERY, key=key, n_draws=4, block=0)
    with pytest.raises(ValueError, match="no grasps"):
        proposal.predictive(dist, {n: e[:0] for n, e in ev.items()}, QUERY, key=key, n_draws=4)
    with pytest.raises(ValueError, match="do not broadcast"):
        proposal.predictive(dist, ev, QUERY, key=key, n_draws=4, mask=np.ones((2, 5), bool))
    with pytest.raises(ValueError, match="log_weights has shape"):
        infer.predictive(net, dist.sample(key, 10), ev, QUERY, semantics="paper", log_weights=np.zeros((10, 4)))


def test_fewer_draws_than_components_spread_over_all_of_them(rng):
    """A hierarchical posterior's components are its draws chain by chain: fewer draws than
    components take evenly spaced ones (every chain), not the first (one chain's); as many or
    more take each in turn."""
    net = _rig()
    dist = _new_subject(net, rng, components=8)
    key = jax.random.key(0)
    mark = {n: a.copy() for n, a in dist.concentration.items()}
    mark["grip"] = np.tile(np.array([[1e-3, 1e-3, 1e3]]), (8, 1))
    mark["grip"][4:] = [1e3, 1e-3, 1e-3]          # components 4..7 (the "second chain") favour pinch
    d = collapsed.DirichletTables(net, mark)
    few = np.asarray(d.sample(key, 4)["grip"])
    assert (few.argmax(-1) == 0).sum() == 2 and (few.argmax(-1) == 2).sum() == 2
    many = np.asarray(d.sample(key, 16)["grip"])
    np.testing.assert_array_equal(many.argmax(-1), np.tile([2, 2, 2, 2, 0, 0, 0, 0], 2))
