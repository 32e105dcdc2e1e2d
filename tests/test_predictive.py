"""The marginal likelihood along a grasp and the predictive over table draws, against brute force."""

import jax
import numpy as np
import pytest

from hbm import infer, networks, tables
from tests import oracle
from tests.conftest import x64


def _evidence(net, rng, n, t):
    ev = {v: rng.integers(0, net[v].card, (n, t)) for v in ("F1", "F2", "F3", "X", "V")}
    ev["O"] = rng.integers(0, net["O"].card, n)
    ev["T"] = rng.integers(0, net["T"].card, n)
    return ev


def _f64(t):
    """Float64 tables whose rows sum to 1 in float64 (pruned barren variables assume it)."""
    out = {}
    for k, v in t.items():
        a = np.asarray(v, np.float64)
        out[k] = a / a.sum(-1, keepdims=True)
    return out


def _row(ev, i):
    trial = {"O": int(ev["O"][i]), "T": int(ev["T"][i])}
    sample = {v: ev[v][i] for v in ("F1", "F2", "F3", "X", "V")}
    return trial, sample


def test_log_evidence_matches_brute_force(rng, key):
    net = networks.eq1()
    with x64():
        t = _f64(tables.random(net, key, 1.0))
        ev = _evidence(net, rng, 2, 4)
        mask = rng.random((2, 4)) > 0.3
        ans, log_ev = infer.filter(net, t, ev, ("B", "S"), semantics="trial", mask=mask, log_evidence=True)
        for i in range(2):
            trial, sample = _row(ev, i)
            want_a, want_e = oracle.filter_trial(net, t, trial, sample, ("B", "S"), mask=mask[i], evidence=True)
            np.testing.assert_allclose(np.asarray(ans[i]), want_a, atol=1e-10)
            np.testing.assert_allclose(np.asarray(log_ev[i]), np.log(want_e), rtol=1e-10)


def test_temper_only_for_trial_semantics(rng, key):
    """The paper's model has a likelihood (log_evidence, tests/test_infer.py) but its recursion is
    not tempered."""
    net = networks.eq1()
    ev = _evidence(net, rng, 2, 3)
    with pytest.raises(ValueError, match="trial"):
        infer.filter(net, tables.random(net, key), ev, ("B",), semantics="paper", log_evidence=True, temper=0.5)


def test_predictive_is_the_evidence_weighted_mixture(rng, key):
    """P(B, S | e) = sum_d p(e, B, S | tables_d) / sum_d p(e | tables_d), brute force per draw."""
    net = networks.eq1()
    n_draws = 3
    with x64():
        draws = _f64(tables.random(net, key, 1.0, n_draws=n_draws))
        ev = _evidence(net, rng, 2, 3)
        for chunk in (2, 512):  # a padded last chunk must not change anything
            pred = infer.predictive(net, draws, ev, ("B", "S"), semantics="trial", chunk=chunk)
            for i in range(2):
                trial, sample = _row(ev, i)
                # X is an uninformative leaf whose factor would cancel for table draws independent
                # across tables; the package leaves it out of the weights, so does the reference
                sample = {k: v for k, v in sample.items() if k != "X"}
                num, den = 0.0, 0.0
                for d in range(n_draws):
                    a, e = oracle.filter_trial(net, {k: v[d] for k, v in draws.items()}, trial, sample,
                                               ("B", "S"), evidence=True)
                    num = num + a * e[:, None, None]
                    den = den + e
                np.testing.assert_allclose(pred.mean[i], num / den[:, None, None], rtol=1e-9, atol=1e-12)


def test_dropping_the_uninformative_leaf_is_exact_when_its_table_is_shared(rng, key):
    """Draws differing only in the X table: every draw gives the same answer, so the predictive
    must equal it; weighting by X's likelihood would not change that, and dropping X is exact."""
    net = networks.eq1()
    with x64():
        base = _f64(tables.random(net, key, 1.0))
        xs = _f64(tables.random(net, jax.random.key(3), 1.0, n_draws=4))["X"]
        draws = {k: np.broadcast_to(v, (4,) + v.shape).copy() for k, v in base.items()}
        draws["X"] = xs
        ev = _evidence(net, rng, 2, 5)
        pred = infer.predictive(net, draws, ev, ("B", "S"))
        want = np.asarray(infer.filter(net, base, ev, ("B", "S"), semantics="trial"))
        np.testing.assert_allclose(pred.mean, want, atol=1e-10)
        # the X factor is what would make the weights unequal; without it they are equal
        np.testing.assert_allclose(pred.ess, 4.0, rtol=1e-9)


