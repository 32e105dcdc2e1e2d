import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hbm import networks, tables as tbl

EQ1 = networks.eq1()


def test_uniform_and_random_rows_sum_to_one(key):
    for t in (tbl.uniform(EQ1), tbl.random(EQ1, key), tbl.random(EQ1, key, concentration=0.01)):
        assert tbl.validate(EQ1, t) is None
        for n in EQ1.names:
            assert t[n].shape == EQ1.table_shape(n)
    d = tbl.random(EQ1, key, n_draws=5)
    assert tbl.validate(EQ1, d) == 5
    assert d["P"].shape == (5, 4, 2, 2, 2, 2)


def test_random_is_reproducible_from_its_key(key):
    a, b = tbl.random(EQ1, key), tbl.random(EQ1, key)
    c = tbl.random(EQ1, jax.random.split(key)[0])
    assert all(np.array_equal(a[n], b[n]) for n in EQ1.names)
    assert not np.array_equal(a["P"], c["P"])


def test_validate_names_variable_and_row():
    t = {n: np.asarray(a) for n, a in tbl.uniform(EQ1).items()}
    t["T"] = t["T"].copy()
    t["T"][2, 1] = [0.7, 0.7]
    with pytest.raises(ValueError, match=r"table 'T': row \[B=strong_sustained, O=rubik_cube\] sums to 1.39"):
        tbl.validate(EQ1, t)
    t["T"][2, 1] = [1.5, -0.5]
    with pytest.raises(ValueError, match="table 'T': negative entry"):
        tbl.validate(EQ1, t)
    t["T"] = np.ones(EQ1.table_shape("T"), dtype=np.int64)
    with pytest.raises(TypeError, match="table 'T': dtype int64"):
        tbl.validate(EQ1, t)


def test_to_xarray_labels_axes(key):
    xs = tbl.to_xarray(EQ1, tbl.random(EQ1, key))
    p = xs["P"]
    assert p.dims == ("B", "S", "O", "T", "P")
    assert list(p.coords["P"].values) == ["light", "strong"]
    np.testing.assert_allclose(p.sum("P"), 1, atol=1e-6)
    d = tbl.to_xarray(EQ1, tbl.random(EQ1, key, n_draws=2))
    assert d["B"].dims == ("draw", "B")


def test_from_arrays_validates():
    arrays = {n: np.asarray(a).tolist() for n, a in tbl.uniform(EQ1).items()}
    assert tbl.from_arrays(EQ1, arrays)["B"].shape == (4,)
    del arrays["X"]
    with pytest.raises(ValueError, match="lack variables \\['X'\\]"):
        tbl.from_arrays(EQ1, arrays)


def test_dirichlet_rows_are_jax_s_own_draws_from_one_compiled_sampler():
    """Padding the draws to a power of two changes no number: the key's stream is a prefix."""
    from hbm.tables import _loggamma, dirichlet_rows

    key = jax.random.key(7)
    a = np.random.default_rng(3).gamma(1.0, 1.0, (5, 2, 3)) + 0.01
    want = jax.nn.softmax(jax.random.loggamma(key, jnp.asarray(a, jnp.float32), dtype=jnp.float32), axis=-1)
    np.testing.assert_array_equal(dirichlet_rows(key, a), want)
    big = np.random.default_rng(4).gamma(1.0, 1.0, (7000, 3)) + 0.01   # past the smallest padded length
    want = jax.nn.softmax(jax.random.loggamma(key, jnp.asarray(big, jnp.float32), dtype=jnp.float32), axis=-1)
    np.testing.assert_array_equal(dirichlet_rows(key, big), want)
    before = _loggamma._cache_size()
    for shape in [(9, 3), (3, 4, 2), (16, 5), (100, 4, 2)]:  # every small table: the one padded program
        dirichlet_rows(key, np.ones(shape))
    assert _loggamma._cache_size() == before
    with pytest.raises(ValueError, match="last axis"):
        dirichlet_rows(key, 1.0)


def _rig_network():
    """A second study's network, unlike Eq. 1: a grip type, a user, a latent phase and a speed."""
    from hbm.networks import Network, Variable

    return Network((Variable("grip", ("pinch", "power", "lateral"), "trial"),
                    Variable("user", ("novice", "expert"), "trial", ("grip",)),
                    Variable("phase", ("reach", "hold"), "sample", ("grip",)),
                    Variable("speed", ("slow", "medium", "fast"), "sample", ("user", "phase"))), name="rig")


