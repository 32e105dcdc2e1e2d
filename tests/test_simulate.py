import jax
import numpy as np
import pytest

from features import extract, simulate
from hbm import learn, networks, tables

EQ1 = networks.eq1()
POP = tables.random(EQ1, jax.random.key(0), concentration=1.0)


@pytest.mark.parametrize("persistence", [0.0, 0.9])
def test_features_of_rendered_demonstrations_give_back_the_levels(persistence):
    lv = simulate.simulate_levels(EQ1, POP, jax.random.key(1), subjects=("a", "b"), repetitions=1,
                                  n_samples=60, persistence=persistence)
    ds = simulate.render(lv, np.random.default_rng(0))
    fs, _ = extract.extract(ds)
    r = simulate.recovery(lv, fs)
    assert r["all"] >= 0.95, r
    for n in ("F1", "F2", "F3", "X"):
        assert r[n] >= 0.99, (n, r)


def test_every_feature_is_recovered_when_the_velocity_level_lasts():
    """Issue 10, item 4: recovery per feature, V included, >= 0.97 at the demo's rendering when
    the velocity level lasts (V | V[t-1], S, O, T with the demo's rows lifted: rho = 0.9, a level
    >= 0.33 s on average). With V flipping every 33 ms (the demo's independent samples) V is
    not recoverable from a 30 Hz camera, whatever the window: checked below as the contrast."""
    from hbm import evaluation

    net_v = networks.grasp_network(persistent=("V",))
    got = {}
    for rho in (0.9, 0.0):
        pop = simulate.default_population(net_v, persistence={"V": rho})
        sim = evaluation.simulate(jax.random.key(3), 2, 1, 90, network=net_v, population=pop)
        fs, _ = extract.extract(sim.dataset)
        got[rho] = simulate.recovery(sim.levels, fs)
    for n in ("F1", "F2", "F3", "X", "V"):
        assert got[0.9][n] >= 0.97, (n, got[0.9])
    assert got[0.0]["V"] < 0.9, got[0.0]  # the contrast: the level flips faster than it can be seen


def test_the_speed_window_spans_the_same_time_at_every_rate():
    from features import spec

    assert spec.speed_window(30.0) == 9  # the paper's window at its rate
    assert [spec.speed_window(r) for r in (10.0, 40.0, 100.0)] == [3, 13, 31]
    assert spec.speed_window(1.0) == 3  # at least polyorder + 1, odd
    assert spec.paper_features(100.0)["V"].smoothing == 31
    assert spec.paper_features(100.0, window=7)["V"].smoothing == 7
    assert spec.speed_window(25.0) == 9  # 7.5 rounds to 8, then up to odd
    for bad in (0.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="rate and seconds"):
            spec.speed_window(bad)


def test_persistence_keeps_the_tables_marginals():
    # 2 subjects x 32 design cells x 25 repetitions x 60 samples; kappa=inf: population tables.
    # P(F1 | P) estimated from all samples must match the table within 5 standard errors.
    lv = simulate.simulate_levels(EQ1, POP, jax.random.key(2), subjects=("a", "b"), repetitions=25,
                                  n_samples=60, kappa=np.inf, persistence=0.8)
    f1, p = lv["F1"].values, lv["P"].values
    for k in range(2):
        sel = f1[p == k]
        freq = np.bincount(sel, minlength=3) / sel.size
        true = np.asarray(POP["F1"])[k]
        n_eff = sel.size * (1 - 0.8) / (1 + 0.8)  # AR(1)-like autocorrelation shrinks the sample
        assert np.all(np.abs(freq - true) < 5 * np.sqrt(true * (1 - true) / n_eff) + 1e-3)
    runs = np.mean(f1[:, 1:] == f1[:, :-1])
    assert runs > 0.8  # and the signal really persists


def test_subject_tables_spread_and_reproducible():
    a = simulate.subject_tables(EQ1, POP, jax.random.key(3), ("s1", "s2"), kappa=20.0)
    b = simulate.subject_tables(EQ1, POP, jax.random.key(3), ("s1", "s2"), kappa=20.0)
    assert np.array_equal(a["s1"]["P"], b["s1"]["P"])
    assert not np.allclose(a["s1"]["P"], a["s2"]["P"])
    same = simulate.subject_tables(EQ1, POP, jax.random.key(3), ("s1",), kappa=np.inf)
    assert np.allclose(same["s1"]["P"], POP["P"])


