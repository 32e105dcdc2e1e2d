"""The collapsed predictive under Dirichlet tables against brute-force enumeration with exact
Dirichlet integrals (tests/oracle.py: dirichlet_trial)."""

import warnings

import jax
import numpy as np
import pytest
from hypothesis import given, strategies as st

from hbm import collapsed, networks
from hbm.networks import Network, Variable
from tests import oracle
from tests.helpers import small_dynamic_networks, small_networks


def _conc(net, rng, n_comp, scale=3.0, shared=()):
    out = {}
    for v in net.variables:
        shape = net.table_shape(v.name)
        a = rng.gamma(2.0, scale / 2.0, (n_comp,) + shape) + 0.2
        if v.name in shared:
            a[:] = a[:1]
        out[v.name] = a
    return out


def _eq1_evidence(net, rng, n, t, with_power=False):
    names = ("F1", "F2", "F3", "X", "V") + (("P",) if with_power else ())
    ev = {v: rng.integers(0, net[v].card, (n, t)) for v in names}
    ev["O"] = rng.integers(0, net["O"].card, n)
    ev["T"] = rng.integers(0, net["T"].card, n)
    return ev


def _reference(net, conc, ev, query, i, mask=None):
    comps = [{k: v[d] for k, v in conc.items()} for d in range(next(iter(conc.values())).shape[0])]
    trial = {k: int(v[i]) for k, v in ev.items() if net.plate(k) == "trial"}
    sample = {k: v[i] for k, v in ev.items() if net.plate(k) == "sample"}
    return oracle.dirichlet_trial(net, comps, trial, sample, query, None if mask is None else mask[i])


@pytest.mark.parametrize("n_comp", [1, 3])
def test_exact_without_latent_samples(rng, key, n_comp):
    """Power observed: every sample row is closed, so the answer is exact -- one evaluation per
    component, no Monte Carlo error."""
    net = networks.eq1()
    conc = _conc(net, rng, n_comp, shared=("X",))
    ev = _eq1_evidence(net, rng, 2, 4, with_power=True)
    mask = np.ones((2, 4), bool)
    mask[1, 0] = mask[1, 2] = False
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B", "S"), key=key, n_draws=7,
                                mask=mask)
    for i in range(2):
        np.testing.assert_allclose(pred.mean[i], _reference(net, conc, ev, ("B", "S"), i, mask), atol=2e-6)
    np.testing.assert_array_equal(pred.se, 0.0) if n_comp == 1 else None
    assert pred.mean.shape == (2, 4, 4, 2)


@pytest.mark.parametrize("method", ["particles", "importance"])
@pytest.mark.parametrize("n_comp", [1, 2])
def test_latent_power_converges_to_the_exact_answer(rng, key, n_comp, method):
    """Power latent: the open rows (P, F1..F3) are sampled -- by the particle filter, or by
    importance sampling (with two components: drawn from the pilot's allocation); the estimate
    after every sample is within a few of its own standard errors of the exact answer, and those
    errors are small with 20,000 draws."""
    net = networks.eq1()
    conc = _conc(net, rng, n_comp, shared=("X",))
    ev = _eq1_evidence(net, rng, 2, 3)
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B", "S"), key=key, n_draws=20000,
                                chunk=2000, method=method)
    for i in range(2):
        want = _reference(net, conc, ev, ("B", "S"), i)
        err = np.abs(pred.mean[i] - want)
        assert np.all(err <= 4.5 * pred.se[i] + 2e-4), (err.max(), pred.se[i].max())
        assert pred.se[i].max() < 0.01


@pytest.mark.parametrize("n_comp", [1, 2])
def test_resampling_when_asked_for_stays_exact_in_the_limit(rng, key, monkeypatch, n_comp):
    """Resampling is off by default (hbm.particles.RESAMPLE_BELOW); asked for at every sample
    whose effective number is below all the particles, it changes the answers (so it ran) and
    they stay within a few standard errors of the exact ones, as without it. A share outside
    [0, 1] is refused before any work."""
    from hbm import particles

    net = networks.eq1()
    conc = _conc(net, rng, n_comp, shared=("X",))
    ev = _eq1_evidence(net, rng, 2, 3)
    tabs = collapsed.DirichletTables(net, conc)
    calls = _spy_kernel(monkeypatch)
    monkeypatch.setattr(particles, "DTYPE", "float64")   # no rounding to mistake for resampling
    off = collapsed.predictive(tabs, ev, ("B", "S"), key=key, n_draws=20000)
    monkeypatch.setattr(particles, "RESAMPLE_BELOW", 1.0)
    on = collapsed.predictive(tabs, ev, ("B", "S"), key=key, n_draws=20000)
    assert [kw["below"] for _, kw in calls] == [0.0, 1.0]
    # the same random numbers up to the first resampling: a later difference is the resampling's
    np.testing.assert_array_equal(on.mean[:, 0], off.mean[:, 0])
    assert np.abs(on.mean[:, -1] - off.mean[:, -1]).max() > 1e-6
    for i in range(2):
        want = _reference(net, conc, ev, ("B", "S"), i)
        for pred in (on, off):
            err = np.abs(pred.mean[i] - want)
            assert np.all(err <= 4.5 * pred.se[i] + 2e-4), (err.max(), pred.se[i].max())
    monkeypatch.setattr(particles, "RESAMPLE_BELOW", 1.5)
    with pytest.raises(ValueError, match="RESAMPLE_BELOW"):
        collapsed.predictive(tabs, ev, ("B", "S"), key=key, n_draws=16)