def test_lasting_gives_the_named_variables_their_own_lag():
    net = _rig_network()
    dyn = net.lasting(("speed",))
    assert dyn.parents("speed") == ("speed[t-1]", "user", "phase") and dyn.parents("phase") == ("grip",)
    assert dyn.lasting(("speed",)).parents("speed") == dyn.parents("speed")  # kept, not doubled
    assert dyn.without_lags().parents("speed") == net.parents("speed")
    for bad in (("grip",), ("nope",)):
        with pytest.raises(ValueError, match="not sample-level variables"):
            net.lasting(bad)


def test_row_concentrations_broadcast_per_table_and_name_what_is_wrong():
    net = _rig_network()
    c = tbl.row_concentrations(net, 20.0)
    assert {n: a.shape for n, a in c.items()} == {"grip": (), "user": (3,), "phase": (3,), "speed": (2, 2)}
    assert all((a == 20.0).all() for a in c.values())
    c = tbl.row_concentrations(net, {"grip": 1.0, "user": [1.0, 2.0, 3.0], "phase": np.inf, "speed": 5.0})
    assert c["user"].tolist() == [1.0, 2.0, 3.0] and np.isinf(c["phase"]).all()
    with pytest.raises(ValueError, match=r"tables \['speed'\] missing"):
        tbl.row_concentrations(net, {"grip": 1.0, "user": 1.0, "phase": 1.0})
    with pytest.raises(ValueError, match="table 'user'.*does not broadcast"):
        tbl.row_concentrations(net, {"grip": 1.0, "user": [1.0, 2.0], "phase": 1.0, "speed": 1.0})
    with pytest.raises(ValueError, match="table 'speed'.*> 0"):
        tbl.row_concentrations(net, {"grip": 1.0, "user": 1.0, "phase": 1.0, "speed": [[1.0, 0.0], [1.0, 1.0]]})


def test_lasting_rows_scatter_the_subjects_stationary_marginals_as_the_static_rows_do():
    """Subjects' lifted rows drawn at ``lasting_concentrations`` (kappa / (1 - rho) where a level
    lasts, kappa at <start>) have stationary marginals of a two-state variable that scatter as
    the static rows drawn at kappa do; drawn at kappa itself they would scatter far more."""
    from hbm.networks import Network, Variable

    net = Network((Variable("grip", ("pinch", "power", "lateral"), "trial"),
                   Variable("speed", ("slow", "fast"), "sample", ("grip",))), name="rig2")
    dyn = net.lasting(("speed",))
    static = {"grip": np.full(3, 1 / 3), "speed": np.array([[0.5, 0.5], [0.2, 0.8], [0.9, 0.1]])}
    rho, kappa, n = 0.9, 50.0, 4000
    pop = {k: np.asarray(v, np.float64) for k, v in tbl.lift(dyn, static, {"speed": rho}).items()}
    conc = tbl.lasting_concentrations(dyn, kappa, {"speed": rho})
    assert np.allclose(conc["speed"][:2], kappa / (1 - rho)) and np.allclose(conc["speed"][2], kappa)
    assert np.allclose(conc["grip"], kappa)
    rng = np.random.default_rng(0)

    def stationary_sd(k_rows):  # of P(fast) at each grip, over n subjects
        a = k_rows[..., None] * pop["speed"]  # (prev 3, grip 3, 2)
        rows = np.stack([[[rng.dirichlet(a[j, g]) for j in range(2)] for g in range(3)] for _ in range(n)])
        stay_slow, stay_fast = rows[:, :, 0, 0], rows[:, :, 1, 1]  # (n, grip)
        return np.std((1 - stay_slow) / ((1 - stay_slow) + (1 - stay_fast)), axis=0)

    want = np.std(np.stack([[rng.dirichlet(kappa * r)[1] for r in static["speed"]] for _ in range(n)]), axis=0)
    got = stationary_sd(conc["speed"])
    assert np.all(np.abs(got - want) < 0.1 * want), (got, want)  # the sd of an sd at n = 4000: ~1%
    assert np.all(stationary_sd(np.full(conc["speed"].shape, kappa)) > 2 * want)  # the flaw this avoids
    with pytest.raises(ValueError, match="no lag of themselves"):
        tbl.lasting_concentrations(dyn, kappa, {"grip": 0.5})
