"""Log-gamma and digamma for positive arguments, in operations XLA vectorises.

The collapsed hierarchical likelihood (:mod:`hbm.model`) is a sum of ``lgamma(kappa mu + n) -
lgamma(kappa mu)`` terms, and NUTS evaluates it and its gradient (digamma) at every leapfrog
step. XLA's ``lgamma`` and ``digamma`` on the CPU cost ~27 ns an element in float64, 15 times a
``log``; NUTS on the flex-glove study's four hierarchical fits spent ~9 of its ~23 s of sampling
in them (docs/benchmarks.md). Here both are a Stirling series after shifting the argument to at
least 8 with the recurrence ``lgamma(x) = lgamma(x + 8) - log(x (x + 1) ... (x + 7))``: a few
logs, one division and polynomials, 2.8x faster than XLA's ``lgamma`` and 5x its gradient.

Accuracy (float64, against ``scipy.special`` on 6e4 arguments from 1e-30 to 1e12,
tests/test_special.py): log-gamma within 6.0e-15 of ``max(|lgamma(x)|, 1)`` (XLA's: 3.6e-15; the
shift's cancellation near x = 1 and 2), 5.5e-16 relative for x >= 8 (XLA's: 8.5e-16); digamma
within 1.2e-15 of ``max(|digamma(x)|, 1)`` (XLA's: 1.7e-15). For ``x > 0`` only (``x = 0`` gives ``+inf`` and
``-inf``; negative arguments are not handled): every argument here is a positive concentration
plus a count.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_HALF_LOG_2PI = 0.91893853320467274178
#: the argument is shifted up to at least this before the series
_SHIFT = 8
# Stirling: lgamma(z) = (z - 1/2) log z - z + log(2 pi) / 2 + sum_k B_2k / (2k (2k - 1) z^(2k - 1))
_LGAMMA_SERIES = (1 / 12, -1 / 360, 1 / 1260, -1 / 1680, 1 / 1188, -691 / 360360, 1 / 156, -3617 / 122400)
# digamma(z) = log z - 1 / (2z) - sum_k B_2k / (2k z^2k)
_DIGAMMA_SERIES = (1 / 12, -1 / 120, 1 / 252, -1 / 240, 1 / 132, -691 / 32760, 1 / 12, -3617 / 8160)


def _shifted(x):
    """``x``, whether it is shifted, the argument of the series (``>= 8``) and its reciprocal."""
    x = jnp.asarray(x)
    small = x < _SHIFT
    z = jnp.where(small, x + _SHIFT, x)
    return x, small, z, 1.0 / z


def _series(coefficients, r2):
    s = coefficients[-1]
    for c in coefficients[-2::-1]:
        s = s * r2 + c
    return s


@jax.custom_jvp
def lgamma(x):
    """``log Gamma(x)`` for ``x > 0`` (see the module text); its derivative is :func:`digamma`."""
    return _lgamma(x)


# Both are jitted: called outside ``jit`` (NumPyro's initialisation runs the model op by op, and
# so do density checks) each is one compiled program per shape instead of ~40 operations
# compiled one by one; inside ``jit`` they are inlined as before.
@jax.jit
def _lgamma(x):
    x, small, z, r = _shifted(x)
    out = (z - 0.5) * jnp.log(z) - z + _HALF_LOG_2PI + r * _series(_LGAMMA_SERIES, r * r)
    p = x
    for j in range(1, _SHIFT):
        p = p * (x + j)
    out = jnp.where(small, out - jnp.log(jnp.where(small, p, 1.0)), out)
    return jnp.where(x == jnp.inf, jnp.inf, out)


@jax.jit
def digamma(x):
    """``d/dx log Gamma(x)`` for ``x > 0``."""
    x, small, z, r = _shifted(x)
    out = jnp.log(z) - 0.5 * r - r * r * _series(_DIGAMMA_SERIES, r * r)
    shift = 0.0
    for j in range(_SHIFT):
        shift = shift + 1.0 / (x + j)
    out = jnp.where(small, out - shift, out)
    return jnp.where(x == jnp.inf, jnp.inf, out)


@lgamma.defjvp
def _lgamma_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return lgamma(x), digamma(x) * dx