def test_more_particles_than_a_filter_holds_run_as_passes_of_one_program(rng, key, monkeypatch):
    """Above PER_REPLICATE particles a filter, a run is several passes of the same compiled
    program, their filters pooled as replicates: 8x the particles call the program of the base
    budget and answer within a few of their (smaller, by ~sqrt(8)) errors of the exact answers
    (in float32: each pass's running shift is added back in float64)."""
    from hbm import particles

    net = networks.eq1()
    conc = _conc(net, rng, 2, shared=("X",))
    ev = _eq1_evidence(net, rng, 2, 3)
    tabs = collapsed.DirichletTables(net, conc)
    monkeypatch.setattr(particles, "PER_REPLICATE", 250)
    calls = _spy_kernel(monkeypatch)
    base = collapsed.predictive(tabs, ev, ("B", "S"), key=key, n_draws=2000)      # 8 filters of 250
    more = collapsed.predictive(tabs, ev, ("B", "S"), key=key, n_draws=16000)     # 8 passes of them
    assert len(calls) == 2 and calls[0] == calls[1]
    for i in range(2):
        want = _reference(net, conc, ev, ("B", "S"), i)
        err = np.abs(more.mean[i] - want)
        assert np.all(err <= 4.5 * more.se[i] + 2e-4), (err.max(), more.se[i].max())
    ratio = np.median(base.se[:, -1] / more.se[:, -1])
    assert 2.0 < ratio < 4.0, ratio
    assert np.all(more.ess[:, -1] > base.ess[:, -1])

@pytest.mark.parametrize("method,n_comp", [("particles", 1), ("particles", 3), ("importance", 1), ("importance", 3)])
def test_monte_carlo_error_matches_replicates(rng, method, n_comp):
    """The reported standard error is the spread of independent runs (the particle filter's from
    its replicates; importance sampling's by the delta method, allocated or not)."""
    net = networks.eq1()
    conc = _conc(net, rng, n_comp)
    ev = _eq1_evidence(net, rng, 2, 6)
    dt = collapsed.DirichletTables(net, conc)
    reps = [collapsed.predictive(dt, ev, ("B",), key=k, n_draws=300, method=method)
            for k in jax.random.split(jax.random.key(1), 30)]
    spread = np.std([r.mean for r in reps], axis=0, ddof=1)[..., -1, :]
    se = np.mean([r.se for r in reps], axis=0)[..., -1, :]
    ratio = se / spread
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


@pytest.mark.parametrize("method", ["particles", "importance"])
def test_a_study_unlike_eq1_hidden_trial_label_and_latent_state(rng, key, method):
    """Another network: a hidden trial label besides the query, a latent sample state with two
    observed children, and an observed sample variable whose parent is another observed one."""
    net = _other_network(jerk=True)
    conc = _conc(net, rng, 2)
    n, t = 2, 3
    ev = {v: rng.integers(0, net[v].card, (n, t)) for v in ("flex", "emg", "speed", "jerk")}
    p = collapsed.plan(net, ev, ("grip",))
    assert p.hyp == ("grip", "user") and set(p.closed) == {"speed", "jerk"}
    assert set(p.open) == {"phase", "flex", "emg"}
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("grip",), key=key, n_draws=20000,
                                chunk=2000, method=method)
    for i in range(n):
        want = _reference(net, conc, ev, ("grip",), i)
        err = np.abs(pred.mean[i] - want)
        assert np.all(err <= 4.5 * pred.se[i] + 2e-4), (err.max(), pred.se[i].max())


@given(small_networks(max_trial=3, max_sample=3, max_card=3), st.integers(0, 2 ** 31 - 1))
def test_exact_on_random_networks_with_every_sample_observed(net, seed):
    rng = np.random.default_rng(seed)
    trial = net.in_plate("trial")
    query = (trial[int(rng.integers(len(trial)))],)
    observed_trial = [n for n in trial if n not in query and rng.random() < 0.5]
    ev = {n: rng.integers(0, net[n].card, (2, 3)) for n in net.in_plate("sample")}
    ev.update({n: rng.integers(0, net[n].card, 2) for n in observed_trial})
    conc = _conc(net, rng, 2, shared=tuple(net.in_plate("sample")))  # leaves dropped: keep them shared
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, query, key=jax.random.key(seed), n_draws=4)
    for i in range(2):
        np.testing.assert_allclose(pred.mean[i], _reference(net, conc, ev, query, i), atol=3e-6)


@given(small_dynamic_networks(max_trial=2, max_sample=3, max_card=3), st.integers(0, 2 ** 31 - 1),
       st.booleans())
def test_dynamic_networks_with_every_sample_observed_are_exact(net, seed, cut):
    """A lagged parent of an observed variable is observed too (the variable one sample back):
    the rows are integrated exactly, also when the mask cuts grasps short."""
    rng = np.random.default_rng(seed)
    trial = net.in_plate("trial")
    query = (trial[int(rng.integers(len(trial)))],)
    ev = {n: rng.integers(0, net[n].card, (2, 4)) for n in net.in_plate("sample")}
    ev.update({n: rng.integers(0, net[n].card, 2) for n in trial if n not in query and rng.random() < 0.5})
    mask = np.arange(4)[None] < rng.integers(1, 5, (2, 1)) if cut else None
    conc = _conc(net, rng, 2, shared=tuple(net.in_plate("sample")))
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, query, key=jax.random.key(seed), n_draws=4,
                                mask=mask)
    np.testing.assert_array_equal(pred.se, 0.0)
    for i in range(2):
        want = _reference(net, conc, ev, query, i, mask)
        valid = slice(None) if mask is None else mask[i]
        np.testing.assert_allclose(pred.mean[i][valid], want[valid], atol=3e-6)