def test_predictive_paper_semantics_and_kept_draws(rng, key):
    net = networks.eq1()
    draws = tables.random(net, key, 1.0, n_draws=6)
    ev = _evidence(net, rng, 3, 4)
    mask = np.ones((3, 4), bool)
    mask[0, 1] = False
    both = infer.predictive(net, draws, ev, ("B",), semantics=("paper", "trial"), mask=mask, keep_draws=True)
    own = infer.predictive(net, draws, ev, ("B",), semantics="paper", mask=mask, keep_draws=True,
                           paper_weights="paper")
    weighting = infer._weighting_evidence(net, ev, ("B",))
    for sem, p, by in (("paper", both["paper"], "trial"), ("trial", both["trial"], "trial"), ("paper", own, "paper")):
        per_draw = infer.filter(net, draws, ev, ("B",), semantics=sem, mask=mask)
        _, log_ev = infer.filter(net, draws, weighting, ("B",), semantics=by, mask=mask, log_evidence=True)
        np.testing.assert_allclose(p.draws, np.asarray(per_draw), atol=1e-6)
        np.testing.assert_allclose(p.weights.sum(0), 1.0, atol=1e-6)
        # the draws weighted by the chosen model's likelihood of the grasp
        want = np.exp(log_ev - log_ev.max(0))
        np.testing.assert_allclose(p.weights, want / want.sum(0), atol=1e-6)
        mix = np.sum(p.weights[..., None] * p.draws, axis=0)
        np.testing.assert_allclose(p.mean, mix, atol=1e-5)
        lo, hi = p.interval(0.9)
        assert np.all(lo <= hi + 1e-12) and np.all(lo >= 0) and np.all(hi <= 1 + 1e-6)
    np.testing.assert_allclose(both["paper"].weights, both["trial"].weights)
    assert not np.allclose(own.weights, both["trial"].weights)  # the paper model's own likelihood
    with pytest.raises(ValueError, match="paper_weights"):
        infer.predictive(net, draws, ev, ("B",), semantics="paper", paper_weights="plate")
    with pytest.raises(ValueError, match="leading draw axis"):
        infer.predictive(net, tables.random(net, key), ev)
    with pytest.raises(ValueError, match="keep_draws"):
        infer.predictive(net, draws, ev, ("B",)).interval()


def test_weighted_interval_against_sorting():
    v = np.arange(10.0)[:, None]
    w = np.full((10,), 0.1)
    lo, hi = infer.weighted_interval(v, w, 0.7)  # inverse CDF at 0.15 and 0.85
    assert lo[0] == 1.0 and hi[0] == 8.0
    w = np.zeros(10)
    w[7] = 1.0
    lo, hi = infer.weighted_interval(v, w, 0.9)
    assert lo[0] == hi[0] == 7.0


def test_predictive_monte_carlo_error_matches_replicates():
    """``se`` estimates the spread of the estimate over independent sets of draws (checked
    against 40 replicates; the delta-method estimate is consistent, so 30% agreement)."""
    from hbm import learn
    from hbm.networks import Network, Variable

    net = Network((Variable("Z", ("a", "b", "c"), "trial"), Variable("Y", ("u", "v"), "sample", ("Z",))), "small")
    conc = {"Z": np.array([3.0, 2.0, 2.0]), "Y": np.array([[4.0, 2.0], [2.0, 4.0], [3.0, 3.0]])}
    post = learn.DirichletPosterior(net, conc, {n: np.ones_like(c) for n, c in conc.items()})
    ev = {"Y": np.array([[0, 0, 1, 0, 1, 0, 0, 0], [1, 1, 1, 0, 1, 1, 1, 1]], np.int32)}
    reps = [infer.predictive(net, post.sample(k, 200), ev, ("Z",)) for k in jax.random.split(jax.random.key(0), 40)]
    spread = np.std([r.mean for r in reps], axis=0, ddof=1)
    se = np.mean([r.se for r in reps], axis=0)
    assert se.shape == spread.shape and np.all(se > 0)
    ratio = se[..., -1, :] / spread[..., -1, :]
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio


def test_predictive_mean_and_se_are_the_weighted_formulas_for_any_chunking(rng, key):
    """The running sums over chunks (Chan's merge of the w^2-weighted moments, the reference
    rescaled as larger log weights arrive) give exactly the self-normalised mean and its
    delta-method se, sum w^2 (a - mean)^2 / (sum w)^2, from the filter's answers and log
    evidence; the first chunk's draws may all be impossible (weight zero)."""
    net = networks.eq1()
    n_draws = 7
    with x64():
        draws = _f64(tables.random(net, key, 1.0, n_draws=n_draws))
        ev = {k: v for k, v in _evidence(net, rng, 3, 6).items() if k != "X"}   # X: an uninformative leaf
        ev["F1"][:, 0] = 0
        f1 = draws["F1"].copy()
        f1[:3, ..., 0] = 0.0                     # draws 0-2 cannot produce F1 = 0: weight zero
        draws["F1"] = f1 / f1.sum(-1, keepdims=True)
        mask = rng.random((3, 6)) > 0.25
        for sem in ("trial", "paper"):
            a = np.asarray(infer.filter(net, draws, ev, ("B", "S"), semantics=sem, mask=mask, on_impossible="nan"))
            _, lw = infer.filter(net, draws, ev, ("B", "S"), semantics="trial", mask=mask, log_evidence=True,
                                 on_impossible="nan")
            lw = np.where(np.isnan(lw), -np.inf, np.asarray(lw))
            assert np.all(np.isneginf(lw[:3]))
            w = np.exp(lw - lw.max(0))
            w = (w / w.sum(0))[..., None, None]
            mean = np.sum(w * np.nan_to_num(a), axis=0)
            se = np.sqrt(np.sum(w**2 * (np.nan_to_num(a) - mean) ** 2, axis=0))
            for chunk in (1, 3, n_draws):
                for keep in (False, True):  # the fused path and the one that keeps every draw
                    pred = infer.predictive(net, draws, ev, ("B", "S"), semantics=sem, mask=mask, chunk=chunk,
                                            keep_draws=keep)
                    np.testing.assert_allclose(pred.mean, mean, rtol=1e-12, atol=1e-14, err_msg=f"{sem} {chunk}")
                    np.testing.assert_allclose(pred.se, se, rtol=1e-10, atol=1e-14, err_msg=f"{sem} {chunk}")


def test_predictive_weighted_formulas_on_a_network_unlike_eq1(rng, key):
    """The same check on another study's network: a grip label over a user, an unobserved phase
    with its own children, sample-level speed (nothing of Eq. 1's names or shapes)."""
    from hbm.networks import Network, Variable

    net = Network((
        Variable("grip", ("pinch", "power", "lateral"), "trial"),
        Variable("user", ("novice", "expert"), "trial", ("grip",)),
        Variable("phase", ("reach", "hold"), "sample", ("grip",)),
        Variable("flex", ("lo", "hi"), "sample", ("phase",)),
        Variable("emg", ("off", "on", "max"), "sample", ("phase", "user")),
        Variable("speed", ("slow", "fast"), "sample", ("grip",))), "flex-emg")
    n_draws, g, t = 9, 4, 7
    with x64():
        draws = _f64(tables.random(net, key, 1.0, n_draws=n_draws))
        ev = {n: rng.integers(0, net[n].card, (g, t)) for n in ("flex", "emg", "speed")}
        mask = rng.random((g, t)) > 0.25
        a, lw = infer.filter(net, draws, ev, ("grip",), semantics="trial", mask=mask, log_evidence=True)
        a, lw = np.asarray(a), np.asarray(lw)
        w = np.exp(lw - lw.max(0))
        w = (w / w.sum(0))[..., None]
        mean = np.sum(w * a, axis=0)
        se = np.sqrt(np.sum(w**2 * (a - mean) ** 2, axis=0))
        for chunk in (1, 4, n_draws):
            for keep in (False, True):
                pred = infer.predictive(net, draws, ev, ("grip",), mask=mask, chunk=chunk, keep_draws=keep)
                np.testing.assert_allclose(pred.mean, mean, rtol=1e-12, atol=1e-14, err_msg=str(chunk))
                np.testing.assert_allclose(pred.se, se, rtol=1e-10, atol=1e-14, err_msg=str(chunk))
