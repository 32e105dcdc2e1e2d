"""hbm.special's log-gamma and digamma against scipy's, over the positive arguments the
collapsed hierarchical likelihood meets (concentrations from ~1e-30 to ~1e8, plus counts)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hbm import special

scipy_special = pytest.importorskip("scipy.special")


def _grid():
    return np.concatenate([np.logspace(-30, 12, 40001), np.linspace(0.5, 20.0, 20001), np.arange(1.0, 200.0),
                           [7.999999999, 8.0, 8.000000001]])


def test_lgamma_matches_scipy_in_float64():
    x = _grid()
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(special.lgamma)(jnp.asarray(x)))
    want = scipy_special.gammaln(x)
    err = np.abs(got - want) / np.maximum(np.abs(want), 1.0)
    assert err.max() < 1e-14, err.max()            # measured 6.0e-15 (XLA's lgamma: 3.6e-15)
    assert err[x >= 8].max() < 2e-15               # no shift: 5.5e-16 (XLA's: 8.5e-16)
    # integers: log((n - 1)!) exactly where float64 can say it
    n = np.arange(1, 30)
    with jax.enable_x64(True):
        fact = np.asarray(special.lgamma(jnp.asarray(n, jnp.float64)))
    np.testing.assert_allclose(fact, [np.log(float(np.prod(np.arange(1, k, dtype=np.float64)))) for k in n],
                               rtol=2e-15, atol=2e-14)


def test_digamma_is_the_gradient_and_matches_scipy():
    x = _grid()
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(special.digamma)(jnp.asarray(x)))
        grad = np.asarray(jax.jit(jax.vmap(jax.grad(special.lgamma)))(jnp.asarray(x)))
    want = scipy_special.digamma(x)
    assert (np.abs(got - want) / np.maximum(np.abs(want), 1.0)).max() < 4e-15   # measured 1.2e-15 (XLA: 1.7e-15)
    np.testing.assert_array_equal(grad, got)


def test_edges_and_float32():
    with jax.enable_x64(True):
        v = np.asarray(special.lgamma(jnp.asarray([0.0, np.inf, 1e300])))
        d = np.asarray(special.digamma(jnp.asarray([0.0, np.inf])))
    assert v[0] == np.inf and v[1] == np.inf and np.isclose(v[2], scipy_special.gammaln(1e300), rtol=1e-15)
    assert d[0] == -np.inf and d[1] == np.inf
    x = np.logspace(-6, 6, 2001).astype(np.float32)
    got = np.asarray(special.lgamma(jnp.asarray(x)))
    assert got.dtype == np.float32
    want = scipy_special.gammaln(x.astype(np.float64))
    assert (np.abs(got - want) / np.maximum(np.abs(want), 1.0)).max() < 5e-6