def test_a_gap_in_one_grasp_leaves_the_others_exact(rng, key):
    """A mask with a gap inside a grasp leaves that grasp's lag unobserved there: it alone gets
    weighted draws; the other grasps of the batch stay exact. Tiny concentrations (BDeu-like)
    whose draws underflow in float32 do not make a grasp impossible under every draw."""
    net = networks.eq1_dynamic()
    ev = _eq1_evidence(net, rng, 3, 5, with_power=True)
    mask = np.ones((3, 5), bool)
    mask[1, 2] = False  # a gap in grasp 1
    mask[2, 4] = False  # grasp 2 cut short: still exact
    conc = _conc(net, rng, 1)
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B", "S"), key=key, n_draws=50, mask=mask)
    assert pred.mean.shape == (3, 5, 4, 2)
    for i in (0, 2):
        np.testing.assert_array_equal(pred.se[i], 0.0)
        want = _reference(net, conc, ev, ("B", "S"), i, mask)
        np.testing.assert_allclose(pred.mean[i][mask[i]], want[mask[i]], atol=3e-6)
    assert pred.se[1, -1].max() > 0 and np.isfinite(pred.mean).all()
    tiny = {n: np.full_like(a, 0.006) for n, a in conc.items()}
    pred = collapsed.predictive(collapsed.DirichletTables(net, tiny), ev, ("B", "S"), key=key, n_draws=50, mask=mask)
    assert np.isfinite(pred.mean).all()


def test_sample_groups_split_what_shares_no_row_and_no_latent_link():
    net = networks.eq1().lasting(("V",))
    assert sorted(collapsed.sample_groups(net)) == [("P", "F1", "F2", "F3"), ("V",), ("X",)]
    assert sorted(collapsed.sample_groups(networks.eq1_dynamic())) == [("P", "F1", "F2", "F3"), ("V",), ("X",)]
    assert collapsed.sample_groups(networks.grasp_network(force_velocity=True)) == [("P", "F1", "F2", "F3", "V"),
                                                                                   ("X",)]


def _gap_network():
    """A second study's network: a grip and its outcome, a latent phase with an observed child,
    and a speed that lasts (its own lag), depending on the outcome."""
    return Network((Variable("grip", ("pinch", "power"), "trial"),
                    Variable("ok", ("no", "yes"), "trial", ("grip",)),
                    Variable("phase", ("reach", "hold"), "sample", ("grip", "ok")),
                    Variable("emg", ("off", "on", "max"), "sample", ("phase",)),
                    Variable("speed", ("slow", "fast"), "sample", ("speed[t-1]", "ok"))), name="gap_rig")