def test_subject_tables_and_the_oracle_take_a_concentration_per_row():
    """kappa per table and row: a row at inf is the population's in every subject, the others
    scatter; hbm.collapsed.known uses the same concentrations; one kappa is the same as before."""
    from hbm import collapsed

    conc = tables.row_concentrations(EQ1, 20.0)
    conc["P"] = conc["P"].copy()
    conc["P"][0] = np.inf  # B = strong/sudden: every subject the population's P rows
    a = simulate.subject_tables(EQ1, POP, jax.random.key(3), ("s1", "s2"), kappa=conc)
    b = simulate.subject_tables(EQ1, POP, jax.random.key(3), ("s1", "s2"), kappa=20.0)
    assert np.allclose(a["s1"]["P"][0], POP["P"][0]) and np.allclose(a["s2"]["P"][0], POP["P"][0])
    assert not np.allclose(a["s1"]["P"][1], a["s2"]["P"][1])
    assert np.array_equal(a["s1"]["V"], b["s1"]["V"])  # the same key, the same draws elsewhere
    with pytest.raises(ValueError, match="table 'P' must be finite"):
        collapsed.known(EQ1, POP, conc)
    conc["P"][0] = 5.0
    k = collapsed.known(EQ1, POP, conc)
    np.testing.assert_allclose(k.concentration["P"][0, 0], np.maximum(5.0 * np.asarray(POP["P"][0]),
                                                                         simulate.CONCENTRATION_FLOOR))
    np.testing.assert_allclose(k.concentration["V"], collapsed.known(EQ1, POP, 20.0).concentration["V"])
    with pytest.raises(ValueError, match="tables .* missing"):
        simulate.draw_levels(EQ1, POP, jax.random.key(0), kappa={"P": 1.0})


def test_simulated_levels_learnable():
    lv = simulate.simulate_levels(EQ1, POP, jax.random.key(4), repetitions=2, n_samples=30)
    data = {n: lv[n].values.astype(np.int64) for n in EQ1.names}
    post = learn.conjugate(EQ1, data, "uniform")
    assert post.concentration["F1"].sum() == pytest.approx(lv.sizes["trial"] * 30 + 6)


def test_simulate_levels_on_any_network():
    from hbm.networks import Network, Variable

    net = Network((Variable("Z", ("a", "b"), "trial"), Variable("Y", ("u", "v", "w"), "sample", ("Z",))))
    lv = simulate.simulate_levels(net, tables.random(net, jax.random.key(0)), jax.random.key(1),
                                  subjects=("s1",), repetitions=5, n_samples=4, persistence=0.5)
    assert lv["Y"].shape == (5, 4) and lv["Z"].shape == (5,)


def test_the_levels_come_with_the_subject_tables_they_were_drawn_from():
    sim = simulate.paper_levels(EQ1, POP, jax.random.key(6), subjects=("a", "b"), repetitions=1, n_samples=5)
    k_sub, _ = jax.random.split(jax.random.key(6))
    replay = simulate.subject_tables(EQ1, POP, k_sub, ("a", "b"), 50.0)
    for s in ("a", "b"):
        for n in EQ1.names:
            np.testing.assert_array_equal(sim.subject_tables[s][n], replay[s][n])
    assert sim.levels.equals(simulate.simulate_levels(EQ1, POP, jax.random.key(6), subjects=("a", "b"),
                                                      repetitions=1, n_samples=5))


def test_a_simulation_whose_levels_last_keeps_its_generator_in_truth_json(tmp_path):
    """evaluation.simulate(lasting=...): the data come from Eq. 1 with V's own lag, subjects
    drawn at the lasting concentrations; the truth file keeps that network, its per-row kappa
    and the stationary tables (what the figures compare Eq. 1's learnt tables with), and reads
    back the same; a bad kappa row is named."""
    import json

    from hbm import evaluation

    sim = evaluation.simulate(jax.random.key(0), 2, 1, 30, lasting={"V": 0.9})
    gen = sim.truth["network"]
    assert gen.parents("V")[0] == "V[t-1]" and sim.network.name == "eq1"
    assert sim.truth["population"]["V"].shape == gen.table_shape("V")
    np.testing.assert_allclose(sim.truth["kappa"]["V"][:2], 500.0)  # kappa / (1 - rho) where a level lasts
    np.testing.assert_allclose(sim.truth["kappa"]["V"][2], 50.0)  # kappa at <start>
    runs = np.mean(sim.levels["V"].values[:, 1:] == sim.levels["V"].values[:, :-1])
    assert runs > 0.85  # the level lasts (rho = 0.9 plus the chance of drawing the same level)
    path = tmp_path / "truth.json"
    evaluation.save_simulation_truth(sim, path)
    back = evaluation.load_truth(path)
    assert back["network"].parents("V") == gen.parents("V")
    for n in gen.names:
        np.testing.assert_allclose(back["population"][n], sim.truth["population"][n], rtol=1e-6)
        np.testing.assert_allclose(back["kappa"][n], sim.truth["kappa"][n])
        np.testing.assert_allclose(back["stationary"][n], sim.population[n], rtol=1e-6)
    d = json.loads(path.read_text())
    d["kappa_rows"]["V"][0][0][0][0] = -1.0
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="kappa_rows of table 'V'"):
        evaluation.load_truth(path)
    with pytest.raises(ValueError, match="two models"):
        evaluation.simulate(jax.random.key(0), 2, 1, 30, persistence=0.5, lasting={"V": 0.9})
