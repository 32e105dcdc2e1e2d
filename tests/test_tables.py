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