def test_a_gap_inside_a_grasp_is_exact_in_the_limit_with_the_lagged_part_factored_out(rng, key):
    """A gap in the mask leaves the lagged speed unobserved there. Of one component (a new
    subject under known concentrations: the oracle), the static part (phase, emg) is
    integrated as any static network and only the speed's own rows are drawn: within a few
    standard errors of the enumeration with the gap samples latent, with errors far below those
    of drawing every table (the older path)."""
    net = _gap_network()
    conc = _conc(net, rng, 1, scale=6.0)
    n, t = 3, 5
    ev = {"emg": rng.integers(0, 3, (n, t)), "speed": rng.integers(0, 2, (n, t))}
    ev["speed"][0] = [0, 0, 1, 1, 1]
    mask = np.ones((n, t), bool)
    mask[0, 2] = False        # a gap inside
    mask[1, 0] = False        # lost at the start
    mask[2, 1:3] = False      # a longer gap
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("grip", "ok"), key=key, n_draws=4000,
                                mask=mask)
    whole = collapsed.infer.predictive(net, collapsed.DirichletTables(net, conc).sample(key, 4000), ev,
                                       ("grip", "ok"), mask=mask)
    comps = [{k: v[0] for k, v in conc.items()}]
    for i in range(n):
        want = oracle.dirichlet_trial(net, comps, {}, {k: v[i] for k, v in ev.items()}, ("grip", "ok"), mask[i],
                                      gaps=True)
        err = np.abs(pred.mean[i] - want)
        assert np.all(err <= 4.5 * pred.se[i] + 2e-4), (i, err.max(), pred.se[i].max())
        assert np.abs(whole.mean[i] - want).max() <= 4.5 * whole.se[i].max() + 2e-4  # the older path agrees
    # the answer at a masked sample is the one after the last valid sample before it
    np.testing.assert_allclose(pred.mean[0, 2], pred.mean[0, 1], atol=1e-6)
    # a long grasp under concentrated rows (a new subject at a kappa of ~50): drawing only the
    # speed's rows leaves a smaller error than drawing every table (on the demo's gappy grasps
    # ~6x, docs/architecture.md)
    conc = {k: 25.0 * v / v.sum(-1, keepdims=True) * v.shape[-1] for k, v in conc.items()}
    n, t = 4, 60
    ev = {"emg": rng.integers(0, 3, (n, t)), "speed": np.repeat(rng.integers(0, 2, (n, t // 10)), 10, axis=1)}
    mask = np.ones((n, t), bool)
    mask[:, 20:23] = False
    tabs = collapsed.DirichletTables(net, conc)
    keys = jax.random.split(key, 6)
    runs = [collapsed.predictive(tabs, ev, ("grip", "ok"), key=k, n_draws=1000, mask=mask) for k in keys]
    fact = np.stack([r.mean[:, -1] for r in runs])
    whole = np.stack([collapsed.infer.predictive(net, tabs.sample(k, 1000), ev, ("grip", "ok"), mask=mask).mean[:, -1]
                      for k in keys])
    sd_f, sd_w = fact.std(0, ddof=1).max(), whole.std(0, ddof=1).max()   # the answers' spread over 6 keys
    assert sd_f < 0.5 * sd_w, (sd_f, sd_w)
    # and the reported error is the spread's size (the sd of 6 runs is itself good to ~30%)
    ratio = np.mean([r.se[:, -1] for r in runs], 0).sum() / fact.std(0, ddof=1).sum()
    assert 0.5 < ratio < 2.0, ratio


def test_dynamic_latent_chain_is_sampled_and_converges(rng, key):
    """P latent in eq1_dynamic: P[t-1] is not observed, so the tables are drawn and weighted
    (hbm.infer.predictive); within a few standard errors of the enumeration of every P sequence
    with exact Dirichlet integrals."""
    net = networks.eq1_dynamic()
    conc = _conc(net, rng, 1)
    ev = _eq1_evidence(net, rng, 2, 3)
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B", "S"), key=key, n_draws=20000,
                                chunk=4000)
    assert np.all(pred.se[..., -1, :, :] > 0)
    for i in range(2):
        want = _reference(net, conc, ev, ("B", "S"), i)
        err = np.abs(pred.mean[i] - want)
        assert np.all(err <= 4.5 * pred.se[i] + 2e-4), (err.max(), pred.se[i].max())


def test_rows_a_hypothesis_reads_early_are_drawn_although_the_grasp_rules_it_out(key):
    """A long grasp that rules a hypothesis out (its posterior underflows: zero proposal counts
    for its rows) still reads that hypothesis' rows at its first samples: they are drawn, not
    left as placeholders (found by review: P(B=b | x_1) was 0.346 against the exact 0.038)."""
    net = Network((Variable("B", ("a", "b"), "trial"),
                   Variable("L", ("l0", "l1"), "sample", ("B",)),
                   Variable("X", ("x0", "x1"), "sample", ("L",))), "rules-out")
    conc = {"B": np.array([[1.0, 1.0]]), "L": np.array([[[1.0, 50.0], [50.0, 1.0]]]),
            "X": np.array([[[50.0, 1.0], [1.0, 50.0]]])}
    ev = {"X": np.ones((1, 40), np.int64)}
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B",), key=key, n_draws=4000)
    want = oracle.dirichlet_trial(net, [{k: v[0] for k, v in conc.items()}], {}, {"X": ev["X"][0, :4]}, ("B",))
    err = np.abs(pred.mean[0, :4] - want)
    assert np.all(err <= 4.5 * pred.se[0, :4] + 2e-4), (pred.mean[0, :4], want)


def test_bad_tables_are_named(rng, key):
    net = networks.eq1()
    conc = _conc(net, rng, 1)
    bad = dict(conc, V=conc["V"][..., :1])
    with pytest.raises(ValueError, match="'V'"):
        collapsed.DirichletTables(net, bad)
    bad = dict(conc, F1=-conc["F1"])
    with pytest.raises(ValueError, match="'F1'.*finite"):
        collapsed.DirichletTables(net, bad)
    with pytest.raises(ValueError, match="no concentration for table 'B'"):
        collapsed.DirichletTables(net, {k: v for k, v in conc.items() if k != "B"})


def test_no_grasps_is_a_clear_error(rng, key):
    net = networks.eq1()
    ev = {k: v[:0] for k, v in _eq1_evidence(net, rng, 2, 3).items()}
    with pytest.raises(ValueError, match="no grasps"):
        collapsed.predictive(collapsed.DirichletTables(net, _conc(net, rng, 1)), ev, ("B", "S"), key=key)


def _kernel_inputs(rng, d=5, h=6, g=7, t=37):
    """Random inputs of the exact sums: tables with no hypothesis parent (C = 1), with a
    hypothesis map that is not the identity (C = 3 < H) and with one configuration per
    hypothesis; two padded components (weight zero) and one impossible hypothesis."""
    prior = np.log(rng.dirichlet(np.ones(h), size=(d, g))).transpose(0, 2, 1)
    prior[-2:] = -np.inf
    prior[:, 1] = -np.inf
    concs, closed, ks, hmaps = [], [], [], []
    for c, rows, k, hmap in ((1, 2, 3, (0,) * h), (3, 6, 2, tuple(i % 3 for i in range(h))),
                             (h, h * 2, 4, tuple(range(h)))):
        concs.append(rng.gamma(1.5, 1.0, (d, rows * k)) + 0.05)
        cell = rng.integers(0, rows * k, (c, g, t)).astype(np.int32)
        closed.append((cell, (cell // k).astype(np.int32), rng.integers(0, 30, (c, g, t)).astype(np.float64),
                       rng.integers(30, 60, (c, g, t)).astype(np.float64)))
        ks.append(k)
        hmaps.append(hmap)
    return prior, concs, closed, ks, hmaps


@pytest.mark.parametrize("block", [1, 4, 16])
def test_products_in_blocks_equal_sums_of_logs(rng, block):
    """The exact sum multiplies each block's factors and takes one log per block; the reference
    adds each sample's log factor. They agree to float64 rounding, the answers after the last
    computed sample hold, and a padded component or impossible hypothesis gives no NaN."""
    import jax.numpy as jnp

    prior, concs, closed, ks, hmaps = _kernel_inputs(rng)
    t = closed[0][0].shape[-1]
    steps = 30
    valid = rng.random((prior.shape[-1], t)) < 0.8
    valid[:, steps:] = False
    with jax.enable_x64(True):
        got = np.asarray(collapsed._exact_sum(
            jnp.asarray(prior), tuple(map(jnp.asarray, concs)), tuple(tuple(map(jnp.asarray, c)) for c in closed),
            jnp.asarray(valid), steps, ks=tuple(ks), hmaps=tuple(hmaps), block=block))
        want = np.asarray(collapsed._exact_sum_log(
            jnp.asarray(prior), tuple(map(jnp.asarray, concs)),
            tuple(tuple(map(jnp.asarray, c)) + (jnp.asarray(hm, jnp.int32),) for c, hm in zip(closed, hmaps)),
            jnp.asarray(valid), tuple(ks)))
    assert got.shape == want.shape == (prior.shape[1], prior.shape[2], t)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    assert not np.isnan(got).any() and np.isneginf(got[1]).all()
    fin = np.isfinite(want)
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-12, atol=1e-9)


def test_many_grasps_of_different_lengths_are_exact(rng, key):
    """More grasps than one call of the exact sum takes, each cut to its own length (one with a
    gap): the grasps go through sorted by length, each call stopping at its longest; every
    answer is the brute-force one, in the batch's order."""
    net = networks.eq1()
    n, t = collapsed.EXACT_GRASPS + 6, 20
    conc = _conc(net, rng, 3, shared=("X",))
    ev = _eq1_evidence(net, rng, n, t, with_power=True)
    length = rng.integers(1, t + 1, n)
    length[5] = t
    mask = np.arange(t)[None] < length[:, None]
    mask[5, 3:9] = False
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B", "S"), key=key, n_draws=3, mask=mask)
    for i in (0, 5, int(np.argmin(length)), int(np.argmax(length[6:])) + 6, n - 1):
        want = _reference(net, conc, ev, ("B", "S"), i, mask)
        np.testing.assert_allclose(pred.mean[i][mask[i]], want[mask[i]], atol=3e-6)
        np.testing.assert_allclose(pred.mean[i][length[i]:], np.broadcast_to(pred.mean[i][length[i] - 1],
                                                                              pred.mean[i][length[i]:].shape))


def test_blocks_shorten_for_small_concentrations_and_tiny_ones_sum_logs(rng, key):
    """The block of samples multiplied before a log shortens where concentrations are small, so
    the product cannot underflow; below ~1e-50 it is zero and the sums run in logs. The answers
    stay exact either way."""
    net = networks.eq1()
    ks = [net.table_shape(n)[-1] for n in ("F1", "F2", "F3", "X", "V", "P")]
    flat = [np.ones((2, int(np.prod(net.table_shape(n))))) for n in ("F1", "F2", "F3", "X", "V", "P")]
    assert collapsed._block(flat, ks, 100) == collapsed.EXACT_BLOCK
    small = [a * 1e-4 for a in flat]
    assert 1 <= collapsed._block(small, ks, 100) < collapsed.EXACT_BLOCK
    assert collapsed._block([a * 1e-60 for a in flat], ks, 100) == 0
    # at 1e-60 a row sticks to its first state (a change costs ~1e-60), so the grasps here keep
    # theirs, for the brute force's sake (it does not work in logs)
    ev = _eq1_evidence(net, rng, 2, 6, with_power=True)
    still = {n: np.repeat(e[:, :1], 6, axis=1) if net.plate(n) == "sample" else e for n, e in ev.items()}
    for scale, e in ((1e-4, ev), (1e-60, still)):
        conc = {n: a * scale if net.plate(n) == "sample" else a for n, a in _conc(net, rng, 2, shared=("X",)).items()}
        pred = collapsed.predictive(collapsed.DirichletTables(net, conc), e, ("B", "S"), key=key, n_draws=2)
        for i in range(2):
            np.testing.assert_allclose(pred.mean[i], _reference(net, conc, e, ("B", "S"), i), atol=3e-6)


def test_batches_of_several_axes_and_huge_concentrations(rng, key):
    """Evidence shaped (2, 3, T) is answered grasp by grasp as the brute force does (found by
    review: the exact path crashed on more than one batch axis). Concentrations so large that a
    sample's product of denominators would overflow (~1e62 a row) go through the sums in logs,
    and answer as concentrations of 1e40 do (both are the mean tables, to ~1e-40)."""
    net = networks.eq1()
    t = 9
    ev = {v: rng.integers(0, net[v].card, (2, 3, t)) for v in ("F1", "F2", "F3", "X", "V", "P")}
    ev["O"], ev["T"] = rng.integers(0, 2, (2, 3)), rng.integers(0, 2, (2, 3))
    mask = np.ones((2, 3, t), bool)
    mask[1, 2, 4:] = False
    conc = _conc(net, rng, 2, shared=("X",))
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B",), key=key, n_draws=2, mask=mask)
    assert pred.mean.shape == (2, 3, t, 4)
    for i, j in ((0, 0), (1, 2), (0, 2)):
        flat = {k: v[i:i + 1, j] for k, v in ev.items()}
        want = _reference(net, conc, flat, ("B",), 0, mask[i:i + 1, j])
        np.testing.assert_allclose(pred.mean[i, j][mask[i, j]], want[mask[i, j]], atol=3e-6)
    ks = [net.table_shape(n)[-1] for n in ("F1", "F2", "F3", "V", "P")]
    ones = [np.ones((1, int(np.prod(net.table_shape(n))))) for n in ("F1", "F2", "F3", "V", "P")]
    assert collapsed._block([a * 1e62 for a in ones], ks, t) == 0
    assert collapsed._block([a * 1e40 for a in ones], ks, t) == collapsed.EXACT_BLOCK
    base = _conc(net, rng, 1, shared=("X",))
    huge, big = ({n: a * s if net.plate(n) == "sample" else a for n, a in base.items()} for s in (1e62, 1e40))
    flat = {k: v[0] for k, v in ev.items()}
    a = collapsed.predictive(collapsed.DirichletTables(net, huge), flat, ("B", "S"), key=key, n_draws=1)
    b = collapsed.predictive(collapsed.DirichletTables(net, big), flat, ("B", "S"), key=key, n_draws=1)
    assert np.isfinite(a.mean).all()
    np.testing.assert_allclose(a.mean, b.mean, atol=1e-6)


def test_systematic_resampling_matches_a_search_of_the_cumulative_weights(rng):
    """The scatter-and-running-maximum resampler gives each position the ancestor a binary
    search of the cumulative weights gives, zero weights and single particles included."""
    from hbm import particles

    with jax.enable_x64(True):
        for n in [1, 2, 7, 33] * 20:
            w = rng.random((3, n)) ** rng.choice([1, 8])
            w[rng.random((3, n)) < 0.3] = 0.0
            w[:, 0] += 1e-12
            w /= w.sum(-1, keepdims=True)
            u = rng.random((3, 1))
            got = np.asarray(particles._systematic(jax.numpy.asarray(w), jax.numpy.asarray(u)))
            pos = (u + np.arange(n)) / n
            want = np.stack([np.minimum(np.searchsorted(np.cumsum(w[i]), pos[i], side="right"), n - 1)
                             for i in range(3)])
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("below", [0.0, 1.0])
def test_particle_answers_do_not_depend_on_the_chunking(rng, key, monkeypatch, below):
    """Grasp i's filter runs on its own key, so chunks of any size give the same answers (bit
    for bit in float64; in float32 to its rounding, which XLA's vector width changes with the
    chunk, and bit for bit for the same chunking); a gap in the mask leaves the estimate where
    it was. With resampling too: a sample at which no grasp of a chunk resamples skips the work
    for the chunk, which must not change any grasp's answer."""
    from hbm import particles

    monkeypatch.setattr(particles, "RESAMPLE_BELOW", below)

    net = networks.eq1()
    dt = collapsed.DirichletTables(net, _conc(net, rng, 3))
    ev = _eq1_evidence(net, rng, 5, 7)
    mask = np.ones((5, 7), bool)
    mask[2, 3] = False
    out = {}
    for dtype in ("float64", "float32"):
        monkeypatch.setattr(particles, "DTYPE", dtype)
        monkeypatch.setattr(particles, "PARTICLE_BUDGET", 1 << 18)
        big = collapsed.predictive(dt, ev, ("B", "S"), key=key, n_draws=64, mask=mask)
        again = collapsed.predictive(dt, ev, ("B", "S"), key=key, n_draws=64, mask=mask)
        monkeypatch.setattr(particles, "PARTICLE_BUDGET", 1)   # one grasp per call
        small = collapsed.predictive(dt, ev, ("B", "S"), key=key, n_draws=64, mask=mask)
        np.testing.assert_array_equal(big.mean, again.mean)
        np.testing.assert_array_equal(big.se, again.se)
        np.testing.assert_array_equal(big.mean[2, 3], big.mean[2, 2])
        np.testing.assert_array_equal(small.mean[2, 3], small.mean[2, 2])
        out[dtype] = big, small
    (big, small), (big32, small32) = out["float64"], out["float32"]
    np.testing.assert_array_equal(big.mean, small.mean)
    np.testing.assert_array_equal(big.se, small.se)
    # float32 rounding differs by chunk (~1e-7 here); 1e-5 is far below any Monte Carlo difference
    np.testing.assert_allclose(small32.mean, big32.mean, rtol=0, atol=1e-5)
    np.testing.assert_allclose(small32.se, big32.se, rtol=0, atol=1e-5)


def _spy_kernel(monkeypatch):
    """Record the arguments of every compiled particle filter built (its static layout)."""
    from hbm import particles

    calls, real = [], particles._kernel

    def spy(*args, **kw):
        calls.append((args, kw))
        return real(*args, **kw)

    monkeypatch.setattr(particles, "_kernel", spy)
    return calls


@pytest.mark.parametrize("scale,dtype", [(1e-110, "float64"), (1e-12, "float32"), (1e32, "float64"), (1e8, "float64")])
def test_particles_work_in_logs_where_a_product_of_factors_could_underflow(key, monkeypatch, scale, dtype):
    """Concentrations of 1e-110 (three open tables): the product of a sample's factors would
    underflow float64 and make a possible grasp 'impossible'; the filter switches to logs and
    stays within its error of the exact answer (found by review). float32 cannot hold 1e-110 (nor
    1e32 safely), so those run in float64; 1e-12 runs in float32 in logs (its products would
    underflow float32's 1e-30 threshold). Rows of ~1e8 fit float32, but a particle's entry
    (concentration + count) would drop every count added to it there: float64 (found by review)."""
    net = Network((Variable("B", ("a", "b"), "trial"), Variable("Z", ("p", "q"), "sample", ("B",)),
                   Variable("X1", ("0", "1", "2"), "sample", ("Z", "B")), Variable("X2", ("0", "1", "2"), "sample", ("Z",)),
                   Variable("X3", ("0", "1", "2"), "sample", ("Z",))), "tiny")
    rng = np.random.default_rng(9)
    conc = {n: a * (scale if net.plate(n) == "sample" else 1.0) for n, a in _conc(net, rng, 1).items()}
    ev = {"X1": np.array([[0, 0, 0]]), "X2": np.array([[1, 1, 1]]), "X3": np.array([[2, 2, 2]])}
    calls = _spy_kernel(monkeypatch)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B",), key=key, n_draws=4000)
    tiny = [w for w in caught if "open rows with concentrations below 1 in all: 'Z'" in str(w.message)]
    assert len(tiny) == (1 if scale < 1 else 0)
    (*_, logs, used), kw = calls[-1]
    assert (used, logs, kw["devices"]) == (dtype, scale < 1, None)
    if scale < 1:
        want = _reference(net, conc, ev, ("B",), 0)
    else:  # rows this concentrated are their means (the brute force's log-gamma differences cancel at 1e32)
        from hbm import infer

        mean = {n: (a / a.sum(-1, keepdims=True))[0] for n, a in conc.items()}
        want = np.asarray(infer.filter(net, mean, ev, ("B",), semantics="trial"))[0]
    assert np.all(np.isfinite(pred.mean))
    assert np.all(np.abs(pred.mean[0] - want) <= 4.5 * pred.se[0] + 2e-4)


def test_particles_carry_only_the_cells_and_rows_their_hypothesis_can_reach(rng, key, monkeypatch):
    """A particle carries its component's concentrations plus its counts at the cells and rows of
    the open tables that its hypothesis can reach in this grasp. Eq. 1 with P latent: under a
    hypothesis P's row is one (B, S and the grasp's O, T), so 2 cells and 1 row; each force
    table's rows are P's 2 values. A child whose rows also follow an observed sample variable
    (X | Z, W) reaches one row per (Z, W) seen. The answers equal brute force either way."""
    from hbm import particles

    calls = _spy_kernel(monkeypatch)
    net = networks.eq1()
    dt = collapsed.DirichletTables(net, _conc(net, rng, 2))
    ev = _eq1_evidence(net, rng, 3, 5)
    collapsed.predictive(dt, ev, ("B", "S"), key=key, n_draws=16)
    ks_open, sizes, row_sizes = calls[-1][0][:3]
    assert ks_open == (2, 3, 3, 3)                            # P, F1, F2, F3
    assert row_sizes == (1, 2, 2, 2) and sizes[0] == 2
    seen = [max(len(np.unique(ev[f][g])) for g in range(3)) for f in ("F1", "F2", "F3")]
    assert list(sizes[1:]) == [collapsed._bucket(2 * k) for k in seen]

    net = Network((Variable("B", ("a", "b"), "trial"), Variable("Z", ("p", "q"), "sample", ("B",)),
                   Variable("W", ("u", "v"), "sample"), Variable("X", ("0", "1", "2"), "sample", ("Z", "W"))), "zw")
    conc = _conc(net, rng, 2)     # two components: each particle's entries gathered from its own
    ev = {"W": np.array([[0, 1, 1, 0]]), "X": np.array([[2, 0, 1, 2]])}
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B",), key=key, n_draws=4000)
    ks_open, sizes, row_sizes = calls[-1][0][:3]
    assert ks_open == (2, 3)                                  # Z's table and X's
    assert row_sizes == (1, 4)                                # X's rows follow (Z, W): 2 x 2 seen
    assert sizes == (2, collapsed._bucket(6))                 # X's cells: (Z, W, X) of 2 x 3 seen
    want = _reference(net, conc, ev, ("B",), 0)
    assert np.all(np.abs(pred.mean[0] - want) <= 4.5 * pred.se[0] + 2e-4)
    # the local entries' global indices, padded with the first (a particle never reads them)
    np.testing.assert_array_equal(particles._entries([np.array([3, 7]), np.array([5])], 1, 2, 3),
                                  [[[3, 7, 3], [5, 5, 5]]])


@pytest.mark.parametrize("method,allocate", [("importance", True), ("importance", False), ("particles", True)])
def test_every_component_is_used_when_the_budget_allows(rng, key, method, allocate):
    """A grasp with no valid sample gets the prior averaged over all the components -- the
    importance path used to drop one of three at 500 draws (found by review)."""
    net = networks.eq1()
    conc = _conc(net, rng, 3)
    ev = _eq1_evidence(net, rng, 2, 4)
    mask = np.ones((2, 4), bool)
    mask[1] = False
    pred = collapsed.predictive(collapsed.DirichletTables(net, conc), ev, ("B",), key=key, n_draws=500, mask=mask,
                                method=method, allocate=allocate)
    want = _reference(net, conc, ev, ("B",), 1, mask)
    np.testing.assert_allclose(pred.mean[1], want, atol=4.5 * float(pred.se[1].max()) + 2e-4)


def test_importance_sampling_needs_two_evaluations_for_its_error(rng, key):
    net = networks.eq1()
    dt = collapsed.DirichletTables(net, _conc(net, rng, 1))
    with pytest.raises(ValueError, match="n_draws >= 2"):
        collapsed.predictive(dt, _eq1_evidence(net, rng, 1, 3), ("B",), key=key, n_draws=1, method="importance")
    assert collapsed.predictive(dt, _eq1_evidence(net, rng, 1, 3), ("B",), key=key, n_draws=1).se.shape == (1, 3, 4)


def test_an_impossible_grasp_is_named_by_its_batch_index():
    """Evidence of probability zero under every table draw is a clear error naming the grasp by
    its index in the batch (not in the flattened batch) and the sample (found by review)."""
    sb = np.ones((6, 4))
    sb[5, 2] = 0.0
    acc = [np.ones((6, 4, 2)), sb, np.ones((6, 4, 2)), np.ones((6, 4, 2)), np.ones((6, 4)),
           np.zeros((6, 4, 2)), np.zeros((6, 4, 2)), np.zeros((6, 4))]
    with pytest.raises(ValueError, match=r"index \(1, 2, 2\)"):
        collapsed._finish(acc, 10, (2, 3))
    with pytest.raises(ValueError, match=r"index \(2,\)"):
        collapsed._finish([x[5:] for x in acc], 10, ())


def _other_network(jerk: bool = False):
    """A second study's network: a hidden trial label besides the query, a latent sample state
    with two observed children, an observed sample variable (and with ``jerk``, one whose
    parent is another observed one)."""
    return Network((
        Variable("grip", ("pinch", "power", "lateral"), "trial"),
        Variable("user", ("novice", "expert"), "trial", ("grip",)),
        Variable("phase", ("reach", "hold"), "sample", ("grip",)),
        Variable("flex", ("lo", "hi"), "sample", ("phase",)),
        Variable("emg", ("off", "on", "max"), "sample", ("phase", "user")),
        Variable("speed", ("slow", "fast"), "sample", ("grip",)),
    ) + ((Variable("jerk", ("lo", "hi"), "sample", ("speed", "user")),) if jerk else ()), "other")


def test_marginal_errors_match_replicates(rng):
    """The particle filter's error of each query variable's marginal (not a function of its
    cells' errors) is the spread of independent runs of that marginal."""
    net = networks.eq1()
    dt = collapsed.DirichletTables(net, _conc(net, rng, 2))
    ev = _eq1_evidence(net, rng, 2, 6)
    reps = [collapsed.predictive(dt, ev, ("B", "S"), key=k, n_draws=300)
            for k in jax.random.split(jax.random.key(2), 30)]
    for j, axis in ((0, -1), (1, -2)):  # B's marginal sums S out, S's sums B out
        spread = np.std([r.mean.sum(axis) for r in reps], axis=0, ddof=1)[:, -1]
        se = np.mean([r.marginal_se[j] for r in reps], axis=0)[:, -1]
        ratio = se / spread
        assert np.all((ratio > 0.6) & (ratio < 1.6)), (j, ratio)
    one = collapsed.predictive(dt, ev, ("B",), key=jax.random.key(3), n_draws=300)
    np.testing.assert_allclose(one.marginal_se[0], one.se, rtol=1e-5, atol=1e-7)   # one variable: its cells


def test_an_adaptive_budget_reruns_the_grasps_above_its_target_and_only_them(rng):
    """``target_se`` on a network unlike Eq. 1: grasps at or below the target keep the first
    run's answers bit for bit; the others rerun with 4x, 16x ... the draws until they are below it
    (or the ceiling), and their answers at the last valid sample -- what the rule reads -- are
    within their error of brute force. (Earlier samples' errors are not what the rule controls:
    from 8 replicates at a few hundred particles one of ~40 was 5 of its se off.)"""
    net = _other_network()
    dt = collapsed.DirichletTables(net, _conc(net, rng, 2))
    n, t = 8, 5
    ev = {v: rng.integers(0, net[v].card, (n, t)) for v in ("flex", "emg", "speed")}
    mask = np.ones((n, t), bool)
    mask[1, 3:] = False   # a shorter grasp: its error is read at its last valid sample
    key = jax.random.key(4)
    fixed = collapsed.predictive(dt, ev, ("grip",), key=key, n_draws=100, mask=mask)
    assert fixed.budget is None
    last = np.array([4, 2] + [4] * (n - 2))
    first = collapsed.worst_se(fixed, 1, last)
    target = float(np.sort(first)[n // 2])           # half of the grasps above it
    with warnings.catch_warnings():
        warnings.simplefilter("error", collapsed.BudgetWarning)
        got = collapsed.predictive(dt, ev, ("grip",), key=key, n_draws=100, mask=mask, target_se=target,
                                   max_draws=100 * 4 ** 4)
    kept = first <= target
    assert kept.sum() == n // 2 + 1 and np.all(got.budget[kept] == 100) and np.all(got.budget[~kept] >= 400)
    np.testing.assert_array_equal(got.mean[kept], fixed.mean[kept])
    np.testing.assert_array_equal(got.se[kept], fixed.se[kept])
    assert np.all(collapsed.worst_se(got, 1, last) <= target)
    for i in np.flatnonzero(~kept):
        want = _reference(net, dt.concentration, ev, ("grip",), i, mask)
        err = np.abs(got.mean[i] - want)[last[i]]
        assert np.all(err <= 4.5 * got.se[i][last[i]] + 2e-4), (i, err.max())


def test_an_adaptive_budget_warns_at_its_ceiling_and_costs_nothing_where_the_answer_is_exact(rng, key):
    net = networks.eq1()
    dt = collapsed.DirichletTables(net, _conc(net, rng, 1))
    ev = _eq1_evidence(net, rng, 3, 4)
    fixed = collapsed.predictive(dt, ev, ("B",), key=key, n_draws=50)
    with pytest.warns(collapsed.BudgetWarning, match=r"3 of 3 grasps .* above target_se=1e-09 at 50 draws"):
        got = collapsed.predictive(dt, ev, ("B",), key=key, n_draws=50, target_se=1e-9, max_draws=199)
    np.testing.assert_array_equal(got.mean, fixed.mean)
    np.testing.assert_array_equal(got.budget, 50)
    # reran twice (200, 800), still above the target: warned at the last budget, answers moved
    with pytest.warns(collapsed.BudgetWarning, match=r"3 of 3 grasps .* at 800 draws, .* max_draws=800"):
        got = collapsed.predictive(dt, ev, ("B",), key=key, n_draws=50, target_se=1e-9, max_draws=800)
    np.testing.assert_array_equal(got.budget, 800)
    assert not np.array_equal(got.mean, fixed.mean) and got.se[:, -1].max() < fixed.se[:, -1].max()
    exact = _eq1_evidence(net, rng, 3, 4, with_power=True)        # P observed: no Monte Carlo error
    with warnings.catch_warnings():
        warnings.simplefilter("error", collapsed.BudgetWarning)
        got = collapsed.predictive(dt, exact, ("B",), key=key, n_draws=50, target_se=1e-9)
    np.testing.assert_array_equal(got.budget, 50)
    for bad, msg in (({"target_se": 0.0}, "target_se must be a positive number"),
                     ({"target_se": float("nan")}, "target_se must be a positive number"),
                     ({"target_se": "small"}, "target_se must be a positive number"),
                     ({"max_draws": 100}, "max_draws bounds an adaptive budget: give target_se too"),
                     ({"target_se": 0.01, "max_draws": 10}, r"max_draws \(10\) is below n_draws \(50\)")):
        with pytest.raises(ValueError, match=msg):
            collapsed.predictive(dt, ev, ("B",), key=key, n_draws=50, **bad)
